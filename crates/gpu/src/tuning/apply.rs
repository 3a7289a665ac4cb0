//! Tuning at build, as two steps of the stages: `select` gives every op the timing cache's pick
//! before the runtime is allocated; `measure` times what the cache lacked on that runtime's own
//! buffers, within the budget, and returns the picks with its choices added. Neither changes the
//! graph.

use super::cache::{default_dir, Entry, Identity, TimingCache};
use super::{key, run_trial, PickSource, Trial, TuneMode, TuneRecord, TuneReport, TuningOptions};
use crate::context::GpuContext;
use crate::graph::{Arg, Graph};
use crate::kernels::{Batch, Capabilities, KernelOp, VariantPolicy};
use crate::picks::Picks;
use crate::pipeline::TexelInput;
use crate::runtime::Runtime;
use crate::texels::Texels;
use crate::Precision;
use std::path::PathBuf;
use std::time::Instant;
use thermalloc_core::error::Result;

/// An op still to measure: its cache key and its candidates, the reference first.
type Pending = (String, Vec<Box<dyn KernelOp>>);

/// The tuner's state between selecting from the cache and measuring.
pub(crate) struct Tuner {
    start: Instant,
    cache: TimingCache,
    cache_file: Option<PathBuf>,
    /// Per op: its cache key and candidates, where it has several; and its record so far.
    ops: Vec<Option<Pending>>,
    records: Vec<Option<TuneRecord>>,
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
fn candidates_times(e: &Entry) -> Vec<super::VariantTime> {
    e.seconds
        .iter()
        .map(|(v, &s)| super::VariantTime {
            variant: v.clone(),
            seconds: Some(s),
            agrees: true,
        })
        .collect()
}

/// Stage `select` with tuning on: the fixed policy's picks, each op with several variants
/// taking the timing cache's where it has one (none in `full` mode); the rest wait for
/// [`Tuner::measure`]. With tuning off, the fixed policy and no tuner.
pub(crate) fn select(
    graph: &Graph,
    ctx: &GpuContext,
    batch: Batch,
    precision: Precision,
    policy: &VariantPolicy,
    options: &TuningOptions,
) -> (Picks, Option<Tuner>) {
    let mut picks = Picks::fixed(graph);
    if options.mode == TuneMode::Off {
        return (picks, None);
    }
    let dir = options.cache_dir.clone().or_else(default_dir);
    if let Some(dir) = &dir {
        ctx.open_driver_cache(dir);
    }
    let identity = Identity::of(ctx);
    let cache_file = dir.map(|d| identity.file(&d));
    let cache = match (&cache_file, options.mode) {
        (Some(file), TuneMode::Cached) => TimingCache::load(file, &identity),
        _ => TimingCache {
            identity: Some(identity),
            ..Default::default()
        },
    };
    let caps = Capabilities::of(ctx);
    let max_texels = Texels::max_vec4s(&ctx.limits);
    let mut tuner = Tuner {
        start: Instant::now(),
        cache,
        cache_file,
        ops: Vec::new(),
        records: Vec::new(),
    };
    for (i, op) in graph.ops.iter().enumerate() {
        let mut candidates = op.kernel.candidates(caps);
        // A family whose variant the environment forced is not tuned: the forced one runs.
        if policy.forces(op.kernel.family()) {
            candidates.clear();
        }
        // A kernel whose texture would not fit this batch is not offered.
        candidates.retain(|c| {
            graph.texel_vec4s_per_image(i, c.as_ref()) * batch.images as u64 <= max_texels
        });
        if candidates.is_empty() {
            tuner.ops.push(None);
            tuner.records.push(None);
            continue;
        }
        let reference = candidates[0].as_ref();
        let k = key(op.kernel.as_ref(), reference, batch, precision);
        let cached = tuner
            .cache
            .entries
            .get(&k)
            .and_then(|e| candidates.iter().position(|c| c.variant() == e.variant));
        match cached {
            Some(c) => {
                let chosen = candidates.swap_remove(c);
                let r = record(
                    &op.label,
                    chosen.as_ref(),
                    &k,
                    PickSource::Cache,
                    batch,
                    precision,
                );
                picks.choose(i, chosen);
                tuner.records.push(Some(r));
                tuner.ops.push(None);
            }
            None => {
                tuner.records.push(None);
                tuner.ops.push(Some((k, candidates)));
            }
        }
    }
    (picks, Some(tuner))
}

impl Tuner {
    /// How many ops [`Tuner::measure`] will time: those the cache lacked, none with a zero
    /// budget. Where there are some, the runtime is first run once so its slots hold real
    /// activations.
    pub(crate) fn to_measure(&self, options: &TuningOptions) -> usize {
        match options.budget.is_some_and(|b| b.is_zero()) {
            true => 0,
            false => self.ops.iter().flatten().count(),
        }
    }

