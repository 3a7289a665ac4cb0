//! `shaders/depthwise.wgsl`: depthwise k×k conv, stride 1 or 2, folded BN and SiLU fused.

use crate::gpu::context::GpuContext;
use crate::gpu::kernel::{Access, Grid, Kernel};
use bytemuck::{Pod, Zeroable};

pub const SOURCE: &str = include_str!("../../shaders/depthwise.wgsl");

#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable, PartialEq)]
pub struct DepthwiseParams {
    pub batch: u32,
    pub height: u32,
    pub width: u32,
    pub channels: u32,
    pub out_height: u32,
    pub out_width: u32,
    pub kernel: u32,
    pub stride: u32,
    pub pad_top: u32,
    pub pad_left: u32,
    pub act: u32,
    pub _pad: u32,
}

pub struct Depthwise {
    pub kernel: Kernel,
}

impl Depthwise {
    /// Buffers: x NHWC, weight [k·k, C], bias [C], out NHWC.
    pub fn new(ctx: &GpuContext) -> Depthwise {
        use Access::*;
        Depthwise {
            kernel: Kernel::new(
                ctx,
                "depthwise",
                SOURCE,
                "depthwise",
                &[(1, Read), (2, Read), (3, Read), (4, ReadWrite)],
            ),
        }
    }

    pub fn grid(p: &DepthwiseParams) -> Grid {
        Grid::Flat(p.batch * p.out_height * p.out_width * p.channels)
    }

    /// PyTorch's [C, 1, k, k] as the kernel's [k·k, C].
    pub fn layout_weight(w: &[f32], channels: usize, k: usize) -> Vec<f32> {
        let mut t = vec![0.0; w.len()];
        for c in 0..channels {
            for tap in 0..k * k {
                t[tap * channels + c] = w[c * k * k + tap];
            }
        }
        t
    }
}
