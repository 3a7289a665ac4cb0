//! The `thermalloc` command line: one file per command, each on the library's front door.

mod bench;
mod demo;
mod engine_args;
mod eval;
mod filter_args;
mod fixtures;
mod frames;
mod infer;
mod info;
mod input_size;
mod peaks;
mod plot;
mod preprocess;
mod profile;
mod stream;
mod synth;
mod tune;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "thermalloc",
    version,
    about = "ThermalLoc thermal-camera relocalization on any GPU"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Print the pose of each frame as CSV: frame,x,y,z,qw,qx,qy,qz.
    Infer(infer::Args),
    /// What a weights file holds: naming, config, tokens, parameters, FLOPs, memory, batch limits.
    Info(info::Args),
    /// Frames per second and GFLOP/s: warm-up, then timed batches (rotating and same inputs).
    Bench(bench::Args),
    /// The paper's error table on datasets (a poses.csv folder or the STheReO layout), with
    /// predictions.csv, errors.csv, summary.json and trajectory.png.
    Eval(eval::Args),
    /// A synthetic thermal sequence: a procedural town seen from a moving camera, 16-bit PNGs
    /// (14-bit values) and poses.csv.
    Synth(synth::Args),
    /// The raw frame (on the 8-bit scale) and the preprocessed one side by side, to tune the
    /// preprocessing; the flags override the file's config.
    Preprocess(preprocess::Args),
    /// Make a short synthetic sequence, run the bundled model on it, print the table and the
    /// throughput, and write the plot.
    Demo(demo::Args),
    /// Poses of a live raw camera stream (gray16le or gray8 frames back to back, as ffmpeg or
    /// GStreamer write them), one line per frame as each is computed.
    Stream(stream::Args),
    /// The frames the inputs hold, as the engine reads them (a line each; `--out`: as PNGs).
    Frames(frames::Args),
    /// Write the deterministic fixtures (tiny weights and frames) into a directory.
    Fixtures(fixtures::Args),
    /// Time every kernel variant of the model's graph on this adapter and fill the timing cache.
    Tune(tune::Args),
    /// The adapter's own peaks, measured: multiply-add GFLOP/s (f32, f16), buffer and texture
    /// GB/s, µs per dispatch; kept per adapter in the cache folder.
    Peaks(peaks::Args),
}

/// The library reports through `log`; the command line prints its crates' messages on stderr
/// (`THERMALLOC_LOG` as `RUST_LOG` sets other levels and crates, e.g. `wgpu_core=warn`).
fn print_the_library_s_messages() {
    use std::io::Write;
    // Under THERMALLOC_VALIDATION=1, the validation layer's messages (wgpu_hal's) as well.
    let validation = thermalloc::EngineOptions::from_env().is_ok_and(|o| o.validation);
    let wgpu_hal = match validation {
        true => log::LevelFilter::Warn,
        false => log::LevelFilter::Off,
    };
    env_logger::Builder::new()
        .filter_level(log::LevelFilter::Off)
        .filter_module("thermalloc", log::LevelFilter::Info)
        .filter_module("wgpu_hal", wgpu_hal)
        .parse_env("THERMALLOC_LOG")
        .format(|out, record| match record.level() {
            log::Level::Error | log::Level::Warn => {
                writeln!(out, "thermalloc: warning: {}", record.args())
            }
            _ => writeln!(out, "thermalloc: {}", record.args()),
        })
        .init();
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    thermalloc::give_mesa_a_runtime_dir();
    print_the_library_s_messages();
    let result = match cli.command {
        Command::Infer(a) => infer::run(a),
        Command::Info(a) => info::run(a),
        Command::Bench(a) => bench::run(a),
        Command::Eval(a) => eval::run(a),
        Command::Synth(a) => synth::run(a),
        Command::Preprocess(a) => preprocess::run(a),
        Command::Demo(a) => demo::run(a),
        Command::Fixtures(a) => fixtures::run(a),
        Command::Frames(a) => frames::run(a),
        Command::Tune(a) => tune::run(a),
        Command::Stream(a) => stream::run(a),
        Command::Peaks(a) => peaks::run(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("thermalloc: error: {e}");
            ExitCode::from(1)
        }
    }
}
