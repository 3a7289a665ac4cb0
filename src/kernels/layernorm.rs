//! `shaders/layernorm.wgsl`: LayerNorm over token rows.

use crate::gpu::context::GpuContext;
use crate::gpu::kernel::{Access, Grid, Kernel};
use bytemuck::{Pod, Zeroable};

pub const SOURCE: &str = include_str!("../../shaders/layernorm.wgsl");

#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable, PartialEq)]
pub struct LayerNormParams {
    pub rows: u32,
    pub dim: u32,
    pub _pad0: u32,
    pub _pad1: u32,
}

pub struct LayerNorm {
    pub kernel: Kernel,
}

impl LayerNorm {
    /// Buffers: x [rows, dim], gamma, beta, out.
    pub fn new(ctx: &GpuContext) -> LayerNorm {
        use Access::*;
        LayerNorm {
            kernel: Kernel::new(
                ctx,
                "layernorm",
                SOURCE,
                "layernorm",
                &[(1, Read), (2, Read), (3, Read), (4, ReadWrite)],
            ),
        }
    }

    pub fn grid(p: &LayerNormParams) -> Grid {
        Grid::Flat(p.rows)
    }
}
