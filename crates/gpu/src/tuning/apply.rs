//! Tuning at build, as two steps of the stages: `select` gives every op the timing cache's pick
//! before the runtime is allocated; `measure` times what the cache lacked through a
//! [`TrialRunner`], within the budget, and returns the picks with its choices added. Neither
//! sees a device or changes the graph: what they know of the adapter is [`AdapterFacts`].

use super::cache::{Entry, Identity, TimingCache};
use super::{
    key, run_trial, PickSource, TrialRunner, TuneMode, TuneRecord, TuneReport, TuningOptions,
    VariantTime,
};
use crate::graph::Graph;
use crate::kernels::{Batch, Capabilities, KernelOp, VariantPolicy};
use crate::picks::Picks;
use crate::Precision;
use std::path::PathBuf;
use std::time::Instant;
use thermalloc_core::error::Result;

/// What tuning needs to know of the adapter: whose timing cache to read, which variants it can
/// run, and the largest texture a kernel may read through.
#[derive(Clone, Debug)]
pub struct AdapterFacts {
    pub identity: Identity,
    pub caps: Capabilities,
    pub max_texels: u64,
}

/// An op still to measure.
struct Pending {
    op: usize,
    key: String,
    /// Its candidates, the reference first.
    candidates: Vec<Box<dyn KernelOp>>,
    /// Its record should the budget run out before it: the fixed policy's kernel.
    policy: TuneRecord,
}

/// The problem `select` leaves to `measure`: the ops the cache lacked, for one batch and
/// precision, and the records of those it had.
pub struct Tuner {
    start: Instant,
    batch: Batch,
    precision: Precision,
    cache: TimingCache,
    cache_file: Option<PathBuf>,
    pending: Vec<Pending>,
    /// Per op with several candidates: its record so far, in graph order.
    records: Vec<(usize, TuneRecord)>,
}

fn record(
    op: &str,
    chosen: &dyn KernelOp,
    key: &str,
    source: PickSource,
    batch: Batch,
    precision: Precision,
) -> TuneRecord {
    TuneRecord {
        op: op.to_string(),
        family: chosen.family(),
        key: key.to_string(),
        times: Vec::new(),
        pick: chosen.variant(),
        source,
        flops: chosen.flops_per_image() * batch.images as u64,
        bytes: chosen.bytes(batch, precision),
    }
}

/// The times a cache entry holds, as a record shows them.
fn entry_times(e: &Entry) -> Vec<VariantTime> {
    e.seconds
        .iter()
        .map(|(v, &s)| VariantTime {
            variant: v.clone(),
            seconds: Some(s),
            agrees: true,
        })
        .collect()
}

/// Stage `select` with tuning on: the fixed policy's picks, each op with several variants
/// taking the timing cache's where it has one (none in `full` mode); the rest wait for
/// [`Tuner::measure`]. With tuning off, the fixed policy and no tuner.
pub fn select(
    graph: &Graph,
    adapter: &AdapterFacts,
    batch: Batch,
    precision: Precision,
    policy: &VariantPolicy,
    options: &TuningOptions,
) -> (Picks, Option<Tuner>) {
    let mut picks = Picks::fixed(graph);
    if options.mode == TuneMode::Off {
        return (picks, None);
    }
    let identity = adapter.identity.clone();
    let cache_file = options.cache_dir.as_ref().map(|d| identity.file(d));
    let cache = match (&cache_file, options.mode) {
        (Some(file), TuneMode::Cached) => TimingCache::load(file, &identity),
        _ => TimingCache {
            identity: Some(identity),
            ..Default::default()
        },
    };
    let mut tuner = Tuner {
        start: Instant::now(),
        batch,
        precision,
        cache,
        cache_file,
        pending: Vec::new(),
        records: Vec::new(),
    };
    for (i, op) in graph.ops.iter().enumerate() {
        let mut candidates = op.kernel.candidates(adapter.caps);
        // A family whose variant the user forced is not tuned: the forced one runs.
        if policy.forces(op.kernel.family()) {
            candidates.clear();
        }
        // A kernel whose texture would not fit this batch is not offered.
        candidates.retain(|c| {
            graph.texel_vec4s_per_image(i, c.as_ref()) * batch.images as u64 <= adapter.max_texels
        });
        if candidates.is_empty() {
            continue;
        }
        let k = key(op.kernel.as_ref(), candidates[0].as_ref(), batch, precision);
        let cached = (tuner.cache.entries.get(&k))
            .and_then(|e| candidates.iter().position(|c| c.variant() == e.variant));
        let record_of =
            |kernel: &dyn KernelOp, source| record(&op.label, kernel, &k, source, batch, precision);
        match cached {
            Some(c) => {
                let chosen = candidates.swap_remove(c);
                tuner
                    .records
                    .push((i, record_of(chosen.as_ref(), PickSource::Cache)));
                picks.choose(i, chosen);
            }
            None => tuner.pending.push(Pending {
                op: i,
                policy: record_of(op.kernel.as_ref(), PickSource::Policy),
                key: k.clone(),
                candidates,
            }),
        }
    }
    (picks, Some(tuner))
}

