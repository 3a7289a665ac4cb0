//! The adapters an engine may run on, asked about without building one: what `info` reports,
//! the measured peaks, what the adapter's shader compiler says of every pipeline, the memory a
//! model would plan.

use crate::engine::{AdapterListing, EngineOptions, MemoryFigures, Peaks, Precision};
use crate::error::Result;
use crate::model::Model;
use thermalloc_gpu::kernels::VariantPolicy;
use thermalloc_gpu::{peaks, GpuContext};

/// An adapter as `info` reports it.
#[derive(Clone, Debug)]
pub struct AdapterReport {
    pub name: String,
    pub limits: wgpu::Limits,
    /// The fixed variant policy an engine takes there (the environment's overrides applied):
    /// it decides the graph, fused on GPUs, and so the memory it plans.
    pub policy: VariantPolicy,
}

/// Opens the adapter an engine built with `options` would take, to report it.
pub fn probe_adapter(options: &EngineOptions) -> Result<AdapterReport> {
    let ctx = GpuContext::open(&options.device_request())?;
    Ok(AdapterReport {
        name: ctx.adapter_name(),
        limits: ctx.limits.clone(),
        policy: VariantPolicy::for_adapter(&ctx, &options.variants, options.max_batch)?,
    })
}

/// The peaks of the adapter an engine built with `options` would take: kept in the options'
/// cache folder (measured there the first time, a few seconds on llvmpipe), or measured again
/// with `fresh`.
pub fn adapter_peaks(options: &EngineOptions, fresh: bool) -> Result<Peaks> {
    let ctx = GpuContext::shared(&options.device_request())?;
    peaks::cached_or_measured(&ctx, options.tuning.cache_dir.as_deref(), fresh)
}

/// What the shader compiler of the adapter `options` name (Tint in a browser, naga natively)
/// rejects of every pipeline the GPU backend can compile, in `options.precision`: one line
/// each, naming the module and entry point; empty where it takes them all. How a WebGPU
/// implementation the engine has not met is checked before it runs a model.
pub async fn shader_compiler_errors(options: &EngineOptions) -> Result<Vec<String>> {
    let ctx = GpuContext::shared_async(&options.device_request()).await?;
    ctx.supports(options.precision)?;
    Ok(thermalloc_gpu::kernels::rejected_by_compiler(&ctx, options.precision).await)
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
