//! The adapter's own peaks, measured clpeak-style with the kernels of `shaders/peaks.wgsl`
//! (`thermalloc peaks`, `bench --json`'s `peaks`): f32 and f16 multiply-add throughput,
//! storage-buffer copy bandwidth, texture-load bandwidth and the cost of one dispatch, so that
//! a kernel's GFLOP/s and GB/s can be read as a fraction of what the adapter can do (the
//! roofline of `bench --profile`). Each figure is the fastest of five runs at the first size
//! that takes 50 ms, timed from submission to completion. Kept per adapter beside the timing
//! cache, under the same identity (adapter, driver, wgpu, crate and shaders).

use crate::context::GpuContext;
use crate::kernels::peaks::PeakOp;
use crate::kernels::{texels, Batch, KernelOp};
use crate::pipeline::Pipelines;
use crate::precision::Precision;
use crate::texels::Texels;
use crate::tuning::cache::Identity;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::Arc;
use std::time::{Instant, SystemTime, UNIX_EPOCH};
use thermalloc_core::error::Result;
use thermalloc_core::files::write_atomically;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Peaks {
    /// "name (backend)", as `bench` names it.
    pub adapter: String,
    pub fma_f32_gflops: f64,
    /// Where the adapter has `SHADER_F16`: multiply-adds on f16 values.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub fma_f16_gflops: Option<f64>,
    /// Bytes read plus bytes written per second by a storage-buffer copy.
    pub copy_gbps: f64,
    /// Bytes per second read through `textureLoad` (rgba32float).
    pub texture_gbps: f64,
    /// Microseconds per dispatch of an empty kernel, many to a pass.
    pub dispatch_us: f64,
    /// On a CPU adapter (llvmpipe): what its host's cores can do at most, to hold
    /// `fma_f32_gflops` against (see [`cpu_fma_bound_gflops`]).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub cpu_fma_bound_gflops: Option<f64>,
    /// When they were measured, in seconds since 1970 (UTC): a shared machine's figures move
    /// with its load, and a kept file may be from another hour. None in a file kept before.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub measured_unix: Option<u64>,
}

impl Peaks {
    /// The roofline at `intensity` FLOPs per byte, in GFLOP/s: min(peak FLOP/s, intensity ×
    /// peak bandwidth). The kernels accumulate in f32 at either stored precision, so the f32
    /// peak is the roof, and the copy's bandwidth the slope.
    pub fn roofline_gflops(&self, intensity: f64) -> f64 {
        self.fma_f32_gflops.min(intensity * self.copy_gbps)
    }

    /// How long ago they were measured, where the time is known (and not in the future).
    pub fn age(&self) -> Option<std::time::Duration> {
        let measured = UNIX_EPOCH + std::time::Duration::from_secs(self.measured_unix?);
        SystemTime::now().duration_since(measured).ok()
    }

    /// The least time `flops` FLOPs over `bytes` bytes take on this roofline: the longer of the
    /// FLOPs at the peak and the bytes at the bandwidth.
    pub fn seconds_at_roofline(&self, flops: u64, bytes: u64) -> f64 {
        (flops as f64 / self.fma_f32_gflops).max(bytes as f64 / self.copy_gbps) * 1e-9
    }
}

/// The run time a figure is taken at: long enough that submitting and waiting (tens of
/// microseconds) do not count.
const MIN_SECONDS: f64 = 0.05;
const RUNS: usize = 5;

/// FMA invocations per dispatch: enough to fill an H100 (132 SMs × 2048 resident threads).
const FMA_INVOCATIONS: u32 = 1 << 18;
/// Vec4s copied or read through a texture: 128 MiB, past any cache (an H200's L2 is 50 MB).
const STREAM_VEC4S: u64 = 1 << 23;
/// Texels each texture-load invocation reads.
const TEXELS_PER_INVOCATION: u32 = 16;

/// Measures every peak on `ctx` (a few seconds on llvmpipe).
pub fn measure(ctx: &Arc<GpuContext>) -> Result<Peaks> {
    let pipelines = Pipelines::of(ctx);
    let fma = |precision| fma_gflops(ctx, &pipelines, precision);
    let fma_f16_gflops = match ctx.supports(Precision::F16) {
        Ok(()) => Some(fma(Precision::F16)?),
        Err(_) => None,
    };
    Ok(Peaks {
        adapter: ctx.adapter_name(),
        fma_f32_gflops: fma(Precision::F32)?,
        fma_f16_gflops,
        copy_gbps: copy_gbps(ctx, &pipelines)?,
        texture_gbps: texture_gbps(ctx, &pipelines)?,
        dispatch_us: dispatch_us(ctx, &pipelines)?,
        cpu_fma_bound_gflops: cpu_fma_bound_gflops(&ctx.info),
        measured_unix: (SystemTime::now().duration_since(UNIX_EPOCH).ok()).map(|d| d.as_secs()),
    })
}

