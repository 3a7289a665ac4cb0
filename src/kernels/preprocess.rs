//! `shaders/preprocess.wgsl`: §4 on the GPU for a batch of frames of any sizes.

use crate::gpu::context::GpuContext;
use crate::gpu::kernel::{Access, Grid, Kernel};
use bytemuck::{Pod, Zeroable};

pub const SOURCE: &str = include_str!("../../shaders/preprocess.wgsl");

/// Where one frame lies in the raw buffer.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable, PartialEq)]
pub struct FrameInfo {
    pub width: u32,
    pub height: u32,
    pub offset: u32,
    pub sixteen_bit: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable, PartialEq)]
pub struct PreParams {
    pub out_height: u32,
    pub out_width: u32,
    pub radius: u32,
    pub minmax: u32,
    pub fixed_lo: f32,
    pub fixed_hi: f32,
    pub contrast: f32,
    pub brightness: f32,
    pub sharpen: f32,
    pub _pad: [u32; 3],
    pub pixel_mean: [f32; 4],
    pub pixel_std: [f32; 4],
}

pub struct Preprocess {
    /// frames, raw → ranges.
    pub frame_range: Kernel,
    /// frames, raw, ranges → pre.
    pub scale_contrast: Kernel,
    /// frames, pre, taps → tmp.
    pub blur_rows: Kernel,
    /// frames, tmp, taps, pre (in place).
    pub blur_cols_sharpen: Kernel,
    /// frames, pre → input NHWC [B, H, W, 3].
    pub resize_normalize: Kernel,
}

impl Preprocess {
    pub fn new(ctx: &GpuContext) -> Preprocess {
        use Access::*;
        let k = |label, storage: &[(u32, Access)]| Kernel::new(ctx, label, SOURCE, label, storage);
        Preprocess {
            frame_range: k("frame_range", &[(1, Read), (2, Read), (3, ReadWrite)]),
            scale_contrast: k(
                "scale_contrast",
                &[(1, Read), (2, Read), (4, Read), (5, ReadWrite)],
            ),
            blur_rows: k(
                "blur_rows",
                &[(1, Read), (6, Read), (9, Read), (7, ReadWrite)],
            ),
            blur_cols_sharpen: k(
                "blur_cols_sharpen",
                &[(1, Read), (8, Read), (9, Read), (5, ReadWrite)],
            ),
            resize_normalize: k("resize_normalize", &[(1, Read), (6, Read), (10, ReadWrite)]),
        }
    }

    /// Per-pixel kernels over the largest frame of the batch (z = frame).
    pub fn pixel_grid(max_pixels: u32, frames: u32) -> Grid {
        Grid::PerFrame {
            invocations: max_pixels,
            frames,
        }
    }
}
