//! Every GPU kernel against the CPU reference on fresh random inputs at several shapes (odd sizes
//! and sizes that are not multiples of the tile or workgroup included), output buffers poisoned.

use crate::common;

use common::*;
use thermalloc::model::arch::axis_pad;
use thermalloc::model::config::Padding;
use thermalloc::model::{BatchNorm, ConvBn, LayerNorm, Linear};
use thermalloc_cpu::ops::{self, Pad2, Tensor4};
use thermalloc_gpu::kernels::attention::{
    AttentionOp, AttentionParams, AttentionVariant, FAST_DIM_HEADS,
};
use thermalloc_gpu::kernels::depthwise::{DepthwiseOp, DepthwiseParams, DepthwiseVariant};
use thermalloc_gpu::kernels::gemm::{GemmOp, GemmParams, GemmVariant, Residual};
use thermalloc_gpu::kernels::layernorm::{LayerNormOp, LayerNormParams};
use thermalloc_gpu::kernels::mbconv::{
    MbConvOp, MbConvParams, MbConvShape, MbConvStage, MbConvVariant,
};
use thermalloc_gpu::kernels::pooling::{PoolOp, PoolParams};
use thermalloc_gpu::kernels::pose::{PoseOp, PoseParams};
use thermalloc_gpu::kernels::squeeze_excite::{SeOp, SeParams, SeStage};
use thermalloc_gpu::kernels::stem::{StemOp, StemParams};
use thermalloc_gpu::kernels::{Act, Batch, KernelOp, VariantPolicy};
use thermalloc_gpu::lowering::{fold_bn, transpose};
use thermalloc_gpu::pipeline::Pipelines;

const TOL: f64 = 1e-5;
const NO_PAD: Pad2 = Pad2 {
    top: 0,
    bottom: 0,
    left: 0,
    right: 0,
};

fn random_bn(r: &mut rand_pcg::Pcg64, n: usize) -> BatchNorm {
    BatchNorm {
        weight: positive(r, n, 0.5, 1.5),
        bias: random(r, n, 0.5),
        running_mean: random(r, n, 0.5),
        running_var: positive(r, n, 0.3, 2.0),
    }
}

fn tensor(r: &mut rand_pcg::Pcg64, n: usize, c: usize, h: usize, w: usize) -> Tensor4 {
    let mut t = Tensor4::zeros(n, c, h, w);
    t.data = random(r, n * c * h * w, 2.0)
        .into_iter()
        .map(f64::from)
        .collect();
    t
}

/// The input as the kernel sees it once stored (f32 or f16): the reference's copy too.
fn stored(s: &Store, t: &Tensor4) -> Tensor4 {
    let mut out = t.clone();
    out.data
        .iter_mut()
        .for_each(|v| *v = s.precision.round(*v as f32) as f64);
    out
}

fn pads(padding: Padding, h: usize, w: usize, k: usize, s: usize) -> (Pad2, usize, usize) {
    let (v, hz) = (axis_pad(padding, h, k, s), axis_pad(padding, w, k, s));
    (
        Pad2 {
            top: v.before,
            bottom: v.after,
            left: hz.before,
            right: hz.after,
        },
        v.out,
        hz.out,
    )
}

/// Runs every GEMM variant the shape allows (the subgroup one where the adapter has it, as
/// llvmpipe does) on poisoned outputs and checks each: `op` in every variant. `op.p.m` holds
/// all rows (one "image").
fn check_gemm_variants(
    s: &Store,
    cache: &Pipelines,
    op: &GemmOp,
    inputs: [&wgpu::Buffer; 6],
    want: &[f64],
    tolerance: f64,
    what: &str,
) {
    for variant in GemmVariant::all() {
        if !variant.fits(op.p.n, op.p.k) {
            continue;
        }
        if !variant.runs_with(s.ctx.runs_subgroup_kernels()) {
            not_run(&format!("GEMM {variant:?} {what}: needs subgroups"));
            continue;
        }
        let op = GemmOp {
            variant,
            ..op.clone()
        };
        let out = s.poisoned(want.len());
        let [a, w, b, g, r, ln] = inputs;
        s.run(cache, &op, Batch::of(1), &[a, w, b, g, r, ln, &out]);
        assert_close(
            &format!("{what} {variant:?} {}", s.name()),
            &s.read(&out, want.len()),
            want,
            tolerance,
        );
    }
}

