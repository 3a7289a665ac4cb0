//! The CPU reference ops, written plainly with PyTorch semantics: NCHW, f64 throughout.

use thermalloc_core::model::{BatchNorm, LayerNorm, Linear};

/// An NCHW tensor of f64.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor4 {
    pub n: usize,
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub data: Vec<f64>,
}

impl Tensor4 {
    pub fn zeros(n: usize, c: usize, h: usize, w: usize) -> Self {
        Tensor4 {
            n,
            c,
            h,
            w,
            data: vec![0.0; n * c * h * w],
        }
    }

    pub fn at(&self, n: usize, c: usize, y: usize, x: usize) -> f64 {
        self.data[((n * self.c + c) * self.h + y) * self.w + x]
    }

    /// The same values in NHWC order (the GPU's layout), as f32.
    pub fn to_nhwc_f32(&self) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.data.len());
        for n in 0..self.n {
            for y in 0..self.h {
                for x in 0..self.w {
                    for c in 0..self.c {
                        out.push(self.at(n, c, y, x) as f32);
                    }
                }
            }
        }
        out
    }

    /// An NCHW tensor from NHWC f32 values.
    pub fn from_nhwc(n: usize, h: usize, w: usize, c: usize, nhwc: &[f32]) -> Self {
        let mut t = Tensor4::zeros(n, c, h, w);
        for (i, &v) in nhwc.iter().enumerate() {
            let ch = i % c;
            let x = (i / c) % w;
            let y = (i / (c * w)) % h;
            let b = i / (c * w * h);
            t.data[((b * c + ch) * h + y) * w + x] = v as f64;
        }
        t
    }
}

/// Zero padding of a conv: rows before/after, columns before/after.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Pad2 {
    pub top: usize,
    pub bottom: usize,
    pub left: usize,
    pub right: usize,
}

/// `torch.nn.functional.conv2d` with zero padding: weight [out, in/groups, k, k].
#[allow(clippy::too_many_arguments)] // F.conv2d's own argument list
pub fn conv2d(
    x: &Tensor4,
    weight: &[f32],
    out_ch: usize,
    kernel: usize,
    stride: usize,
    pad: Pad2,
    groups: usize,
    bias: Option<&[f32]>,
) -> Tensor4 {
    let in_per_group = x.c / groups;
    let out_per_group = out_ch / groups;
    let oh = (x.h + pad.top + pad.bottom - kernel) / stride + 1;
    let ow = (x.w + pad.left + pad.right - kernel) / stride + 1;
    if groups == 1 && kernel > 1 {
        return dense_conv2d(x, weight, out_ch, kernel, stride, pad, bias, (oh, ow));
    }
    let mut out = Tensor4::zeros(x.n, out_ch, oh, ow);
    for n in 0..x.n {
        for oc in 0..out_ch {
            let g = oc / out_per_group;
            let plane = &mut out.data[((n * out_ch + oc) * oh) * ow..][..oh * ow];
            plane.fill(bias.map_or(0.0, |b| b[oc] as f64));
            for icg in 0..in_per_group {
                let ic = g * in_per_group + icg;
                let src = &x.data[((n * x.c + ic) * x.h) * x.w..][..x.h * x.w];
                if kernel == 1 && stride == 1 && (oh, ow) == (x.h, x.w) {
                    // Pointwise and unpadded: the plane is one row.
                    let wv = weight[oc * in_per_group + icg] as f64;
                    for (o, &v) in plane.iter_mut().zip(src) {
                        *o += wv * v;
                    }
                    continue;
                }
                for ky in 0..kernel {
                    for kx in 0..kernel {
                        let wv =
                            weight[((oc * in_per_group + icg) * kernel + ky) * kernel + kx] as f64;
                        for oy in 0..oh {
                            let iy = (oy * stride + ky) as isize - pad.top as isize;
                            if iy < 0 || iy >= x.h as isize {
                                continue;
                            }
                            let row = &src[iy as usize * x.w..][..x.w];
                            let orow = &mut plane[oy * ow..][..ow];
                            // The outputs whose input column ox·stride + kx − left is inside
                            // the row, each summed in the same order as without the bounds.
                            let (ox0, ox1) = columns_inside(x.w, ow, stride, kx, pad.left);
                            let first = (ox0 * stride + kx).saturating_sub(pad.left);
                            let inputs = row[first.min(x.w)..].iter().step_by(stride);
                            for (o, &v) in orow[ox0..ox1].iter_mut().zip(inputs) {
                                *o += wv * v;
                            }
                        }
                    }
                }
            }
        }
    }
    out
}

