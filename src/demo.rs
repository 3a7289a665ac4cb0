//! `thermalloc demo`: a short synthetic pass, the bundled model on it, the table and the plot.

use crate::eval::{evaluate_into, render_table};
use std::path::{Path, PathBuf};
use thermalloc::data::dataset::DEFAULT_TOLERANCE_S;
use thermalloc::data::synth::{write_sequence, SynthOptions};
use thermalloc::EngineOptions;

/// The bundled model `demo` runs: trained on passes 0 and 1 of the synthetic scene (seed 7).
const DEMO_WEIGHTS: &str = "weights-fixtures/synth-trained.safetensors";
/// The untrained fixture, whose errors say nothing of accuracy.
const UNTRAINED_WEIGHTS: &str = "weights-fixtures/tiny.safetensors";

#[derive(clap::Args)]
pub struct Args {
    #[arg(long, default_value = DEMO_WEIGHTS)]
    weights: PathBuf,
    #[arg(long, default_value = "demo-output")]
    out: PathBuf,
    #[arg(long, default_value_t = 48)]
    frames: usize,
}

pub fn run(a: Args) -> thermalloc::Result<()> {
    let sequence = a.out.join("synthetic-pass2");
    println!(
        "thermalloc demo: rendering {} synthetic thermal frames into {}",
        a.frames,
        sequence.display()
    );
    let o = SynthOptions {
        frames: a.frames,
        pass: 2,
        ..Default::default()
    };
    write_sequence(&sequence, &o)?;
    let report = evaluate_into(
        &a.weights,
        &[sequence],
        &a.out,
        &EngineOptions::from_env()?,
        DEFAULT_TOLERANCE_S,
        None,
        &Default::default(),
    )?;
    print!("{}", render_table(&report));
    println!(
        "throughput: {:.2} frames/s on {} (decoding included)",
        report.frames_per_second, report.device
    );
    println!("plot: {}", a.out.join("trajectory.png").display());
    if a.weights == Path::new(DEMO_WEIGHTS) {
        println!(
            "note: {DEMO_WEIGHTS} was trained on passes 0 and 1 of this synthetic scene; pass 2, \
             rendered here, was held out. It is a small model of a synthetic town, not of your city."
        );
    } else if a.weights == Path::new(UNTRAINED_WEIGHTS) {
        println!(
            "note: {UNTRAINED_WEIGHTS} holds untrained random fixture weights, so these errors show \
             the pipeline working end to end, not localization accuracy."
        );
    }
    Ok(())
}