/// A 1×1 conv with BN (and SiLU or nothing) in NCHW against the GEMM on NHWC rows.
#[test]
fn gemm_as_conv1x1_matches_conv2d_bn() {
    let ctx = gpu();
    let cache = Pipelines::of(&ctx);
    for s in stores(&ctx) {
        let mut r = rng(1);
        for &(n, h, w, cin, cout, act) in &[
            (1, 1, 1, 1, 1, Act::None),
            (1, 3, 5, 7, 5, Act::Silu),
            (2, 7, 9, 16, 24, Act::Silu),
            (3, 5, 6, 65, 33, Act::None),
            (1, 17, 15, 96, 40, Act::Silu),
            (2, 9, 13, 24, 48, Act::None),
            (1, 11, 7, 144, 24, Act::Silu),
            (1, 3, 3, 320, 1280, Act::Silu),
            // vec4_columns' workgroups of 64 vec4 columns, the last one partial.
            (1, 3, 5, 36, 1036, Act::Silu),
            // Many 64 × 64 blocks, k and n not multiples of the workgroup tile.
            (1, 33, 35, 36, 132, Act::Silu),
        ] {
            let x = stored(&s, &tensor(&mut r, n, cin, h, w));
            let cb = ConvBn {
                weight: random(&mut r, cout * cin, (3.0 / cin as f32).sqrt()),
                out_ch: cout,
                in_per_group: cin,
                kernel: 1,
                bn: random_bn(&mut r, cout),
            };
            let mut want = ops::conv2d(
                &x,
                &cb.weight,
                cout,
                1,
                1,
                Pad2 {
                    top: 0,
                    bottom: 0,
                    left: 0,
                    right: 0,
                },
                1,
                None,
            );
            ops::batch_norm(&mut want, &cb.bn, 1e-5);
            if act == Act::Silu {
                ops::apply(&mut want.data, ops::silu);
            }
            let (wf, bf) = fold_bn(&cb, 1e-5);
            let m = n * h * w;
            let a = s.input("a", &x.to_nhwc_f32());
            let wb = s.input("w", &transpose(&wf, cout, cin));
            let bias = s.input("b", &bf);
            let unused = s.input("unused", &[0.0; 4]);
            let p = GemmParams {
                m: m as u32,
                n: cout as u32,
                k: cin as u32,
                has_bias: 1,
                ..Default::default()
            };
            let want_nhwc: Vec<f64> = want.to_nhwc_f32().iter().map(|&v| v as f64).collect();
            // Folding BN into f32 weights costs an f32 rounding per weight on top of the sum.
            check_gemm_variants(
                &s,
                &cache,
                &GemmOp {
                    p,
                    act,
                    residual: Residual::None,
                    norm: false,
                    variant: GemmVariant::SCALAR,
                },
                [&a, &wb, &bias, &unused, &unused, &unused],
                &want_nhwc,
                s.tol(2.0 * TOL),
                &format!("conv1x1 {n}x{cin}x{h}x{w}->{cout}"),
            );
        }
    }
}

