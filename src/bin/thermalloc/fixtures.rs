//! `thermalloc fixtures`: the deterministic weights and frames of `weights-fixtures/`.

use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    #[arg(long, default_value = "weights-fixtures")]
    out: PathBuf,
    /// Also write default.safetensors, the contract's default config (~70 MB).
    #[arg(long)]
    default: bool,
}

pub fn run(a: Args) -> thermalloc::Result<()> {
    for f in thermalloc::model::fixtures::write_fixtures(&a.out, a.default)? {
        println!("{}", f.display());
    }
    Ok(())
}
