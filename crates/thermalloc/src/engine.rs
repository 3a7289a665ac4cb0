//! The library's front door: load a weights file once, then frames in, poses out, on the GPU
//! or on the CPU reference — with what a benchmark or a report needs to see of the engine.

use crate::data::frame::Frame;
use crate::error::{Error, Result};
use crate::model::config::Config;
use crate::model::Model;
use crate::pose::Pose;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;
use thermalloc_gpu::build::BuildOptions;
pub use thermalloc_gpu::context::AdapterListing;
use thermalloc_gpu::context::DeviceRequest;
pub use thermalloc_gpu::kernels::VariantOverrides;
use thermalloc_gpu::kernels::{
    ATTENTION_VARIANT_ENV, CONV_ENV, DEPTHWISE_VARIANT_ENV, GEMM_VARIANT_ENV, MBCONV_ENV,
    POLICY_ENV,
};
use thermalloc_gpu::{GpuContext, Runtime};

use crate::data::FrameRef;
pub use thermalloc_gpu::memory::MemoryFigures;
pub use thermalloc_gpu::peaks::{self, Peaks};
pub use thermalloc_gpu::tuning::whole::WholeModel;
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

/// How to build an engine. `Default` reads nothing; [`EngineOptions::from_env`] is the
/// defaults with the environment's `THERMALLOC_*` variables applied (what the command line, the
/// C ABI and the Python package start from).
#[derive(Clone, Debug)]
pub struct EngineOptions {
    pub backend: Backend,
    /// Frames per GPU submission (fewer if the adapter's limits require), and frames decoded at
    /// a time by [`Engine::infer_refs`].
    pub max_batch: usize,
    /// A substring of the adapter name; None: the fastest adapter.
    pub adapter: Option<String>,
    /// The adapter at this position of [`list_adapters`] (one GPU of several, as a Ray actor
    /// is given); not with `adapter`.
    pub adapter_index: Option<usize>,
    /// Plan as if the adapter's storage-binding and buffer limits were this many bytes (at
    /// least 256), to see how batches are capped and split.
    pub max_binding_bytes: Option<u64>,
    /// How the GPU engine tunes its kernel variants: by default the timing cache's picks, and
    /// up to 10 s tuning what it lacks; with no `cache_dir`, nothing is kept after the engine.
    pub tuning: TuningOptions,
    /// Kernel variants forced over the adapter's policy and the tuner.
    pub variants: VariantOverrides,
    /// How the GPU stores activations and weights (accumulation is f32 in both); f16 needs the
    /// adapter's `SHADER_F16`. The CPU reference is f64 and takes f32 only.
    pub precision: Precision,
    /// The most pixels a frame may have: a frame file's header saying more is refused before
    /// its pixels are allocated, and a larger buffer before it is uploaded.
    pub max_pixels: usize,
    /// wgpu's validation and, on Vulkan, the Khronos validation layer where installed; its
    /// messages go to the `log` facade (target `wgpu_hal`). Slower: for finding API misuse.
    pub validation: bool,
    /// The frames the job will run, where known ([`EngineOptions::for_job`]): a job of less
    /// than [`QUICK_JOB_GFLOP`] on a CPU adapter takes the kernels that compile fastest.
    pub job_frames: Option<usize>,
}

impl Default for EngineOptions {
    fn default() -> Self {
        EngineOptions {
            backend: Backend::Gpu,
            max_batch: 8,
            adapter: None,
            adapter_index: None,
            max_binding_bytes: None,
            tuning: TuningOptions::default(),
            variants: VariantOverrides::default(),
            precision: Precision::F32,
            max_pixels: thermalloc_core::frame::DEFAULT_MAX_PIXELS,
            validation: false,
            job_frames: None,
        }
    }
}

