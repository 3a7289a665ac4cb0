//! Self-tuning: for every distinct (family, shape, batch) of the planned graph, each variant
//! the adapter can run is checked against the family's portable reference variant on the
//! engine's own buffers and timed; the fastest that agrees is kept, and the picks go to a timing
//! cache on disk ([`cache`]) so that a later engine on the same adapter, driver and shaders
//! tunes nothing. A variant that disagrees is dropped with a warning naming it.

mod apply;
pub mod cache;
pub mod fronts;
#[cfg(test)]
mod tests;
pub mod whole;

pub use apply::{select, AdapterFacts, Tuner};

use crate::kernels::{Batch, KernelOp};
use crate::precision::Precision;
use crate::spec::Grid;
use std::path::PathBuf;
use std::time::Duration;
use thermalloc_core::error::Result;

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
    /// Where the timing cache and the driver's pipeline cache live; None: nowhere (what is
    /// measured lasts as long as the engine). The front door's default is the user's cache
    /// folder.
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
            // Trials block on the GPU and read a clock, neither of which a browser's std has.
            mode: match cfg!(target_arch = "wasm32") {
                true => TuneMode::Off,
                false => TuneMode::Cached,
            },
            budget: Some(DEFAULT_BUDGET),
            cache_dir: None,
            slow_variant: None,
            wrong_variant: None,
            partial_variant: None,
        }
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
    /// The tuned picks against the fixed policy as whole models, where they differ.
    pub whole_model: Option<whole::WholeModel>,
    /// Each expanding MBConv block's choice between the fused and the unfused front, where the
    /// adapter can run the fused one and nothing forced it ([`fronts`]).
    pub fronts: Vec<fronts::FrontChoice>,
}

/// What the tuner asks of whatever runs the kernels: one op's candidates run on that op's
/// real operands, each writing a scratch output. The runtime implements it on its own buffers
/// ([`crate::trials`]); the tuner sees only candidates, seconds and numbers.
pub trait TrialRunner {
    /// Makes op `op`'s candidates ready to run for the batch being tuned.
    fn prepare(&mut self, op: usize, candidates: &[Box<dyn KernelOp>]) -> Result<()>;
    /// Fills the scratch output with NaN, so that a candidate that leaves part of it unwritten
    /// does not inherit the numbers of the one before, then dispatches candidate `candidate`
    /// over `grid` `runs` times: the median GPU seconds of one dispatch.
    fn time(&mut self, candidate: usize, grid: Grid, runs: usize) -> Result<f64>;
    /// The scratch output as the last dispatch left it, widened to f32.
    fn output(&mut self) -> Result<Vec<f32>>;
    /// The adapter's name, for warnings.
    fn adapter(&self) -> String;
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
/// [`HOPELESS`] against the fastest of those times so far (the reference's included) are timed
/// [`RUNS`] more times. The reference goes first, for its output, and is timed in full last, if
/// it is still in the running.
pub fn run_trial(
    runner: &mut dyn TrialRunner,
    op_label: &str,
    candidates: &[Box<dyn KernelOp>],
    batch: Batch,
    precision: Precision,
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
    let tolerance = match precision {
        Precision::F32 => TOLERANCE,
        Precision::F16 => F16_TOLERANCE,
    };
    let mut reference: Option<Vec<f32>> = None;
    let mut times = Vec::new();
    let mut best: Option<(usize, f64)> = None;
    for (i, op) in candidates.iter().enumerate() {
        let grid = match options.partial_variant.as_deref() == Some(name(op.as_ref()).as_str()) {
            true => op.grid(batch).first_row(),
            false => op.grid(batch),
        };
        // An untimed run first: drivers (llvmpipe among them) compile a pipeline on first use.
        runner.time(i, grid, 1)?;
        let first = slowed(op.as_ref(), runner.time(i, grid, 1)?);
        // Against the fastest first run yet, the reference's included.
        let bar = (best.map(|(_, b)| b).into_iter())
            .chain(times.first().and_then(|t: &VariantTime| t.seconds))
            .fold(f64::INFINITY, f64::min);
        let seconds = if i > 0 && first < HOPELESS * bar {
            slowed(op.as_ref(), runner.time(i, grid, RUNS)?)
        } else {
            first
        };
        let mut out = runner.output()?;
        if options.wrong_variant.as_deref() == Some(name(op.as_ref()).as_str()) {
            out.iter_mut().take(4).for_each(|v| *v = f32::NAN);
        }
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
                        name(candidates[0].as_ref()),
                        op_label,
                        runner.adapter()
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
    let op = candidates[0].as_ref();
    let first = times[0].seconds.expect("the reference agrees with itself");
    if best.is_none_or(|(_, b)| first < HOPELESS * b) {
        let seconds = slowed(op, runner.time(0, op.grid(batch), RUNS)?);
        times[0].seconds = Some(seconds);
        if best.is_none_or(|(_, b)| seconds < b) {
            best = Some((0, seconds));
        }
    }
    Ok((best.map_or(0, |(i, _)| i), times))
}
