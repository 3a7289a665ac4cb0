//! Tuning that never loses: per-op trials mislead (caches warm for one kernel alone, the texel
//! copies a pick adds, a shared machine's noise), so the picks they made run as a whole model
//! against the fixed policy, alternating, and are kept only when every run of theirs beat every
//! run of the fixed policy's. Undecided is the fixed policy.

use super::cache::{fnv1a, Entry, Identity, TimingCache};
use super::{TuneMode, TuneReport, TuningOptions};
use serde::Serialize;
use std::time::{Duration, Instant};
use thermalloc_core::error::Result;
use thermalloc_core::pose::metrics::median;

/// What the comparison asks of the runtime: one run of the whole batch on the inputs it holds.
pub trait WholeModelRuns {
    /// Wall seconds of one run with the tuned picks (`tuned`) or the fixed policy's.
    fn seconds(&mut self, tuned: bool) -> Result<f64>;
}

/// Runs of each side before a verdict: with no true difference, every one of 5 runs of one side
/// below every one of the other's happens by chance 1 time in 252 (C(10, 5)); over the looks
/// up to [`MAX_ROUNDS`], about 1 in 190.
pub const MIN_ROUNDS: usize = 5;
/// Rounds at most; no separation by then is no verdict for the tuned picks.
pub const MAX_ROUNDS: usize = 8;

/// What the whole-model comparison found.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct WholeModel {
    /// Whether the tuned picks run: every one of their runs was faster than every one of the
    /// fixed policy's.
    pub tuned_kept: bool,
    /// Each side's run times, in the order they ran (empty where the verdict came from the cache).
    pub tuned_seconds: Vec<f64>,
    pub fixed_seconds: Vec<f64>,
    /// Median fixed over median tuned: above 1 where the tuned picks are faster.
    pub gain: f64,
    pub from_cache: bool,
    /// The minimum rounds would have run past the build's budget (judged from the first):
    /// no verdict, the fixed policy runs, and `thermalloc tune` (no budget) compares them.
    pub out_of_budget: bool,
}

fn max(v: &[f64]) -> f64 {
    v.iter().copied().fold(f64::NEG_INFINITY, f64::max)
}

fn min(v: &[f64]) -> f64 {
    v.iter().copied().fold(f64::INFINITY, f64::min)
}

impl WholeModel {
    /// Each side's (fastest, slowest) run: the spread the verdict stood against.
    pub fn spread(&self) -> ((f64, f64), (f64, f64)) {
        let of = |v: &[f64]| (min(v), max(v));
        (of(&self.tuned_seconds), of(&self.fixed_seconds))
    }
}

/// Alternates runs of the two sides (the tuned picks first in even rounds, the fixed policy in
/// odd ones, so that a drift falls on both) until, after [`MIN_ROUNDS`], one side's slowest run
/// is faster than the other's fastest, or [`MAX_ROUNDS`] pass, or `deadline` (checked after
/// each round past the minimum). Where the first round shows that the minimum would end past
/// `deadline`, it stops there, out of budget.
pub fn compare(runs: &mut dyn WholeModelRuns, deadline: Option<Instant>) -> Result<WholeModel> {
    let (mut tuned, mut fixed) = (Vec::new(), Vec::new());
    let mut tuned_kept = false;
    let start = Instant::now();
    for round in 0..MAX_ROUNDS {
        for tuned_side in [round % 2 == 0, round % 2 == 1] {
            let s = runs.seconds(tuned_side)?;
            match tuned_side {
                true => tuned.push(s),
                false => fixed.push(s),
            }
        }
        if round == 0 {
            let minimum = start + start.elapsed() * MIN_ROUNDS as u32;
            if deadline.is_some_and(|d| minimum > d) {
                return Ok(WholeModel {
                    tuned_kept: false,
                    gain: fixed[0] / tuned[0],
                    tuned_seconds: tuned,
                    fixed_seconds: fixed,
                    from_cache: false,
                    out_of_budget: true,
                });
            }
        }
        if round + 1 < MIN_ROUNDS {
            continue;
        }
        if max(&tuned) < min(&fixed) {
            tuned_kept = true;
            break;
        }
        let late = deadline.is_some_and(|d| Instant::now() > d);
        if max(&fixed) < min(&tuned) || late {
            break;
        }
    }
    Ok(WholeModel {
        tuned_kept,
        gain: median(&fixed) / median(&tuned),
        tuned_seconds: tuned,
        fixed_seconds: fixed,
        from_cache: false,
        out_of_budget: false,
    })
}