/// The GEMM's epilogues: GELU, the SE gate per image, a same-shape residual and a residual
/// broadcast over images; no bias. Every variant runs every epilogue in f32; in f16 each runs
/// the epilogues that read f16 operands (bias, gate, both residuals, the LayerNorm's
/// parameters) and one activation, since each (activation, norm) pair is a pipeline of its own
/// and the register-blocked variants take 4–10 s each to compile on llvmpipe, where the
/// activations' f32 arithmetic is the same code in either precision.
#[test]
fn gemm_epilogues_match_linear() {
    let ctx = gpu();
    let cache = Pipelines::of(&ctx);
    for s in stores(&ctx) {
        let mut r = rng(2);
        for &(images, rows, inp, outp) in &[
            (1, 1, 3, 2),
            (2, 6, 32, 96),
            (3, 7, 13, 9),
            (2, 135, 40, 17),
        ] {
            let m = images * rows;
            let x = s.round(random(&mut r, m * inp, 1.5));
            let lin = Linear {
                weight: random(&mut r, outp * inp, 1.0 / (inp as f32).sqrt()),
                bias: Some(random(&mut r, outp, 0.3)),
                out_features: outp,
                in_features: inp,
            };
            let gate = s.round(positive(&mut r, images * inp, 0.0, 1.0));
            let res_same = s.round(random(&mut r, m * outp, 1.0));
            let res_image = s.round(random(&mut r, rows * outp, 1.0));
            let xb = s.input("x", &x);
            let wb = s.input("w", &transpose(&lin.weight, outp, inp));
            let bb = s.input("b", lin.bias.as_ref().unwrap());
            let gb = s.input("gate", &gate);
            let unused = s.input("unused", &[0.0; 4]);
            // (act, bias, gate, residual: 0 none / 1 same / 2 per image)
            let ln = LayerNorm {
                weight: positive(&mut r, inp, 0.5, 1.5),
                bias: random(&mut r, inp, 0.5),
            };
            let lnb = s.input("ln", &[ln.weight.as_slice(), ln.bias.as_slice()].concat());
            let normed_x = ops::layer_norm(&x.iter().map(|&v| v as f64).collect::<Vec<_>>(), &ln);
            for &(act, bias, gated, residual, normed) in &[
                (Act::Gelu, true, false, 0, false),
                (Act::None, false, false, 0, false),
                (Act::None, true, true, 1, false),
                (Act::Silu, true, true, 0, false),
                (Act::None, true, false, 2, false),
                // LayerNorm fused into the loads, as the transformer's pre-norms are.
                (Act::Gelu, true, false, 0, true),
                (Act::None, false, false, 1, true),
            ] {
                let f16 = s.precision == thermalloc_gpu::Precision::F16;
                if f16
                    && matches!(
                        (act, normed),
                        (Act::Silu, _) | (Act::Gelu, false) | (Act::None, true)
                    )
                {
                    continue;
                }
                let xin: Vec<f64> = (0..m * inp)
                    .map(|i| {
                        if normed {
                            return normed_x[i];
                        }
                        let g = if gated {
                            gate[(i / inp / rows) * inp + i % inp] as f64
                        } else {
                            1.0
                        };
                        x[i] as f64 * g
                    })
                    .collect();
                let plain = Linear {
                    bias: if bias { lin.bias.clone() } else { None },
                    ..lin.clone()
                };
                let mut want = ops::linear(&xin, &plain);
                match act {
                    Act::Gelu => ops::apply(&mut want, ops::gelu),
                    Act::Silu => ops::apply(&mut want, ops::silu),
                    Act::Relu => ops::apply(&mut want, ops::relu),
                    Act::None => {}
                }
                for (i, v) in want.iter_mut().enumerate() {
                    *v += match residual {
                        1 => res_same[i] as f64,
                        2 => res_image[i % (rows * outp)] as f64,
                        _ => 0.0,
                    };
                }
                let rb = match residual {
                    1 => s.input("res", &res_same),
                    2 => s.input("res", &res_image),
                    _ => s.input("res", &[0.0; 4]),
                };
                let p = GemmParams {
                    m: m as u32,
                    n: outp as u32,
                    k: inp as u32,
                    has_bias: bias as u32,
                    gate_rows: if gated { rows as u32 } else { 0 },
                    ..Default::default()
                };
                let residual_kind = match residual {
                    1 => Residual::Same,
                    2 => Residual::PerImage { rows: rows as u32 },
                    _ => Residual::None,
                };
                let gate_buf = if gated { &gb } else { &unused };
                check_gemm_variants(
                    &s,
                    &cache,
                    &GemmOp {
                        p,
                        act,
                        residual: residual_kind,
                        norm: normed,
                        variant: GemmVariant::SCALAR,
                    },
                    [
                        &xb,
                        &wb,
                        &bb,
                        gate_buf,
                        &rb,
                        if normed { &lnb } else { &unused },
                    ],
                    &want,
                    s.tol(TOL),
                    &format!(
                    "gemm {m}x{inp}->{outp} {act:?} bias={bias} gate={gated} residual={residual} \
                     norm={normed}"
                ),
                );
            }
        }
    }
}

