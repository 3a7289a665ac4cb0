//! The CPU reference's own loops against the textbook sums they stand for: `conv2d` (whose
//! loops skip the padding instead of testing each column) and `linear` (whose outputs
//! accumulate side by side) give the same f64 bits as one output at a time, each a sum over its
//! inputs in order, on odd shapes, every stride and padding the models use, and groups.

use crate::common;

use common::*;
use thermalloc::model::Linear;
use thermalloc_cpu::ops::{conv2d, linear, Pad2, Tensor4};

/// out[n, oc, oy, ox] = bias + Σ over (ic, ky, kx) in order of w · x, zero outside the input.
#[allow(clippy::too_many_arguments)]
fn textbook_conv(
    x: &Tensor4,
    weight: &[f32],
    out_ch: usize,
    kernel: usize,
    stride: usize,
    pad: Pad2,
    groups: usize,
    bias: Option<&[f32]>,
) -> Tensor4 {
    let (cin, cout) = (x.c / groups, out_ch / groups);
    let oh = (x.h + pad.top + pad.bottom - kernel) / stride + 1;
    let ow = (x.w + pad.left + pad.right - kernel) / stride + 1;
    let mut out = Tensor4::zeros(x.n, out_ch, oh, ow);
    for n in 0..x.n {
        for oc in 0..out_ch {
            for oy in 0..oh {
                for ox in 0..ow {
                    let mut sum = bias.map_or(0.0, |b| b[oc] as f64);
                    for icg in 0..cin {
                        for ky in 0..kernel {
                            for kx in 0..kernel {
                                let iy = (oy * stride + ky) as isize - pad.top as isize;
                                let ix = (ox * stride + kx) as isize - pad.left as isize;
                                if iy < 0 || ix < 0 || iy >= x.h as isize || ix >= x.w as isize {
                                    continue;
                                }
                                let ic = oc / cout * cin + icg;
                                let w = weight[((oc * cin + icg) * kernel + ky) * kernel + kx];
                                sum += w as f64 * x.at(n, ic, iy as usize, ix as usize);
                            }
                        }
                    }
                    out.data[((n * out_ch + oc) * oh + oy) * ow + ox] = sum;
                }
            }
        }
    }
    out
}

#[test]
fn conv2d_equals_its_textbook_sum_bit_for_bit() {
    let mut r = rng(71);
    // (batch, channels in, out, groups, h, w, kernel, stride, pad top, bottom, left, right)
    let cases = [
        (2, 5, 7, 1, 9, 13, 1, 1, 0, 0, 0, 0),
        (1, 3, 4, 1, 17, 11, 1, 2, 0, 0, 0, 0),
        (1, 3, 6, 1, 17, 23, 3, 2, 0, 1, 0, 1),
        (2, 6, 6, 6, 9, 7, 3, 1, 1, 1, 1, 1),
        (1, 8, 8, 8, 10, 13, 5, 2, 1, 2, 2, 1),
        (1, 3, 5, 1, 21, 19, 7, 2, 3, 3, 3, 3),
        (1, 4, 4, 2, 3, 2, 5, 1, 2, 2, 2, 2),
        (1, 2, 3, 1, 5, 4, 3, 3, 0, 2, 2, 0),
    ];
    for (n, cin, cout, groups, h, w, kernel, stride, top, bottom, left, right) in cases {
        let x = Tensor4 {
            n,
            c: cin,
            h,
            w,
            data: (random(&mut r, n * cin * h * w, 2.0).iter())
                .map(|&v| v as f64)
                .collect(),
        };
        let weight = random(&mut r, cout * cin / groups * kernel * kernel, 1.0);
        let bias = random(&mut r, cout, 1.0);
        let pad = Pad2 {
            top,
            bottom,
            left,
            right,
        };
        for bias in [None, Some(bias.as_slice())] {
            let got = conv2d(&x, &weight, cout, kernel, stride, pad, groups, bias);
            let want = textbook_conv(&x, &weight, cout, kernel, stride, pad, groups, bias);
            let what = format!("{n}x{cin}x{h}x{w} -> {cout} k{kernel} s{stride} pad {pad:?}");
            assert_eq!((got.c, got.h, got.w), (want.c, want.h, want.w), "{what}");
            assert_bits_equal(&what, &got.data, &want.data);
        }
    }
}

#[test]
fn linear_equals_one_dot_product_per_output_bit_for_bit() {
    let mut r = rng(72);
    for (rows, inputs, outputs, bias) in [(1, 1, 1, true), (7, 13, 5, true), (3, 64, 33, false)] {
        let lin = Linear {
            weight: random(&mut r, outputs * inputs, 1.0),
            bias: bias.then(|| random(&mut r, outputs, 1.0)),
            out_features: outputs,
            in_features: inputs,
        };
        let x: Vec<f64> = (random(&mut r, rows * inputs, 2.0).iter())
            .map(|&v| v as f64)
            .collect();
        let want: Vec<f64> = (0..rows * outputs)
            .map(|i| {
                let (row, o) = (i / outputs, i % outputs);
                let mut sum = 0.0;
                for k in 0..inputs {
                    sum += x[row * inputs + k] * lin.weight[o * inputs + k] as f64;
                }
                sum + lin.bias.as_ref().map_or(0.0, |b| b[o] as f64)
            })
            .collect();
        assert_bits_equal(
            &format!("{rows}x{inputs} -> {outputs}"),
            &linear(&x, &lin),
            &want,
        );
    }
}

#[track_caller]
fn assert_bits_equal(what: &str, got: &[f64], want: &[f64]) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert_eq!(
            g.to_bits(),
            w.to_bits(),
            "{what}: element {i}: {g} against {w}"
        );
    }
}
