//! The kernel families §6's systems add, each against the CPU reference on random inputs at odd
//! shapes (sizes that are not multiples of the tiles or workgroups included), outputs poisoned,
//! in f32 and f16: the dense conv (ResNet: implicit, and im2col with every GEMM variant and the
//! shortcut before the ReLU), max-pool, Patch-First's gather, AtLoc's attention and the
//! LayerNorm that adds a per-image table.

use crate::common;

use common::*;
use thermalloc::model::{BatchNorm, ConvBn, LayerNorm};
use thermalloc_cpu::ops::{self, Pad2, Tensor4};
use thermalloc_gpu::kernels::atloc::{AtLocOp, AtLocParams};
use thermalloc_gpu::kernels::conv::{ConvOp, ConvParams, ConvVariant, Im2colOp};
use thermalloc_gpu::kernels::gemm::{GemmOp, GemmParams, GemmVariant, Residual};
use thermalloc_gpu::kernels::layernorm::{LayerNormOp, LayerNormParams};
use thermalloc_gpu::kernels::maxpool::{MaxPoolOp, MaxPoolParams};
use thermalloc_gpu::kernels::patches::{PatchOp, PatchParams};
use thermalloc_gpu::kernels::{Act, Batch, KernelOp};
use thermalloc_gpu::lowering::fold_bn;
use thermalloc_gpu::pipeline::Pipelines;

const TOL: f64 = 1e-5;

/// Random NCHW data as the store holds it (rounded to f16 there), for both sides.
fn tensor(s: &Store, r: &mut rand_pcg::Pcg64, n: usize, c: usize, h: usize, w: usize) -> Tensor4 {
    let mut t = Tensor4::zeros(n, c, h, w);
    t.data = s
        .round(random(r, n * c * h * w, 2.0))
        .into_iter()
        .map(f64::from)
        .collect();
    t
}

fn nhwc(t: &Tensor4) -> Vec<f64> {
    t.to_nhwc_f32().iter().map(|&v| v as f64).collect()
}