/// The end of the budget of a build that started tuning at `start`.
pub fn deadline(start: Instant, budget: Option<Duration>) -> Option<Instant> {
    budget.map(|b| start + b)
}

/// The timing cache's key of the verdict on a set of picks: every tuned op's key and pick.
pub fn key(report: &TuneReport) -> String {
    let picks: String = (report.records.iter())
        .map(|r| format!("{}={};", r.key, r.pick))
        .collect();
    format!("whole|{:016x}", fnv1a(picks.as_bytes()))
}

const TUNED: &str = "tuned";
const FIXED: &str = "fixed";
/// A comparison a budget cut short, with the seconds of its first round.
const UNDECIDED: &str = "undecided";
const ROUND: &str = "round";

/// The verdict the timing cache keeps for `key` (none in full mode, which retunes); or, where
/// an earlier build ran out of budget and this one's (ending at `deadline`) is no longer, that
/// again without a run.
pub fn cached(
    options: &TuningOptions,
    identity: &Identity,
    key: &str,
    deadline: Option<Instant>,
) -> Option<WholeModel> {
    if options.mode != TuneMode::Cached {
        return None;
    }
    let file = identity.file(options.cache_dir.as_ref()?);
    let entry = TimingCache::load(&file, identity).entries.remove(key)?;
    let seconds = |side| entry.seconds.get(side).copied().unwrap_or(f64::NAN);
    let out_of_budget = entry.variant == UNDECIDED;
    if out_of_budget {
        let minimum = Duration::try_from_secs_f64(seconds(ROUND) * MIN_ROUNDS as f64).ok()?;
        deadline.filter(|&d| Instant::now() + minimum > d)?;
    }
    Some(WholeModel {
        tuned_kept: entry.variant == TUNED,
        tuned_seconds: Vec::new(),
        fixed_seconds: Vec::new(),
        gain: seconds(FIXED) / seconds(TUNED),
        from_cache: true,
        out_of_budget,
    })
}

