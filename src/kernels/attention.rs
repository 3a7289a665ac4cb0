//! `shaders/attention.wgsl`: fused multi-head attention on the to_qkv output.

use crate::gpu::context::GpuContext;
use crate::gpu::kernel::{Access, Grid, Kernel};
use bytemuck::{Pod, Zeroable};

pub const SOURCE: &str = include_str!("../../shaders/attention.wgsl");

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
    pub kernel: Kernel,
}

impl Attention {
    /// Buffers: qkv [B·N, 3·inner], out [B·N, inner].
    pub fn new(ctx: &GpuContext) -> Attention {
        use Access::*;
        Attention {
            kernel: Kernel::new(
                ctx,
                "attention",
                SOURCE,
                "attention",
                &[(1, Read), (2, ReadWrite)],
            ),
        }
    }

    pub fn grid(p: &AttentionParams) -> Grid {
        Grid::Flat(p.batch * p.heads * p.tokens)
    }
}