/// `THERMALLOC_ADAPTER`: an adapter by a substring of its name.
pub const ADAPTER_ENV: &str = "THERMALLOC_ADAPTER";
/// `THERMALLOC_MAX_BINDING_BYTES`: [`EngineOptions::max_binding_bytes`].
pub const MAX_BINDING_ENV: &str = "THERMALLOC_MAX_BINDING_BYTES";
/// `THERMALLOC_TUNE`: off (the fixed policy), cached (tune what the cache lacks), full (retune).
pub const TUNE_ENV: &str = "THERMALLOC_TUNE";
/// `THERMALLOC_TUNE_BUDGET`: seconds an engine build may spend tuning.
pub const BUDGET_ENV: &str = "THERMALLOC_TUNE_BUDGET";
/// Jobs of fewer frames do not tune ([`EngineOptions::for_job`]): tuning spends up to its
/// budget (10 s) and a synthetic batch before the first pose, which a job of a few batches
/// cannot win back; what a longer job or `thermalloc tune` measures lasts in the timing cache.
pub const FRAMES_WORTH_TUNING: usize = 64;
/// A job of less work than this (frames × GFLOP per frame) on a CPU adapter runs the GEMM and
/// attention kernels that compile fastest, `vec4_narrow` and `vec4`, unless the environment
/// forces them: on llvmpipe each of the register-blocked kernels' pipelines takes 0.25–0.45 s
/// to compile (the tiny model's first pose: 1.22–1.52 s against 0.40–0.47 s), while the
/// narrow kernels run ~0.45 s per GFLOP slower, so a job of 1 GFLOP still gains ~0.4 s.
pub const QUICK_JOB_GFLOP: f64 = 1.0;
/// `THERMALLOC_VALIDATION=1`: [`EngineOptions::validation`].
pub const VALIDATION_ENV: &str = "THERMALLOC_VALIDATION";
/// `THERMALLOC_CACHE_DIR`: where the timing and pipeline caches live instead of the default.
pub const CACHE_DIR_ENV: &str = "THERMALLOC_CACHE_DIR";

/// An environment variable's text, None where unset or empty.
fn env_text(name: &str) -> Option<String> {
    std::env::var(name).ok().filter(|v| !v.is_empty())
}

/// `$THERMALLOC_CACHE_DIR`, else `$XDG_CACHE_HOME/thermalloc`, else `~/.cache/thermalloc`.
pub fn default_cache_dir() -> Option<PathBuf> {
    let var = |name| env_text(name).map(PathBuf::from);
    var(CACHE_DIR_ENV)
        .or_else(|| var("XDG_CACHE_HOME").map(|d| d.join("thermalloc")))
        .or_else(|| var("HOME").map(|d| d.join(".cache").join("thermalloc")))
}

impl EngineOptions {
    /// The defaults with the environment applied: `THERMALLOC_ADAPTER`,
    /// `THERMALLOC_MAX_BINDING_BYTES`, `THERMALLOC_TUNE` (off, cached, full),
    /// `THERMALLOC_TUNE_BUDGET` (seconds), `THERMALLOC_VALIDATION` (1: validate), the cache folder ([`default_cache_dir`]) and the
    /// forced variants (`THERMALLOC_GEMM`, `_DEPTHWISE`, `_ATTENTION`, `_CONV`, `_MBCONV`, `_POLICY`,
    /// whose names the engine build checks against the adapter). A value that cannot mean
    /// anything is an error naming the variable.
    pub fn from_env() -> Result<EngineOptions> {
        let mut o = EngineOptions {
            adapter: env_text(ADAPTER_ENV),
            ..EngineOptions::default()
        };
        if let Some(text) = env_text(MAX_BINDING_ENV) {
            o.max_binding_bytes = Some(match text.parse() {
                Ok(bytes) if bytes >= 256 => bytes,
                _ => {
                    return Err(Error::Invalid(format!(
                        "{MAX_BINDING_ENV}={text:?}: expected a number of bytes, at least 256"
                    )))
                }
            });
        }
        match env_text(TUNE_ENV).as_deref() {
            None | Some("cached") => {}
            Some("off") => o.tuning.mode = TuneMode::Off,
            Some("full") => o.tuning.mode = TuneMode::Full,
            Some(other) => {
                return Err(Error::Invalid(format!(
                    "{TUNE_ENV}={other:?}: expected off, cached or full"
                )))
            }
        }
        if let Some(text) = env_text(BUDGET_ENV) {
            let seconds: f64 = (text.parse().ok())
                .filter(|s: &f64| s.is_finite() && *s >= 0.0)
                .ok_or_else(|| {
                    Error::Invalid(format!(
                        "{BUDGET_ENV}={text:?}: expected a number of seconds ≥ 0"
                    ))
                })?;
            o.tuning.budget = Some(Duration::from_secs_f64(seconds));
        }
        o.validation = match env_text(VALIDATION_ENV).as_deref() {
            None | Some("0") => false,
            Some("1") => true,
            Some(other) => {
                return Err(Error::Invalid(format!(
                    "{VALIDATION_ENV}={other:?}: expected 1 (validate) or 0"
                )))
            }
        };
        o.tuning.cache_dir = default_cache_dir();
        o.variants = VariantOverrides {
            gemm: env_text(GEMM_VARIANT_ENV),
            depthwise: env_text(DEPTHWISE_VARIANT_ENV),
            attention: env_text(ATTENTION_VARIANT_ENV),
            conv: env_text(CONV_ENV),
            mbconv: env_text(MBCONV_ENV),
            policy: env_text(POLICY_ENV),
        };
        Ok(o)
    }

