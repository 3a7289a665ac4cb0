//! `shaders/depthwise.wgsl`: depthwise k×k conv, any stride, folded BN and the pipeline's
//! activation fused.

use super::{
    bytes, f32_bytes, params, Act, Batch, Capabilities, Interface, KernelOp, ParamsLayout,
    VariantPolicy, VariantRow,
};
use crate::spec::{Access, Grid, PipelineSpec, Shader};

pub static SHADER: Shader = Shader {
    name: "depthwise",
    parts: &[include_str!("../../shaders/depthwise.wgsl")],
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

/// Pixel strips per submission below which the fixed policy takes the scalar kernel on CPU
/// adapters: a vec4 workgroup holds one channel group, its 64 lanes strips of pixels, so a
/// 2×3 map at batch 1 (the tiny model's last stage) used 2 lanes of 64. There, `thermalloc tune
/// --full`: scalar 2.3–2.6× (SwiftShader) and 1.5–1.6× (llvmpipe) faster; at 4×6 (8 strips)
/// vec4 was the faster on both.
pub const MIN_STRIPS: u32 = 8;

/// Buffers of the scalar and of the vec4 variants: x NHWC, weight [k·k, C], bias [C], out NHWC.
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

/// Which depthwise kernel an op runs: a row of [`DEPTHWISE_KERNELS`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DepthwiseVariant {
    Scalar,
    Vec4,
    Tiled,
}

/// The shapes a variant runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Shapes {
    Any,
    /// Channels a multiple of 4 and a (kernel, stride) of [`VEC4_SHAPES`].
    Unrolled,
    /// Channels a multiple of 4, kernel ≤ 5, stride ≤ 2.
    Tiles,
}

/// How a variant's invocations cover the output.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Cover {
    /// One output per invocation.
    Flat,
    /// 4 pixels of a row × 4 channels per invocation, 64 invocations per workgroup.
    Strips,
    /// A 4×4 pixel tile of 32 channels per workgroup.
    Tiles,
}

/// One depthwise variant: what the engine, `THERMALLOC_DEPTHWISE`, the tuner, the profiles and
/// the tests know of it. A new variant is a WGSL entry point and a row here (and a case of
/// [`DepthwiseVariant`] naming the row).
pub struct DepthwiseKernel {
    pub variant: DepthwiseVariant,
    /// What every family's row says: name, entry point, adapter needs.
    pub row: VariantRow,
    shapes: Shapes,
    cover: Cover,
}

pub static DEPTHWISE_KERNELS: [DepthwiseKernel; 3] = [
    DepthwiseKernel {
        variant: DepthwiseVariant::Scalar,
        row: VariantRow {
            name: "scalar",
            summary: "any channel count, kernel and stride: one output per invocation",
            shader: &SHADER,
            entry: "depthwise",
            bindings: SCALAR_BINDINGS,
            subgroups: false,
            tuned_on_cpu: true,
        },
        shapes: Shapes::Any,
        cover: Cover::Flat,
    },
    DepthwiseKernel {
        variant: DepthwiseVariant::Vec4,
        row: VariantRow {
            name: "vec4",
            summary: "4 pixels × 4 channels per invocation, row strips reused, loops unrolled \
                      for B0's (kernel, stride) pairs",
            shader: &SHADER,
            entry: "depthwise_vec4",
            bindings: VEC4_BINDINGS,
            subgroups: false,
            tuned_on_cpu: true,
        },
        shapes: Shapes::Unrolled,
        cover: Cover::Strips,
    },
    DepthwiseKernel {
        variant: DepthwiseVariant::Tiled,
        row: VariantRow {
            name: "tiled",
            summary: "for GPUs: a 4×4 pixel tile of 32 channels per workgroup of 128, its \
                      input and halo in workgroup memory",
            shader: &SHADER,
            entry: "depthwise_tiled",
            bindings: VEC4_BINDINGS,
            subgroups: false,
            tuned_on_cpu: false,
        },
        shapes: Shapes::Tiles,
        cover: Cover::Tiles,
    },
];

impl DepthwiseVariant {
    /// Every variant, in table order (the portable reference first).
    pub fn all() -> impl Iterator<Item = DepthwiseVariant> {
        DEPTHWISE_KERNELS.iter().map(|k| k.variant)
    }

