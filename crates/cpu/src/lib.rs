//! The CPU reference: every op in f64 with PyTorch semantics, BN unfolded, NCHW. It is the
//! backend that the GPU is tested against, and a backend of its own (`--backend cpu`).

pub mod ops;
pub mod preprocess;

use ops::{Pad2, Tensor4};
use thermalloc_core::frame::Frame;
use thermalloc_core::model::arch::axis_pad;
use thermalloc_core::model::config::Config;
use thermalloc_core::model::resnet::BasicBlock;
use thermalloc_core::model::{
    Backbone, Baseline, ConvBn, Linear, MbConv, Model, Neck, Tokenizer, Transformer,
};
use thermalloc_core::pose::{finish_pose, Pose};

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
    let mut y = conv_bn_plain(c, x, cb, stride, groups);
    if activate {
        ops::apply(&mut y.data, ops::silu);
    }
    y
}

/// conv → BN, no activation.
fn conv_bn_plain(c: &Config, x: &Tensor4, cb: &ConvBn, stride: usize, groups: usize) -> Tensor4 {
    let pad = conv_pad(c, x, cb.kernel, stride);
    let mut y = ops::conv2d(
        x, &cb.weight, cb.out_ch, cb.kernel, stride, pad, groups, None,
    );
    ops::batch_norm(&mut y, &cb.bn, c.bn_eps);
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

/// torchvision's BasicBlock: relu(bn2(conv2(relu(bn1(conv1(x))))) + shortcut(x)).
pub fn basic_block(c: &Config, x: &Tensor4, b: &BasicBlock) -> Tensor4 {
    let mut y = conv_bn_plain(c, x, &b.conv1, b.spec.stride, 1);
    ops::apply(&mut y.data, ops::relu);
    let mut out = conv_bn_plain(c, &y, &b.conv2, 1, 1);
    let shortcut = match &b.downsample {
        Some(d) => conv_bn_plain(c, x, d, b.spec.stride, 1),
        None => x.clone(),
    };
    for (o, s) in out.data.iter_mut().zip(&shortcut.data) {
        *o = ops::relu(*o + s);
    }
    out
}

/// The backbone: [n, 3, H, W] → [n, C, h, w].
pub fn backbone(m: &Model, x: &Tensor4) -> Tensor4 {
    let c = &m.config;
    match &m.backbone {
        Backbone::EfficientNet(e) => {
            let mut y = conv_bn(c, x, &e.stem, 2, 1, true);
            for b in &e.blocks {
                y = mbconv(c, &y, b);
            }
            conv_bn(c, &y, &e.head, 1, 1, true)
        }
        Backbone::ResNet(r) => {
            let mut y = conv_bn_plain(c, x, &r.stem, 2, 1);
            ops::apply(&mut y.data, ops::relu);
            y = ops::max_pool(&y, 3, 2, 1);
            for b in &r.blocks {
                y = basic_block(c, &y, b);
            }
            y
        }
    }
}

/// Tokens [n·N, C] of the feature map, token y·w + x holding that pixel's channels.
fn pixel_tokens(f: &Tensor4) -> Vec<f64> {
    let mut t = Vec::with_capacity(f.data.len());
    for n in 0..f.n {
        for y in 0..f.h {
            for x in 0..f.w {
                t.extend((0..f.c).map(|ch| f.at(n, ch, y, x)));
            }
        }
    }
    t
}

/// Bridge, transformer and pooling: features [n, C, h, w] → pooled [n, dim].
pub fn transformer(m: &Model, t: &Transformer, f: &Tensor4) -> Vec<f64> {
    let c = &m.config;
    let mut x = match &t.tokenizer {
        Tokenizer::Pooled(embed) => ops::linear(&ops::mean_hw(f), embed),
        Tokenizer::ShapeFirst(embed) => ops::linear(&pixel_tokens(f), embed),
        Tokenizer::PatchFirst {
            norm_in,
            linear,
            norm_out,
        } => {
            let p = ops::patches(f, c.patch_size[0], c.patch_size[1]);
            let y = ops::linear(&ops::layer_norm(&p, norm_in), linear);
            ops::layer_norm(&y, norm_out)
        }
    };
    let tokens = x.len() / (f.n * c.dim);
    for (i, v) in x.iter_mut().enumerate() {
        *v += t.pos_embedding[i % (tokens * c.dim)] as f64;
    }
    for layer in &t.layers {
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
    let x = ops::layer_norm(&x, &t.final_norm);
    ops::mean_tokens(&x, f.n, tokens, c.dim)
}

/// PoseNet's and AtLoc's feature vector: relu(fc(mean)), then AtLoc's W(attention) + x.
pub fn baseline(b: &Baseline, f: &Tensor4) -> Vec<f64> {
    let mut x = ops::linear(&ops::mean_hw(f), &b.fc);
    ops::apply(&mut x, ops::relu);
    if let Some(a) = &b.attention {
        let d = a.g.out_features;
        let y = ops::outer_attention(
            &ops::linear(&x, &a.g),
            &ops::linear(&x, &a.theta),
            &ops::linear(&x, &a.phi),
            d,
        );
        x.iter_mut()
            .zip(ops::linear(&y, &a.w))
            .for_each(|(v, w)| *v += w);
    }
    x
}

/// What the pose heads read: [n, head_input].
pub fn neck(m: &Model, f: &Tensor4) -> Vec<f64> {
    match &m.neck {
        Neck::Transformer(t) => transformer(m, t, f),
        Neck::NoBridge => ops::mean_hw(f),
        Neck::Baseline(b) => baseline(b, f),
    }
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
    let pooled = neck(m, &backbone(m, input));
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
