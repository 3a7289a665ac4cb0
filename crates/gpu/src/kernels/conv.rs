//! `shaders/conv.wgsl`: dense k×k conv as an implicit GEMM, any stride and padding, the folded
//! BN, the residual add and the pipeline's activation fused (the ResNet backbones of §6).

use super::{
    bytes, f32_bytes, params, Act, Batch, Capabilities, Interface, KernelOp, ParamsLayout,
};
use crate::spec::{Access, Grid, PipelineSpec, Shader};

pub static SHADER: Shader = Shader {
    name: "conv",
    parts: &[include_str!("../../shaders/conv.wgsl")],
};

params! {
    ConvParams {
        batch: u32,
        height: u32,
        width: u32,
        in_ch: u32,
        out_height: u32,
        out_width: u32,
        out_ch: u32,
        kernel: u32,
        stride: u32,
        pad_top: u32,
        pad_left: u32,
        has_residual: u32,
    }
}

/// Buffers: x NHWC, weight [k, k, C_in, C_out], bias [C_out], residual (the output's shape),
/// out NHWC.
const SCALAR_BINDINGS: &[(u32, Access)] = &[
    (1, Access::Read),
    (2, Access::Read),
    (3, Access::Read),
    (4, Access::Read),
    (5, Access::ReadWrite),
];
const VEC4_BINDINGS: &[(u32, Access)] = &[
    (6, Access::Read),
    (7, Access::Read),
    (8, Access::Read),
    (9, Access::Read),
    (10, Access::ReadWrite),
];

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ConvVariant {
    /// Any shape: one output per invocation.
    Scalar,
    /// C_out a multiple of 8: 4 pixels × 8 channels per invocation, uniform weight loads.
    Vec4,
}

impl ConvVariant {
    pub const ALL: [ConvVariant; 2] = [ConvVariant::Scalar, ConvVariant::Vec4];

    pub fn fits(self, p: &ConvParams) -> bool {
        match self {
            ConvVariant::Scalar => true,
            ConvVariant::Vec4 => p.out_ch.is_multiple_of(8),
        }
    }

    /// The register-tiled variant wherever it fits (when the policy runs convs implicitly).
    pub fn choose(p: &ConvParams) -> ConvVariant {
        match ConvVariant::Vec4.fits(p) {
            true => ConvVariant::Vec4,
            false => ConvVariant::Scalar,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            ConvVariant::Scalar => "scalar",
            ConvVariant::Vec4 => "vec4",
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct ConvOp {
    /// `batch` is set per dispatch.
    pub p: ConvParams,
    pub act: Act,
    pub variant: ConvVariant,
}

impl ConvOp {
    fn params(&self, batch: Batch) -> ConvParams {
        ConvParams {
            batch: batch.images,
            ..self.p
        }
    }

    /// PyTorch's [out, in, k, k] as the kernel's [k, k, in, out].
    pub fn layout_weight(w: &[f32], out_ch: usize, in_ch: usize, k: usize) -> Vec<f32> {
        let mut t = vec![0.0; w.len()];
        for o in 0..out_ch {
            for i in 0..in_ch {
                for tap in 0..k * k {
                    t[(tap * in_ch + i) * out_ch + o] = w[(o * in_ch + i) * k * k + tap];
                }
            }
        }
        t
    }
}

impl KernelOp for ConvOp {
    fn family(&self) -> &'static str {
        "conv"
    }

    fn variant(&self) -> &'static str {
        self.variant.name()
    }

    fn pipeline(&self) -> PipelineSpec {
        let (entry, bindings) = match self.variant {
            ConvVariant::Scalar => ("conv", SCALAR_BINDINGS),
            ConvVariant::Vec4 => ("conv_vec4", VEC4_BINDINGS),
        };
        PipelineSpec {
            shader: &SHADER,
            entry,
            constants: vec![self.act.constant()],
            bindings,
        }
    }

    fn uniform(&self, batch: Batch) -> Vec<u8> {
        bytes(&self.params(batch))
    }

    fn grid(&self, batch: Batch) -> Grid {
        let p = self.params(batch);
        match self.variant {
            ConvVariant::Scalar => Grid::Flat(p.batch * p.out_height * p.out_width * p.out_ch),
            ConvVariant::Vec4 => Grid::Tiles {
                x: p.out_ch / 8,
                y: (p.batch * p.out_height * p.out_width.div_ceil(4)).div_ceil(64),
            },
        }
    }

    fn flops_per_image(&self) -> u64 {
        let p = &self.p;
        let outputs = (p.out_height * p.out_width * p.out_ch) as u64;
        2 * outputs * (p.kernel * p.kernel * p.in_ch) as u64
    }

    fn bytes_as_f32(&self, batch: Batch) -> u64 {
        let p = self.params(batch);
        let b = p.batch as u64;
        let input = b * (p.height * p.width * p.in_ch) as u64;
        let output = b * (p.out_height * p.out_width * p.out_ch) as u64;
        let weights = (p.kernel * p.kernel * p.in_ch * p.out_ch + p.out_ch) as u64;
        f32_bytes(input + output * (1 + p.has_residual as u64) + weights)
    }

    fn candidates(&self, _caps: Capabilities) -> Vec<Box<dyn KernelOp>> {
        ConvVariant::ALL
            .into_iter()
            .filter(|v| v.fits(&self.p))
            .map(|variant| -> Box<dyn KernelOp> {
                Box::new(ConvOp {
                    variant,
                    ..self.clone()
                })
            })
            .collect()
    }
}

/// Buffers: x NHWC, cols [B·pixels, K4].
const IM2COL_BINDINGS: &[(u32, Access)] = &[(11, Access::Read), (12, Access::ReadWrite)];
const IM2COL_VEC4_BINDINGS: &[(u32, Access)] = &[(13, Access::Read), (14, Access::ReadWrite)];

/// The conv's input as the GEMM's A: [pixels, K4] per image, K4 = k·k·C_in rounded up to a
/// multiple of 4 (zero columns), so the GEMM with [`ConvOp::layout_weight`]'s weight (zero rows
/// appended) and the fused epilogue is the conv. `has_residual` is unused.
#[derive(Clone, Debug, PartialEq)]
pub struct Im2colOp {
    pub p: ConvParams,
    /// One vec4 per invocation, lanes along the channels (GPUs: coalesced); else one tap's
    /// channel run per invocation (llvmpipe: index arithmetic once per run). C_in a multiple
    /// of 4 for either vec4 form.
    pub coalesced: bool,
}

impl Im2colOp {
    /// Columns of A: k·k·C_in rounded up to 4.
    pub fn columns(p: &ConvParams) -> u32 {
        (p.kernel * p.kernel * p.in_ch).div_ceil(4) * 4
    }