    /// These options for a job of `frames` frames: one shorter than [`FRAMES_WORTH_TUNING`]
    /// measures nothing new (tuning one takes longer on llvmpipe than the job, and the first
    /// pose would wait on it) and runs the timing cache's picks, the fixed policy where it has
    /// none. A budget set by `THERMALLOC_TUNE_BUDGET`, or a mode other than `cached`, is kept.
    pub fn for_job(mut self, frames: usize) -> EngineOptions {
        let cached = self.tuning.mode == TuneMode::Cached;
        if frames < FRAMES_WORTH_TUNING && cached && env_text(BUDGET_ENV).is_none() {
            self.tuning.budget = Some(Duration::ZERO);
        }
        self.job_frames = Some(frames);
        self
    }

    /// The variants an engine for `model` on `ctx` runs: these options', and for a job of less
    /// than [`QUICK_JOB_GFLOP`] on a CPU adapter, the quickest to compile where nothing forces
    /// the GEMM or attention family.
    fn variants_for(&self, model: &Model, ctx: &GpuContext) -> VariantOverrides {
        let mut v = self.variants.clone();
        let job_gflop = |frames: usize| {
            frames as f64
                * thermalloc_core::model::cost::flops_per_frame(&model.config) as f64
                * 1e-9
        };
        let quick = self
            .job_frames
            .is_some_and(|f| job_gflop(f) < QUICK_JOB_GFLOP)
            && ctx.info.device_type == wgpu::DeviceType::Cpu
            && v.policy.is_none();
        if quick {
            v.gemm.get_or_insert_with(|| "vec4_narrow".into());
            v.attention.get_or_insert_with(|| "vec4".into());
        }
        v
    }

