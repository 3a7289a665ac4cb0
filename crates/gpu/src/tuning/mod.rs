//! Self-tuning: for every distinct (family, shape, batch) of the planned graph, each variant
//! the adapter can run is checked against the family's portable reference variant on the
//! engine's own buffers and timed; the fastest that agrees is kept, and the picks go to a timing
//! cache on disk ([`cache`]) so that a later engine on the same adapter, driver and shaders
//! tunes nothing. A variant that disagrees is dropped with a warning naming it.

mod apply;
pub mod cache;

pub(crate) use apply::select;

use crate::context::GpuContext;
use crate::kernels::{Batch, KernelOp};
use crate::pipeline::{Bound, Grid, Pipeline};
use crate::precision::Precision;
use std::path::PathBuf;
use std::time::{Duration, Instant};
use thermalloc_core::error::{Error, Result};

/// `THERMALLOC_TUNE`: off (the fixed policy), cached (tune what the cache lacks), full (retune).
pub const TUNE_ENV: &str = "THERMALLOC_TUNE";
/// `THERMALLOC_TUNE_BUDGET`: seconds an engine build may spend tuning.
pub const BUDGET_ENV: &str = "THERMALLOC_TUNE_BUDGET";
/// The budget when none is given: what a first `infer` may wait on llvmpipe.
pub const DEFAULT_BUDGET: Duration = Duration::from_secs(10);

/// Timed runs of each variant in the running, after its first run; the median is kept.
const RUNS: usize = 3;
/// A variant whose first run is this many times slower than the best so far is out of the
/// running: its first run is all the timing it gets.
const HOPELESS: f64 = 2.0;
/// A variant agrees with the reference when every output is within this of it, relative to
/// max(|reference|, RMS of the reference): a few f32 roundings of a different summation order.
const TOLERANCE: f64 = 2e-5;
/// In f16 two correct variants can round one output a unit of the last place apart (2⁻¹⁰).
const F16_TOLERANCE: f64 = 2e-3;

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum TuneMode {
    /// The fixed policy from the adapter's properties; no timing, no cache.
    Off,
    /// Picks from the cache; what it lacks is tuned (within the budget) and added.
    Cached,
    /// Everything retuned and the cache rewritten.
    Full,
}

impl TuneMode {
    pub fn name(self) -> &'static str {
        match self {
            TuneMode::Off => "off",
            TuneMode::Cached => "cached",
            TuneMode::Full => "full",
        }
    }
}

/// How an engine build tunes.
#[derive(Clone, Debug, PartialEq)]
pub struct TuningOptions {
    pub mode: TuneMode,
    /// The most an engine build spends timing; None: no limit (`thermalloc tune`). It is
    /// checked before each op's trial, so a build overruns it by at most one op's trial.
    pub budget: Option<Duration>,
    /// Where the timing cache and the pipeline cache live; None: [`cache::default_dir`].
    pub cache_dir: Option<PathBuf>,
    /// Test knob: this variant ("family/variant") is timed as if 1000× slower.
    #[doc(hidden)]
    pub slow_variant: Option<String>,
    /// Test knob: this variant's output is corrupted before the check.
    #[doc(hidden)]
    pub wrong_variant: Option<String>,
    /// Test knob: this variant is dispatched over the first row of its grid only, so it
    /// writes part of its output.
    #[doc(hidden)]
    pub partial_variant: Option<String>,
}

impl Default for TuningOptions {
    fn default() -> Self {
        TuningOptions {
            mode: TuneMode::Cached,
            budget: Some(DEFAULT_BUDGET),
            cache_dir: None,
            slow_variant: None,
            wrong_variant: None,
            partial_variant: None,
        }
    }
}

impl TuningOptions {
    /// The defaults with `THERMALLOC_TUNE` and `THERMALLOC_TUNE_BUDGET` applied.
    pub fn from_env() -> Result<TuningOptions> {
        let mut o = TuningOptions::default();
        match std::env::var(TUNE_ENV).ok().as_deref() {
            None | Some("") | Some("cached") => {}
            Some("off") => o.mode = TuneMode::Off,
            Some("full") => o.mode = TuneMode::Full,
            Some(other) => {
                return Err(Error::Invalid(format!(
                    "{TUNE_ENV}={other:?}: expected off, cached or full"
                )))
            }
        }
        if let Some(text) = std::env::var(BUDGET_ENV).ok().filter(|s| !s.is_empty()) {
            let seconds: f64 = text
                .parse()
                .ok()
                .filter(|s: &f64| s.is_finite() && *s >= 0.0)
                .ok_or_else(|| {
                    Error::Invalid(format!(
                        "{BUDGET_ENV}={text:?}: expected a number of seconds ≥ 0"
                    ))
                })?;
            o.budget = Some(Duration::from_secs_f64(seconds));
        }
        Ok(o)
    }
}

