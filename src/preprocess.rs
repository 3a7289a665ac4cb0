//! `thermalloc preprocess`: the raw frame and the preprocessed one side by side (Fig. 2a).

use std::path::PathBuf;
use thermalloc::model::weights::TensorStore;
use thermalloc::FrameFile;
use thermalloc::{sharpened_8bit, Config, Frame};

#[derive(clap::Args)]
pub struct Args {
    #[arg(long)]
    weights: PathBuf,
    frame: PathBuf,
    #[arg(long)]
    out: PathBuf,
    #[arg(long)]
    contrast: Option<f32>,
    #[arg(long)]
    brightness: Option<f32>,
    #[arg(long)]
    sharpen: Option<f32>,
    #[arg(long)]
    sigma: Option<f32>,
}

pub fn run(a: Args) -> thermalloc::Result<()> {
    let mut config = TensorStore::open(&a.weights)?.config()?;
    config.contrast = a.contrast.unwrap_or(config.contrast);
    config.brightness = a.brightness.unwrap_or(config.brightness);
    config.sharpen = a.sharpen.unwrap_or(config.sharpen);
    config.sigma = a.sigma.unwrap_or(config.sigma);
    config.validate()?;
    let f = Frame::load(&a.frame)?;
    let raw_only = Config {
        contrast: 1.0,
        brightness: 0.0,
        sharpen: 0.0,
        ..config.clone()
    };
    let left = sharpened_8bit(&f, &raw_only);
    let right = sharpened_8bit(&f, &config);
    let w = f.width;
    let side: Vec<u8> = left
        .chunks_exact(w)
        .zip(right.chunks_exact(w))
        .flat_map(|(lr, rr)| lr.iter().chain(rr).copied())
        .collect();
    Frame::from_u8(2 * w, f.height, side)?.save(&a.out)?;
    println!(
        "{}: raw (left) and preprocessed (right): contrast {}, brightness {}, sharpen {}, sigma {}",
        a.out.display(),
        config.contrast,
        config.brightness,
        config.sharpen,
        config.sigma
    );
    Ok(())
}
