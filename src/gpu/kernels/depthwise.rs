//! `shaders/depthwise.wgsl`: depthwise k×k conv, any stride, folded BN and the pipeline's
//! activation fused.

use super::{
    bytes, f32_bytes, params, Act, Batch, Capabilities, Interface, KernelOp, ParamsLayout,
    VariantPolicy,
};
use crate::gpu::pipeline::{Access, Grid, PipelineSpec, Shader};

pub static SHADER: Shader = Shader {
    name: "depthwise",
    parts: &[include_str!("../../../shaders/depthwise.wgsl")],
};

params! {
    DepthwiseParams {
        batch: u32,
        height: u32,
        width: u32,
        channels: u32,
        out_height: u32,
        out_width: u32,
        kernel: u32,
        stride: u32,
        pad_top: u32,
        pad_left: u32,
        _pad0: u32,
        _pad1: u32,
    }
}

/// The (kernel, stride) pairs of EfficientNet-B0's depthwise convs: the vec4 variant has its
/// loops unrolled for each.
pub const VEC4_SHAPES: [(u32, u32); 4] = [(3, 1), (3, 2), (5, 1), (5, 2)];

/// Buffers of both variants: x NHWC, weight [k·k, C], bias [C], out NHWC.
const SCALAR_BINDINGS: &[(u32, Access)] = &[
    (1, Access::Read),
    (2, Access::Read),
    (3, Access::Read),
    (4, Access::ReadWrite),
];
const VEC4_BINDINGS: &[(u32, Access)] = &[
    (5, Access::Read),
    (6, Access::Read),
    (7, Access::Read),
    (8, Access::ReadWrite),
];

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DepthwiseVariant {
    /// Any channel count, kernel and stride: one output per invocation.
    Scalar,
    /// Channels a multiple of 4 and a (kernel, stride) of [`VEC4_SHAPES`]: 4 pixels × 4
    /// channels per invocation, row strips reused.
    Vec4,
    /// For GPUs: channels a multiple of 4, kernel ≤ 5, stride ≤ 2; a 4×4 pixel tile of 32
    /// channels per workgroup of 128, its input and halo in workgroup memory.
    Tiled,
}

impl DepthwiseVariant {
    pub const ALL: [DepthwiseVariant; 3] = [
        DepthwiseVariant::Scalar,
        DepthwiseVariant::Vec4,
        DepthwiseVariant::Tiled,
    ];

    /// Whether this variant runs `p`'s shape.
    pub fn fits(self, p: &DepthwiseParams) -> bool {
        let vec4 = p.channels.is_multiple_of(4);
        match self {
            DepthwiseVariant::Scalar => true,
            DepthwiseVariant::Vec4 => vec4 && VEC4_SHAPES.contains(&(p.kernel, p.stride)),
            DepthwiseVariant::Tiled => vec4 && p.kernel <= 5 && (1..=2).contains(&p.stride),
        }
    }

    /// The variant for the shape: the one forced where it fits, else the workgroup tiles on
    /// GPUs and the vec4 strips elsewhere, where they fit.
    pub fn choose(p: &DepthwiseParams, policy: VariantPolicy) -> DepthwiseVariant {
        let preferred = match policy.forced_depthwise {
            Some(v) => v,
            None if policy.workgroup_tiles => DepthwiseVariant::Tiled,
            None => DepthwiseVariant::Vec4,
        };
        [preferred, DepthwiseVariant::Vec4]
            .into_iter()
            .find(|v| v.fits(p))
            .unwrap_or(DepthwiseVariant::Scalar)
    }

    pub fn name(self) -> &'static str {
        match self {
            DepthwiseVariant::Scalar => "scalar",
            DepthwiseVariant::Vec4 => "vec4",
            DepthwiseVariant::Tiled => "tiled",
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct DepthwiseOp {
    /// `batch` is set per dispatch.
    pub p: DepthwiseParams,
    pub act: Act,
    pub variant: DepthwiseVariant,
}

impl DepthwiseOp {
    fn params(&self, batch: Batch) -> DepthwiseParams {
        DepthwiseParams {
            batch: batch.images,
            ..self.p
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

impl KernelOp for DepthwiseOp {
    fn family(&self) -> &'static str {
        "depthwise"
    }

    fn variant(&self) -> &'static str {
        self.variant.name()
    }

    fn pipeline(&self) -> PipelineSpec {
        let (entry, bindings, mut constants) = match self.variant {
            DepthwiseVariant::Vec4 => (
                "depthwise_vec4",
                VEC4_BINDINGS,
                vec![("KERNEL", self.p.kernel), ("STRIDE", self.p.stride)],
            ),
            DepthwiseVariant::Tiled => (
                "depthwise_tiled",
                VEC4_BINDINGS,
                vec![("KERNEL", self.p.kernel), ("STRIDE", self.p.stride)],
            ),
            DepthwiseVariant::Scalar => ("depthwise", SCALAR_BINDINGS, Vec::new()),
        };
        constants.push(self.act.constant());
        PipelineSpec {
            shader: &SHADER,
            entry,
            constants,
            bindings,
        }
    }

    fn uniform(&self, batch: Batch) -> Vec<u8> {
        bytes(&self.params(batch))
    }

    fn grid(&self, batch: Batch) -> Grid {
        let p = self.params(batch);
        match self.variant {
            DepthwiseVariant::Vec4 => Grid::Tiles {
                x: p.channels / 4,
                y: (p.batch * p.out_height * p.out_width.div_ceil(4)).div_ceil(64),
            },
            DepthwiseVariant::Tiled => Grid::Tiles {
                x: (p.channels / 4).div_ceil(8),
                y: p.batch * p.out_height.div_ceil(4) * p.out_width.div_ceil(4),
            },
            DepthwiseVariant::Scalar => {
                Grid::Flat(p.batch * p.out_height * p.out_width * p.channels)
            }
        }
    }

    fn flops_per_image(&self) -> u64 {
        let p = &self.p;
        2 * (p.out_height * p.out_width * p.channels) as u64 * (p.kernel * p.kernel) as u64
    }

    fn bytes_as_f32(&self, batch: Batch) -> u64 {
        let p = self.params(batch);
        let (b, c) = (p.batch as u64, p.channels as u64);
        let input = b * (p.height * p.width) as u64 * c;
        let output = b * (p.out_height * p.out_width) as u64 * c;
        f32_bytes(input + output + (p.kernel * p.kernel) as u64 * c + c)
    }

    fn candidates(&self, caps: Capabilities) -> Vec<Box<dyn KernelOp>> {
        if !DepthwiseVariant::Vec4.fits(&self.p) {
            return Vec::new();
        }
        // The workgroup tiles only where they can win (GPUs), as for the GEMM.
        DepthwiseVariant::ALL
            .into_iter()
            .filter(|v| caps.gpu || *v != DepthwiseVariant::Tiled)
            .filter(|v| v.fits(&self.p))
            .map(|variant| -> Box<dyn KernelOp> {
                Box::new(DepthwiseOp {
                    variant,
                    ..self.clone()
                })
            })
            .collect()
    }
}

pub fn catalogue() -> Vec<Interface> {
    DepthwiseVariant::ALL
        .iter()
        .map(|&variant| Interface {
            spec: DepthwiseOp {
                p: DepthwiseParams {
                    kernel: 3,
                    stride: 1,
                    ..Default::default()
                },
                act: Act::Silu,
                variant,
            }
            .pipeline(),
            params: ParamsLayout::of::<DepthwiseParams>(),
        })
        .collect()
}