#[test]
fn conv_matches_conv2d_bn_residual_and_activation() {
    let ctx = gpu();
    let cache = Pipelines::of(&ctx);
    for s in stores(&ctx) {
        let mut r = rng(11);
        // (batch, in, out, h, w, kernel, stride): the ResNet stem, 3×3 and 1×1 downsamples, and
        // odd sizes whose strips of 4 pixels and channel groups of 8 do not divide them.
        for &(n, cin, cout, h, w, k, stride) in &[
            (1, 3, 16, 13, 17, 7, 2),
            (2, 5, 8, 9, 11, 3, 1),
            (1, 16, 24, 10, 7, 3, 2),
            (3, 8, 16, 5, 6, 1, 2),
            (1, 7, 5, 6, 9, 3, 1),
            (2, 12, 32, 1, 1, 3, 1),
            (1, 24, 8, 15, 3, 3, 2),
        ] {
            let x = tensor(&s, &mut r, n, cin, h, w);
            let cb = ConvBn {
                weight: random(&mut r, cout * cin * k * k, 0.5),
                out_ch: cout,
                in_per_group: cin,
                kernel: k,
                bn: BatchNorm {
                    weight: positive(&mut r, cout, 0.5, 1.5),
                    bias: random(&mut r, cout, 0.5),
                    running_mean: random(&mut r, cout, 0.5),
                    running_var: positive(&mut r, cout, 0.3, 2.0),
                },
            };
            let pad = (k - 1) / 2;
            let pad2 = Pad2 {
                top: pad,
                bottom: pad,
                left: pad,
                right: pad,
            };
            let mut want = ops::conv2d(&x, &cb.weight, cout, k, stride, pad2, 1, None);
            ops::batch_norm(&mut want, &cb.bn, 1e-5);
            let (oh, ow) = (want.h, want.w);
            let residual = tensor(&s, &mut r, n, cout, oh, ow);
            // With the shortcut and ReLU as a BasicBlock ends; without, as a downsample.
            let with_residual = cout % 3 != 1;
            if with_residual {
                want.data
                    .iter_mut()
                    .zip(&residual.data)
                    .for_each(|(v, s)| *v = ops::relu(*v + s));
            }
            let act = if with_residual { Act::Relu } else { Act::None };
            let (wf, bf) = fold_bn(&cb, 1e-5);
            let xb = s.input("x", &x.to_nhwc_f32());
            let wb = s.input("w", &ConvOp::layout_weight(&wf, cout, cin, k));
            let bb = s.input("b", &bf);
            let rb = s.input("res", &residual.to_nhwc_f32());
            let p = ConvParams {
                batch: n as u32,
                height: h as u32,
                width: w as u32,
                in_ch: cin as u32,
                out_height: oh as u32,
                out_width: ow as u32,
                out_ch: cout as u32,
                kernel: k as u32,
                stride: stride as u32,
                pad_top: pad as u32,
                pad_left: pad as u32,
                has_residual: with_residual as u32,
            };
            let want = nhwc(&want);
            assert_eq!(ConvVariant::choose(&p) == ConvVariant::Vec4, cout % 8 == 0);
            let what = format!(
                "{n}x{cin}x{h}x{w}→{cout} k{k} s{stride} {act:?} {}",
                s.name()
            );
            for variant in ConvVariant::ALL.into_iter().filter(|v| v.fits(&p)) {
                let op = ConvOp { p, act, variant };
                let out = s.poisoned(want.len());
                s.run(
                    &cache,
                    &op,
                    Batch::of(n as u32),
                    &[&xb, &wb, &bb, &rb, &out],
                );
                assert_close(
                    &format!("conv {} {what}", op.variant()),
                    &s.read(&out, want.len()),
                    &want,
                    s.tol(2.0 * TOL),
                );
            }
            // The same conv as im2col (columns poisoned too) and each GEMM variant, the
            // shortcut added before the activation.
            let cols = Im2colOp::columns(&p) as usize;
            let a = s.poisoned(n * oh * ow * cols);
            // Both forms write the same columns: the GPU one is checked against the other.
            let gpu_form = Im2colOp { p, coalesced: true };
            s.run(&cache, &gpu_form, Batch::of(n as u32), &[&xb, &a]);
            let coalesced = s.read(&a, n * oh * ow * cols);
            let im2col = Im2colOp {
                p,
                coalesced: false,
            };
            let a = s.poisoned(n * oh * ow * cols);
            s.run(&cache, &im2col, Batch::of(n as u32), &[&xb, &a]);
            let cpu_form = s.read(&a, n * oh * ow * cols);
            let same = coalesced.iter().zip(&cpu_form).all(|(x, y)| x == y);
            assert!(
                same,
                "{} and {} differ: {what}",
                gpu_form.variant(),
                im2col.variant()
            );
            let mut w_kn = ConvOp::layout_weight(&wf, cout, cin, k);
            w_kn.resize(cols * cout, 0.0);
            let wkb = s.input("w_kn", &w_kn);
            let unused = s.input("unused", &[0.0; 4]);
            let gemm = GemmParams {
                m: (n * oh * ow) as u32,
                n: cout as u32,
                k: cols as u32,
                has_bias: 1,
                ..Default::default()
            };
            let residual = match with_residual {
                true => Residual::Shortcut,
                false => Residual::None,
            };
            for variant in GemmVariant::all() {
                if !variant.fits(gemm.n, gemm.k) {
                    continue;
                }
                if !variant.runs_with(ctx.runs_subgroup_kernels()) {
                    not_run(&format!(
                        "GEMM {variant:?} as a ResNet conv: needs subgroups"
                    ));
                    continue;
                }
                let op = GemmOp {
                    p: gemm,
                    act,
                    residual,
                    norm: false,
                    variant,
                };
                let out = s.poisoned(want.len());
                s.run(
                    &cache,
                    &op,
                    Batch::of(1),
                    &[&a, &wkb, &bb, &unused, &rb, &unused, &out],
                );
                assert_close(
                    &format!("{} + gemm {} {what}", im2col.variant(), op.variant()),
                    &s.read(&out, want.len()),
                    &want,
                    s.tol(2.0 * TOL),
                );
            }
        }
    }
}

#[test]
fn max_pool_matches_reference_and_ignores_padding() {
    let ctx = gpu();
    let cache = Pipelines::of(&ctx);
    for s in stores(&ctx) {
        let mut r = rng(12);
        for &(n, c, h, w) in &[(1, 3, 7, 9), (2, 64, 13, 6), (1, 5, 1, 1), (3, 8, 2, 5)] {
            // All negative, so a padding zero would win a max if the kernel let it.
            let mut x = tensor(&s, &mut r, n, c, h, w);
            x.data
                .iter_mut()
                .for_each(|v| *v = s.precision.round(-v.abs() as f32 - 0.5) as f64);
            let want = ops::max_pool(&x, 3, 2, 1);
            let p = MaxPoolParams {
                batch: n as u32,
                height: h as u32,
                width: w as u32,
                channels: c as u32,
                out_height: want.h as u32,
                out_width: want.w as u32,
                kernel: 3,
                stride: 2,
                pad: 1,
                ..Default::default()
            };
            let want = nhwc(&want);
            assert!(want.iter().all(|&v| v < 0.0));
            let xb = s.input("x", &x.to_nhwc_f32());
            let out = s.poisoned(want.len());
            s.run(&cache, &MaxPoolOp { p }, Batch::of(n as u32), &[&xb, &out]);
            let got = s.read(&out, want.len());
            // A max is one of its inputs: exact in either precision.
            assert_close(
                &format!("max_pool {n}x{c}x{h}x{w} {}", s.name()),
                &got,
                &want,
                0.0,
            );
        }
    }
}

