//! The library's front door: load a weights file once, then frames in, poses out, on the GPU
//! or on the CPU reference — with what a benchmark or a report needs to see of the engine.

use crate::data::frame::Frame;
use crate::error::{Error, Result};
use crate::model::config::Config;
use crate::model::Model;
use crate::pose::Pose;
use std::path::Path;
pub use thermalloc_gpu::context::AdapterListing;
use thermalloc_gpu::kernels::VariantPolicy;
use thermalloc_gpu::{GpuContext, Runtime};

use crate::data::FrameRef;
pub use thermalloc_gpu::memory::MemoryFigures;
pub use thermalloc_gpu::tuning::{PickSource, TuneMode, TuneRecord, TuneReport, TuningOptions};
pub use thermalloc_gpu::OpTiming;
pub use thermalloc_gpu::Precision;

/// What runs the model.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    /// The wgpu engine, on the adapter picked.
    Gpu,
    /// The f64 CPU reference.
    Cpu,
}

impl std::str::FromStr for Backend {
    type Err = String;

    /// "gpu" or "cpu", as the command line, Python and the C ABI spell them.
    fn from_str(s: &str) -> std::result::Result<Backend, String> {
        match s {
            "gpu" => Ok(Backend::Gpu),
            "cpu" => Ok(Backend::Cpu),
            other => Err(format!("backend {other:?}: expected \"gpu\" or \"cpu\"")),
        }
    }
}

#[derive(Clone, Debug)]
pub struct EngineOptions {
    pub backend: Backend,
    /// Frames per GPU submission (fewer if the adapter's limits require), and frames decoded at
    /// a time by [`Engine::infer_refs`].
    pub max_batch: usize,
    /// A substring of the adapter name; else `THERMALLOC_ADAPTER`, else the fastest adapter.
    pub adapter: Option<String>,
    /// The adapter at this position of [`list_adapters`] (one GPU of several, as a Ray actor
    /// is given); not with `adapter`.
    pub adapter_index: Option<usize>,
    /// How the GPU engine tunes its kernel variants; None: `THERMALLOC_TUNE` and
    /// `THERMALLOC_TUNE_BUDGET`, else the cache with a 10 s budget.
    pub tuning: Option<TuningOptions>,
    /// How the GPU stores activations and weights (accumulation is f32 in both); f16 needs the
    /// adapter's `SHADER_F16`. The CPU reference is f64 and takes f32 only.
    pub precision: Precision,
}

impl Default for EngineOptions {
    fn default() -> Self {
        EngineOptions {
            backend: Backend::Gpu,
            max_batch: 8,
            adapter: None,
            adapter_index: None,
            tuning: None,
            precision: Precision::F32,
        }
    }
}

/// A batch handed to the engine whose poses are still to be read ([`Engine::collect`]).
pub(crate) enum Submitted {
    Gpu(thermalloc_gpu::runtime::InFlight),
    /// The CPU reference computes at submission.
    Cpu(Vec<Pose>),
}

enum Runner {
    Gpu(Box<Runtime>),
    Cpu,
}

pub struct Engine {
    model: Model,
    runner: Runner,
    max_batch: usize,
    /// What tuning measured when the GPU engine was built.
    tuning: Option<TuneReport>,
}

/// An adapter as `info` reports it.
#[derive(Clone, Debug)]
pub struct AdapterReport {
    pub name: String,
    pub limits: wgpu::Limits,
    /// The fixed variant policy an engine takes there (the environment's overrides applied):
    /// it decides the graph, fused on GPUs, and so the memory it plans.
    pub policy: VariantPolicy,
}

/// Opens the adapter an engine would take (a substring of its name, else
/// `THERMALLOC_ADAPTER`, else the fastest), to report it.
pub fn probe_adapter(adapter: Option<&str>) -> Result<AdapterReport> {
    let ctx = GpuContext::new(adapter, None)?;
    Ok(AdapterReport {
        name: ctx.adapter_name(),
        limits: ctx.limits.clone(),
        policy: VariantPolicy::for_adapter(&ctx)?,
    })
}