    pub(crate) fn device_request(&self) -> DeviceRequest {
        DeviceRequest {
            adapter: self.adapter.clone(),
            adapter_index: self.adapter_index,
            max_binding_bytes: self.max_binding_bytes,
            validation: self.validation,
            ..Default::default()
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
    max_pixels: usize,
    /// What tuning measured when the GPU engine was built.
    tuning: Option<TuneReport>,
    /// Where the timing cache and the adapter's peaks are kept.
    cache_dir: Option<PathBuf>,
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
        let ctx = match options.backend {
            Backend::Gpu => Some(GpuContext::shared(&options.device_request())?),
            Backend::Cpu => None,
        };
        Engine::on_context(model, options, ctx)
    }

    /// [`Engine::from_model`] without blocking, as a browser's one thread must: the adapter and
    /// device are opened while the caller awaits (the web build's only way to a GPU engine).
    pub async fn from_model_async(model: Model, options: &EngineOptions) -> Result<Engine> {
        let ctx = match options.backend {
            Backend::Gpu => Some(GpuContext::shared_async(&options.device_request()).await?),
            Backend::Cpu => None,
        };
        Engine::on_context(model, options, ctx)
    }

    /// The engine on `ctx`, the device a GPU engine runs on; the CPU reference without one.
    fn on_context(
        model: Model,
        options: &EngineOptions,
        ctx: Option<Arc<GpuContext>>,
    ) -> Result<Engine> {
        let mut tuned = None;
        let runner = match ctx {
            None if options.precision != Precision::F32 => {
                return Err(Error::Unsupported(format!(
                    "precision {} is a GPU storage format; the CPU reference computes in f64 \
                     (use --precision f32 with --backend cpu)",
                    options.precision.name()
                )))
            }
            None => Runner::Cpu,
            Some(ctx) => {
                let build = BuildOptions {
                    max_batch: options.max_batch,
                    keep: Vec::new(),
                    precision: options.precision,
                    tuning: options.tuning.clone(),
                    variants: options.variants_for(&model, &ctx),
                };
                let (engine, report) = Runtime::build(ctx, &model, &build)?;
                tuned = report;
                Runner::Gpu(Box::new(engine))
            }
        };
        Ok(Engine {
            model,
            runner,
            max_batch: options.max_batch.max(1),
            max_pixels: options.max_pixels,
            tuning: tuned,
            cache_dir: options.tuning.cache_dir.clone(),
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

    /// The dispatches the last GPU batch recorded, counted where they were encoded (0 on the
    /// CPU or before a batch): what [`Engine::dispatches_per_batch`] plans, counted apart.
    pub fn dispatches_recorded(&self) -> usize {
        match &self.runner {
            Runner::Gpu(g) => g.dispatches_recorded(),
            Runner::Cpu => 0,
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

    /// The most pixels a frame may have ([`EngineOptions::max_pixels`]).
    pub fn max_pixels(&self) -> usize {
        self.max_pixels
    }

    /// Each frame checked against the pixel budget, named by its place.
    fn check_budget(&self, frames: &[Frame]) -> Result<()> {
        for (i, f) in frames.iter().enumerate() {
            let name = std::path::PathBuf::from(format!("frames[{i}]"));
            thermalloc_core::frame::check_budget(&name, f.width, f.height, self.max_pixels)?;
        }
        Ok(())
    }

    /// The pose of each frame, in order.
    pub fn infer(&mut self, frames: &[Frame]) -> Result<Vec<Pose>> {
        self.check_budget(frames)?;
        match &mut self.runner {
            Runner::Gpu(g) => g.infer(frames),
            Runner::Cpu => Ok(thermalloc_cpu::infer(&self.model, frames)),
        }
    }

    /// [`Engine::infer`] without blocking (the browser's path): the GPU's poses are awaited.
    pub async fn infer_async(&mut self, frames: &[Frame]) -> Result<Vec<Pose>> {
        self.check_budget(frames)?;
        match &mut self.runner {
            Runner::Gpu(g) => g.infer_async(frames).await,
            Runner::Cpu => Ok(thermalloc_cpu::infer(&self.model, frames)),
        }
    }

    /// Starts the first frames of `frames` that fit one submission, and says how many it took;
    /// their poses come from [`Engine::collect`]. On the GPU the call returns once the batch is
    /// submitted, so the caller can decode the next while it runs; two may be outstanding.
    pub(crate) fn submit(&mut self, frames: &[Frame]) -> Result<(Submitted, usize)> {
        self.check_budget(frames)?;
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

    /// The peaks of the engine's adapter, kept in its cache folder ([`adapter_peaks`]); the CPU
    /// reference has none.
    pub fn peaks(&self) -> Result<Peaks> {
        match &self.runner {
            Runner::Gpu(g) => peaks::cached_or_measured(&g.ctx, self.cache_dir.as_deref(), false),
            Runner::Cpu => Err(Error::Invalid(
                "the CPU reference has no adapter peaks".into(),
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
                match (frame.load_within(self.max_pixels), skip.as_mut()) {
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