#[test]
fn depthwise_matches_grouped_conv2d_bn_and_activation() {
    let ctx = gpu();
    let cache = Pipelines::of(&ctx);
    for s in stores(&ctx) {
        let mut r = rng(3);
        for &(n, c, h, w, kernel, stride, padding) in &[
            (1, 3, 7, 5, 3, 1, Padding::Symmetric),
            (2, 8, 9, 11, 5, 2, Padding::Symmetric),
            (1, 24, 16, 24, 3, 2, Padding::TfSame),
            (2, 13, 10, 7, 5, 1, Padding::TfSame),
            (1, 40, 17, 15, 5, 2, Padding::TfSame),
            (1, 5, 1, 1, 3, 2, Padding::Symmetric),
            (2, 12, 9, 13, 3, 1, Padding::Symmetric),
            (1, 96, 17, 23, 5, 2, Padding::TfSame),
            (1, 16, 2, 2, 5, 1, Padding::Symmetric),
            (3, 32, 11, 10, 3, 2, Padding::Symmetric),
        ] {
            let x = stored(&s, &tensor(&mut r, n, c, h, w));
            let cb = ConvBn {
                weight: random(&mut r, c * kernel * kernel, 0.5),
                out_ch: c,
                in_per_group: 1,
                kernel,
                bn: random_bn(&mut r, c),
            };
            let (pad, oh, ow) = pads(padding, h, w, kernel, stride);
            let mut want = ops::conv2d(&x, &cb.weight, c, kernel, stride, pad, c, None);
            ops::batch_norm(&mut want, &cb.bn, 1e-3);
            // SiLU as in B0; every third shape without, so each activation's pipeline is checked.
            let act = if c % 3 == 0 { Act::None } else { Act::Silu };
            if act == Act::Silu {
                ops::apply(&mut want.data, ops::silu);
            }
            let (wf, bf) = fold_bn(&cb, 1e-3);
            let xb = s.input("x", &x.to_nhwc_f32());
            let wb = s.input("w", &DepthwiseOp::layout_weight(&wf, c, kernel));
            let bb = s.input("b", &bf);
            let p = DepthwiseParams {
                batch: n as u32,
                height: h as u32,
                width: w as u32,
                channels: c as u32,
                out_height: oh as u32,
                out_width: ow as u32,
                kernel: kernel as u32,
                stride: stride as u32,
                pad_top: pad.top as u32,
                pad_left: pad.left as u32,
                ..Default::default()
            };
            let want: Vec<f64> = want.to_nhwc_f32().iter().map(|&v| v as f64).collect();
            // A batch that makes enough strips (fewer take the scalar kernel: MIN_STRIPS).
            let policy = VariantPolicy {
                batch: 64,
                ..Default::default()
            };
            assert_eq!(
                DepthwiseVariant::choose(&p, policy) == DepthwiseVariant::Vec4,
                c % 4 == 0
            );
            for variant in DepthwiseVariant::all().filter(|v| v.fits(&p)) {
                let op = DepthwiseOp { p, act, variant };
                let out = s.poisoned(n * oh * ow * c);
                s.run(&cache, &op, Batch::of(n as u32), &[&xb, &wb, &bb, &out]);
                let got = s.read(&out, n * oh * ow * c);
                assert_close(
                    &format!(
                        "depthwise {} {n}x{c}x{h}x{w} k{ks} s{stride} {padding:?} {act:?} {}",
                        op.variant(),
                        s.name(),
                        ks = p.kernel
                    ),
                    &got,
                    &want,
                    s.tol(2.0 * TOL),
                );
            }
        }
    }
}