    /// Times the ops the cache lacked on `engine`, a runtime allocated with `picks`, in graph
    /// order, until the budget is spent (checked before each op's trial); the rest keep the
    /// fixed policy and are tuned by a later build. Returns `picks` with the measured choices.
    pub(crate) fn measure(
        mut self,
        engine: &Runtime,
        mut picks: Picks,
        options: &TuningOptions,
    ) -> Result<(Picks, TuneReport)> {
        let t = &mut self;
        let (graph, ctx, precision) = (&engine.graph, &engine.ctx, engine.precision);
        let batch = Batch::of(engine.capacity as u32);
        let missing = t.to_measure(options);
        let mut measured = 0;
        let scratch_floats = (0..graph.ops.len())
            .filter(|&i| t.ops[i].is_some())
            .filter_map(|i| match graph.ops[i].args.last() {
                Some(&Arg::Tensor(out)) => Some(graph.tensors[out].floats_per_image),
                _ => None,
            })
            .max()
            .unwrap_or(0)
            * engine.capacity;
        let scratch = (missing > 0).then(|| ctx.empty_storage("tuning scratch", scratch_floats));
        for i in 0..graph.ops.len() {
            let Some((k, candidates)) = t.ops[i].take() else {
                continue;
            };
            let label = &graph.ops[i].label;
            if missing == 0 || options.budget.is_some_and(|b| t.start.elapsed() > b) {
                let current = picks.kernel(graph, i);
                t.records[i] = Some(record(
                    label,
                    current,
                    &k,
                    PickSource::Policy,
                    batch,
                    precision,
                ));
                continue;
            }
            let measured_record = |chosen: &dyn KernelOp, times| TuneRecord {
                times,
                ..record(label, chosen, &k, PickSource::Measured, batch, precision)
            };
            // An op of a shape measured earlier in this build takes that pick.
            if let Some(e) = t.cache.entries.get(&k) {
                if let Some(p) = candidates.iter().position(|c| c.variant() == e.variant) {
                    let chosen = candidates.into_iter().nth(p).expect("a pick");
                    t.records[i] = Some(measured_record(chosen.as_ref(), candidates_times(e)));
                    picks.choose(i, chosen);
                    continue;
                }
            }
            let scratch = scratch.as_ref().expect("made where an op is missing");
            let Some(&Arg::Tensor(out)) = graph.ops[i].args.last() else {
                continue;
            };
            let output_floats = graph.tensors[out].floats_per_image * engine.capacity;
            let mut uniforms = Vec::new();
            let mut trial_candidates = Vec::new();
            // One texture for the candidates that read through one, made for this trial.
            let texel_vec4s =
                |c: &dyn KernelOp| graph.texel_vec4s_per_image(i, c) * batch.images as u64;
            let most = candidates.iter().map(|c| texel_vec4s(c.as_ref())).max();
            let texels = match most {
                Some(v) if v > 0 => Some(Texels::new(ctx, v)?),
                _ => None,
            };
            for cand in candidates {
                let pipeline = (engine.cache).get(ctx, &cand.pipeline(), precision);
                let uniform = ctx.uniform(label, &cand.uniform(batch));
                let mut buffers: Vec<&wgpu::Buffer> = graph.ops[i]
                    .args
                    .iter()
                    .map(|&a| engine.buffer(a))
                    .collect();
                *buffers.last_mut().expect("an output") = scratch;
                let vec4s = texel_vec4s(cand.as_ref());
                let input = (texels.as_ref())
                    .filter(|_| vec4s > 0)
                    .map(|texels| TexelInput {
                        texels,
                        vec4s: vec4s as u32,
                    });
                let bg = pipeline.bind(ctx, &uniform, &buffers, input);
                uniforms.push(uniform);
                trial_candidates.push((cand, pipeline, bg));
            }
            let trial = Trial {
                op: label,
                batch,
                candidates: trial_candidates,
                scratch,
                output_floats,
                precision,
            };
            let (pick, times) = run_trial(ctx, &trial, options)?;
            let (chosen, _, _) = trial.candidates.into_iter().nth(pick).expect("a pick");
            let seconds = times
                .iter()
                .filter_map(|v| v.seconds.map(|s| (v.variant.clone(), s)))
                .collect();
            t.cache.entries.insert(
                k.clone(),
                Entry {
                    variant: chosen.variant().to_string(),
                    seconds,
                },
            );
            t.records[i] = Some(measured_record(chosen.as_ref(), times));
            picks.choose(i, chosen);
            measured += 1;
        }
        if measured > 0 {
            if let Some(file) = &t.cache_file {
                t.cache.save(file)?;
            }
        }
        let report = TuneReport {
            mode: options.mode,
            from_cache: measured == 0
                && t.records
                    .iter()
                    .flatten()
                    .all(|r| r.source == PickSource::Cache),
            records: std::mem::take(&mut t.records)
                .into_iter()
                .flatten()
                .collect(),
            cache_file: t.cache_file.take(),
            seconds: t.start.elapsed().as_secs_f64(),
        };
        Ok((picks, report))
    }
}
