//! Each kernel at the default config's real shapes (270×480, batch 8), on the adapter that
//! `THERMALLOC_ADAPTER` or the default picks. Throughput is reported in elements, and the FLOP
//! count of each case is printed beside it.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use thermalloc::gpu::kernel::{Grid, Kernel};
use thermalloc::gpu::GpuContext;
use thermalloc::kernels::attention::{Attention, AttentionParams};
use thermalloc::kernels::depthwise::{Depthwise, DepthwiseParams};
use thermalloc::kernels::gemm::{Gemm, GemmParams, GemmPolicy, GemmVariant};
use thermalloc::kernels::layernorm::{LayerNorm, LayerNormParams};
use thermalloc::kernels::squeeze_excite::{SeParams, SqueezeExcite};
use thermalloc::kernels::Kernels;

const BATCH: u32 = 8;

/// One dispatch to time: the kernel, its params, its grid and its buffers (output last).
struct Run<'a> {
    kernel: &'a Kernel,
    params: &'a [u8],
    grid: Grid,
    buffers: &'a [&'a wgpu::Buffer],
}

fn time(c: &mut Criterion, ctx: &GpuContext, name: &str, flops: u64, run: Run<'_>) {
    let mut g = c.benchmark_group("kernels");
    g.sample_size(10);
    g.throughput(Throughput::Elements(flops));
    eprintln!(
        "{name}: {:.3} GFLOP per run on {}",
        flops as f64 * 1e-9,
        ctx.adapter_name()
    );
    g.bench_function(name, |b| {
        b.iter(|| {
            run.kernel
                .run(ctx, run.params, run.grid, run.buffers)
                .unwrap();
            ctx.read(run.buffers[run.buffers.len() - 1], 1).unwrap();
        })
    });
    g.finish();
}

fn kernels(c: &mut Criterion) {
    let ctx = GpuContext::new(None).expect("a GPU adapter (apt-get install mesa-vulkan-drivers)");
    let k = Kernels::new(&ctx);
    let policy = GemmPolicy::for_adapter(&ctx).unwrap();
    let buf = |n: usize| ctx.storage("bench", &vec![0.1f32; n]);
    // 1×1 convs and token GEMMs, rows as named: 32400 = one 135×240 image (the largest expand),
    // 2040 = 8 images at 17×15, 1080 = 8 images at 9×15 or 8·135 tokens.
    for (name, m, n, kk) in [
        ("gemm expand 32400x96x16", 32400, 96, 16),
        ("gemm expand 2040x480x80", 2040, 480, 80),
        ("gemm project 2040x80x480", 2040, 80, 480),
        ("gemm head 1080x1280x320", 1080, 1280, 320),
        ("gemm to_qkv 1080x1536x512", 1080, 1536, 512),
        ("gemm ff2 1080x512x1024", 1080, 512, 1024),
    ] {
        let p = GemmParams {
            m: m as u32,
            n: n as u32,
            k: kk as u32,
            act: 1,
            has_bias: 1,
            ..Default::default()
        };
        let v = GemmVariant::choose(n, kk, policy);
        let (a, w, b, u, out) = (buf(m * kk), buf(kk * n), buf(n), buf(4), buf(m * n));
        let name = format!("{name} {v:?}");
        time(
            c,
            &ctx,
            &name,
            2 * (m * n * kk) as u64,
            Run {
                kernel: k.gemm.kernel(&ctx, v, &p),
                params: bytemuck::bytes_of(&p),
                grid: Gemm::grid(&p, v),
                buffers: &[&a, &w, &b, &u, &u, &out],
            },
        );
    }
    // Depthwise 3×3 and 5×5 at stride 1 and 2 on B0's shapes.
    for (name, h, w, ch, kernel, stride) in [
        ("depthwise 3x3 s1 135x240x32", 135, 240, 32, 3, 1),
        ("depthwise 3x3 s2 135x240x96", 135, 240, 96, 3, 2),
        ("depthwise 5x5 s1 34x60x240", 34, 60, 240, 5, 1),
        ("depthwise 5x5 s2 68x120x144", 68, 120, 144, 5, 2),
    ] {
        let (oh, ow) = (
            (h + 2 * (kernel / 2) - kernel) / stride + 1,
            (w + 2 * (kernel / 2) - kernel) / stride + 1,
        );
        let p = DepthwiseParams {
            batch: BATCH,
            height: h as u32,
            width: w as u32,
            channels: ch as u32,
            out_height: oh as u32,
            out_width: ow as u32,
            kernel: kernel as u32,
            stride: stride as u32,
            pad_top: (kernel / 2) as u32,
            pad_left: (kernel / 2) as u32,
            act: 1,
            _pad: 0,
        };
        let b = BATCH as usize;
        let (x, wt, bias, out) = (
            buf(b * h * w * ch),
            buf(kernel * kernel * ch),
            buf(ch),
            buf(b * oh * ow * ch),
        );
        let flops = 2 * (b * oh * ow * ch * kernel * kernel) as u64;
        time(
            c,
            &ctx,
            name,
            flops,
            Run {
                kernel: k.depthwise.kernel(&ctx, &p),
                params: bytemuck::bytes_of(&p),
                grid: Depthwise::grid(&p),
                buffers: &[&x, &wt, &bias, &out],
            },
        );
    }
    // Squeeze-excitation of the widest block at 9×15.
    let p = SeParams {
        batch: BATCH,
        pixels: 135,
        channels: 1152,
        squeeze: 48,
    };
    let (x, pooled) = (buf(8 * 135 * 1152), buf(8 * 1152));
    time(
        c,
        &ctx,
        "se mean 9x15x1152",
        8 * 135 * 1152,
        Run {
            kernel: &k.se.mean,
            params: bytemuck::bytes_of(&p),
            grid: SqueezeExcite::channel_grid(&p),
            buffers: &[&x, &pooled],
        },
    );
    // Attention at N = 135, 8 heads of 64, and the transformer's layernorm.
    let p = AttentionParams {
        batch: BATCH,
        tokens: 135,
        heads: 8,
        dim_head: 64,
        scale: 0.125,
        _pad: [0; 3],
    };
    let (qkv, att) = (buf(8 * 135 * 1536), buf(8 * 135 * 512));
    let flops = 4 * 8 * 8 * 135 * 135 * 64;
    let variant = Attention::variant(&p, policy.subgroups);
    time(
        c,
        &ctx,
        &format!("attention n135 h8 d64 {variant:?}"),
        flops,
        Run {
            kernel: k.attention.kernel(&ctx, &p, variant),
            params: bytemuck::bytes_of(&p),
            grid: Attention::grid(&p, variant),
            buffers: &[&qkv, &att],
        },
    );
    let p = LayerNormParams {
        rows: 8 * 135,
        dim: 512,
        ..Default::default()
    };
    let (x, g, b, out) = (buf(8 * 135 * 512), buf(512), buf(512), buf(8 * 135 * 512));
    time(
        c,
        &ctx,
        "layernorm 1080x512",
        8 * 135 * 512,
        Run {
            kernel: &k.layernorm.kernel,
            params: bytemuck::bytes_of(&p),
            grid: LayerNorm::grid(&p),
            buffers: &[&x, &g, &b, &out],
        },
    );
}

criterion_group!(benches, kernels);
criterion_main!(benches);
