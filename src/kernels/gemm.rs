//! `shaders/gemm.wgsl`: every 1×1 conv and Linear, with bias, activation, SE gate and residual
//! fused.

use crate::gpu::context::GpuContext;
use crate::gpu::kernel::{Access, Grid, Kernel};
use bytemuck::{Pod, Zeroable};

pub const SOURCE: &str = include_str!("../../shaders/gemm.wgsl");

#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable, PartialEq)]
pub struct GemmParams {
    pub m: u32,
    pub n: u32,
    pub k: u32,
    pub act: u32,
    pub has_bias: u32,
    pub residual_rows: u32,
    pub gate_rows: u32,
    pub _pad: u32,
}

/// Activation codes shared by the kernels (`ACT_*` in `shaders/common.wgsl`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum Act {
    None = 0,
    Silu = 1,
    Gelu = 2,
}

pub struct Gemm {
    pub kernel: Kernel,
}

impl Gemm {
    /// Buffers: a [m, k], w [k, n], bias [n], gate, residual, out [m, n].
    pub fn new(ctx: &GpuContext) -> Gemm {
        use Access::*;
        Gemm {
            kernel: Kernel::new(
                ctx,
                "gemm",
                SOURCE,
                "gemm",
                &[
                    (1, Read),
                    (2, Read),
                    (3, Read),
                    (4, Read),
                    (5, Read),
                    (6, ReadWrite),
                ],
            ),
        }
    }

    pub fn grid(p: &GemmParams) -> Grid {
        Grid::Flat(p.m.div_ceil(4) * p.n.div_ceil(4))
    }
}
