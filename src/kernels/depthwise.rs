//! `shaders/depthwise.wgsl`: depthwise k×k conv, stride 1 or 2, folded BN and SiLU fused.

use crate::gpu::context::GpuContext;
use crate::gpu::kernel::{Access, Grid, Kernel, LazyKernel, PerActivation};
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
    /// Any channel count, kernel and stride.
    pub scalar: PerActivation,
    /// Channels a multiple of 4, one pipeline per (kernel, stride) of B0.
    pub vec4: Vec<((u32, u32), PerActivation)>,
}

/// The (kernel, stride) pairs of EfficientNet-B0's depthwise convs.
pub const VEC4_SHAPES: [(u32, u32); 4] = [(3, 1), (3, 2), (5, 1), (5, 2)];

impl Default for Depthwise {
    fn default() -> Depthwise {
        Depthwise::new()
    }
}

impl Depthwise {
    /// Buffers, for every variant: x NHWC, weight [k·k, C], bias [C], out NHWC.
    pub fn new() -> Depthwise {
        use Access::*;
        let vec4 = VEC4_SHAPES
            .iter()
            .map(|&(k, s)| {
                let constants = [("KERNEL", k as f64), ("STRIDE", s as f64)];
                let storage = [(5, Read), (6, Read), (7, Read), (8, ReadWrite)];
                (
                    (k, s),
                    PerActivation::new(LazyKernel::new(
                        "depthwise_vec4",
                        SOURCE,
                        "depthwise_vec4",
                        &storage,
                        &constants,
                    )),
                )
            })
            .collect();
        Depthwise {
            scalar: PerActivation::new(LazyKernel::new(
                "depthwise",
                SOURCE,
                "depthwise",
                &[(1, Read), (2, Read), (3, Read), (4, ReadWrite)],
                &[],
            )),
            vec4,
        }
    }

    /// Whether this shape has a vec4 pipeline.
    pub fn uses_vec4(p: &DepthwiseParams) -> bool {
        p.channels.is_multiple_of(4) && VEC4_SHAPES.contains(&(p.kernel, p.stride))
    }

    /// The vec4 pipeline where the shape has one, else the scalar one; for `p`'s activation.
    pub fn kernel(&self, ctx: &GpuContext, p: &DepthwiseParams) -> &Kernel {
        let per_act = match self
            .vec4
            .iter()
            .find(|(ks, _)| Depthwise::uses_vec4(p) && *ks == (p.kernel, p.stride))
        {
            Some((_, k)) => k,
            None => &self.scalar,
        };
        per_act.get(ctx, p.act)
    }

    pub fn grid(p: &DepthwiseParams) -> Grid {
        if Depthwise::uses_vec4(p) {
            Grid::Tiles {
                x: p.channels / 4,
                y: (p.batch * p.out_height * p.out_width.div_ceil(4)).div_ceil(64),
            }
        } else {
            Grid::Flat(p.batch * p.out_height * p.out_width * p.channels)
        }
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
