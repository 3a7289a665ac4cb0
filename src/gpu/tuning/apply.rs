//! Tuning an engine at build: the cache's picks applied before its pipelines are compiled, then
//! what the cache lacked measured on the engine's own buffers, within the budget.

use super::cache::{default_dir, Entry, Identity, TimingCache};
use super::{key, run_trial, PickSource, Trial, TuneMode, TuneRecord, TuneReport, TuningOptions};
use crate::data::test_frames::synthetic_frame;
use crate::error::Result;
use crate::gpu::graph::Arg;
use crate::gpu::kernels::{Batch, Capabilities, KernelOp};
use crate::gpu::runtime::GpuEngine;
use crate::gpu::Precision;
use std::path::PathBuf;
use std::time::Instant;

/// An op still to measure: its cache key and its candidates, the reference first.
type Pending = (String, Vec<Box<dyn KernelOp>>);

/// The tuner's state between applying the cache and measuring.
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

impl GpuEngine {
    /// Opens the caches and gives every op its cached pick; None with tuning off.
    pub(crate) fn apply_cached_picks(&mut self, options: &TuningOptions) -> Option<Tuner> {
        if options.mode == TuneMode::Off {
            return None;
        }
        let dir = options.cache_dir.clone().or_else(default_dir);
        if let Some(dir) = &dir {
            self.ctx.open_pipeline_cache(dir);
        }
        let identity = Identity::of(&self.ctx);
        let cache_file = dir.map(|d| identity.file(&d));
        let cache = match (&cache_file, options.mode) {
            (Some(file), TuneMode::Cached) => TimingCache::load(file, &identity),
            _ => TimingCache {
                identity: Some(identity),
                ..Default::default()
            },
        };
        let batch = Batch::of(self.capacity as u32);
        let caps = Capabilities::of(&self.ctx);
        let mut tuner = Tuner {
            start: Instant::now(),
            cache,
            cache_file,
            ops: Vec::new(),
            records: Vec::new(),
        };
        for op in &mut self.graph.ops {
            let mut candidates = op.kernel.candidates(caps);
            if candidates.is_empty() {
                tuner.ops.push(None);
                tuner.records.push(None);
                continue;
            }
            let reference = candidates[0].as_ref();
            let k = key(op.kernel.as_ref(), reference, batch, self.precision);
            let cached = tuner
                .cache
                .entries
                .get(&k)
                .and_then(|e| candidates.iter().position(|c| c.variant() == e.variant));
            match cached {
                Some(i) => {
                    let r = record(
                        &op.label,
                        candidates[i].as_ref(),
                        &k,
                        PickSource::Cache,
                        batch,
                        self.precision,
                    );
                    op.kernel = candidates.swap_remove(i);
                    tuner.records.push(Some(r));
                    tuner.ops.push(None);
                }
                None => {
                    tuner.records.push(None);
                    tuner.ops.push(Some((k, candidates)));
                }
            }
        }
        Some(tuner)
    }