/// Adds the verdict to the timing cache, with each side's median seconds.
pub fn keep(
    options: &TuningOptions,
    identity: &Identity,
    key: &str,
    verdict: &WholeModel,
) -> Result<()> {
    let Some(dir) = &options.cache_dir else {
        return Ok(());
    };
    let file = identity.file(dir);
    let mut cache = TimingCache::load(&file, identity);
    let (tuned, fixed) = (
        median(&verdict.tuned_seconds),
        median(&verdict.fixed_seconds),
    );
    let mut seconds: std::collections::BTreeMap<String, f64> =
        [(TUNED.to_string(), tuned), (FIXED.to_string(), fixed)].into();
    let variant = match (verdict.out_of_budget, verdict.tuned_kept) {
        (true, _) => {
            seconds.insert(ROUND.to_string(), tuned + fixed);
            UNDECIDED
        }
        (false, true) => TUNED,
        (false, false) => FIXED,
    };
    let entry = Entry {
        variant: variant.to_string(),
        seconds,
    };
    cache.entries.insert(key.to_string(), entry);
    cache.save(&file)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A timer whose runs are `mean` times a uniform factor in [1 − noise, 1 + noise].
    struct Noisy {
        state: u64,
        tuned_mean: f64,
        noise: f64,
        runs: usize,
    }

    impl Noisy {
        fn uniform(&mut self) -> f64 {
            // SplitMix64: deterministic per seed.
            self.state = self.state.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = self.state;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            (z ^ (z >> 31)) as f64 / u64::MAX as f64
        }
    }

    impl WholeModelRuns for Noisy {
        fn seconds(&mut self, tuned: bool) -> Result<f64> {
            self.runs += 1;
            let mean = if tuned { self.tuned_mean } else { 1.0 };
            Ok(mean * (1.0 + self.noise * (2.0 * self.uniform() - 1.0)))
        }
    }

    fn verdicts(tuned_mean: f64, noise: f64, seeds: u64) -> (usize, Vec<WholeModel>) {
        let mut runs = 0;
        let found = (0..seeds)
            .map(|seed| {
                let mut timer = Noisy {
                    state: seed,
                    tuned_mean,
                    noise,
                    runs: 0,
                };
                let verdict = compare(&mut timer, None).unwrap();
                runs += timer.runs;
                verdict
            })
            .collect();
        (runs, found)
    }

    #[test]
    fn slower_tuned_picks_are_never_kept_however_noisy_the_timer() {
        // Slower by half the noise's amplitude or more (10 % against ±20 %, …): never, over
        // 2000 seeds each.
        for (slower, noise) in [(1.1, 0.2), (1.15, 0.3), (1.25, 0.5), (1.3, 0.05)] {
            let (_, found) = verdicts(slower, noise, 2000);
            let kept = found.iter().filter(|v| v.tuned_kept).count();
            assert_eq!(
                kept, 0,
                "tuned {slower}× as slow, noise ±{noise}: kept {kept} times"
            );
            assert!(found.iter().all(|v| v.tuned_seconds.len() >= MIN_ROUNDS));
        }
        // Slower by less than the noise can show in a few runs: rarely (6 and 2 of 2000 here),
        // at a cost of that much.
        for (slower, noise) in [(1.02, 0.3), (1.05, 0.2)] {
            let (_, found) = verdicts(slower, noise, 2000);
            let kept = found.iter().filter(|v| v.tuned_kept).count();
            assert!(
                kept <= 2000 / 200,
                "tuned {slower}× as slow, noise ±{noise}: kept {kept}"
            );
        }
    }

    #[test]
    fn clearly_faster_tuned_picks_are_kept_in_the_fewest_rounds() {
        let (runs, found) = verdicts(0.7, 0.05, 200);
        assert!(
            found.iter().all(|v| v.tuned_kept && v.gain > 1.3),
            "{found:?}"
        );
        assert_eq!(runs, 200 * 2 * MIN_ROUNDS);
        let ((tuned_min, tuned_max), (fixed_min, _)) = found[0].spread();
        assert!(tuned_min <= tuned_max && tuned_max < fixed_min);
    }

    /// With no difference, a verdict for the tuned picks is chance, and rare: 1 in 252 per
    /// look, four looks at most.
    #[test]
    fn equal_picks_are_rarely_kept_and_undecided_runs_stop_at_the_maximum() {
        let (_, found) = verdicts(1.0, 0.2, 2000);
        let kept = found.iter().filter(|v| v.tuned_kept).count();
        assert!(kept < 2000 / 100, "kept {kept} of 2000");
        assert!(found.iter().all(|v| v.tuned_seconds.len() <= MAX_ROUNDS));
        assert!(found.iter().any(|v| v.tuned_seconds.len() == MAX_ROUNDS));
    }

    /// A timer that takes real time: `seconds` a run.
    struct Sleeping(f64);

    impl WholeModelRuns for Sleeping {
        fn seconds(&mut self, _tuned: bool) -> Result<f64> {
            std::thread::sleep(Duration::from_secs_f64(self.0));
            Ok(self.0)
        }
    }

    #[test]
    fn a_budget_too_short_for_the_minimum_ends_after_one_round_with_no_verdict() {
        let soon = Instant::now() + Duration::from_millis(30);
        let v = compare(&mut Sleeping(0.01), Some(soon)).unwrap();
        assert!(v.out_of_budget && !v.tuned_kept, "{v:?}");
        assert_eq!((v.tuned_seconds.len(), v.fixed_seconds.len()), (1, 1));
        // A budget the minimum fits in runs it.
        let later = Instant::now() + Duration::from_secs(10);
        let v = compare(&mut Sleeping(0.002), Some(later)).unwrap();
        assert!(
            !v.out_of_budget && v.tuned_seconds.len() >= MIN_ROUNDS,
            "{v:?}"
        );
    }
}
