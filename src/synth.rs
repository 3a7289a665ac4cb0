//! `thermalloc synth`: a synthetic sequence and its poses.csv.

use std::path::PathBuf;
use thermalloc::data::synth::{write_sequence, SynthOptions};

#[derive(clap::Args)]
pub struct Args {
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 200)]
    frames: usize,
    /// The scene.
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// The pass over the scene: trajectory and time of day differ per pass.
    #[arg(long, default_value_t = 0)]
    pass: u32,
    #[arg(long, default_value_t = 144)]
    width: usize,
    #[arg(long, default_value_t = 96)]
    height: usize,
}

pub fn run(a: Args) -> thermalloc::Result<()> {
    let o = SynthOptions {
        frames: a.frames,
        seed: a.seed,
        pass: a.pass,
        width: a.width,
        height: a.height,
    };
    write_sequence(&a.out, &o)?;
    println!("{} frames in {}", a.frames, a.out.display());
    Ok(())
}