#[derive(Serialize, Deserialize)]
struct PeaksFile {
    identity: Identity,
    peaks: Peaks,
}

/// The peaks kept for this adapter in `cache_dir`: none where its file is missing, of another
/// identity or does not parse.
pub fn kept(ctx: &GpuContext, cache_dir: &Path) -> Option<Peaks> {
    let identity = Identity::of(&ctx.info);
    let bytes = std::fs::read(identity.file_of("peaks", cache_dir)).ok()?;
    let kept = serde_json::from_slice::<PeaksFile>(&bytes).ok()?;
    (kept.identity == identity).then_some(kept.peaks)
}

/// The peaks kept for this adapter in `cache_dir`, else (or with `fresh`) measured and kept
/// there, unless measured under lowered limits. A file of another identity, or one that does
/// not parse, is measured over.
pub fn cached_or_measured(
    ctx: &Arc<GpuContext>,
    cache_dir: Option<&Path>,
    fresh: bool,
) -> Result<Peaks> {
    let identity = Identity::of(&ctx.info);
    let file = cache_dir.map(|d| identity.file_of("peaks", d));
    if let (Some(dir), false) = (cache_dir, fresh) {
        if let Some(peaks) = kept(ctx, dir) {
            return Ok(peaks);
        }
    }
    let peaks = measure(ctx)?;
    // Under lowered limits the streams are shorter than the adapter's caches may hold: those
    // figures are this device's, not the adapter's, and are not kept for it.
    if let (Some(file), false) = (&file, ctx.limits_lowered) {
        if let Some(dir) = file.parent() {
            std::fs::create_dir_all(dir).map_err(|e| thermalloc_core::Error::io(dir, e))?;
        }
        let kept = PeaksFile {
            identity,
            peaks: peaks.clone(),
        };
        let text = serde_json::to_string_pretty(&kept).expect("serialisable");
        write_atomically(file, text.as_bytes())?;
    }
    Ok(peaks)
}

/// A CPU adapter's bound: SIMD lanes (its subgroup width: llvmpipe's subgroups are its vector
/// registers) × 2 FLOPs per multiply-add × 2 FMA units per core × the host's threads × the clock
/// `/proc/cpuinfo` reports. An upper bound: two threads may share one core's FMA units.
pub fn cpu_fma_bound_gflops(info: &wgpu::AdapterInfo) -> Option<f64> {
    if info.device_type != wgpu::DeviceType::Cpu {
        return None;
    }
    let threads = std::thread::available_parallelism().ok()?.get() as f64;
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    let mhz = (cpuinfo.lines())
        .filter(|l| l.starts_with("cpu MHz"))
        .filter_map(|l| l.split(':').nth(1)?.trim().parse::<f64>().ok())
        .fold(None, |max: Option<f64>, v| {
            Some(max.map_or(v, |m| m.max(v)))
        })?;
    let lanes = info.subgroup_max_size.max(1) as f64;
    Some(lanes * 2.0 * 2.0 * threads * mhz * 1e-3)
}

/// Seconds from submitting `repeats` dispatches of `op` (one pass) to their completion.
fn timed(
    ctx: &GpuContext,
    pipelines: &Pipelines,
    precision: Precision,
    op: &PeakOp,
    buffers: &[&wgpu::Buffer],
    texels: Option<&Texels>,
    repeats: u32,
) -> Result<f64> {
    let pipeline = pipelines.get(ctx, &op.pipeline(), precision);
    let uniform = ctx.uniform("peaks", &op.uniform(Batch::of(1)));
    let input = texels.map(|t| texels::texel_input(ctx, pipelines, t, t.vec4s as u32, precision));
    let filled = input.is_some();
    let bound = pipeline.bind(ctx, &uniform, buffers, input);
    let grid = op.grid(Batch::of(1));
    if filled {
        // The texture is filled once, untimed; the timed dispatches read it as left.
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        pipeline.encode(
            &mut enc.begin_compute_pass(&Default::default()),
            &bound,
            grid,
        );
        ctx.wait_for(ctx.queue.submit([enc.finish()]))?;
    }
    let mut enc = ctx.device.create_command_encoder(&Default::default());
    {
        let mut pass = enc.begin_compute_pass(&Default::default());
        for _ in 0..repeats {
            pipeline.encode_without_copy(&mut pass, &bound, grid);
        }
    }
    let commands = enc.finish();
    let start = Instant::now();
    ctx.wait_for(ctx.queue.submit([commands]))?;
    Ok(start.elapsed().as_secs_f64())
}

