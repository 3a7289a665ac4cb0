//! Every kernel family at the default config's real shapes (270×480, batch 8), on the adapter
//! that `THERMALLOC_ADAPTER` or the default picks. Only the GPU work is timed: pipelines,
//! uniforms and bind groups are made before the loop, and each iteration encodes one dispatch,
//! submits it and waits for it. Throughput is in FLOPs (elements) for compute-bound kernels and
//! in bytes for the rest; each case prints its FLOP and byte counts and the adapter.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use thermalloc_core::Config;
use thermalloc_gpu::kernels::attention::{AttentionOp, AttentionParams, AttentionVariant};
use thermalloc_gpu::kernels::depthwise::{DepthwiseOp, DepthwiseParams, DepthwiseVariant};
use thermalloc_gpu::kernels::gemm::{GemmOp, GemmParams, GemmVariant, Residual};
use thermalloc_gpu::kernels::layernorm::{LayerNormOp, LayerNormParams};
use thermalloc_gpu::kernels::mbconv::{
    MbConvOp, MbConvParams, MbConvShape, MbConvStage, MbConvVariant,
};
use thermalloc_gpu::kernels::pooling::{PoolOp, PoolParams};
use thermalloc_gpu::kernels::pose::{PoseOp, PoseParams};
use thermalloc_gpu::kernels::preprocess::{FrameInfo, PreOp, PreParams, PreStage};
use thermalloc_gpu::kernels::squeeze_excite::{SeOp, SeParams, SeStage};
use thermalloc_gpu::kernels::stem::{StemOp, StemParams};
use thermalloc_gpu::kernels::texels::{texel_input, texels_for};
use thermalloc_gpu::kernels::{
    Act, Batch, Capabilities, KernelOp, VariantOverrides, VariantPolicy, ATTENTION_VARIANT_ENV,
    CONV_ENV, DEPTHWISE_VARIANT_ENV, GEMM_VARIANT_ENV, MBCONV_ENV, POLICY_ENV,
};
use thermalloc_gpu::pipeline::Pipelines;
use thermalloc_gpu::{GpuContext, Precision};

const BATCH: u32 = 8;

/// One dispatch to time: the op, the batch it runs for and its buffers in binding order.
struct Case {
    name: String,
    op: Box<dyn KernelOp>,
    batch: Batch,
    buffers: Vec<wgpu::Buffer>,
    /// Throughput in FLOPs rather than bytes.
    compute_bound: bool,
}

fn time(c: &mut Criterion, ctx: &GpuContext, cache: &Pipelines, case: Case) {
    let op = case.op.as_ref();
    let pipeline = cache.get(ctx, &op.pipeline(), Precision::F32);
    let uniform = ctx.uniform(&case.name, &op.uniform(case.batch));
    let refs: Vec<&wgpu::Buffer> = case.buffers.iter().collect();
    // A kernel that reads its A through a texture is timed with the copy into it.
    let texels = texels_for(ctx, &pipeline, &refs, Precision::F32).unwrap();
    let input = (texels.as_ref())
        .map(|(texels, vec4s)| texel_input(ctx, cache, texels, *vec4s, Precision::F32));
    let bind_group = pipeline.bind(ctx, &uniform, &refs, input);
    let grid = op.grid(case.batch);
    let flops = op.flops_per_image() * case.batch.images as u64;
    let bytes = op.bytes(case.batch, Precision::F32);
    eprintln!(
        "{}: {:.3} GFLOP, {:.1} MB per run on {}",
        case.name,
        flops as f64 * 1e-9,
        bytes as f64 * 1e-6,
        ctx.adapter_name()
    );
    let mut g = c.benchmark_group("kernels");
    g.sample_size(10);
    g.throughput(if case.compute_bound {
        Throughput::Elements(flops)
    } else {
        Throughput::Bytes(bytes)
    });
    g.bench_function(&case.name, |b| {
        b.iter(|| {
            let mut enc = ctx.device.create_command_encoder(&Default::default());
            {
                let mut pass = enc.begin_compute_pass(&Default::default());
                pipeline.encode(&mut pass, &bind_group, grid);
            }
            let submission = ctx.queue.submit([enc.finish()]);
            ctx.device
                .poll(wgpu::PollType::Wait {
                    submission_index: Some(submission),
                    timeout: None,
                })
                .unwrap();
        })
    });
    g.finish();
}

