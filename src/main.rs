//! The `thermalloc` command line.

use clap::{Parser, Subcommand, ValueEnum};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use thermalloc::frame::collect_frame_paths;
use thermalloc::{Backend, Engine, EngineOptions, Frame};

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

#[derive(Clone, Copy, ValueEnum)]
enum BackendArg {
    Gpu,
    Cpu,
}

#[derive(Subcommand)]
enum Command {
    /// Print the pose of each frame as CSV: frame,x,y,z,qw,qx,qy,qz.
    Infer {
        #[arg(long)]
        weights: PathBuf,
        #[arg(long, value_enum, default_value = "gpu")]
        backend: BackendArg,
        /// Frames per GPU submission.
        #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u32).range(1..=4096))]
        batch: u32,
        /// Write the CSV here instead of standard output (atomically: a temporary file renamed).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Report a frame that cannot be read and go on without it, instead of stopping.
        #[arg(long)]
        keep_going: bool,
        /// PNG frames, or directories of them (taken in name order).
        #[arg(required = true)]
        frames: Vec<PathBuf>,
    },
    /// What a weights file holds: naming, config, tokens, parameters, FLOPs, memory, batch limits.
    Info {
        #[arg(long)]
        weights: PathBuf,
        /// Figures for this input height instead of the config's (with --width).
        #[arg(long, requires = "width", value_parser = clap::value_parser!(u32).range(1..=8192))]
        height: Option<u32>,
        #[arg(long, requires = "height", value_parser = clap::value_parser!(u32).range(1..=8192))]
        width: Option<u32>,
        /// List the file's keys that the model does not use.
        #[arg(long)]
        verbose: bool,
    },
    /// Frames per second and GFLOP/s: warm-up, then timed batches (rotating and same inputs).
    Bench {
        #[arg(long)]
        weights: PathBuf,
        #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u32).range(1..=4096))]
        batch: u32,
        /// Frames timed in each mode.
        #[arg(long, default_value_t = 32, value_parser = clap::value_parser!(u32).range(1..))]
        frames: u32,
        #[arg(long, value_enum, default_value = "gpu")]
        backend: BackendArg,
        /// Another input size than the config's (the position embedding is zeroed: speed only).
        #[arg(long, requires = "width", value_parser = clap::value_parser!(u32).range(1..=8192))]
        height: Option<u32>,
        #[arg(long, requires = "height", value_parser = clap::value_parser!(u32).range(1..=8192))]
        width: Option<u32>,
        /// GPU time per op and per kernel family, from timestamp queries.
        #[arg(long)]
        profile: bool,
        /// The figures as one JSON object on standard output.
        #[arg(long)]
        json: bool,
    },
    /// The paper's error table on datasets (a poses.csv folder or the STheReO layout), with
    /// predictions.csv, errors.csv, summary.json and trajectory.png.
    Eval {
        #[arg(long)]
        weights: PathBuf,
        /// A sequence folder; give several for several rows.
        #[arg(long = "dataset", required = true)]
        datasets: Vec<PathBuf>,
        #[arg(long, default_value = "eval-output")]
        out: PathBuf,
        #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u32).range(1..=4096))]
        batch: u32,
        #[arg(long, value_enum, default_value = "gpu")]
        backend: BackendArg,
        /// STheReO: frames further than this from every pose are skipped (seconds).
        #[arg(long, default_value_t = thermalloc::dataset::DEFAULT_TOLERANCE_S)]
        tolerance: f64,
    },
    /// A synthetic thermal sequence: a procedural town seen from a moving camera, 16-bit PNGs
    /// (14-bit values) and poses.csv.
    Synth {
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
    },
    /// The raw frame (on the 8-bit scale) and the preprocessed one side by side, to tune the
    /// preprocessing; the flags override the file's config.
    Preprocess {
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
    },
    /// Make a short synthetic sequence, run the bundled model on it, print the table and the
    /// throughput, and write the plot.
    Demo {
        #[arg(long, default_value = DEMO_WEIGHTS)]
        weights: PathBuf,
        #[arg(long, default_value = "demo-output")]
        out: PathBuf,
        #[arg(long, default_value_t = 48)]
        frames: usize,
    },
    /// Write the deterministic fixtures (tiny weights and frames) into a directory.
    Fixtures {
        #[arg(long, default_value = "weights-fixtures")]
        out: PathBuf,
        /// Also write default.safetensors, the contract's default config (~70 MB).
        #[arg(long)]
        default: bool,
    },
}

fn engine_options(backend: BackendArg, batch: u32) -> EngineOptions {
    EngineOptions {
        backend: match backend {
            BackendArg::Gpu => Backend::Gpu,
            BackendArg::Cpu => Backend::Cpu,
        },
        max_batch: batch as usize,
        adapter: None,
    }
}