    /// Which entry point runs it, and how many invocations each (pixel, tap) gets.
    fn entry(&self) -> (&'static str, &'static [(u32, Access)], u32) {
        match (self.p.in_ch.is_multiple_of(4), self.coalesced) {
            (false, _) => ("im2col", IM2COL_BINDINGS, 1),
            (true, false) => ("im2col_vec4", IM2COL_VEC4_BINDINGS, 1),
            (true, true) => ("im2col_coalesced", IM2COL_VEC4_BINDINGS, self.p.in_ch / 4),
        }
    }
}

impl KernelOp for Im2colOp {
    fn family(&self) -> &'static str {
        "conv"
    }

    fn variant(&self) -> &'static str {
        self.entry().0
    }

    fn pipeline(&self) -> PipelineSpec {
        let (entry, bindings, _) = self.entry();
        PipelineSpec::plain(&SHADER, entry, bindings)
    }

    fn uniform(&self, batch: Batch) -> Vec<u8> {
        bytes(&ConvParams {
            batch: batch.images,
            ..self.p
        })
    }

    fn grid(&self, batch: Batch) -> Grid {
        let p = &self.p;
        let per_tap = self.entry().2;
        Grid::Flat(batch.images * p.out_height * p.out_width * p.kernel * p.kernel * per_tap)
    }

    fn bytes_as_f32(&self, batch: Batch) -> u64 {
        let p = &self.p;
        let b = batch.images as u64;
        let cols = b * (p.out_height * p.out_width * Im2colOp::columns(p)) as u64;
        f32_bytes(b * (p.height * p.width * p.in_ch) as u64 + cols)
    }

    /// Both vec4 forms write the same columns; which is faster is the adapter's to say.
    fn candidates(&self, _caps: Capabilities) -> Vec<Box<dyn KernelOp>> {
        if !self.p.in_ch.is_multiple_of(4) {
            return Vec::new();
        }
        [false, true]
            .into_iter()
            .map(|coalesced| -> Box<dyn KernelOp> {
                Box::new(Im2colOp {
                    coalesced,
                    ..self.clone()
                })
            })
            .collect()
    }
}

pub fn catalogue() -> Vec<Interface> {
    let mut all: Vec<Interface> = ConvVariant::ALL
        .iter()
        .map(|&variant| Interface {
            spec: ConvOp {
                p: ConvParams::default(),
                act: Act::Relu,
                variant,
            }
            .pipeline(),
            params: ParamsLayout::of::<ConvParams>(),
        })
        .collect();
    for (in_ch, coalesced) in [(3, false), (4, false), (4, true)] {
        all.push(Interface {
            spec: Im2colOp {
                p: ConvParams {
                    in_ch,
                    ..Default::default()
                },
                coalesced,
            }
            .pipeline(),
            params: ParamsLayout::of::<ConvParams>(),
        });
    }
    all
}