/// The fused MBConv front (expand 1×1 → depthwise → SE sums, then the pool) in each variant
/// against the unfused reference ops in f64: the depthwise output and the SE mean, on every
/// expanding block shape of B0 (input, expanded, kernel, stride) at odd sizes that leave
/// partial tiles, both paddings.
#[test]
fn fused_mbconv_front_matches_expand_depthwise_and_se_mean() {
    let ctx = gpu();
    let cache = Pipelines::of(&ctx);
    let blocks: Vec<_> = thermalloc::model::arch::blocks()
        .into_iter()
        .filter(|b| b.has_expand())
        .map(|b| (b.in_ch, b.expanded, b.kernel, b.stride))
        .fold(Vec::new(), |mut all, b| {
            if !all.contains(&b) {
                all.push(b);
            }
            all
        });
    assert_eq!(blocks.len(), 11, "{blocks:?}");
    for s in stores(&ctx) {
        let mut r = rng(61);
        for (i, &(cin, e, kernel, stride)) in blocks.iter().enumerate() {
            let (n, h, w) = [(2, 9, 13), (1, 17, 23), (3, 5, 7), (1, 1, 3)][i % 4];
            let padding = [Padding::Symmetric, Padding::TfSame][i % 2];
            let x = stored(&s, &tensor(&mut r, n, cin, h, w));
            let bound = 1.0 / (cin as f32).sqrt();
            let expand = ConvBn {
                weight: random(&mut r, e * cin, bound),
                out_ch: e,
                in_per_group: cin,
                kernel: 1,
                bn: random_bn(&mut r, e),
            };
            let depthwise = ConvBn {
                weight: random(&mut r, e * kernel * kernel, 0.5),
                out_ch: e,
                in_per_group: 1,
                kernel,
                bn: random_bn(&mut r, e),
            };
            let mut expanded = ops::conv2d(&x, &expand.weight, e, 1, 1, NO_PAD, 1, None);
            ops::batch_norm(&mut expanded, &expand.bn, 1e-3);
            ops::apply(&mut expanded.data, ops::silu);
            let (pad, oh, ow) = pads(padding, h, w, kernel, stride);
            let mut want = ops::conv2d(
                &expanded,
                &depthwise.weight,
                e,
                kernel,
                stride,
                pad,
                e,
                None,
            );
            ops::batch_norm(&mut want, &depthwise.bn, 1e-3);
            ops::apply(&mut want.data, ops::silu);
            let want_pooled = ops::mean_hw(&want);
            let want: Vec<f64> = want.to_nhwc_f32().iter().map(|&v| v as f64).collect();
            let (ew, eb) = fold_bn(&expand, 1e-3);
            let (dw, db) = fold_bn(&depthwise, 1e-3);
            let buffers = [
                s.input("x", &x.to_nhwc_f32()),
                s.input("expand w", &transpose(&ew, e, cin)),
                s.input("expand b", &eb),
                s.input("dw w", &DepthwiseOp::layout_weight(&dw, e, kernel)),
                s.input("dw b", &db),
            ];
            let shape = MbConvShape::new(
                MbConvParams {
                    batch: n as u32,
                    height: h as u32,
                    width: w as u32,
                    in_channels: cin as u32,
                    channels: e as u32,
                    out_height: oh as u32,
                    out_width: ow as u32,
                    pad_top: pad.top as u32,
                    pad_left: pad.left as u32,
                    ..Default::default()
                },
                kernel as u32,
                stride as u32,
            );
            assert!(shape.fits());
            let batch = Batch::of(n as u32);
            // f16: the rounding of two layers' folded weights, which the reference does not share.
            let tolerance = s.tol(4.0 * TOL)
                * if s.precision == thermalloc_gpu::Precision::F16 {
                    2.0
                } else {
                    1.0
                };
            for variant in MbConvVariant::all() {
                let sums = poisoned(&ctx, n * shape.sums_per_image());
                let out = s.poisoned(n * oh * ow * e);
                let pooled = s.poisoned(n * e);
                let front = MbConvOp {
                    shape,
                    stage: MbConvStage::Front(variant),
                };
                let [xb, ewb, ebb, dwb, dbb] = &buffers;
                s.run(
                    &cache,
                    &front,
                    batch,
                    &[xb, ewb, ebb, dwb, dbb, &sums, &out],
                );
                let pool = MbConvOp {
                    shape,
                    stage: MbConvStage::Pool,
                };
                s.run(&cache, &pool, batch, &[&sums, &pooled]);
                let what = format!(
                    "mbconv {} {n}x{cin}->{e}x{h}x{w} k{kernel} s{stride} {padding:?} {}",
                    variant.name(),
                    s.name()
                );
                assert_close(
                    &format!("{what}: depthwise output"),
                    &s.read(&out, n * oh * ow * e),
                    &want,
                    tolerance,
                );
                assert_close(
                    &format!("{what}: SE mean"),
                    &s.read(&pooled, n * e),
                    &want_pooled,
                    tolerance,
                );
            }
        }
    }
}

#[test]
fn stem_matches_conv2d_bn_silu() {
    let ctx = gpu();
    let cache = Pipelines::of(&ctx);
    for s in stores(&ctx) {
        let mut r = rng(4);
        for &(n, h, w, padding) in &[
            (1, 17, 23, Padding::Symmetric),
            (2, 32, 48, Padding::Symmetric),
            (1, 33, 20, Padding::TfSame),
            (3, 2, 3, Padding::TfSame),
        ] {
            let (cin, cout) = (3, 32);
            let x = stored(&s, &tensor(&mut r, n, cin, h, w));
            let cb = ConvBn {
                weight: random(&mut r, cout * cin * 9, 0.3),
                out_ch: cout,
                in_per_group: cin,
                kernel: 3,
                bn: random_bn(&mut r, cout),
            };
            let (pad, oh, ow) = pads(padding, h, w, 3, 2);
            let mut want = ops::conv2d(&x, &cb.weight, cout, 3, 2, pad, 1, None);
            ops::batch_norm(&mut want, &cb.bn, 1e-5);
            ops::apply(&mut want.data, ops::silu);
            let (wf, bf) = fold_bn(&cb, 1e-5);
            let xb = s.input("x", &x.to_nhwc_f32());
            // Uniform buffers: f32 in either precision.
            let wb = ctx.storage("w", &StemOp::layout_weight(&wf));
            let bb = ctx.storage("b", &bf);
            let out = s.poisoned(n * oh * ow * cout);
            let p = StemParams {
                batch: n as u32,
                height: h as u32,
                width: w as u32,
                out_height: oh as u32,
                out_width: ow as u32,
                stride: 2,
                pad_top: pad.top as u32,
                pad_left: pad.left as u32,
            };
            let op = StemOp { p, act: Act::Silu };
            s.run(&cache, &op, Batch::of(n as u32), &[&xb, &wb, &bb, &out]);
            let got = s.read(&out, n * oh * ow * cout);
            let want: Vec<f64> = want.to_nhwc_f32().iter().map(|&v| v as f64).collect();
            assert_close(
                &format!("stem {n}x{h}x{w} {padding:?} {}", s.name()),
                &got,
                &want,
                s.tol(2.0 * TOL),
            );
        }
    }
}