fn infer(
    weights: &Path,
    backend: BackendArg,
    batch: u32,
    out: Option<&Path>,
    keep_going: bool,
    inputs: &[PathBuf],
) -> thermalloc::Result<()> {
    let paths = collect_frame_paths(inputs)?;
    let mut engine = Engine::new(weights, &engine_options(backend, batch))?;
    eprintln!(
        "thermalloc: {} frames on {}",
        paths.len(),
        engine.device_name()
    );
    let mut csv = String::from("frame,x,y,z,qw,qx,qy,qz\n");
    let start = std::time::Instant::now();
    let mut skipped = 0;
    for chunk in paths.chunks(batch as usize) {
        let mut frames = Vec::with_capacity(chunk.len());
        let mut names = Vec::with_capacity(chunk.len());
        for path in chunk {
            match Frame::load(path) {
                Ok(f) => {
                    frames.push(f);
                    names.push(path);
                }
                Err(e) if keep_going => {
                    eprintln!("thermalloc: skipped: {e}");
                    skipped += 1;
                }
                Err(e) => return Err(e),
            }
        }
        for (path, pose) in names.iter().zip(engine.infer(&frames)?) {
            let a = pose.to_array();
            let cols: Vec<String> = a.iter().map(f32::to_string).collect();
            csv.push_str(&format!("{},{}\n", path.display(), cols.join(",")));
        }
    }
    let secs = start.elapsed().as_secs_f64();
    let done = paths.len() - skipped;
    eprintln!(
        "thermalloc: {:.1} ms per frame ({done} frames, {:.2} s, decoding included){}",
        1e3 * secs / done.max(1) as f64,
        secs,
        if skipped > 0 {
            format!("; {skipped} bad frames skipped")
        } else {
            String::new()
        }
    );
    match out {
        Some(path) => thermalloc::output::write_atomically(path, csv.as_bytes()),
        None => std::io::stdout()
            .write_all(csv.as_bytes())
            .map_err(|e| thermalloc::Error::Invalid(format!("standard output: {e}"))),
    }
}

/// The bundled model `demo` runs: trained on passes 0 and 1 of the synthetic scene (seed 7).
const DEMO_WEIGHTS: &str = "weights-fixtures/synth-trained.safetensors";
/// The untrained fixture, whose errors say nothing of accuracy.
const UNTRAINED_WEIGHTS: &str = "weights-fixtures/tiny.safetensors";

fn eval(
    weights: &Path,
    datasets: &[PathBuf],
    out: &Path,
    batch: u32,
    backend: BackendArg,
    tolerance: f64,
    progress: bool,
) -> thermalloc::Result<thermalloc::eval::Report> {
    let sequences = datasets
        .iter()
        .map(|d| thermalloc::dataset::open(d, tolerance))
        .collect::<thermalloc::Result<Vec<_>>>()?;
    let mut engine = Engine::new(weights, &engine_options(backend, batch))?;
    let report = thermalloc::eval::evaluate(&mut engine, sequences, batch as usize, progress)?;
    thermalloc::eval::write_outputs(&report, out)?;
    Ok(report)
}

fn preprocess(
    weights: &Path,
    frame: &Path,
    out: &Path,
    overrides: [Option<f32>; 4],
) -> thermalloc::Result<()> {
    let mut config = thermalloc::weights::TensorStore::open(weights)?.config()?;
    let [contrast, brightness, sharpen, sigma] = overrides;
    config.contrast = contrast.unwrap_or(config.contrast);
    config.brightness = brightness.unwrap_or(config.brightness);
    config.sharpen = sharpen.unwrap_or(config.sharpen);
    config.sigma = sigma.unwrap_or(config.sigma);
    config.validate()?;
    let f = Frame::load(frame)?;
    let raw_only = thermalloc::Config {
        contrast: 1.0,
        brightness: 0.0,
        sharpen: 0.0,
        ..config.clone()
    };
    let left = thermalloc::cpu::preprocess::sharpened(&f, &raw_only);
    let right = thermalloc::cpu::preprocess::sharpened(&f, &config);
    let (w, h) = (f.width, f.height);
    let mut side = vec![0u8; 2 * w * h];
    for y in 0..h {
        for x in 0..w {
            side[y * 2 * w + x] = left[y * w + x].round() as u8;
            side[y * 2 * w + w + x] = right[y * w + x].round() as u8;
        }
    }
    Frame::from_u8(2 * w, h, side)?.save_png(out)?;
    println!(
        "{}: raw (left) and preprocessed (right): contrast {}, brightness {}, sharpen {}, sigma {}",
        out.display(),
        config.contrast,
        config.brightness,
        config.sharpen,
        config.sigma
    );
    Ok(())
}

