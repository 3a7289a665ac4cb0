//! What a model costs, computed from the model alone (no device): parameter counts per part
//! and FLOPs per frame, the one FLOP count the throughput figures use.

use super::arch::{axis_pad, HEAD_OUT};
use super::config::Config;
use super::{BatchNorm, ConvBn, LayerNorm, Linear, Model};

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
    let blocks: usize = m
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
    let transformer: usize = m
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
        .sum::<usize>()
        + layer_norm(&m.final_norm);
    ParameterCounts {
        backbone: conv_bn(&m.stem) + blocks + conv_bn(&m.head),
        bridge: linear(&m.embed) + m.pos_embedding.len(),
        transformer,
        heads: m.fc_position.iter().chain(&m.fc_rotation).map(linear).sum(),
    }
}

/// FLOPs of one frame (a multiply-add is 2) for the convs, linears, SE layers and attention's
/// two matrix products; elementwise work, norms and pooling are left out.
pub fn flops_per_frame(c: &Config) -> u64 {
    let mut flops = 0u64;
    let mut mac = |n: usize| flops += 2 * n as u64;
    let (mut h, mut w) = (
        axis_pad(c.padding, c.input_height, 3, 2).out,
        axis_pad(c.padding, c.input_width, 3, 2).out,
    );
    mac(h * w * 32 * 27);
    for b in crate::model::arch::blocks() {
        if b.has_expand() {
            mac(h * w * b.in_ch * b.expanded);
        }
        h = axis_pad(c.padding, h, b.kernel, b.stride).out;
        w = axis_pad(c.padding, w, b.kernel, b.stride).out;
        mac(h * w * b.expanded * b.kernel * b.kernel);
        mac(2 * b.expanded * b.squeeze);
        mac(h * w * b.expanded * b.out_ch);
    }
    mac(h * w * 320 * HEAD_OUT);
    let n = h * w;
    let inner = c.inner();
    mac(n * HEAD_OUT * c.dim);
    let to_out = if c.has_to_out() { n * inner * c.dim } else { 0 };
    let attention = 2 * c.heads * n * n * c.dim_head;
    mac(c.depth * (n * c.dim * 3 * inner + attention + to_out + 2 * n * c.dim * c.mlp_dim));
    let head = |outputs: usize| match c.head_hidden {
        0 => c.dim * outputs,
        hid => c.dim * hid + hid * outputs,
    };
    mac(head(3) + head(c.rotation.outputs()));
    flops
}
