//! `shaders/attention.wgsl`: fused multi-head attention on the to_qkv output.

use crate::gpu::context::GpuContext;
use crate::gpu::kernel::{Access, Grid, Kernel, LazyKernel};
use bytemuck::{Pod, Zeroable};

pub const SOURCE: &str = include_str!("../../shaders/attention.wgsl");
/// The entry point for subgroups of ≥ 8 lanes, compiled after `SOURCE` in a module of its own.
pub const SUBGROUP_ENTRY: &str = include_str!("../../shaders/attention_subgroup.wgsl");

pub fn subgroup_source() -> String {
    format!("{SOURCE}\n{SUBGROUP_ENTRY}")
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable, PartialEq)]
pub struct AttentionParams {
    pub batch: u32,
    pub tokens: u32,
    pub heads: u32,
    pub dim_head: u32,
    pub scale: f32,
    pub _pad: [u32; 3],
}

pub struct Attention {
    /// Any dim_head.
    pub scalar: LazyKernel,
    /// dim_head 16, 32, 64: (dim_head, pipeline).
    pub vec4: Vec<(u32, LazyKernel)>,
    /// The same for subgroups of ≥ 8 lanes; empty where the adapter has none.
    pub subgroup: Vec<(u32, LazyKernel)>,
}

/// The fast paths' head widths.
const FAST_DIM_HEADS: [u32; 3] = [16, 32, 64];

impl Attention {
    /// Buffers, for every variant: qkv [B·N, 3·inner], out [B·N, inner].
    pub fn new(ctx: &GpuContext) -> Attention {
        use Access::*;
        let storage = [(3, Read), (4, ReadWrite)];
        let fast = |entry: &'static str, source: &str| -> Vec<(u32, LazyKernel)> {
            FAST_DIM_HEADS
                .iter()
                .map(|&dh| {
                    let constants = [("BLOCKS", (dh / 16) as f64)];
                    (
                        dh,
                        LazyKernel::new(entry, source, entry, &storage, &constants),
                    )
                })
                .collect()
        };
        Attention {
            scalar: LazyKernel::new(
                "attention",
                SOURCE,
                "attention",
                &[(1, Read), (2, ReadWrite)],
                &[],
            ),
            vec4: fast("attention_vec4", SOURCE),
            subgroup: if ctx.has_subgroups_of(8) {
                fast("attention_subgroup", &subgroup_source())
            } else {
                Vec::new()
            },
        }
    }

    /// Which kernel runs: the subgroup or vec4 fast path for dim_head 16/32/64, else the
    /// any-width one. `subgroup` asks for the subgroup path where it exists.
    pub fn variant(p: &AttentionParams, subgroup: bool) -> AttentionVariant {
        match FAST_DIM_HEADS.contains(&p.dim_head) {
            false => AttentionVariant::Scalar,
            true if subgroup => AttentionVariant::Subgroup,
            true => AttentionVariant::Vec4,
        }
    }

    pub fn kernel(&self, ctx: &GpuContext, p: &AttentionParams, v: AttentionVariant) -> &Kernel {
        let chosen = match v {
            AttentionVariant::Scalar => None,
            AttentionVariant::Vec4 => pick(&self.vec4, p.dim_head),
            AttentionVariant::Subgroup => {
                pick(&self.subgroup, p.dim_head).or_else(|| pick(&self.vec4, p.dim_head))
            }
        };
        chosen.unwrap_or(&self.scalar).get(ctx)
    }

    pub fn grid(p: &AttentionParams, v: AttentionVariant) -> Grid {
        match v {
            AttentionVariant::Subgroup => Grid::Tiles {
                x: 1,
                y: p.batch * p.heads * p.tokens.div_ceil(8),
            },
            _ => Grid::Flat(p.batch * p.heads * p.tokens),
        }
    }
}

fn pick(list: &[(u32, LazyKernel)], dim_head: u32) -> Option<&LazyKernel> {
    list.iter().find(|(dh, _)| *dh == dim_head).map(|(_, k)| k)
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AttentionVariant {
    Scalar,
    Vec4,
    Subgroup,
}
