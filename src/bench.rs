//! `thermalloc bench`: frames per second and achieved GFLOP/s, measured the same way every time.

use crate::engine_args::EngineArgs;
use crate::input_size::InputSize;
use crate::profile::{summarise, Profile};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};
use thermalloc::data::frame::synthetic_frame;
use thermalloc::model::cost::flops_per_frame;
use thermalloc::pose::metrics::median;
use thermalloc::{Backend, Engine, Frame, Model, Peaks, Result, Stream, StreamOptions};

#[derive(clap::Args)]
pub struct Args {
    #[arg(long)]
    weights: PathBuf,
    /// Frames timed in each mode.
    #[arg(long, default_value_t = 32, value_parser = clap::value_parser!(u32).range(1..))]
    frames: u32,
    #[command(flatten)]
    engine: EngineArgs,
    #[command(flatten)]
    size: InputSize,
    /// GPU time per op and per kernel, from timestamp queries, with each one's FLOPs, bytes,
    /// intensity and fraction of the adapter's roofline (`thermalloc peaks`).
    #[arg(long)]
    profile: bool,
    /// With --profile: the roofline drawn to this PNG, each kernel a point.
    #[arg(long, requires = "profile")]
    plot: Option<PathBuf>,
    /// The figures as one JSON object on standard output.
    #[arg(long)]
    json: bool,
    /// Feed `--frames` synthetic frames through the live-stream path instead (micro-batches,
    /// drops when behind a paced feed) and report frames/s, drops and latency.
    #[arg(long)]
    stream: bool,
    /// With --stream: frames per second to feed, like a camera (frames the engine cannot keep
    /// up with are dropped); without it, as fast as the engine takes them.
    #[arg(long, requires = "stream")]
    fps: Option<f64>,
}

/// GPU batches run before timing.
const WARMUP_BATCHES: usize = 2;

pub fn run(a: Args) -> Result<()> {
    let model = a.size.load(&a.weights)?;
    if a.stream {
        let report = measure_stream(model, &a)?;
        match a.json {
            true => println!(
                "{}",
                serde_json::to_string_pretty(&report).expect("serialisable")
            ),
            false => print!("{}", render_stream(&report)),
        }
        return Ok(());
    }
    let report = measure(model, &a)?;
    if let (Some(file), Some(profile), Some(peaks)) = (&a.plot, &report.profile, &report.peaks) {
        crate::plot::plot_roofline(profile, peaks, file)?;
    }
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&report).expect("serialisable")
        );
    } else {
        print!("{}", render(&report));
    }
    Ok(())
}

/// Timing over batches: per-frame figures from each call's wall time divided by the frames
/// that call ran (its poses).
#[derive(Clone, Debug, Serialize)]
pub struct Timing {
    pub frames_per_second: f64,
    pub ms_per_frame_median: f64,
    pub ms_per_frame_p90: f64,
    pub gflops_per_second: f64,
    pub batches: usize,
    /// Frames the timed calls ran, and the wall seconds they took in all.
    pub frames_timed: usize,
    pub seconds_timed: f64,
}