fn demo(weights: &Path, out: &Path, frames: usize) -> thermalloc::Result<()> {
    let sequence = out.join("synthetic-pass2");
    println!(
        "thermalloc demo: rendering {frames} synthetic thermal frames into {}",
        sequence.display()
    );
    let o = thermalloc::synth::SynthOptions {
        frames,
        pass: 2,
        ..Default::default()
    };
    thermalloc::synth::write_sequence(&sequence, &o)?;
    let report = eval(
        weights,
        &[sequence],
        out,
        8,
        BackendArg::Gpu,
        thermalloc::dataset::DEFAULT_TOLERANCE_S,
        true,
    )?;
    print!("{}", thermalloc::eval::render_table(&report));
    println!(
        "throughput: {:.2} frames/s on {} (decoding included)",
        report.frames_per_second, report.device
    );
    println!("plot: {}", out.join("trajectory.png").display());
    if weights == Path::new(DEMO_WEIGHTS) {
        println!(
            "note: {DEMO_WEIGHTS} was trained on passes 0 and 1 of this synthetic scene; pass 2, \
             rendered here, was held out. It is a small model of a synthetic town, not of your city."
        );
    } else if weights == Path::new(UNTRAINED_WEIGHTS) {
        println!(
            "note: {UNTRAINED_WEIGHTS} holds untrained random fixture weights, so these errors show \
             the pipeline working end to end, not localization accuracy."
        );
    }
    Ok(())
}

fn bench(
    weights: &Path,
    batch: u32,
    frames: u32,
    backend: BackendArg,
    size: Option<(u32, u32)>,
    profile: bool,
    json: bool,
) -> thermalloc::Result<()> {
    use thermalloc::bench::{BenchBackend, BenchOptions};
    let mut model = thermalloc::Model::load(weights)?;
    if let Some((h, w)) = size {
        model = model.resized_for_figures(h as usize, w as usize)?;
    }
    let options = BenchOptions {
        backend: match backend {
            BackendArg::Gpu => BenchBackend::Gpu,
            BackendArg::Cpu => BenchBackend::Cpu,
        },
        batch: batch as usize,
        frames: frames as usize,
        warmup_batches: 2,
        profile,
    };
    let report = thermalloc::bench::run(&model, None, &options)?;
    if json {
        println!(
            "{}",
            serde_json::to_string_pretty(&report).expect("serialisable")
        );
    } else {
        print!("{}", thermalloc::bench::render(&report));
    }
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Infer {
            weights,
            backend,
            batch,
            out,
            keep_going,
            frames,
        } => infer(
            &weights,
            backend,
            batch,
            out.as_deref(),
            keep_going,
            &frames,
        ),
        Command::Info {
            weights,
            height,
            width,
            verbose,
        } => {
            let size = height.zip(width).map(|(h, w)| (h as usize, w as usize));
            let adapter = thermalloc::gpu::GpuContext::new(None)
                .map(|ctx| (ctx.adapter_name(), ctx.limits.clone()))
                .map_err(|e| e.to_string());
            thermalloc::stats::info_report(&weights, size, adapter, verbose)
                .map(|text| print!("{text}"))
        }
        Command::Bench {
            weights,
            batch,
            frames,
            backend,
            height,
            width,
            profile,
            json,
        } => bench(
            &weights,
            batch,
            frames,
            backend,
            height.zip(width),
            profile,
            json,
        ),
        Command::Eval {
            weights,
            datasets,
            out,
            batch,
            backend,
            tolerance,
        } => eval(&weights, &datasets, &out, batch, backend, tolerance, true).map(|report| {
            print!("{}", thermalloc::eval::render_table(&report));
            println!(
                "{:.2} frames/s on {}; outputs in {}",
                report.frames_per_second,
                report.device,
                out.display()
            );
        }),
        Command::Synth {
            out,
            frames,
            seed,
            pass,
            width,
            height,
        } => {
            let o = thermalloc::synth::SynthOptions {
                frames,
                seed,
                pass,
                width,
                height,
            };
            thermalloc::synth::write_sequence(&out, &o)
                .map(|()| println!("{} frames in {}", frames, out.display()))
        }
        Command::Preprocess {
            weights,
            frame,
            out,
            contrast,
            brightness,
            sharpen,
            sigma,
        } => preprocess(
            &weights,
            &frame,
            &out,
            [contrast, brightness, sharpen, sigma],
        ),
        Command::Demo {
            weights,
            out,
            frames,
        } => demo(&weights, &out, frames),
        Command::Fixtures { out, default } => thermalloc::fixtures::write_fixtures(&out, default)
            .map(|files| {
                for f in files {
                    println!("{}", f.display());
                }
            }),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("thermalloc: error: {e}");
            ExitCode::from(1)
        }
    }
}
