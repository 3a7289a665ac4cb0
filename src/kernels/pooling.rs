//! `shaders/pooling.wgsl`: mean over tokens.

use crate::gpu::context::GpuContext;
use crate::gpu::kernel::{Access, Grid, Kernel};
use bytemuck::{Pod, Zeroable};

pub const SOURCE: &str = include_str!("../../shaders/pooling.wgsl");

#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable, PartialEq)]
pub struct PoolParams {
    pub batch: u32,
    pub tokens: u32,
    pub dim: u32,
    pub _pad: u32,
}

pub struct Pooling {
    pub kernel: Kernel,
}

impl Pooling {
    /// Buffers: x [B, N, dim], out [B, dim].
    pub fn new(ctx: &GpuContext) -> Pooling {
        use Access::*;
        Pooling {
            kernel: Kernel::new(
                ctx,
                "token_mean",
                SOURCE,
                "token_mean",
                &[(1, Read), (2, ReadWrite)],
            ),
        }
    }

    pub fn grid(p: &PoolParams) -> Grid {
        Grid::Flat(p.batch * p.dim)
    }
}
