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
    /// Any dim_head.
    pub scalar: Kernel,
    /// dim_head 16, 32, 64: (dim_head, pipeline).
    pub vec4: Vec<(u32, Kernel)>,
}

impl Attention {
    /// Buffers, for every variant: qkv [B·N, 3·inner], out [B·N, inner].
    pub fn new(ctx: &GpuContext) -> Attention {
        use Access::*;
        let vec4 = [16u32, 32, 64]
            .into_iter()
            .map(|dh| {
                let constants = [("BLOCKS", (dh / 16) as f64)];
                let storage = [(3, Read), (4, ReadWrite)];
                (
                    dh,
                    Kernel::with_constants(
                        ctx,
                        "attention_vec4",
                        SOURCE,
                        "attention_vec4",
                        &storage,
                        &constants,
                    ),
                )
            })
            .collect();
        Attention {
            scalar: Kernel::new(
                ctx,
                "attention",
                SOURCE,
                "attention",
                &[(1, Read), (2, ReadWrite)],
            ),
            vec4,
        }
    }

    /// The fast path for this dim_head, else the any-width kernel.
    pub fn kernel(&self, p: &AttentionParams) -> &Kernel {
        self.vec4
            .iter()
            .find(|(dh, _)| *dh == p.dim_head)
            .map_or(&self.scalar, |(_, k)| k)
    }

    pub fn grid(p: &AttentionParams) -> Grid {
        Grid::Flat(p.batch * p.heads * p.tokens)
    }
}
