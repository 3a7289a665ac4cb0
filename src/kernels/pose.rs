//! `shaders/pose.wgsl`: head outputs to the final [B, 7] poses.

use crate::gpu::context::GpuContext;
use crate::gpu::kernel::{Access, Grid, Kernel};
use bytemuck::{Pod, Zeroable};

pub const SOURCE: &str = include_str!("../../shaders/pose.wgsl");

#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable, PartialEq)]
pub struct PoseParams {
    pub batch: u32,
    pub log_quaternion: u32,
    pub _pad: [u32; 2],
    pub position_mean: [f32; 4],
    pub position_std: [f32; 4],
}

pub struct PoseKernel {
    pub kernel: Kernel,
}

impl PoseKernel {
    /// Buffers: position [B, 3], rotation [B, 4 or 3], out [B, 7].
    pub fn new(ctx: &GpuContext) -> PoseKernel {
        use Access::*;
        PoseKernel {
            kernel: Kernel::new(
                ctx,
                "pose",
                SOURCE,
                "pose",
                &[(1, Read), (2, Read), (3, ReadWrite)],
            ),
        }
    }

    pub fn grid(p: &PoseParams) -> Grid {
        Grid::Flat(p.batch)
    }
}
