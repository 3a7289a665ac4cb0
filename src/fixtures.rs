//! `thermalloc fixtures`: the deterministic weights and frames of `weights-fixtures/`, or random
//! weights of any config (any §6 system) for `bench` and `info`.

use std::path::PathBuf;
use thermalloc::model::Naming;
use thermalloc::Config;
use thermalloc_fixtures::{random_model, save, state_dict, write_fixtures, TINY_SEED};

#[derive(clap::Args)]
pub struct Args {
    #[arg(long, default_value = "weights-fixtures")]
    out: PathBuf,
    /// Also write default.safetensors, the contract's default config (~70 MB).
    #[arg(long, conflicts_with = "config")]
    default: bool,
    /// Instead, write OUT/NAME.safetensors: random weights of this config (JSON, §2 and §6
    /// fields over the defaults), e.g. '{"architecture": "atloc"}'.
    #[arg(long)]
    config: Option<String>,
    #[arg(long, default_value = "random", requires = "config")]
    name: String,
}

pub fn run(a: Args) -> thermalloc::Result<()> {
    if let Some(json) = &a.config {
        let config = Config::from_json(json)?;
        std::fs::create_dir_all(&a.out).map_err(|e| thermalloc::Error::io(&a.out, e))?;
        let path = a.out.join(format!("{}.safetensors", a.name));
        let model = random_model(&config, TINY_SEED + 2);
        save(
            &path,
            &state_dict(&model, Naming::Torchvision),
            Some(&config),
        )?;
        println!("{}", path.display());
        return Ok(());
    }
    for f in write_fixtures(&a.out, a.default)? {
        println!("{}", f.display());
    }
    Ok(())
}