    pub fn kernel(self) -> &'static DepthwiseKernel {
        &DEPTHWISE_KERNELS[self as usize]
    }

    /// Whether this variant runs `p`'s shape.
    pub fn fits(self, p: &DepthwiseParams) -> bool {
        let vec4 = p.channels.is_multiple_of(4);
        match self.kernel().shapes {
            Shapes::Any => true,
            Shapes::Unrolled => vec4 && VEC4_SHAPES.contains(&(p.kernel, p.stride)),
            Shapes::Tiles => vec4 && p.kernel <= 5 && (1..=2).contains(&p.stride),
        }
    }

    /// The variant for the shape: the one forced where it fits, else the workgroup tiles on
    /// GPUs and the vec4 strips elsewhere, where they fit and the batch gives them at least
    /// [`MIN_STRIPS`] strips.
    pub fn choose(p: &DepthwiseParams, policy: VariantPolicy) -> DepthwiseVariant {
        let strips = policy.batch * p.out_height * p.out_width.div_ceil(4);
        let preferred = match policy.forced_depthwise {
            Some(v) => v,
            None if policy.workgroup_tiles => DepthwiseVariant::Tiled,
            None if strips < MIN_STRIPS => DepthwiseVariant::Scalar,
            None => DepthwiseVariant::Vec4,
        };
        [preferred, DepthwiseVariant::Vec4]
            .into_iter()
            .find(|v| v.fits(p))
            .unwrap_or(DepthwiseVariant::Scalar)
    }

    pub fn name(self) -> &'static str {
        self.kernel().row.name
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
        let kernel = self.variant.kernel();
        let mut constants = match kernel.shapes {
            Shapes::Any => Vec::new(),
            Shapes::Unrolled | Shapes::Tiles => {
                vec![("KERNEL", self.p.kernel), ("STRIDE", self.p.stride)]
            }
        };
        constants.push(self.act.constant());
        PipelineSpec {
            shader: kernel.row.shader,
            entry: kernel.row.entry,
            constants,
            bindings: kernel.row.bindings,
        }
    }

    fn uniform(&self, batch: Batch) -> Vec<u8> {
        bytes(&self.params(batch))
    }

    fn grid(&self, batch: Batch) -> Grid {
        let p = self.params(batch);
        match self.variant.kernel().cover {
            Cover::Strips => Grid::Tiles {
                x: p.channels / 4,
                y: (p.batch * p.out_height * p.out_width.div_ceil(4)).div_ceil(64),
            },
            Cover::Tiles => Grid::Tiles {
                x: (p.channels / 4).div_ceil(8),
                y: p.batch * p.out_height.div_ceil(4) * p.out_width.div_ceil(4),
            },
            Cover::Flat => Grid::Flat(p.batch * p.out_height * p.out_width * p.channels),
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
        DepthwiseVariant::all()
            .filter(|v| v.kernel().row.tuned_on(caps) && v.fits(&self.p))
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
    DepthwiseVariant::all()
        .map(|variant| Interface {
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

#[cfg(test)]
mod tests {
    use super::*;
    use DepthwiseVariant::{Scalar, Tiled, Vec4};

    #[test]
    fn few_strips_take_the_scalar_kernel_on_cpu_adapters() {
        let shape = |out_height, out_width| DepthwiseParams {
            out_height,
            out_width,
            channels: 1152,
            kernel: 5,
            stride: 1,
            ..Default::default()
        };
        let cpu = VariantPolicy::new(wgpu::DeviceType::Cpu, true, None);
        assert_eq!(DepthwiseVariant::choose(&shape(2, 3), cpu), Scalar);
        assert_eq!(DepthwiseVariant::choose(&shape(4, 6), cpu), Vec4);
        let batch_4 = VariantPolicy { batch: 4, ..cpu };
        assert_eq!(DepthwiseVariant::choose(&shape(2, 3), batch_4), Vec4);
        let forced = VariantPolicy {
            forced_depthwise: Some(Vec4),
            ..cpu
        };
        assert_eq!(DepthwiseVariant::choose(&shape(2, 3), forced), Vec4);
        let gpu = VariantPolicy::new(wgpu::DeviceType::DiscreteGpu, false, None);
        assert_eq!(DepthwiseVariant::choose(&shape(2, 3), gpu), Tiled);
    }
}
