//! The runtime's side of tuning: [`TrialRunner`] on a runtime's own buffers (a candidate reads
//! the op's real inputs and weights and writes a scratch buffer in place of the op's output, so
//! trying one changes nothing the runtime runs), and [`WholeModelRuns`], the whole batch rerun
//! with the tuned picks or the fixed policy's.

use crate::context::GpuContext;
use crate::graph::Arg;
use crate::kernels::texels::texel_input;
use crate::kernels::{Batch, KernelOp};
use crate::picks::Picks;
use crate::pipeline::{Bound, Pipeline};
use crate::runtime::Runtime;
use crate::spec::{Grid, PipelineSpec};
use crate::texels::Texels;
use crate::tuning::whole::WholeModelRuns;
use crate::tuning::TrialRunner;
use std::sync::Arc;
use std::time::Instant;
use thermalloc_core::error::{Error, Result};

/// Trials of a runtime's ops for its full batch.
pub(crate) struct RuntimeTrials<'a> {
    runtime: &'a Runtime,
    batch: Batch,
    /// Made at the first trial: a build that measures nothing (the cache had it all, or the
    /// budget is spent) allocates nothing.
    scratch: std::sync::OnceLock<wgpu::Buffer>,
    scratch_floats: usize,
    /// The op being tried: how many numbers its output holds, and each candidate ready to run.
    output_floats: usize,
    candidates: Vec<(Arc<Pipeline>, Bound)>,
    // Kept alive for the bind groups.
    _uniforms: Vec<wgpu::Buffer>,
    _texels: Option<Texels>,
}

impl<'a> RuntimeTrials<'a> {
    /// Trials with a scratch output as large as the largest output of `ops`.
    pub(crate) fn new(runtime: &'a Runtime, ops: impl Iterator<Item = usize>) -> RuntimeTrials<'a> {
        let graph = &runtime.graph;
        let most = ops
            .filter_map(|i| match graph.ops[i].args.last() {
                Some(&Arg::Tensor(out)) => Some(graph.tensors[out].floats_per_image),
                _ => None,
            })
            .max()
            .unwrap_or(0);
        RuntimeTrials {
            batch: Batch::of(runtime.capacity as u32),
            scratch: std::sync::OnceLock::new(),
            scratch_floats: most * runtime.capacity,
            output_floats: 0,
            candidates: Vec::new(),
            _uniforms: Vec::new(),
            _texels: None,
            runtime,
        }
    }

    fn ctx(&self) -> &GpuContext {
        &self.runtime.ctx
    }

    fn scratch(&self) -> &wgpu::Buffer {
        (self.scratch)
            .get_or_init(|| (self.runtime.ctx).empty_storage("tuning scratch", self.scratch_floats))
    }
}

impl TrialRunner for RuntimeTrials<'_> {
    fn prepare(&mut self, op: usize, candidates: &[Box<dyn KernelOp>]) -> Result<()> {
        let (rt, batch) = (self.runtime, self.batch);
        let (graph, ctx) = (&rt.graph, &rt.ctx);
        let args = &graph.ops[op].args;
        let Some(&Arg::Tensor(out)) = args.last() else {
            return Err(Error::Gpu(format!(
                "op {} writes no tensor: nothing to tune",
                graph.ops[op].label
            )));
        };
        self.output_floats = graph.tensors[out].floats_per_image * rt.capacity;
        // One texture for the candidates that read through one.
        let texel_vec4s =
            |c: &dyn KernelOp| graph.texel_vec4s_per_image(op, c) * batch.images as u64;
        let most = candidates.iter().map(|c| texel_vec4s(c.as_ref())).max();
        let texels = match most {
            Some(v) if v > 0 => Some(Texels::new(ctx, v)?),
            _ => None,
        };
        let specs: Vec<PipelineSpec> = candidates.iter().map(|c| c.pipeline()).collect();
        rt.cache.compile_all(ctx, &specs, rt.precision);
        let mut uniforms = Vec::new();
        let mut ready = Vec::new();
        for (cand, spec) in candidates.iter().zip(&specs) {
            let pipeline = (rt.cache).get(ctx, spec, rt.precision);
            let uniform = ctx.uniform(&graph.ops[op].label, &cand.uniform(batch));
            let mut buffers: Vec<&wgpu::Buffer> = args.iter().map(|&a| rt.buffer(a)).collect();
            *buffers.last_mut().expect("an output") = self.scratch();
            let vec4s = texel_vec4s(cand.as_ref());
            let input = (texels.as_ref())
                .filter(|_| vec4s > 0)
                .map(|t| texel_input(ctx, &rt.cache, t, vec4s as u32, rt.precision));
            let bound = pipeline.bind(ctx, &uniform, &buffers, input);
            uniforms.push(uniform);
            ready.push((pipeline, bound));
        }
        self.candidates = ready;
        self._uniforms = uniforms;
        self._texels = texels;
        Ok(())
    }