/// An ungrouped k×k conv, one output pixel at a time with its channels side by side (the
/// ResNets' late maps are a few pixels wide, their channels hundreds): each output still sums
/// over (input channel, ky, kx) in order, as [`conv2d`]'s planes do.
#[allow(clippy::too_many_arguments)]
fn dense_conv2d(
    x: &Tensor4,
    weight: &[f32],
    out_ch: usize,
    kernel: usize,
    stride: usize,
    pad: Pad2,
    bias: Option<&[f32]>,
    (oh, ow): (usize, usize),
) -> Tensor4 {
    let taps = x.c * kernel * kernel;
    // [ic, ky, kx, oc]: the weights of one tap for every output channel, contiguous.
    let mut by_tap = vec![0.0; taps * out_ch];
    for (oc, w) in weight.chunks_exact(taps).enumerate() {
        for (tap, &v) in w.iter().enumerate() {
            by_tap[tap * out_ch + oc] = v as f64;
        }
    }
    let mut out = Tensor4::zeros(x.n, out_ch, oh, ow);
    let mut sums = vec![0.0; out_ch];
    for n in 0..x.n {
        for oy in 0..oh {
            for ox in 0..ow {
                match bias {
                    Some(b) => (sums.iter_mut().zip(b)).for_each(|(s, &b)| *s = b as f64),
                    None => sums.fill(0.0),
                }
                for ic in 0..x.c {
                    for ky in 0..kernel {
                        let iy = (oy * stride + ky) as isize - pad.top as isize;
                        if iy < 0 || iy >= x.h as isize {
                            continue;
                        }
                        for kx in 0..kernel {
                            let ix = (ox * stride + kx) as isize - pad.left as isize;
                            if ix < 0 || ix >= x.w as isize {
                                continue;
                            }
                            let v = x.at(n, ic, iy as usize, ix as usize);
                            let w =
                                &by_tap[((ic * kernel + ky) * kernel + kx) * out_ch..][..out_ch];
                            for (s, &w) in sums.iter_mut().zip(w) {
                                *s += w * v;
                            }
                        }
                    }
                }
                for (oc, &s) in sums.iter().enumerate() {
                    out.data[((n * out_ch + oc) * oh + oy) * ow + ox] = s;
                }
            }
        }
    }
    out
}

/// The outputs [ox0, ox1) of a row of `outputs` whose input column ox·stride + kx − left lies
/// in [0, width).
fn columns_inside(
    width: usize,
    outputs: usize,
    stride: usize,
    kx: usize,
    left: usize,
) -> (usize, usize) {
    let ox0 = left.saturating_sub(kx).div_ceil(stride);
    let ox1 = match (width + left).checked_sub(kx + 1) {
        Some(last) => (last / stride + 1).min(outputs),
        None => 0,
    };
    (ox0.min(ox1), ox1)
}

/// Eval-mode `BatchNorm2d`, applied in place.
pub fn batch_norm(x: &mut Tensor4, bn: &BatchNorm, eps: f32) {
    let plane = x.h * x.w;
    for n in 0..x.n {
        for c in 0..x.c {
            let scale = bn.weight[c] as f64 / (bn.running_var[c] as f64 + eps as f64).sqrt();
            let mean = bn.running_mean[c] as f64;
            let bias = bn.bias[c] as f64;
            for v in &mut x.data[(n * x.c + c) * plane..][..plane] {
                *v = (*v - mean) * scale + bias;
            }
        }
    }
}

pub fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

pub fn silu(x: f64) -> f64 {
    x * sigmoid(x)
}

/// Exact GELU, 0.5·x·(1 + erf(x/√2)).
pub fn gelu(x: f64) -> f64 {
    0.5 * x * (1.0 + libm::erf(x / std::f64::consts::SQRT_2))
}

pub fn apply(values: &mut [f64], f: fn(f64) -> f64) {
    for v in values {
        *v = f(*v);
    }
}

/// Mean over H×W: [n, c].
pub fn mean_hw(x: &Tensor4) -> Vec<f64> {
    let plane = x.h * x.w;
    x.data
        .chunks(plane)
        .map(|p| p.iter().sum::<f64>() / plane as f64)
        .collect()
}

/// `nn.Linear` over `rows` rows of `lin.in_features` values.
pub fn linear(x: &[f64], lin: &Linear) -> Vec<f64> {
    let (inp, outp) = (lin.in_features, lin.out_features);
    let rows = x.len() / inp;
    // The weight transposed, so that a row's outputs accumulate side by side (vectorised),
    // each over the inputs in order, as a dot product taken one output at a time would.
    let mut transposed = vec![0.0; inp * outp];
    for (o, wr) in lin.weight.chunks_exact(inp).enumerate() {
        for (i, &w) in wr.iter().enumerate() {
            transposed[i * outp + o] = w as f64;
        }
    }
    let mut out = vec![0.0; rows * outp];
    for (xr, or) in x.chunks_exact(inp).zip(out.chunks_exact_mut(outp)) {
        for (&a, wi) in xr.iter().zip(transposed.chunks_exact(outp)) {
            for (o, &w) in or.iter_mut().zip(wi) {
                *o += a * w;
            }
        }
        if let Some(bias) = &lin.bias {
            for (o, &b) in or.iter_mut().zip(bias) {
                *o += b as f64;
            }
        }
    }
    out
}