#[test]
fn squeeze_excite_gate_matches_reference() {
    let ctx = gpu();
    let cache = Pipelines::of(&ctx);
    for s in stores(&ctx) {
        let mut r = rng(5);
        for &(n, c, h, w, sq) in &[
            (1, 8, 1, 1, 1),
            (2, 24, 5, 7, 4),
            (3, 96, 11, 13, 6),
            (1, 67, 3, 2, 17),
            // More squeeze and channels than the workgroup has lanes.
            (2, 200, 2, 3, 130),
        ] {
            let x = stored(&s, &tensor(&mut r, n, c, h, w));
            let reduce = Linear {
                weight: random(&mut r, sq * c, 0.5),
                bias: Some(random(&mut r, sq, 0.5)),
                out_features: sq,
                in_features: c,
            };
            let expand = Linear {
                weight: random(&mut r, c * sq, 0.5),
                bias: Some(random(&mut r, c, 0.5)),
                out_features: c,
                in_features: sq,
            };
            let want_pooled = ops::mean_hw(&x);
            let want = thermalloc_cpu::se_gates(&x, &reduce, &expand);
            let p = SeParams {
                batch: n as u32,
                pixels: (h * w) as u32,
                channels: c as u32,
                squeeze: sq as u32,
            };
            let xb = s.input("x", &x.to_nhwc_f32());
            let pooled = s.poisoned(n * c);
            let hidden = s.poisoned(n * sq);
            let gate = s.poisoned(n * c);
            let w1 = s.input("w1", &reduce.weight);
            let b1 = s.input("b1", reduce.bias.as_ref().unwrap());
            let w2 = s.input("w2", &expand.weight);
            let b2 = s.input("b2", expand.bias.as_ref().unwrap());
            let batch = Batch::of(n as u32);
            let run = |stage, buffers: &[&wgpu::Buffer]| {
                s.run(&cache, &SeOp { p, stage }, batch, buffers)
            };
            run(SeStage::Mean, &[&xb, &pooled]);
            run(SeStage::Reduce, &[&pooled, &w1, &b1, &hidden]);
            run(SeStage::Expand, &[&hidden, &w2, &b2, &gate]);
            let shape = format!("{n}x{c}x{h}x{w} squeeze {sq} {}", s.name());
            assert_close(
                &format!("se mean {shape}"),
                &s.read(&pooled, n * c),
                &want_pooled,
                s.tol(TOL),
            );
            assert_close(
                &format!("se gate {shape}"),
                &s.read(&gate, n * c),
                &want,
                s.tol(TOL),
            );
            // The workgroup-reduction mean, on a fresh poisoned output.
            let tiled_mean = s.poisoned(n * c);
            run(SeStage::MeanTiled, &[&xb, &tiled_mean]);
            assert_close(
                &format!("se mean tiled {shape}"),
                &s.read(&tiled_mean, n * c),
                &want_pooled,
                s.tol(TOL),
            );
            // Reduce and expand fused, on a fresh poisoned gate.
            let fused = s.poisoned(n * c);
            run(SeStage::Excite, &[&pooled, &w1, &b1, &w2, &b2, &fused]);
            assert_close(
                &format!("se excite {shape}"),
                &s.read(&fused, n * c),
                &want,
                s.tol(TOL),
            );
        }
    }
}

