//! What a model costs, computed from the model alone (no device): parameter counts per part
//! and FLOPs per frame, the one FLOP count the throughput figures use.

use super::arch::{axis_pad, HEAD_OUT};
use super::config::{Architecture, BackboneKind, Bridge, Config};
use super::{resnet, Backbone, BatchNorm, ConvBn, LayerNorm, Linear, Model, Neck, Tokenizer};

/// Learnable parameters, as PyTorch's `sum(p.numel() for p in model.parameters())` counts
/// them: BN running statistics are buffers, not parameters.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ParameterCounts {
    pub backbone: usize,
    pub bridge: usize,
    pub transformer: usize,
    pub heads: usize,
}

impl ParameterCounts {
    pub fn total(&self) -> usize {
        self.backbone + self.bridge + self.transformer + self.heads
    }
}

fn bn(b: &BatchNorm) -> usize {
    b.weight.len() + b.bias.len()
}

fn conv_bn(c: &ConvBn) -> usize {
    c.weight.len() + bn(&c.bn)
}

fn linear(l: &Linear) -> usize {
    l.weight.len() + l.bias.as_ref().map_or(0, Vec::len)
}

fn layer_norm(l: &LayerNorm) -> usize {
    l.weight.len() + l.bias.len()
}

pub fn parameter_counts(m: &Model) -> ParameterCounts {
    let backbone = match &m.backbone {
        Backbone::EfficientNet(e) => {
            let blocks: usize = e
                .blocks
                .iter()
                .map(|b| {
                    b.expand.as_ref().map_or(0, conv_bn)
                        + conv_bn(&b.depthwise)
                        + linear(&b.se_reduce)
                        + linear(&b.se_expand)
                        + conv_bn(&b.project)
                })
                .sum();
            conv_bn(&e.stem) + blocks + conv_bn(&e.head)
        }
        Backbone::ResNet(r) => {
            let blocks: usize = r
                .blocks
                .iter()
                .map(|b| {
                    conv_bn(&b.conv1) + conv_bn(&b.conv2) + b.downsample.as_ref().map_or(0, conv_bn)
                })
                .sum();
            conv_bn(&r.stem) + blocks
        }
    };
    let (bridge, transformer) = match &m.neck {
        Neck::Transformer(t) => {
            let tokenizer = match &t.tokenizer {
                Tokenizer::ShapeFirst(l) | Tokenizer::Pooled(l) => linear(l),
                Tokenizer::PatchFirst {
                    norm_in,
                    linear: l,
                    norm_out,
                } => layer_norm(norm_in) + linear(l) + layer_norm(norm_out),
            };
            let layers: usize = t
                .layers
                .iter()
                .map(|l| {
                    layer_norm(&l.attn_norm)
                        + linear(&l.to_qkv)
                        + l.to_out.as_ref().map_or(0, linear)
                        + layer_norm(&l.ff_norm)
                        + linear(&l.ff1)
                        + linear(&l.ff2)
                })
                .sum();
            (
                tokenizer + t.pos_embedding.len(),
                layers + layer_norm(&t.final_norm),
            )
        }
        Neck::NoBridge => (0, 0),
        Neck::Baseline(b) => {
            let att = b.attention.as_ref().map_or(0, |a| {
                linear(&a.g) + linear(&a.theta) + linear(&a.phi) + linear(&a.w)
            });
            (linear(&b.fc) + att, 0)
        }
    };
    ParameterCounts {
        backbone,
        bridge,
        transformer,
        heads: m.fc_position.iter().chain(&m.fc_rotation).map(linear).sum(),
    }
}

/// FLOPs of one frame (a multiply-add is 2) for the convs, linears, SE layers and attention's
/// matrix products; elementwise work, norms and pooling are left out.
pub fn flops_per_frame(c: &Config) -> u64 {
    let mut macs = 0usize;
    match c.backbone {
        BackboneKind::EfficientNetB0 => b0_macs(c, &mut macs),
        kind => resnet_macs(c, kind, &mut macs),
    }
    let channels = c.backbone.out_channels();
    if c.architecture.is_baseline() {
        let d = c.feat_dim;
        macs += channels * d;
        if c.architecture == Architecture::AtLoc {
            // g, θ, φ; the outer product and its product with g; W.
            macs += 3 * d * (d / 8) + 2 * (d / 8) * (d / 8) + (d / 8) * d;
        }
    } else if c.runs_transformer() {
        let n = c.tokens_for(c.input_height, c.input_width);
        macs += match c.bridge {
            Bridge::PatchFirst => n * c.patch_size[0] * c.patch_size[1] * channels * c.dim,
            _ => n * channels * c.dim,
        };
        let inner = c.inner();
        let to_out = if c.has_to_out() { n * inner * c.dim } else { 0 };
        let attention = 2 * c.heads * n * n * c.dim_head;
        macs += c.depth * (n * c.dim * 3 * inner + attention + to_out + 2 * n * c.dim * c.mlp_dim);
    }
    let inp = c.head_input();
    let head = |outputs: usize| match c.head_hidden {
        hid if hid > 0 && !c.architecture.is_baseline() => inp * hid + hid * outputs,
        _ => inp * outputs,
    };
    macs += head(3) + head(c.rotation.outputs());
    2 * macs as u64
}

/// EfficientNet-B0's multiply-adds.
fn b0_macs(c: &Config, macs: &mut usize) {
    let (mut h, mut w) = (
        axis_pad(c.padding, c.input_height, 3, 2).out,
        axis_pad(c.padding, c.input_width, 3, 2).out,
    );
    *macs += h * w * 32 * 27;
    for b in crate::model::arch::blocks() {
        if b.has_expand() {
            *macs += h * w * b.in_ch * b.expanded;
        }
        h = axis_pad(c.padding, h, b.kernel, b.stride).out;
        w = axis_pad(c.padding, w, b.kernel, b.stride).out;
        *macs += h * w * b.expanded * b.kernel * b.kernel;
        *macs += 2 * b.expanded * b.squeeze;
        *macs += h * w * b.expanded * b.out_ch;
    }
    *macs += h * w * 320 * HEAD_OUT;
}

/// A ResNet's multiply-adds.
fn resnet_macs(c: &Config, kind: BackboneKind, macs: &mut usize) {
    let (conv_h, mut h) = resnet::stem_sizes(c.input_height);
    let (conv_w, mut w) = resnet::stem_sizes(c.input_width);
    *macs += conv_h * conv_w * resnet::STEM_OUT * 3 * resnet::STEM_KERNEL * resnet::STEM_KERNEL;
    for b in resnet::specs(kind) {
        h = resnet::conv_out(h, 3, b.stride, 1);
        w = resnet::conv_out(w, 3, b.stride, 1);
        *macs += h * w * b.out_ch * 9 * (b.in_ch + b.out_ch);
        if b.has_downsample() {
            *macs += h * w * b.out_ch * b.in_ch;
        }
    }
}