/// One variant's showing on one op.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct VariantTime {
    pub variant: String,
    /// Median seconds per dispatch; None where it was not timed (from the cache, or dropped).
    pub seconds: Option<f64>,
    /// Whether its output agreed with the reference variant's.
    pub agrees: bool,
}

/// Where an op's pick came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum PickSource {
    Cache,
    Measured,
    /// The fixed policy: tuning off, or the budget ran out before this op.
    Policy,
}

/// The tuning of one op.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct TuneRecord {
    pub op: String,
    pub family: &'static str,
    /// The cache key: family, params for the batch, constants.
    pub key: String,
    pub times: Vec<VariantTime>,
    pub pick: &'static str,
    pub source: PickSource,
    pub flops: u64,
    pub bytes: u64,
}

/// What tuning did at an engine build.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct TuneReport {
    pub mode: TuneMode,
    pub records: Vec<TuneRecord>,
    /// The timing cache file, where there is one.
    pub cache_file: Option<PathBuf>,
    /// Every op with several candidates took its pick from the cache: nothing was timed.
    pub from_cache: bool,
    pub seconds: f64,
}

/// One tunable op as the runtime gives it: its candidates (the reference first), the batch it
/// runs for, and what each candidate needs to run: a pipeline and a bind group writing into a
/// scratch output.
pub struct Trial<'a> {
    pub op: &'a str,
    pub batch: Batch,
    pub candidates: Vec<(Box<dyn KernelOp>, std::sync::Arc<Pipeline>, Bound)>,
    pub scratch: &'a wgpu::Buffer,
    pub output_floats: usize,
    /// How the output is stored.
    pub precision: Precision,
}

/// The key of an op in the timing cache.
pub fn key(
    op: &dyn KernelOp,
    reference: &dyn KernelOp,
    batch: Batch,
    precision: Precision,
) -> String {
    let hex: String = op
        .uniform(batch)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    let constants = reference.pipeline().constants;
    match precision {
        Precision::F32 => format!("{}|{hex}|{constants:?}", op.family()),
        Precision::F16 => format!("{}|{hex}|{constants:?}|f16", op.family()),
    }
}

/// Median GPU seconds of one dispatch over `runs` runs: timestamps around each dispatch
/// where the adapter has them, else wall time around each submission.
fn time_dispatch(
    ctx: &GpuContext,
    p: &Pipeline,
    bg: &Bound,
    grid: Grid,
    runs: usize,
) -> Result<f64> {
    let run = |timestamps: Option<&wgpu::QuerySet>, n: usize| -> wgpu::SubmissionIndex {
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            for i in 0..n {
                if let Some(q) = timestamps {
                    pass.write_timestamp(q, 2 * i as u32);
                }
                p.encode(&mut pass, bg, grid);
                if let Some(q) = timestamps {
                    pass.write_timestamp(q, 2 * i as u32 + 1);
                }
            }
        }
        ctx.queue.submit([enc.finish()])
    };
    let wait = |s| ctx.wait_for(s);
    let mut seconds: Vec<f64> = if ctx.has_timestamps() {
        let queries = ctx.device.create_query_set(&wgpu::QuerySetDescriptor {
            label: Some("tuning"),
            ty: wgpu::QueryType::Timestamp,
            count: 2 * runs as u32,
        });
        wait(run(Some(&queries), runs))?;
        let ticks = ctx.read_timestamps(&queries, 2 * runs)?;
        let period = ctx.queue.get_timestamp_period() as f64 * 1e-9;
        ticks
            .chunks_exact(2)
            .map(|t| t[1].saturating_sub(t[0]) as f64 * period)
            .collect()
    } else {
        let mut wall = Vec::with_capacity(runs);
        for _ in 0..runs {
            let start = Instant::now();
            wait(run(None, 1))?;
            wall.push(start.elapsed().as_secs_f64());
        }
        wall
    };
    seconds.sort_by(f64::total_cmp);
    Ok(seconds[runs / 2])
}

