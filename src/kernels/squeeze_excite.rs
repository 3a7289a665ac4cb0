//! `shaders/squeeze_excite.wgsl`: SE mean, reduce (+SiLU) and expand (+sigmoid) to the gate.

use crate::gpu::context::GpuContext;
use crate::gpu::kernel::{Access, Grid, Kernel};
use bytemuck::{Pod, Zeroable};

pub const SOURCE: &str = include_str!("../../shaders/squeeze_excite.wgsl");

#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable, PartialEq)]
pub struct SeParams {
    pub batch: u32,
    pub pixels: u32,
    pub channels: u32,
    pub squeeze: u32,
}

pub struct SqueezeExcite {
    /// x NHWC → pooled [B, C].
    pub mean: Kernel,
    /// pooled, w1 [S, C], b1 → hidden [B, S].
    pub reduce: Kernel,
    /// hidden, w2 [C, S], b2 → gate [B, C].
    pub expand: Kernel,
}

impl SqueezeExcite {
    pub fn new(ctx: &GpuContext) -> SqueezeExcite {
        use Access::*;
        SqueezeExcite {
            mean: Kernel::new(
                ctx,
                "se_mean",
                SOURCE,
                "se_mean",
                &[(1, Read), (2, ReadWrite)],
            ),
            reduce: Kernel::new(
                ctx,
                "se_reduce",
                SOURCE,
                "se_reduce",
                &[(3, Read), (4, Read), (5, Read), (6, ReadWrite)],
            ),
            expand: Kernel::new(
                ctx,
                "se_expand",
                SOURCE,
                "se_expand",
                &[(7, Read), (8, Read), (9, Read), (10, ReadWrite)],
            ),
        }
    }

    pub fn channel_grid(p: &SeParams) -> Grid {
        Grid::Flat(p.batch * p.channels)
    }

    pub fn squeeze_grid(p: &SeParams) -> Grid {
        Grid::Flat(p.batch * p.squeeze)
    }
}