    /// Measures the ops the cache lacked, in graph order, until the budget is spent; the rest
    /// keep the fixed policy and are tuned by a later build.
    pub(crate) fn tune(&mut self, mut t: Tuner, options: &TuningOptions) -> Result<TuneReport> {
        let batch = Batch::of(self.capacity as u32);
        let missing = t.ops.iter().flatten().count();
        let mut measured = 0;
        let missing = if options.budget.is_some_and(|b| b.is_zero()) {
            0
        } else {
            missing
        };
        if missing > 0 {
            let budget = options.budget.map_or("no limit".to_string(), |b| {
                format!("{:.0} s", b.as_secs_f64())
            });
            eprintln!(
                "thermalloc: tuning {missing} kernel choices on {} (budget {budget}; \
                 `thermalloc tune` tunes them all)",
                self.ctx.adapter_name()
            );
            // Real activations in every slot: run the graph once on synthetic frames.
            let c = self.config().clone();
            let frames: Vec<_> = (0..self.capacity)
                .map(|i| synthetic_frame(c.input_width, c.input_height, true, 7000 + i as u64))
                .collect();
            self.infer(&frames)?;
        }
        let scratch_floats = (0..self.graph.ops.len())
            .filter(|&i| t.ops[i].is_some())
            .filter_map(|i| match self.graph.ops[i].args.last() {
                Some(&Arg::Tensor(out)) => Some(self.graph.tensors[out].floats_per_image),
                _ => None,
            })
            .max()
            .unwrap_or(0)
            * self.capacity;
        let scratch =
            (missing > 0).then(|| self.ctx.empty_storage("tuning scratch", scratch_floats));
        for i in 0..self.graph.ops.len() {
            let Some((k, candidates)) = t.ops[i].take() else {
                continue;
            };
            let label = self.graph.ops[i].label.clone();
            if missing == 0 || options.budget.is_some_and(|b| t.start.elapsed() > b) {
                let current = self.graph.ops[i].kernel.as_ref();
                t.records[i] = Some(record(
                    &label,
                    current,
                    &k,
                    PickSource::Policy,
                    batch,
                    self.precision,
                ));
                continue;
            }
            let precision = self.precision;
            let measured_record = |chosen: &dyn KernelOp, times| TuneRecord {
                times,
                ..record(&label, chosen, &k, PickSource::Measured, batch, precision)
            };
            // An op of a shape measured earlier in this build takes that pick.
            if let Some(e) = t.cache.entries.get(&k) {
                if let Some(p) = candidates.iter().position(|c| c.variant() == e.variant) {
                    let chosen = candidates.into_iter().nth(p).expect("a pick");
                    t.records[i] = Some(measured_record(chosen.as_ref(), candidates_times(e)));
                    self.pipelines[i] =
                        (self.cache).get(&self.ctx, &chosen.pipeline(), self.precision);
                    self.graph.ops[i].kernel = chosen;
                    continue;
                }
            }
            let scratch = scratch.as_ref().expect("made where an op is missing");
            let Some(&Arg::Tensor(out)) = self.graph.ops[i].args.last() else {
                continue;
            };
            let output_floats = self.graph.tensors[out].floats_per_image * self.capacity;
            let args = self.graph.ops[i].args.clone();
            let mut uniforms = Vec::new();
            let mut trial_candidates = Vec::new();
            for cand in candidates {
                let pipeline = (self.cache).get(&self.ctx, &cand.pipeline(), self.precision);
                let uniform = self.ctx.uniform(&label, &cand.uniform(batch));
                let mut buffers: Vec<&wgpu::Buffer> =
                    args.iter().map(|&a| self.buffer(a)).collect();
                *buffers.last_mut().expect("an output") = scratch;
                let bg = pipeline.bind(&self.ctx, &uniform, &buffers);
                uniforms.push(uniform);
                trial_candidates.push((cand, pipeline, bg));
            }
            let trial = Trial {
                op: &label,
                batch,
                candidates: trial_candidates,
                scratch,
                output_floats,
                precision: self.precision,
            };
            let (pick, times) = run_trial(&self.ctx, &trial, options)?;
            let (chosen, pipeline, _) = trial.candidates.into_iter().nth(pick).expect("a pick");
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
            self.graph.ops[i].kernel = chosen;
            self.pipelines[i] = pipeline;
            measured += 1;
        }
        // Bind groups of the warm-up run refer to the pipelines replaced.
        self.prepared.clear();
        if measured > 0 {
            if let Some(file) = &t.cache_file {
                t.cache.save(file)?;
            }
        }
        Ok(TuneReport {
            mode: options.mode,
            from_cache: measured == 0
                && t.records
                    .iter()
                    .flatten()
                    .all(|r| r.source == PickSource::Cache),
            records: t.records.into_iter().flatten().collect(),
            cache_file: t.cache_file,
            seconds: t.start.elapsed().as_secs_f64(),
        })
    }
}