/// Largest error of `got` against `want`, relative to max(|want|, RMS of want).
fn max_rel_error(got: &[f32], want: &[f32]) -> f64 {
    let rms = (want.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / want.len().max(1) as f64)
        .sqrt()
        .max(1e-30);
    got.iter()
        .zip(want)
        .map(|(&g, &w)| {
            let e = (g as f64 - w as f64).abs() / (w as f64).abs().max(rms);
            if e.is_nan() {
                f64::INFINITY
            } else {
                e
            }
        })
        .fold(0.0, f64::max)
}

/// Checks and times every candidate of a trial; the index of the fastest that agrees with
/// the reference (candidate 0, which is always kept), and each one's showing. Each candidate
/// runs twice (the first untimed; the second's output checked and its time taken); those not
/// [`HOPELESS`] against the best so
/// far are timed [`RUNS`] more times. The reference goes first, for its output, and is timed
/// in full last, if it is still in the running.
pub fn run_trial(
    ctx: &GpuContext,
    trial: &Trial<'_>,
    options: &TuningOptions,
) -> Result<(usize, Vec<VariantTime>)> {
    let name = |op: &dyn KernelOp| format!("{}/{}", op.family(), op.variant());
    let slowed = |op: &dyn KernelOp, s: f64| {
        let slow = options.slow_variant.as_deref() == Some(name(op).as_str());
        if slow {
            s * 1000.0
        } else {
            s
        }
    };
    let tolerance = match trial.precision {
        Precision::F32 => TOLERANCE,
        Precision::F16 => F16_TOLERANCE,
    };
    let mut reference: Option<Vec<f32>> = None;
    let mut times = Vec::new();
    let mut best: Option<(usize, f64)> = None;
    for (i, (op, pipeline, bg)) in trial.candidates.iter().enumerate() {
        let grid = match options.partial_variant.as_deref() == Some(name(op.as_ref()).as_str()) {
            true => op.grid(trial.batch).first_row(),
            false => op.grid(trial.batch),
        };
        // NaN in every element first: a candidate that leaves any of its output unwritten
        // must not inherit the values of the one before it.
        ctx.poison(trial.scratch);
        let time = |runs| -> Result<f64> {
            Ok(slowed(
                op.as_ref(),
                time_dispatch(ctx, pipeline, bg, grid, runs)?,
            ))
        };
        // An untimed run first: drivers (llvmpipe among them) compile a pipeline on first use.
        time_dispatch(ctx, pipeline, bg, grid, 1)?;
        let first = time(1)?;
        let in_running =
            |best: Option<(usize, f64)>| best.is_none_or(|(_, b)| first < HOPELESS * b);
        let seconds = if i > 0 && in_running(best) {
            time(RUNS)?
        } else {
            first
        };
        if options.wrong_variant.as_deref() == Some(name(op.as_ref()).as_str()) {
            ctx.queue
                .write_buffer(trial.scratch, 0, bytemuck::cast_slice(&[f32::NAN; 4]));
        }
        let out = ctx.read_as(trial.scratch, trial.output_floats, trial.precision)?;
        let agrees = match &reference {
            None => {
                reference = Some(out);
                true
            }
            Some(want) => {
                let e = max_rel_error(&out, want);
                if e > tolerance {
                    log::warn!(
                        "kernel variant {} disagrees with {} on {} \
                         (max relative error {e:.2e} on {}): dropped",
                        name(op.as_ref()),
                        name(trial.candidates[0].0.as_ref()),
                        trial.op,
                        ctx.adapter_name()
                    );
                }
                e <= tolerance
            }
        };
        if i == 0 {
            // Timed in full once the others are known, if they leave it in the running.
            times.push(VariantTime {
                variant: op.variant().to_string(),
                seconds: Some(seconds),
                agrees,
            });
            continue;
        }
        if agrees && best.is_none_or(|(_, s)| seconds < s) {
            best = Some((i, seconds));
        }
        times.push(VariantTime {
            variant: op.variant().to_string(),
            seconds: agrees.then_some(seconds),
            agrees,
        });
    }
    let (op, pipeline, bg) = &trial.candidates[0];
    let first = times[0].seconds.expect("the reference agrees with itself");
    if best.is_none_or(|(_, b)| first < HOPELESS * b) {
        let grid = op.grid(trial.batch);
        let seconds = slowed(op.as_ref(), time_dispatch(ctx, pipeline, bg, grid, RUNS)?);
        times[0].seconds = Some(seconds);
        if best.is_none_or(|(_, b)| seconds < b) {
            best = Some((0, seconds));
        }
    }
    Ok((best.map_or(0, |(i, _)| i), times))
}