impl Tuner {
    /// How many ops [`Tuner::measure`] will time: those the cache lacked, none with a zero
    /// budget. Where there are some, the runtime is first run once so its slots hold real
    /// activations.
    pub fn to_measure(&self, options: &TuningOptions) -> usize {
        match options.budget.is_some_and(|b| b.is_zero()) {
            true => 0,
            false => self.pending.len(),
        }
    }

    /// The ops to measure, by index: a runner's scratch output holds the largest of theirs.
    pub fn ops_to_measure(&self) -> impl Iterator<Item = usize> + '_ {
        self.pending.iter().map(|p| p.op)
    }

    /// Times the ops the cache lacked through `runner`, in graph order, until the budget is
    /// spent (checked before each op's trial); the rest keep the fixed policy and are tuned by a
    /// later build. Returns `picks` with the measured choices added, and the report.
    pub fn measure(
        mut self,
        runner: &mut dyn TrialRunner,
        mut picks: Picks,
        options: &TuningOptions,
    ) -> Result<(Picks, TuneReport)> {
        let (batch, precision) = (self.batch, self.precision);
        let missing = self.to_measure(options);
        let mut measured = 0;
        for p in std::mem::take(&mut self.pending) {
            let Pending {
                op,
                key: k,
                candidates,
                policy,
            } = p;
            if missing == 0 || options.budget.is_some_and(|b| self.start.elapsed() > b) {
                self.records.push((op, policy));
                continue;
            }
            let label = policy.op.clone();
            let measured_record = |chosen: &dyn KernelOp, times| TuneRecord {
                times,
                ..record(&label, chosen, &k, PickSource::Measured, batch, precision)
            };
            // An op of a shape measured earlier in this build takes that pick.
            let earlier = (self.cache.entries.get(&k)).and_then(|e| {
                let at = candidates.iter().position(|c| c.variant() == e.variant)?;
                Some((at, entry_times(e)))
            });
            let (pick, times) = match earlier {
                Some(found) => found,
                None => {
                    runner.prepare(op, &candidates)?;
                    let (pick, times) =
                        run_trial(runner, &label, &candidates, batch, precision, options)?;
                    let seconds = (times.iter())
                        .filter_map(|v| v.seconds.map(|s| (v.variant.clone(), s)))
                        .collect();
                    let variant = candidates[pick].variant().to_string();
                    (self.cache.entries).insert(k.clone(), Entry { variant, seconds });
                    measured += 1;
                    (pick, times)
                }
            };
            let chosen = candidates.into_iter().nth(pick).expect("a pick");
            self.records
                .push((op, measured_record(chosen.as_ref(), times)));
            picks.choose(op, chosen);
        }
        if measured > 0 {
            if let Some(file) = &self.cache_file {
                self.cache.save(file)?;
            }
        }
        self.records.sort_by_key(|(op, _)| *op);
        let records: Vec<TuneRecord> = self.records.into_iter().map(|(_, r)| r).collect();
        Ok((
            picks,
            TuneReport {
                mode: options.mode,
                from_cache: measured == 0 && records.iter().all(|r| r.source == PickSource::Cache),
                records,
                cache_file: self.cache_file,
                seconds: self.start.elapsed().as_secs_f64(),
                whole_model: None,
                fronts: Vec::new(),
            },
        ))
    }
}