    fn time(&mut self, candidate: usize, grid: Grid, runs: usize) -> Result<f64> {
        self.ctx().poison(self.scratch());
        let (pipeline, bound) = &self.candidates[candidate];
        time_dispatch(self.ctx(), pipeline, bound, grid, runs)
    }

    fn output(&mut self) -> Result<Vec<f32>> {
        let precision = self.runtime.precision;
        (self.ctx()).read_as(self.scratch(), self.output_floats, precision)
    }

    fn adapter(&self) -> String {
        self.ctx().adapter_name()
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
    let mut seconds: Vec<f64> = if ctx.has_timestamps() {
        let queries = ctx.device.create_query_set(&wgpu::QuerySetDescriptor {
            label: Some("tuning"),
            ty: wgpu::QueryType::Timestamp,
            count: 2 * runs as u32,
        });
        ctx.wait_for(run(Some(&queries), runs))?;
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
            ctx.wait_for(run(None, 1))?;
            wall.push(start.elapsed().as_secs_f64());
        }
        wall
    };
    seconds.sort_by(f64::total_cmp);
    Ok(seconds[runs / 2])
}

/// [`WholeModelRuns`] on a runtime: its uploaded batch rerun with the tuned picks or the fixed
/// policy's, each run after the picks are adopted (each side pays the rebinding alike).
pub(crate) struct WholeModelTrials<'a> {
    runtime: &'a mut Runtime,
    /// The side not running now.
    other: Option<Picks>,
    running_tuned: bool,
}

impl<'a> WholeModelTrials<'a> {
    /// Trials on `runtime`, which runs the tuned picks and holds a batch to rerun.
    pub(crate) fn new(runtime: &'a mut Runtime) -> WholeModelTrials<'a> {
        let fixed = Picks::fixed(&runtime.graph);
        WholeModelTrials {
            runtime,
            other: Some(fixed),
            running_tuned: true,
        }
    }

    fn swap_to(&mut self, tuned: bool) -> Result<()> {
        if self.running_tuned != tuned {
            let other = self.other.take().expect("the side not running");
            self.other = Some(self.runtime.take_picks());
            self.runtime.adopt(other)?;
            self.running_tuned = tuned;
        }
        Ok(())
    }

    /// Leaves the runtime on the tuned picks or the fixed policy.
    pub(crate) fn finish(mut self, tuned: bool) -> Result<()> {
        self.swap_to(tuned)
    }
}

impl WholeModelRuns for WholeModelTrials<'_> {
    fn seconds(&mut self, tuned: bool) -> Result<f64> {
        match self.running_tuned == tuned {
            // Adopted again, so that every run rebinds its ops as one after a swap does.
            true => {
                let same = self.runtime.take_picks();
                self.runtime.adopt(same)?;
            }
            false => self.swap_to(tuned)?,
        }
        let start = Instant::now();
        self.runtime.rerun()?;
        Ok(start.elapsed().as_secs_f64())
    }
}