/// The SE mean of an early block at 270×480 (135×240 pixels, all positive after SiLU): summed
/// one after another, f32 rounding grows with the 32400 additions (5.2e-6 relative here); in
/// blocks of 16 and 256 it was 3.3e-7.
#[test]
fn squeeze_excite_mean_of_many_pixels_keeps_f32_precision() {
    let ctx = gpu();
    let cache = Pipelines::of(&ctx);
    let s = Store {
        ctx: &ctx,
        precision: thermalloc_gpu::Precision::F32,
    };
    let (n, c, h, w) = (2, 19, 135, 240);
    let mut r = rng(51);
    let values: Vec<f32> = random(&mut r, n * c * h * w, 1.0)
        .iter()
        .map(|v| v.abs() + 0.5)
        .collect();
    let x = Tensor4::from_nhwc(n, h, w, c, &values);
    let want = ops::mean_hw(&x);
    let p = SeParams {
        batch: n as u32,
        pixels: (h * w) as u32,
        channels: c as u32,
        squeeze: 1,
    };
    let xb = s.input("x", &values);
    for stage in [SeStage::Mean, SeStage::MeanTiled] {
        let pooled = s.poisoned(n * c);
        s.run(
            &cache,
            &SeOp { p, stage },
            Batch::of(n as u32),
            &[&xb, &pooled],
        );
        let what = format!("se {stage:?} over {h}x{w} pixels");
        assert_close(&what, &s.read(&pooled, n * c), &want, 1e-6);
    }
}

#[test]
fn layernorm_matches_reference() {
    let ctx = gpu();
    let cache = Pipelines::of(&ctx);
    for s in stores(&ctx) {
        let mut r = rng(6);
        for &(rows, dim) in &[(1, 3), (7, 32), (130, 67), (65, 512)] {
            let x: Vec<f32> = s.round(
                random(&mut r, rows * dim, 3.0)
                    .iter()
                    .map(|v| v + 1.0)
                    .collect(),
            );
            let ln = LayerNorm {
                weight: positive(&mut r, dim, 0.5, 1.5),
                bias: random(&mut r, dim, 0.5),
            };
            let want = ops::layer_norm(&x.iter().map(|&v| v as f64).collect::<Vec<_>>(), &ln);
            let p = LayerNormParams {
                rows: rows as u32,
                dim: dim as u32,
                ..Default::default()
            };
            let xb = s.input("x", &x);
            let g = s.input("g", &ln.weight);
            let b = s.input("b", &ln.bias);
            let out = s.poisoned(rows * dim);
            s.run(
                &cache,
                &LayerNormOp { p },
                Batch::of(1),
                &[&xb, &g, &b, &out],
            );
            assert_close(
                &format!("layernorm {rows}x{dim} {}", s.name()),
                &s.read(&out, rows * dim),
                &want,
                s.tol(TOL),
            );
        }
    }
}

#[test]
fn attention_matches_reference() {
    let ctx = gpu();
    let cache = Pipelines::of(&ctx);
    for s in stores(&ctx) {
        let mut r = rng(7);
        for &(batch, tokens, heads, dim_head, scale) in &[
            (1, 1, 1, 1, 1.0),
            (2, 6, 2, 16, 1.0),
            (3, 37, 3, 70, 3.0),
            (1, 135, 8, 64, 2.0),
            (2, 5, 1, 130, 1.0),
            (2, 9, 3, 32, 2.0),
            (3, 7, 2, 16, 4.0),
            // Several query blocks and a partial key tile for the workgroup tiles.
            (2, 131, 2, 40, 2.0),
        ] {
            let inner = heads * dim_head;
            // Large scores (×scale) exercise the running-max softmax.
            let qkv: Vec<f32> = s.round(random(&mut r, batch * tokens * 3 * inner, scale));
            let want = ops::attention(
                &qkv.iter().map(|&v| v as f64).collect::<Vec<_>>(),
                batch,
                tokens,
                heads,
                dim_head,
            );
            let p = AttentionParams {
                batch: batch as u32,
                tokens: tokens as u32,
                heads: heads as u32,
                dim_head: dim_head as u32,
                scale: (dim_head as f32).powf(-0.5),
                ..Default::default()
            };
            let qb = s.input("qkv", &qkv);
            let variants = AttentionVariant::all()
                .filter(|v| v.fits(p.dim_head))
                .filter(|v| {
                    let runs = v.runs_with(ctx.runs_subgroup_kernels());
                    if !runs {
                        not_run(&format!("attention {v:?}: needs subgroups"));
                    }
                    runs
                });
            assert_eq!(
                AttentionVariant::Vec4.fits(p.dim_head),
                FAST_DIM_HEADS.contains(&p.dim_head)
            );
            for variant in variants {
                let out = s.poisoned(batch * tokens * inner);
                s.run(
                    &cache,
                    &AttentionOp { p, variant },
                    Batch::of(batch as u32),
                    &[&qb, &out],
                );
                assert_close(
                    &format!(
                        "attention {variant:?} b{batch} n{tokens} h{heads} d{dim_head} {}",
                        s.name()
                    ),
                    &s.read(&out, batch * tokens * inner),
                    &want,
                    s.tol(TOL),
                );
            }
        }
    }
}