/// The fastest of [`RUNS`] runs at the first size, from `start` growing up to `max`, whose
/// run takes [`MIN_SECONDS`]: (that size, its seconds).
fn fastest(start: u32, max: u32, mut run: impl FnMut(u32) -> Result<f64>) -> Result<(u32, f64)> {
    let mut size = start;
    loop {
        let seconds = run(size)?;
        if seconds >= MIN_SECONDS || size >= max {
            let mut best = seconds;
            for _ in 1..RUNS {
                best = best.min(run(size)?);
            }
            return Ok((size, best));
        }
        // Straight to about the size that takes long enough, at most 16× at a time.
        let factor = (MIN_SECONDS / seconds.max(1e-9)).clamp(2.0, 16.0);
        size = ((size as f64 * factor).ceil() as u32).min(max);
    }
}

fn fma_gflops(ctx: &GpuContext, pipelines: &Pipelines, precision: Precision) -> Result<f64> {
    // A vec4 written per invocation, within the binding limit.
    let invocations = (FMA_INVOCATIONS as u64).min(ctx.max_binding_bytes() / 16) as u32;
    let dst = ctx.empty_bytes("peaks fma", invocations as usize * 16);
    let op = |iterations| PeakOp::fma(invocations, iterations, 1.0, 0.0);
    let (iterations, seconds) = fastest(16, 1 << 20, |iterations| {
        timed(ctx, pipelines, precision, &op(iterations), &[&dst], None, 1)
    })?;
    Ok(op(iterations).flops_per_image() as f64 / seconds * 1e-9)
}

/// The largest stream of vec4s that one binding holds, up to [`STREAM_VEC4S`].
fn stream_vec4s(ctx: &GpuContext) -> u32 {
    STREAM_VEC4S.min(ctx.max_binding_bytes() / 16) as u32
}

fn copy_gbps(ctx: &GpuContext, pipelines: &Pipelines) -> Result<f64> {
    let vec4s = stream_vec4s(ctx);
    let src = ctx.empty_bytes("peaks src", vec4s as usize * 16);
    let dst = ctx.empty_bytes("peaks dst", vec4s as usize * 16);
    let op = PeakOp::copy(vec4s);
    let (repeats, seconds) = fastest(1, 1 << 12, |repeats| {
        timed(
            ctx,
            pipelines,
            Precision::F32,
            &op,
            &[&src, &dst],
            None,
            repeats,
        )
    })?;
    Ok(op.bytes(Batch::of(1), Precision::F32) as f64 * repeats as f64 / seconds * 1e-9)
}

fn texture_gbps(ctx: &GpuContext, pipelines: &Pipelines) -> Result<f64> {
    let texels = (stream_vec4s(ctx) as u64).min(Texels::max_vec4s(&ctx.limits));
    let invocations = (texels / TEXELS_PER_INVOCATION as u64) as u32;
    let texture = Texels::new(ctx, invocations as u64 * TEXELS_PER_INVOCATION as u64)?;
    let src = ctx.empty_bytes("peaks texels", texture.vec4s as usize * 16);
    let dst = ctx.empty_bytes("peaks dst", invocations as usize * 16);
    let op = PeakOp::texture_loads(invocations, TEXELS_PER_INVOCATION);
    let (repeats, seconds) = fastest(1, 1 << 12, |repeats| {
        let buffers = [&src, &dst];
        timed(
            ctx,
            pipelines,
            Precision::F32,
            &op,
            &buffers,
            Some(&texture),
            repeats,
        )
    })?;
    Ok(op.bytes(Batch::of(1), Precision::F32) as f64 * repeats as f64 / seconds * 1e-9)
}

fn dispatch_us(ctx: &GpuContext, pipelines: &Pipelines) -> Result<f64> {
    let dst = ctx.empty_bytes("peaks dispatch", 16);
    let op = PeakOp::empty();
    let (repeats, seconds) = fastest(16, 1 << 16, |repeats| {
        timed(ctx, pipelines, Precision::F32, &op, &[&dst], None, repeats)
    })?;
    Ok(seconds / repeats as f64 * 1e6)
}