#[test]
fn patches_match_vit_rearrange() {
    let ctx = gpu();
    let cache = Pipelines::of(&ctx);
    for s in stores(&ctx) {
        let mut r = rng(13);
        for &(n, c, h, w, p1, p2) in &[
            (1, 3, 4, 6, 2, 3),
            (2, 5, 9, 15, 3, 3),
            (1, 7, 3, 2, 1, 2),
            (2, 4, 2, 2, 2, 2),
        ] {
            let x = tensor(&s, &mut r, n, c, h, w);
            let want = ops::patches(&x, p1, p2);
            let p = PatchParams {
                batch: n as u32,
                height: h as u32,
                width: w as u32,
                channels: c as u32,
                patch_h: p1 as u32,
                patch_w: p2 as u32,
                ..Default::default()
            };
            let xb = s.input("x", &x.to_nhwc_f32());
            let out = s.poisoned(want.len());
            s.run(&cache, &PatchOp { p }, Batch::of(n as u32), &[&xb, &out]);
            let what = format!("patches {n}x{c}x{h}x{w} [{p1}, {p2}] {}", s.name());
            assert_close(&what, &s.read(&out, want.len()), &want, 0.0);
        }
    }
}

#[test]
fn atloc_attention_matches_reference() {
    let ctx = gpu();
    let cache = Pipelines::of(&ctx);
    for s in stores(&ctx) {
        let mut r = rng(14);
        for &(n, d) in &[(1, 1), (3, 8), (2, 67), (5, 256)] {
            let gtp: Vec<f64> = s
                .round(random(&mut r, n * 3 * d, 3.0))
                .into_iter()
                .map(f64::from)
                .collect();
            let part = |k: usize| -> Vec<f64> {
                gtp.chunks(3 * d)
                    .flat_map(|row| row[k * d..][..d].to_vec())
                    .collect()
            };
            let want = ops::outer_attention(&part(0), &part(1), &part(2), d);
            let p = AtLocParams {
                batch: n as u32,
                d: d as u32,
                ..Default::default()
            };
            let f32s: Vec<f32> = gtp.iter().map(|&v| v as f32).collect();
            let xb = s.input("gtp", &f32s);
            let out = s.poisoned(n * d);
            s.run(&cache, &AtLocOp { p }, Batch::of(n as u32), &[&xb, &out]);
            assert_close(
                &format!("atloc attention {n}x{d} {}", s.name()),
                &s.read(&out, n * d),
                &want,
                s.tol(4.0 * TOL),
            );
        }
    }
}

#[test]
fn layernorm_add_adds_the_per_image_table() {
    let ctx = gpu();
    let cache = Pipelines::of(&ctx);
    for s in stores(&ctx) {
        let mut r = rng(15);
        for &(images, rows, dim) in &[(1, 1, 3), (3, 4, 32), (2, 15, 67)] {
            let x = s.round(random(&mut r, images * rows * dim, 3.0));
            let table = s.round(random(&mut r, rows * dim, 1.0));
            let ln = LayerNorm {
                weight: positive(&mut r, dim, 0.5, 1.5),
                bias: random(&mut r, dim, 0.5),
            };
            let x64: Vec<f64> = x.iter().map(|&v| v as f64).collect();
            let mut want = ops::layer_norm(&x64, &ln);
            for (i, v) in want.iter_mut().enumerate() {
                *v += table[i % (rows * dim)] as f64;
            }
            let p = LayerNormParams {
                rows: rows as u32,
                dim: dim as u32,
                residual_rows: rows as u32,
                ..Default::default()
            };
            let bufs = [
                s.input("x", &x),
                s.input("g", &ln.weight),
                s.input("b", &ln.bias),
                s.poisoned(x.len()),
                s.input("table", &table),
            ];
            let refs: Vec<&wgpu::Buffer> = bufs.iter().collect();
            s.run(&cache, &LayerNormOp { p }, Batch::of(images as u32), &refs);
            assert_close(
                &format!("layernorm_add {images}x{rows}x{dim} {}", s.name()),
                &s.read(&bufs[3], x.len()),
                &want,
                s.tol(TOL),
            );
        }
    }
}