#[test]
fn token_mean_matches_reference() {
    let ctx = gpu();
    let cache = Pipelines::of(&ctx);
    for s in stores(&ctx) {
        let mut r = rng(8);
        for &(batch, tokens, dim) in &[(1, 1, 1), (2, 6, 32), (3, 135, 17), (9, 7, 65)] {
            let x = s.round(random(&mut r, batch * tokens * dim, 2.0));
            let want = ops::mean_tokens(
                &x.iter().map(|&v| v as f64).collect::<Vec<_>>(),
                batch,
                tokens,
                dim,
            );
            let p = PoolParams {
                batch: batch as u32,
                tokens: tokens as u32,
                dim: dim as u32,
                ..Default::default()
            };
            let xb = s.input("x", &x);
            let out = s.poisoned(batch * dim);
            s.run(&cache, &PoolOp { p }, Batch::of(batch as u32), &[&xb, &out]);
            assert_close(
                &format!("token mean {batch}x{tokens}x{dim} {}", s.name()),
                &s.read(&out, batch * dim),
                &want,
                s.tol(TOL),
            );
        }
    }
}

#[test]
fn pose_matches_reference_for_both_rotation_kinds() {
    use thermalloc::model::config::{Config, Rotation};
    let ctx = gpu();
    let cache = Pipelines::of(&ctx);
    for s in stores(&ctx) {
        let mut r = rng(9);
        for rotation in [Rotation::Quaternion, Rotation::LogQuaternion] {
            let ro = rotation.outputs();
            let batch = 67;
            let position = s.round(random(&mut r, batch * 3, 2.0));
            let mut rot = s.round(random(&mut r, batch * ro, 2.0));
            // A zero output, and (for quaternions) one with w < 0 and one with w = 0 exactly.
            rot[..ro].fill(0.0);
            rot[ro] = -0.5;
            rot[2 * ro] = 0.0;
            let config = Config {
                rotation,
                position_mean: [1.0, -2.0, 3.0],
                position_std: [10.0, 20.0, 0.5],
                ..Config::default()
            };
            let p = PoseParams {
                batch: batch as u32,
                log_quaternion: (rotation == Rotation::LogQuaternion) as u32,
                position_mean: [1.0, -2.0, 3.0, 0.0],
                position_std: [10.0, 20.0, 0.5, 0.0],
                ..Default::default()
            };
            let pb = s.input("pos", &position);
            let rb = s.input("rot", &rot);
            // The poses are f32 in either precision.
            let out = poisoned(&ctx, batch * 7);
            s.run(
                &cache,
                &PoseOp { p },
                Batch::of(batch as u32),
                &[&pb, &rb, &out],
            );
            let got = ctx.read(&out, batch * 7).unwrap();
            let f64s = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<_>>();
            let mut want = Vec::new();
            for b in 0..batch {
                let pose = thermalloc::pose::finish_pose(
                    &f64s(&position[b * 3..][..3]),
                    &f64s(&rot[b * ro..][..ro]),
                    &config,
                );
                want.extend(pose.to_array().iter().map(|&v| v as f64));
            }
            assert_close(&format!("pose {rotation:?} {}", s.name()), &got, &want, TOL);
            assert_eq!(
                &got[3..7],
                &[1.0, 0.0, 0.0, 0.0],
                "a zero rotation output gives the identity"
            );
            assert!(
                got.chunks(7).all(|q| q[3] >= 0.0),
                "every quaternion on the w >= 0 hemisphere"
            );
            if rotation == Rotation::Quaternion {
                approx::assert_relative_eq!(
                    got[7 + 3],
                    0.5 / (0.25 + rot[ro + 1].powi(2) + rot[ro + 2].powi(2) + rot[ro + 3].powi(2))
                        .sqrt(),
                    max_relative = 1e-5
                );
            }
        }
    }
}
