//! `shaders/stem.wgsl`: the dense 3×3 stem conv (3 → 32 channels) with folded BN and SiLU.

use crate::gpu::context::GpuContext;
use crate::gpu::kernel::{Access, Grid, Kernel, LazyKernel, PerActivation};
use bytemuck::{Pod, Zeroable};

pub const SOURCE: &str = include_str!("../../shaders/stem.wgsl");

#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable, PartialEq)]
pub struct StemParams {
    pub batch: u32,
    pub height: u32,
    pub width: u32,
    pub in_channels: u32,
    pub out_height: u32,
    pub out_width: u32,
    pub out_channels: u32,
    pub kernel: u32,
    pub stride: u32,
    pub pad_top: u32,
    pub pad_left: u32,
    pub act: u32,
}

pub struct Stem {
    kernels: PerActivation,
}

impl Default for Stem {
    fn default() -> Stem {
        Stem::new()
    }
}

impl Stem {
    /// Buffers: x NHWC, weight [k, k, in, out] and bias [out] (uniform buffers), out NHWC.
    pub fn new() -> Stem {
        use Access::*;
        Stem {
            kernels: PerActivation::new(LazyKernel::new(
                "stem",
                SOURCE,
                "stem_conv",
                &[(1, Read), (2, Uniform), (3, Uniform), (4, ReadWrite)],
                &[],
            )),
        }
    }

    /// The pipeline for `p`'s activation.
    pub fn kernel(&self, ctx: &GpuContext, p: &StemParams) -> &Kernel {
        self.kernels.get(ctx, p.act)
    }

    pub fn grid(p: &StemParams) -> Grid {
        Grid::Flat(p.batch * p.out_height * p.out_width.div_ceil(2))
    }

    /// PyTorch's [out, in, k, k] as the kernel's [k, k, in, out].
    pub fn layout_weight(w: &[f32], out_ch: usize, in_ch: usize, k: usize) -> Vec<f32> {
        let mut t = vec![0.0; w.len()];
        for o in 0..out_ch {
            for i in 0..in_ch {
                for ky in 0..k {
                    for kx in 0..k {
                        t[((ky * k + kx) * in_ch + i) * out_ch + o] =
                            w[((o * in_ch + i) * k + ky) * k + kx];
                    }
                }
            }
        }
        t
    }
}