/// Every adapter of this machine, numbered as [`EngineOptions::adapter_index`] counts them.
pub fn list_adapters() -> Vec<AdapterListing> {
    thermalloc_gpu::context::list_adapters()
}

/// GPU memory the model needs per frame in `precision`, from the graph an engine on `adapter`
/// plans (its policy; None: the portable policy's unfused graph); no device is opened. An
/// engine's own figures are [`Engine::memory_figures`].
pub fn memory_figures(
    model: &Model,
    precision: Precision,
    adapter: Option<&AdapterReport>,
) -> MemoryFigures {
    let policy = adapter.map(|a| a.policy).unwrap_or_default();
    thermalloc_gpu::build::memory_figures(model, policy, precision)
}

/// §4 steps 1–3 as the reference computes them: the sharpened frame on the 8-bit scale at the
/// frame's own size, row-major, rounded to 8 bits (what `preprocess` shows).
pub fn sharpened_8bit(frame: &Frame, config: &Config) -> Vec<u8> {
    thermalloc_cpu::preprocess::sharpened(frame, config)
        .iter()
        .map(|v| v.round() as u8)
        .collect()
}

impl Engine {
    pub fn new(weights: &Path, options: &EngineOptions) -> Result<Engine> {
        Engine::from_model(Model::load(weights)?, options)
    }

    pub fn from_model(model: Model, options: &EngineOptions) -> Result<Engine> {
        let mut tuned = None;
        let runner = match options.backend {
            Backend::Cpu if options.precision != Precision::F32 => {
                return Err(Error::Unsupported(format!(
                    "precision {} is a GPU storage format; the CPU reference computes in f64 \
                     (use --precision f32 with --backend cpu)",
                    options.precision.name()
                )))
            }
            Backend::Cpu => Runner::Cpu,
            Backend::Gpu => {
                let tuning = match &options.tuning {
                    Some(t) => t.clone(),
                    None => TuningOptions::from_env()?,
                };
                let ctx = GpuContext::new(options.adapter.as_deref(), options.adapter_index)?;
                let (engine, report) = Runtime::build(
                    ctx,
                    &model,
                    options.max_batch,
                    &[],
                    options.precision,
                    &tuning,
                )?;
                tuned = report;
                Runner::Gpu(Box::new(engine))
            }
        };
        Ok(Engine {
            model,
            runner,
            max_batch: options.max_batch.max(1),
            tuning: tuned,
        })
    }

    pub fn model(&self) -> &Model {
        &self.model
    }

    pub fn backend(&self) -> Backend {
        match self.runner {
            Runner::Gpu(_) => Backend::Gpu,
            Runner::Cpu => Backend::Cpu,
        }
    }

    /// What runs the model: the adapter's name, or the CPU reference.
    pub fn device_name(&self) -> String {
        match &self.runner {
            Runner::Gpu(g) => g.ctx.adapter_name(),
            Runner::Cpu => "CPU reference (f64)".to_string(),
        }
    }

    /// How activations and weights are stored: the GPU's precision, f32 on the CPU (which
    /// computes in f64).
    pub fn precision(&self) -> Precision {
        match &self.runner {
            Runner::Gpu(g) => g.precision,
            Runner::Cpu => Precision::F32,
        }
    }

    /// GPU memory of this engine's planned graph; None on the CPU.
    pub fn memory_figures(&self) -> Option<MemoryFigures> {
        match &self.runner {
            Runner::Gpu(g) => Some(g.memory),
            Runner::Cpu => None,
        }
    }

    /// Frames per submission: the requested batch, or fewer where the adapter's limits say so.
    pub fn capacity(&self) -> usize {
        match &self.runner {
            Runner::Gpu(g) => g.capacity,
            Runner::Cpu => self.max_batch,
        }
    }

    /// The kernel variant of every op, (op, family, variant) in graph order; empty on the CPU.
    pub fn variants(&self) -> Vec<(String, &'static str, &'static str)> {
        match &self.runner {
            Runner::Gpu(g) => g
                .variants()
                .into_iter()
                .map(|(op, family, variant)| (op.to_string(), family, variant))
                .collect(),
            Runner::Cpu => Vec::new(),
        }
    }