fn kernels(c: &mut Criterion) {
    // The bench sits below the front door, so it reads the variables `EngineOptions::from_env`
    // reads for an engine itself.
    let var = |name| std::env::var(name).ok().filter(|v: &String| !v.is_empty());
    let ctx = GpuContext::new(var("THERMALLOC_ADAPTER").as_deref(), None)
        .expect("a GPU adapter (apt-get install mesa-vulkan-drivers)");
    let cache = Pipelines::default();
    let overrides = VariantOverrides {
        gemm: var(GEMM_VARIANT_ENV),
        depthwise: var(DEPTHWISE_VARIANT_ENV),
        attention: var(ATTENTION_VARIANT_ENV),
        conv: var(CONV_ENV),
        mbconv: var(MBCONV_ENV),
        policy: var(POLICY_ENV),
    };
    // Batch 1 here; each GEMM case gives the policy its own batch.
    let policy = VariantPolicy::for_adapter(&ctx, &overrides, 1).unwrap();
    let caps = Capabilities::of(&ctx);
    let buf = |n: usize| ctx.storage("bench", &vec![0.1f32; n]);
    let b = BATCH as usize;
    let batch = Batch::of(BATCH);
    let mut cases = Vec::new();

    // Preprocessing of 8 frames at the input size, 270×480.
    let config = Config::default();
    let (h, w) = (config.input_height, config.input_width);
    let infos: Vec<FrameInfo> = (0..BATCH)
        .map(|i| FrameInfo {
            width: w as u32,
            height: h as u32,
            offset: i * (h * w) as u32,
            sixteen_bit: 1,
        })
        .collect();
    let frames = || ctx.storage("frames", bytemuck::cast_slice(&infos));
    let pixels = b * h * w;
    let pre = PreParams::of(&config);
    let pre_batch = Batch {
        images: BATCH,
        max_pixels: (h * w) as u32,
    };
    let taps = 2 * config.blur_radius() + 1;
    for (stage, buffers) in [
        (
            PreStage::FrameRange,
            vec![frames(), buf(pixels), buf(2 * b)],
        ),
        (
            PreStage::ScaleContrast,
            vec![frames(), buf(pixels), buf(2 * b), buf(pixels)],
        ),
        (
            PreStage::BlurRows,
            vec![frames(), buf(pixels), buf(taps), buf(pixels)],
        ),
        (
            PreStage::BlurColsSharpen,
            vec![frames(), buf(pixels), buf(taps), buf(pixels)],
        ),
        (
            PreStage::ResizeNormalize,
            vec![frames(), buf(pixels), buf(3 * pixels)],
        ),
    ] {
        cases.push(Case {
            name: format!("preprocess {stage:?} 8x{h}x{w}"),
            op: Box::new(PreOp { p: pre, stage }),
            batch: pre_batch,
            buffers,
            compute_bound: false,
        });
    }

    // The stem: 270×480×3 → 135×240×32.
    cases.push(Case {
        name: "stem 270x480x3 s2".into(),
        op: Box::new(StemOp {
            p: StemParams {
                height: h as u32,
                width: w as u32,
                out_height: 135,
                out_width: 240,
                stride: 2,
                ..Default::default()
            },
            act: Act::Silu,
        }),
        batch,
        buffers: vec![
            buf(pixels * 3),
            buf(27 * 32),
            buf(32),
            buf(b * 135 * 240 * 32),
        ],
        compute_bound: true,
    });

    // 1×1 convs and token GEMMs, rows per image as named: 32400 = one 135×240 image (the
    // largest expand, batch 1), 255 = a 17×15 map, 135 = a 9×15 map or 135 tokens.
    for (name, images, rows, n, k, gated, residual) in [
        ("gemm expand 32400x96x16", 1, 32400, 96, 16, false, false),
        (
            "gemm expand 8x255x480x80",
            BATCH,
            255,
            480,
            80,
            false,
            false,
        ),
        ("gemm project 8x255x80x480", BATCH, 255, 80, 480, true, true),
        (
            "gemm head 8x135x1280x320",
            BATCH,
            135,
            1280,
            320,
            false,
            false,
        ),
        (
            "gemm to_qkv 8x135x1536x512",
            BATCH,
            135,
            1536,
            512,
            false,
            false,
        ),
        (
            "gemm ff2 8x135x512x1024",
            BATCH,
            135,
            512,
            1024,
            false,
            true,
        ),
    ] {
        let m = images as usize * rows;
        let op = GemmOp {
            p: GemmParams {
                m: rows as u32,
                n: n as u32,
                k: k as u32,
                has_bias: 1,
                gate_rows: if gated { rows as u32 } else { 0 },
                ..Default::default()
            },
            act: if residual { Act::None } else { Act::Silu },
            norm: false,
            residual: if residual {
                Residual::Same
            } else {
                Residual::None
            },
            variant: GemmVariant::choose(
                rows,
                n,
                k,
                VariantPolicy {
                    batch: images,
                    ..policy
                },
            ),
        };
        // Every variant the tuner would time on this adapter, side by side.
        let mut variants = op.candidates(caps);
        if variants.is_empty() {
            variants.push(Box::new(op));
        }
        for variant in variants {
            cases.push(Case {
                name: format!("{name} {}", variant.variant()),
                op: variant,
                batch: Batch::of(images),
                buffers: vec![
                    buf(m * k),
                    buf(k * n),
                    buf(n),
                    buf(if gated { images as usize * k } else { 4 }),
                    buf(if residual { m * n } else { 4 }),
                    buf(4),
                    buf(m * n),
                ],
                compute_bound: true,
            });
        }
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
            height: h as u32,
            width: w as u32,
            channels: ch as u32,
            out_height: oh as u32,
            out_width: ow as u32,
            kernel: kernel as u32,
            stride: stride as u32,
            pad_top: (kernel / 2) as u32,
            pad_left: (kernel / 2) as u32,
            ..Default::default()
        };
        // The portable strips and the workgroup tiles, side by side.
        for variant in [DepthwiseVariant::Vec4, DepthwiseVariant::Tiled] {
            cases.push(Case {
                name: format!("{name} {variant:?}"),
                op: Box::new(DepthwiseOp {
                    p,
                    act: Act::Silu,
                    variant,
                }),
                batch,
                buffers: vec![
                    buf(b * h * w * ch),
                    buf(kernel * kernel * ch),
                    buf(ch),
                    buf(b * oh * ow * ch),
                ],
                compute_bound: false,
            });
        }
    }

    // The fused MBConv front (expand → depthwise → SE sums) of B0's blocks 1, 2, 5 and 9
    // (input, expanded channels, kernel, stride), against the expand GEMM, the depthwise and the
    // SE mean it replaces (above and below).
    for (name, h, w, cin, e, kernel, stride) in [
        ("mbconv 16->96 3x3 s2 135x240", 135, 240, 16, 96, 3, 2),
        ("mbconv 24->144 3x3 s1 68x120", 68, 120, 24, 144, 3, 1),
        ("mbconv 40->240 3x3 s2 34x60", 34, 60, 40, 240, 3, 2),
        ("mbconv 80->480 5x5 s1 17x30", 17, 30, 80, 480, 5, 1),
    ] {
        let pad = kernel / 2;
        let (oh, ow) = (
            (h + 2 * pad - kernel) / stride + 1,
            (w + 2 * pad - kernel) / stride + 1,
        );
        let shape = MbConvShape::new(
            MbConvParams {
                height: h as u32,
                width: w as u32,
                in_channels: cin as u32,
                channels: e as u32,
                out_height: oh as u32,
                out_width: ow as u32,
                pad_top: pad as u32,
                pad_left: pad as u32,
                ..Default::default()
            },
            kernel as u32,
            stride as u32,
        );
        for variant in MbConvVariant::all() {
            cases.push(Case {
                name: format!("{name} {}", variant.name()),
                op: Box::new(MbConvOp {
                    shape,
                    stage: MbConvStage::Front(variant),
                }),
                batch,
                buffers: vec![
                    buf(b * h * w * cin),
                    buf(cin * e),
                    buf(e),
                    buf(kernel * kernel * e),
                    buf(e),
                    buf(b * shape.sums_per_image()),
                    buf(b * oh * ow * e),
                ],
                compute_bound: true,
            });
        }
    }

    // Squeeze-excitation of the widest block at 9×15.
    let se = SeParams {
        pixels: 135,
        channels: 1152,
        squeeze: 48,
        ..Default::default()
    };
    for (stage, buffers) in [
        (SeStage::Mean, vec![buf(b * 135 * 1152), buf(b * 1152)]),
        (SeStage::MeanTiled, vec![buf(b * 135 * 1152), buf(b * 1152)]),
        (
            SeStage::Reduce,
            vec![buf(b * 1152), buf(48 * 1152), buf(48), buf(b * 48)],
        ),
        (
            SeStage::Expand,
            vec![buf(b * 48), buf(48 * 1152), buf(1152), buf(b * 1152)],
        ),
        (
            SeStage::Excite,
            vec![
                buf(b * 1152),
                buf(48 * 1152),
                buf(48),
                buf(48 * 1152),
                buf(1152),
                buf(b * 1152),
            ],
        ),
    ] {
        cases.push(Case {
            name: format!("squeeze_excite {stage:?} 9x15x1152"),
            op: Box::new(SeOp { p: se, stage }),
            batch,
            buffers,
            compute_bound: false,
        });
    }

    // The transformer at N = 135: attention (8 heads of 64), its layernorm, the token mean,
    // and the pose step.
    let attention = AttentionParams {
        tokens: 135,
        heads: 8,
        dim_head: 64,
        scale: 0.125,
        ..Default::default()
    };
    // The adapter's pick and the workgroup tiles, side by side.
    let mut variants = vec![AttentionVariant::choose(64, policy)];
    if variants[0] != AttentionVariant::Tiled {
        variants.push(AttentionVariant::Tiled);
    }
    for variant in variants {
        cases.push(Case {
            name: format!("attention n135 h8 d64 {variant:?}"),
            op: Box::new(AttentionOp {
                p: attention,
                variant,
            }),
            batch,
            buffers: vec![buf(b * 135 * 1536), buf(b * 135 * 512)],
            compute_bound: true,
        });
    }
    cases.push(Case {
        name: "layernorm 8x135x512".into(),
        op: Box::new(LayerNormOp {
            p: LayerNormParams {
                rows: 135,
                dim: 512,
                ..Default::default()
            },
        }),
        batch,
        buffers: vec![buf(b * 135 * 512), buf(512), buf(512), buf(b * 135 * 512)],
        compute_bound: false,
    });
    cases.push(Case {
        name: "pooling 8x135x512".into(),
        op: Box::new(PoolOp {
            p: PoolParams {
                tokens: 135,
                dim: 512,
                ..Default::default()
            },
        }),
        batch,
        buffers: vec![buf(b * 135 * 512), buf(b * 512)],
        compute_bound: false,
    });
    cases.push(Case {
        name: "pose 8".into(),
        op: Box::new(PoseOp {
            p: PoseParams {
                position_std: [1.0; 4],
                ..Default::default()
            },
        }),
        batch,
        buffers: vec![buf(b * 3), buf(b * 4), buf(b * 7)],
        compute_bound: false,
    });

    for case in cases {
        time(c, &ctx, &cache, case);
    }
}

criterion_group!(benches, kernels);
criterion_main!(benches);
