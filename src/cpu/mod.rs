//! The CPU reference: every op in f64 with PyTorch semantics, BN unfolded, NCHW. It is the
//! backend that the GPU is tested against, and a backend of its own (`--backend cpu`).

pub mod ops;
pub mod preprocess;

use crate::data::frame::Frame;
use crate::model::arch::axis_pad;
use crate::model::config::Config;
use crate::model::{ConvBn, Linear, MbConv, Model};
use crate::pose::{finish_pose, Pose};
use ops::{Pad2, Tensor4};

/// Padding of a k×k, stride-s conv on this input under the config's padding mode.
pub fn conv_pad(c: &Config, x: &Tensor4, kernel: usize, stride: usize) -> Pad2 {
    let v = axis_pad(c.padding, x.h, kernel, stride);
    let h = axis_pad(c.padding, x.w, kernel, stride);
    Pad2 {
        top: v.before,
        bottom: v.after,
        left: h.before,
        right: h.after,
    }
}

/// conv → BN, then SiLU when `activate`.
pub fn conv_bn(
    c: &Config,
    x: &Tensor4,
    cb: &ConvBn,
    stride: usize,
    groups: usize,
    activate: bool,
) -> Tensor4 {
    let pad = conv_pad(c, x, cb.kernel, stride);
    let mut y = ops::conv2d(
        x, &cb.weight, cb.out_ch, cb.kernel, stride, pad, groups, None,
    );
    ops::batch_norm(&mut y, &cb.bn, c.bn_eps);
    if activate {
        ops::apply(&mut y.data, ops::silu);
    }
    y
}

/// Squeeze-excitation gates [n, c]: mean over H×W, reduce + SiLU, expand + sigmoid.
pub fn se_gates(x: &Tensor4, reduce: &Linear, expand: &Linear) -> Vec<f64> {
    let mut hidden = ops::linear(&ops::mean_hw(x), reduce);
    ops::apply(&mut hidden, ops::silu);
    let mut gates = ops::linear(&hidden, expand);
    ops::apply(&mut gates, ops::sigmoid);
    gates
}

pub fn mbconv(c: &Config, x: &Tensor4, b: &MbConv) -> Tensor4 {
    let s = &b.spec;
    let expanded = match &b.expand {
        Some(e) => conv_bn(c, x, e, 1, 1, true),
        None => x.clone(),
    };
    let mut y = conv_bn(c, &expanded, &b.depthwise, s.stride, s.expanded, true);
    let gates = se_gates(&y, &b.se_reduce, &b.se_expand);
    let plane = y.h * y.w;
    for (i, chunk) in y.data.chunks_mut(plane).enumerate() {
        for v in chunk {
            *v *= gates[i];
        }
    }
    let mut out = conv_bn(c, &y, &b.project, 1, 1, false);
    if s.has_residual() {
        for (o, i) in out.data.iter_mut().zip(&x.data) {
            *o += i;
        }
    }
    out
}

/// The backbone: [n, 3, H, W] → [n, 1280, h, w].
pub fn backbone(m: &Model, x: &Tensor4) -> Tensor4 {
    let c = &m.config;
    let mut y = conv_bn(c, x, &m.stem, 2, 1, true);
    for b in &m.blocks {
        y = mbconv(c, &y, b);
    }
    conv_bn(c, &y, &m.head, 1, 1, true)
}

/// Bridge, transformer and pooling: features [n, 1280, h, w] → pooled [n, dim].
pub fn transformer(m: &Model, f: &Tensor4) -> Vec<f64> {
    let c = &m.config;
    let tokens = f.h * f.w;
    // Shape-First: token y·w + x holds the 1280 channels of that pixel.
    let mut t = Vec::with_capacity(f.n * tokens * f.c);
    for n in 0..f.n {
        for y in 0..f.h {
            for x in 0..f.w {
                t.extend((0..f.c).map(|ch| f.at(n, ch, y, x)));
            }
        }
    }
    let mut x = ops::linear(&t, &m.embed);
    for (i, v) in x.iter_mut().enumerate() {
        *v += m.pos_embedding[i % (tokens * c.dim)] as f64;
    }
    for layer in &m.layers {
        let qkv = ops::linear(&ops::layer_norm(&x, &layer.attn_norm), &layer.to_qkv);
        let att = ops::attention(&qkv, f.n, tokens, c.heads, c.dim_head);
        let att = match &layer.to_out {
            Some(l) => ops::linear(&att, l),
            None => att,
        };
        x.iter_mut().zip(&att).for_each(|(a, b)| *a += b);
        let mut hid = ops::linear(&ops::layer_norm(&x, &layer.ff_norm), &layer.ff1);
        ops::apply(&mut hid, ops::gelu);
        let ff = ops::linear(&hid, &layer.ff2);
        x.iter_mut().zip(&ff).for_each(|(a, b)| *a += b);
    }
    let x = ops::layer_norm(&x, &m.final_norm);
    ops::mean_tokens(&x, f.n, tokens, c.dim)
}

/// A pose head: one Linear, or Linear → GELU → Linear.
pub fn pose_head(layers: &[Linear], x: &[f64]) -> Vec<f64> {
    let mut y = ops::linear(x, &layers[0]);
    if let Some(last) = layers.get(1) {
        ops::apply(&mut y, ops::gelu);
        y = ops::linear(&y, last);
    }
    y
}

/// The whole model on preprocessed inputs [n, 3, H, W].
pub fn forward(m: &Model, input: &Tensor4) -> Vec<Pose> {
    let pooled = transformer(m, &backbone(m, input));
    let rot_n = m.config.rotation.outputs();
    let pos = pose_head(&m.fc_position, &pooled);
    let rot = pose_head(&m.fc_rotation, &pooled);
    (0..input.n)
        .map(|i| finish_pose(&pos[i * 3..][..3], &rot[i * rot_n..][..rot_n], &m.config))
        .collect()
}

/// Frames → preprocessed NCHW batch.
pub fn preprocess_batch(frames: &[Frame], c: &Config) -> Tensor4 {
    let mut t = Tensor4::zeros(frames.len(), 3, c.input_height, c.input_width);
    t.data.clear();
    for f in frames {
        t.data.extend(preprocess::preprocess(f, c));
    }
    t
}

/// The CPU backend: frames in, poses out.
pub fn infer(m: &Model, frames: &[Frame]) -> Vec<Pose> {
    frames
        .iter()
        .flat_map(|f| forward(m, &preprocess_batch(std::slice::from_ref(f), &m.config)))
        .collect()
}