    /// GPU dispatches per batch (0 on the CPU).
    pub fn dispatches_per_batch(&self) -> usize {
        match &self.runner {
            Runner::Gpu(g) => g.dispatches(),
            Runner::Cpu => 0,
        }
    }

    /// What tuning did when the engine was built; None on the CPU or with tuning off.
    pub fn tuning_report(&self) -> Option<&TuneReport> {
        self.tuning.as_ref()
    }

    /// The pose of each frame, in order.
    pub fn infer(&mut self, frames: &[Frame]) -> Result<Vec<Pose>> {
        match &mut self.runner {
            Runner::Gpu(g) => g.infer(frames),
            Runner::Cpu => Ok(thermalloc_cpu::infer(&self.model, frames)),
        }
    }

    /// Starts the first frames of `frames` that fit one submission, and says how many it took;
    /// their poses come from [`Engine::collect`]. On the GPU the call returns once the batch is
    /// submitted, so the caller can decode the next while it runs; two may be outstanding.
    pub(crate) fn submit(&mut self, frames: &[Frame]) -> Result<(Submitted, usize)> {
        match &mut self.runner {
            Runner::Gpu(g) => {
                let (in_flight, taken) = g.submit_first(frames)?;
                Ok((Submitted::Gpu(in_flight), taken))
            }
            Runner::Cpu => {
                let taken = frames.len().min(self.max_batch);
                let poses = thermalloc_cpu::infer(&self.model, &frames[..taken]);
                Ok((Submitted::Cpu(poses), taken))
            }
        }
    }

    /// The poses of a submitted batch, in order, once the device has them.
    pub(crate) fn collect(&mut self, submitted: Submitted) -> Result<Vec<Pose>> {
        match (&mut self.runner, submitted) {
            (Runner::Gpu(g), Submitted::Gpu(in_flight)) => g.read_poses(in_flight),
            (_, Submitted::Cpu(poses)) => Ok(poses),
            (Runner::Cpu, Submitted::Gpu(_)) => unreachable!("a CPU engine submits no GPU batch"),
        }
    }

    /// Runs the last batch again on the inputs already uploaded to the GPU (for benchmarks).
    pub fn rerun(&mut self) -> Result<Vec<Pose>> {
        match &mut self.runner {
            Runner::Gpu(g) => g.rerun(),
            Runner::Cpu => Err(Error::Invalid(
                "the CPU reference keeps no uploaded batch to rerun".into(),
            )),
        }
    }

    /// One batch (at most [`Engine::capacity`] frames) with GPU time per op, where the adapter
    /// has timestamp queries inside passes.
    pub fn profile(&mut self, frames: &[Frame]) -> Result<Vec<OpTiming>> {
        match &mut self.runner {
            Runner::Gpu(g) => g.profile(frames),
            Runner::Cpu => Err(Error::Invalid(
                "the CPU reference has no per-op GPU profile".into(),
            )),
        }
    }

    /// Poses of frames not yet decoded (what [`crate::data::open`] finds), decoded
    /// `max_batch` at a time: `each` gets every frame's index and its pose, in order. A frame
    /// that cannot be read stops the run with its error, or, where `skip` is given, goes to it
    /// with its index and the run goes on.
    pub fn infer_refs(
        &mut self,
        refs: &[FrameRef],
        mut skip: Option<&mut dyn FnMut(usize, Error)>,
        mut each: impl FnMut(usize, Pose),
    ) -> Result<()> {
        let mut frames = Vec::with_capacity(self.max_batch);
        let mut indices = Vec::with_capacity(self.max_batch);
        for (start, chunk) in (0..refs.len())
            .step_by(self.max_batch)
            .zip(refs.chunks(self.max_batch))
        {
            frames.clear();
            indices.clear();
            for (i, frame) in (start..).zip(chunk) {
                match (frame.load(), skip.as_mut()) {
                    (Ok(f), _) => {
                        frames.push(f);
                        indices.push(i);
                    }
                    (Err(e), Some(skip)) => skip(i, e),
                    (Err(e), None) => return Err(e),
                }
            }
            for (&i, pose) in indices.iter().zip(self.infer(&frames)?) {
                each(i, pose);
            }
        }
        Ok(())
    }
}