/// `nn.LayerNorm(dim)` with eps 1e-5 over rows of `dim` values.
pub fn layer_norm(x: &[f64], ln: &LayerNorm) -> Vec<f64> {
    let dim = ln.weight.len();
    let mut out = Vec::with_capacity(x.len());
    for row in x.chunks(dim) {
        let mean = row.iter().sum::<f64>() / dim as f64;
        let var = row.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / dim as f64;
        let inv = 1.0 / (var + 1e-5).sqrt();
        for (i, v) in row.iter().enumerate() {
            out.push((v - mean) * inv * ln.weight[i] as f64 + ln.bias[i] as f64);
        }
    }
    out
}

/// vit-pytorch attention core: `qkv` [batch·tokens, 3·heads·dim_head] split q, k, v, each
/// head-major; softmax(q·kᵀ/√dim_head)·v with heads concatenated: [batch·tokens, heads·dim_head].
pub fn attention(
    qkv: &[f64],
    batch: usize,
    tokens: usize,
    heads: usize,
    dim_head: usize,
) -> Vec<f64> {
    let inner = heads * dim_head;
    let row = |b: usize, t: usize| &qkv[(b * tokens + t) * 3 * inner..][..3 * inner];
    let scale = (dim_head as f64).powf(-0.5);
    let mut out = vec![0.0; batch * tokens * inner];
    for b in 0..batch {
        for h in 0..heads {
            let cols = h * dim_head..(h + 1) * dim_head;
            for i in 0..tokens {
                let q = &row(b, i)[cols.clone()];
                let scores: Vec<f64> = (0..tokens)
                    .map(|j| {
                        let k = &row(b, j)[inner..][cols.clone()];
                        q.iter().zip(k).map(|(a, c)| a * c).sum::<f64>() * scale
                    })
                    .collect();
                let max = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let exps: Vec<f64> = scores.iter().map(|s| (s - max).exp()).collect();
                let total: f64 = exps.iter().sum();
                let o = &mut out[(b * tokens + i) * inner..][cols.clone()];
                for (j, e) in exps.iter().enumerate() {
                    let v = &row(b, j)[2 * inner..][cols.clone()];
                    for (od, vd) in o.iter_mut().zip(v) {
                        *od += e / total * vd;
                    }
                }
            }
        }
    }
    out
}

/// Mean over the tokens of each image: [batch, dim].
pub fn mean_tokens(x: &[f64], batch: usize, tokens: usize, dim: usize) -> Vec<f64> {
    let mut out = vec![0.0; batch * dim];
    for b in 0..batch {
        for t in 0..tokens {
            for d in 0..dim {
                out[b * dim + d] += x[(b * tokens + t) * dim + d] / tokens as f64;
            }
        }
    }
    out
}

pub fn relu(x: f64) -> f64 {
    x.max(0.0)
}

/// `nn.MaxPool2d(kernel, stride, padding)`: padding never wins the max.
pub fn max_pool(x: &Tensor4, kernel: usize, stride: usize, pad: usize) -> Tensor4 {
    let out_side = |n: usize| (n + 2 * pad - kernel) / stride + 1;
    let (oh, ow) = (out_side(x.h), out_side(x.w));
    let mut out = Tensor4::zeros(x.n, x.c, oh, ow);
    for n in 0..x.n {
        for c in 0..x.c {
            for oy in 0..oh {
                for ox in 0..ow {
                    let mut best = f64::NEG_INFINITY;
                    for ky in 0..kernel {
                        for kx in 0..kernel {
                            let iy = (oy * stride + ky) as isize - pad as isize;
                            let ix = (ox * stride + kx) as isize - pad as isize;
                            if (0..x.h as isize).contains(&iy) && (0..x.w as isize).contains(&ix) {
                                best = best.max(x.at(n, c, iy as usize, ix as usize));
                            }
                        }
                    }
                    out.data[((n * x.c + c) * oh + oy) * ow + ox] = best;
                }
            }
        }
    }
    out
}

/// vit-pytorch's `Rearrange('b c (h p1) (w p2) -> b (h w) (p1 p2 c)')`: [n·N, p1·p2·C].
pub fn patches(f: &Tensor4, p1: usize, p2: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(f.data.len());
    for n in 0..f.n {
        for gy in 0..f.h / p1 {
            for gx in 0..f.w / p2 {
                for i in 0..p1 {
                    for j in 0..p2 {
                        out.extend((0..f.c).map(|c| f.at(n, c, gy * p1 + i, gx * p2 + j)));
                    }
                }
            }
        }
    }
    out
}

/// AtLoc's attention core on rows of g, θ, φ (each [rows, d]): f = φ·θᵀ, softmax over its last
/// axis, times g: [rows, d].
pub fn outer_attention(g: &[f64], theta: &[f64], phi: &[f64], d: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(g.len());
    for ((g, t), p) in g.chunks(d).zip(theta.chunks(d)).zip(phi.chunks(d)) {
        for &pi in p {
            let scores: Vec<f64> = t.iter().map(|tj| pi * tj).collect();
            let max = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let exps: Vec<f64> = scores.iter().map(|s| (s - max).exp()).collect();
            let total: f64 = exps.iter().sum();
            out.push(exps.iter().zip(g).map(|(e, gj)| e * gj).sum::<f64>() / total);
        }
    }
    out
}