/// All timed frames passed to one `infer` call: each batch is uploaded while the one before
/// runs, so this is the throughput of a stream of frames.
#[derive(Clone, Debug, Serialize)]
pub struct Streamed {
    pub frames: usize,
    pub frames_per_second: f64,
    pub ms_per_frame: f64,
    pub gflops_per_second: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct BenchReport {
    pub adapter: String,
    pub backend: String,
    /// How activations and weights were stored: "f32" or "f16".
    pub precision: String,
    /// Dispatches per batch (ops in the graph, and copies into textures); 0 on the CPU.
    pub dispatches: usize,
    /// The dispatches the last timed batch recorded, counted by the encoder.
    pub dispatches_recorded: usize,
    /// `--batch`, and the frames per submission the engine runs: fewer where the adapter's
    /// limits cap it. Every timed call runs `batch` frames.
    pub batch_requested: usize,
    pub batch: usize,
    /// Frames behind the headline figures (the rotating inputs' timed calls).
    pub frames_timed: usize,
    pub height: usize,
    pub width: usize,
    pub gflop_per_frame: f64,
    /// GPU memory of the engine's planned graph (the figures `info` reports); None on the CPU.
    pub memory: Option<thermalloc::MemoryFigures>,
    /// The headline figures: inputs that change every batch (uploaded each time).
    pub frames_per_second: f64,
    pub ms_per_frame_median: f64,
    pub ms_per_frame_p90: f64,
    pub gflops_per_second: f64,
    /// The adapter's peaks (`thermalloc peaks`, kept in the cache folder); None on the CPU.
    pub peaks: Option<Peaks>,
    /// Why there are no peaks on a GPU, where they could not be measured.
    pub peaks_note: Option<String>,
    /// `gflops_per_second` over the adapter's f32 multiply-add peak.
    pub peak_fraction: Option<f64>,
    /// How the variants were picked: "off" (the fixed policy), "cached" or "full".
    pub tuning: String,
    /// Every pick came from the timing cache.
    pub tuned_from_cache: bool,
    /// The variants the engine picked, per kernel family.
    pub variants: BTreeMap<String, Vec<String>>,
    pub rotating_inputs: Timing,
    /// The same inputs, already uploaded, run again.
    pub same_inputs: Option<Timing>,
    pub streamed: Option<Streamed>,
    pub profile: Option<Profile>,
    /// Why there is no profile, where one was asked for and none could be taken.
    pub profile_note: Option<String>,
}

/// What `bench --stream` measured.
#[derive(Clone, Debug, Serialize)]
pub struct StreamBench {
    pub adapter: String,
    pub precision: String,
    pub height: usize,
    pub width: usize,
    pub gflop_per_frame: f64,
    /// Frames per second offered; None: as fast as the engine took them.
    pub fps_offered: Option<f64>,
    pub frames_offered: usize,
    pub frames_posed: u64,
    pub dropped: u64,
    pub frames_per_second: f64,
    pub gflops_per_second: f64,
    pub latency_ms_p50: f64,
    pub latency_ms_p90: f64,
    pub latency_ms_p99: f64,
    /// Batches run, by size.
    pub batches: BTreeMap<usize, u64>,
}

/// Synthetic frames through a [`Stream`]: paced at `--fps` with drops when behind, or flat out
/// with at most two batches waiting.
fn measure_stream(model: Model, a: &Args) -> Result<StreamBench> {
    let c = model.config.clone();
    let gflop = flops_per_frame(&c) as f64 * 1e-9;
    let mut engine = Engine::from_model(model, &a.engine.options()?)?;
    let batch = engine.capacity();
    let pool: Vec<Frame> = (0..2 * batch)
        .map(|i| synthetic_frame(c.input_width, c.input_height, true, 1000 + i as u64))
        .collect();
    // Warm-up: every batch size a stream may run is prepared once.
    for size in 1..=batch {
        engine.infer(&pool[..size])?;
    }
    let adapter = engine.device_name();
    let precision = engine.precision().name().to_string();
    let options = StreamOptions {
        max_batch: None,
        drop_when_behind: a.fps.is_some(),
        filter: None,
    };
    let mut stream = Stream::new(engine, options)?;
    let feeder = stream.feeder()?;
    stream.close();
    let offered = a.frames as usize;
    let posed = std::sync::Arc::new(AtomicU64::new(0));
    let fps = a.fps;
    let seen = posed.clone();
    let pusher = std::thread::spawn(move || -> Result<()> {
        let start = Instant::now();
        for i in 0..offered {
            // Paced, a frame is stamped when the camera would have captured it, not when the
            // pusher got to it: a loaded machine's lateness counts in the latency.
            let captured = match fps {
                Some(r) => {
                    let due = start + Duration::from_secs_f64(i as f64 / r);
                    std::thread::sleep(due.saturating_duration_since(Instant::now()));
                    due
                }
                // Flat out: at most two batches wait, so latency is the engine's own.
                None => {
                    while i as u64 >= seen.load(Ordering::Acquire) + 2 * batch as u64 {
                        std::thread::sleep(Duration::from_micros(200));
                    }
                    Instant::now()
                }
            };
            feeder.push_captured(pool[i % pool.len()].clone(), captured)?;
        }
        Ok(())
    });
    while let Some(p) = stream.pull() {
        p?;
        posed.fetch_add(1, Ordering::Release);
    }
    pusher
        .join()
        .map_err(|_| thermalloc::Error::Invalid("the feeding thread panicked".into()))??;
    let (_, stats) = stream.finish()?;
    Ok(StreamBench {
        adapter,
        precision,
        height: c.input_height,
        width: c.input_width,
        gflop_per_frame: gflop,
        fps_offered: fps,
        frames_offered: offered,
        frames_posed: stats.frames,
        dropped: stats.dropped,
        frames_per_second: stats.frames_per_second(),
        gflops_per_second: stats.frames_per_second() * gflop,
        latency_ms_p50: stats.latency_percentile_ms(50.0),
        latency_ms_p90: stats.latency_percentile_ms(90.0),
        latency_ms_p99: stats.latency_percentile_ms(99.0),
        batches: stats.batches,
    })
}

pub fn render_stream(r: &StreamBench) -> String {
    let offered = match r.fps_offered {
        Some(f) => format!("{f} frames/s offered, dropping when behind"),
        None => "flat out (at most two batches waiting)".to_string(),
    };
    let batches: Vec<String> = (r.batches.iter())
        .map(|(size, n)| format!("{n}×{size}"))
        .collect();
    format!(
        "adapter: {}\nstream of {} frames {}×{}, {}, {offered}, {:.3} GFLOP per frame\n\
         {} posed, {} dropped: {:.2} frames/s, {:.2} GFLOP/s; latency p50 {:.1} ms, p90 {:.1} \
         ms, p99 {:.1} ms; batches (count×size): {}\n",
        r.adapter,
        r.frames_offered,
        r.height,
        r.width,
        r.precision,
        r.gflop_per_frame,
        r.frames_posed,
        r.dropped,
        r.frames_per_second,
        r.gflops_per_second,
        r.latency_ms_p50,
        r.latency_ms_p90,
        r.latency_ms_p99,
        batches.join(" ")
    )
}

/// One timed call: its wall seconds and the frames it ran.
type Call = (f64, usize);

/// Times `run`, which returns the poses of the frames it ran.
fn time_call<T>(run: impl FnOnce() -> Result<Vec<T>>) -> Result<Call> {
    let t = Instant::now();
    let frames = run()?.len();
    Ok((t.elapsed().as_secs_f64(), frames))
}

fn timing(calls: &[Call], gflop: f64) -> Timing {
    let mut per_frame: Vec<f64> = calls
        .iter()
        .map(|&(s, frames)| s * 1e3 / frames as f64)
        .collect();
    per_frame.sort_by(f64::total_cmp);
    let median = median(&per_frame);
    Timing {
        frames_per_second: 1e3 / median,
        ms_per_frame_median: median,
        ms_per_frame_p90: thermalloc::pose::metrics::percentile(&per_frame, 0.9),
        gflops_per_second: gflop * 1e3 / median,
        batches: calls.len(),
        frames_timed: calls.iter().map(|c| c.1).sum(),
        seconds_timed: calls.iter().map(|c| c.0).sum(),
    }
}

/// Warm-up, then timed batches; the model's config fixes the input size.
fn measure(model: Model, a: &Args) -> Result<BenchReport> {
    let c = model.config.clone();
    let gflop = flops_per_frame(&c) as f64 * 1e-9;
    let mut engine = Engine::from_model(model, &a.engine.options()?)?;
    let gpu = engine.backend() == Backend::Gpu;
    // Each timed call is one submission: the batch the engine runs, not the one asked for.
    let batch = engine.capacity();
    let batches = (a.frames as usize).div_ceil(batch).max(1);
    // Twice a batch of distinct frames, so consecutive batches never repeat their inputs.
    let pool: Vec<Frame> = (0..2 * batch)
        .map(|i| synthetic_frame(c.input_width, c.input_height, true, 1000 + i as u64))
        .collect();
    let batch_of = |i: usize| -> Vec<Frame> {
        (0..batch)
            .map(|j| pool[(i * batch + j) % pool.len()].clone())
            .collect()
    };
    let report_tuning = match engine.tuning_report() {
        Some(t) => (t.mode.name().to_string(), t.from_cache),
        None => ("off".to_string(), false),
    };
    let mut variants: BTreeMap<String, Vec<String>> = BTreeMap::new();
    for (_, family, variant) in engine.variants() {
        let list = variants.entry(family.to_string()).or_default();
        if !list.iter().any(|v| v == variant) {
            list.push(variant.to_string());
        }
    }
    let warmup = if gpu { WARMUP_BATCHES } else { 1 };
    for i in 0..warmup {
        engine.infer(&batch_of(i))?;
    }
    let mut rotating = Vec::new();
    for i in 0..batches {
        let frames = batch_of(i + 1);
        rotating.push(time_call(|| engine.infer(&frames))?);
    }
    let (mut same_inputs, mut streamed, mut profile, mut profile_note) = (None, None, None, None);
    let (mut peaks, mut peaks_note) = (None, None);
    if gpu {
        let mut same = Vec::new();
        for _ in 0..batches {
            same.push(time_call(|| engine.rerun())?);
        }
        same_inputs = Some(timing(&same, gflop));
        let stream: Vec<Frame> = (0..batches).flat_map(|i| batch_of(i + 1)).collect();
        let t = Instant::now();
        engine.infer(&stream)?;
        let seconds = t.elapsed().as_secs_f64();
        streamed = Some(Streamed {
            frames: stream.len(),
            frames_per_second: stream.len() as f64 / seconds,
            ms_per_frame: seconds * 1e3 / stream.len() as f64,
            gflops_per_second: gflop * stream.len() as f64 / seconds,
        });
        // After the timed runs, so that measuring them (seconds, the first time) does not
        // disturb those.
        match engine.peaks() {
            Ok(p) => peaks = Some(p),
            Err(e) => peaks_note = Some(e.to_string()),
        }
        if a.profile {
            match engine.profile(&batch_of(0)) {
                Ok(t) => profile = Some(summarise(&t, batch, peaks.as_ref())),
                Err(e) => profile_note = Some(e.to_string()),
            }
        }
    }
    let t = timing(&rotating, gflop);
    Ok(BenchReport {
        adapter: engine.device_name(),
        backend: if gpu { "gpu" } else { "cpu" }.into(),
        precision: engine.precision().name().into(),
        dispatches: engine.dispatches_per_batch(),
        dispatches_recorded: engine.dispatches_recorded(),
        batch_requested: a.engine.batch as usize,
        batch,
        frames_timed: t.frames_timed,
        height: c.input_height,
        width: c.input_width,
        gflop_per_frame: gflop,
        memory: engine.memory_figures(),
        frames_per_second: t.frames_per_second,
        ms_per_frame_median: t.ms_per_frame_median,
        ms_per_frame_p90: t.ms_per_frame_p90,
        gflops_per_second: t.gflops_per_second,
        peak_fraction: peaks
            .as_ref()
            .map(|p| t.gflops_per_second / p.fma_f32_gflops),
        peaks,
        peaks_note,
        tuning: report_tuning.0,
        tuned_from_cache: report_tuning.1,
        variants,
        rotating_inputs: t,
        same_inputs,
        streamed,
        profile,
        profile_note,
    })
}

/// The report as text for a terminal.
pub fn render(r: &BenchReport) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    writeln!(s, "adapter: {}", r.adapter).unwrap();
    let source = if r.tuned_from_cache {
        ", all from the timing cache"
    } else {
        ""
    };
    writeln!(s, "kernel variants (tuning {}{source}):", r.tuning).unwrap();
    for (family, variants) in &r.variants {
        writeln!(s, "  {family}: {}", variants.join(", ")).unwrap();
    }
    let capped = match r.batch < r.batch_requested {
        true => format!(
            " (--batch {} capped by the adapter's limits)",
            r.batch_requested
        ),
        false => String::new(),
    };
    writeln!(
        s,
        "input {}×{}, batch {}{capped}, {}, {} dispatches per batch, {:.3} GFLOP per frame (a multiply-add counted as 2)",
        r.height, r.width, r.batch, r.precision, r.dispatches, r.gflop_per_frame
    )
    .unwrap();
    let row = |s: &mut String, name: &str, t: &Timing| {
        writeln!(
            s,
            "{name:<16} {:>9.2} frames/s  {:>9.2} ms/frame median  {:>9.2} p90  {:>7.2} GFLOP/s  ({} batches, {} frames)",
            t.frames_per_second, t.ms_per_frame_median, t.ms_per_frame_p90, t.gflops_per_second, t.batches, t.frames_timed
        )
        .unwrap();
    };
    row(&mut s, "rotating inputs", &r.rotating_inputs);
    if let Some(t) = &r.same_inputs {
        row(&mut s, "same inputs", t);
    }
    if let Some(t) = &r.streamed {
        writeln!(
            s,
            "{:<16} {:>9.2} frames/s  {:>9.2} ms/frame (all {} frames in one call, each batch uploaded while the last runs)  {:>7.2} GFLOP/s",
            "streamed", t.frames_per_second, t.ms_per_frame, t.frames, t.gflops_per_second
        )
        .unwrap();
    }
    match (&r.peaks, r.peak_fraction) {
        (Some(p), Some(fraction)) => writeln!(
            s,
            "{:.1} % of the adapter's f32 multiply-add peak ({:.1} GFLOP/s; copy {:.1} GB/s, \
             {:.1} µs a dispatch: `thermalloc peaks`{})",
            100.0 * fraction,
            p.fma_f32_gflops,
            p.copy_gbps,
            p.dispatch_us,
            crate::peaks::measured_ago(p).map_or(String::new(), |age| format!(", {age}"))
        )
        .unwrap(),
        _ => {
            if let Some(note) = &r.peaks_note {
                writeln!(s, "peaks: {note}").unwrap();
            }
        }
    }
    if let Some(note) = &r.profile_note {
        writeln!(s, "profile: {note}").unwrap();
    }
    if let Some(p) = &r.profile {
        s.push_str(&crate::profile::render(p));
    }
    s
}
