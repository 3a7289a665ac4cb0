//! `shaders/mbconv.wgsl`: an MBConv block's expand 1×1 → depthwise k×k → SE channel sums in
//! one dispatch, the expanded activation kept in the invocation's or the workgroup's memory for
//! a tile of output pixels and its halo, so that it never goes to memory; and the pool of those
//! sums into the SE mean. The SE excitation and the gated project GEMM follow as unfused.

use super::depthwise::DepthwiseParams;
use super::{
    bytes, f32_bytes, params, Batch, Capabilities, Interface, KernelOp, ParamsLayout, VariantRow,
};
use crate::spec::{Access, Grid, PipelineSpec, Shader};

pub static SHADER: Shader = Shader {
    name: "mbconv",
    parts: &[include_str!("../../shaders/mbconv.wgsl")],
};

params! {
    MbConvParams {
        batch: u32,
        height: u32,
        width: u32,
        in_channels: u32,
        /// The expanded channels.
        channels: u32,
        out_height: u32,
        out_width: u32,
        pad_top: u32,
        pad_left: u32,
        /// The 4×4 output quadrants the sums are kept per.
        quads_y: u32,
        quads_x: u32,
        _pad0: u32,
    }
}

/// Output pixels per side of the quadrants the sums are kept per (`QUAD`).
const QUAD: u32 = 4;
/// The pixels variant's widest input window: 22² pixels × 2 channel groups fill the shader's
/// `tile_memory` (1024 vec4s, 16 KiB).
const PIXELS_MAX_SIDE: u32 = 22;

/// Buffers of the fused front: x NHWC, expand weight [Cin, E], expand bias [E], depthwise
/// weight [k·k, E], depthwise bias [E], the quadrants' sums (f32), out NHWC (last: what the
/// tuner compares).
const FRONT_BINDINGS: &[(u32, Access)] = &[
    (1, Access::Read),
    (2, Access::Read),
    (3, Access::Read),
    (4, Access::Read),
    (5, Access::Read),
    (6, Access::ReadWrite),
    (7, Access::ReadWrite),
];
/// Buffers of the pool: the sums, pooled [B, E].
const POOL_BINDINGS: &[(u32, Access)] = &[(8, Access::Read), (9, Access::ReadWrite)];

/// Which fused kernel an op runs: a row of [`MBCONV_KERNELS`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MbConvVariant {
    Pixels,
    Tiled,
}

/// One fused MBConv variant: a WGSL entry point and what the engine, the tuner, the profiles
/// and the tests know of it.
pub struct MbConvKernel {
    pub variant: MbConvVariant,
    pub row: VariantRow,
    /// Channel groups of 4 per workgroup.
    groups: u32,
}

pub static MBCONV_KERNELS: [MbConvKernel; 2] = [
    MbConvKernel {
        variant: MbConvVariant::Pixels,
        row: VariantRow {
            name: "pixels",
            summary: "for llvmpipe: lanes take pixels, a workgroup 8 channels (uniform weight \
                      loads); output tiles of 8 to 20 a side, the largest whose window fits \
                      workgroup memory",
            shader: &SHADER,
            entry: "mbconv_pixels",
            bindings: FRONT_BINDINGS,
            subgroups: false,
            tuned_on_cpu: true,
        },
        groups: 2,
    },
    MbConvKernel {
        variant: MbConvVariant::Tiled,
        row: VariantRow {
            name: "tiled",
            summary: "for GPUs: a 4×4 output tile of 32 channels per workgroup of 128, the \
                      expanded tile and its halo in workgroup memory, coalesced weight loads",
            shader: &SHADER,
            entry: "mbconv_tiled",
            bindings: FRONT_BINDINGS,
            subgroups: false,
            tuned_on_cpu: false,
        },
        groups: 8,
    },
];

impl MbConvVariant {
    /// Every variant, in table order (the portable reference first).
    pub fn all() -> impl Iterator<Item = MbConvVariant> {
        MBCONV_KERNELS.iter().map(|k| k.variant)
    }

    pub fn kernel(self) -> &'static MbConvKernel {
        &MBCONV_KERNELS[self as usize]
    }

    pub fn name(self) -> &'static str {
        self.kernel().row.name
    }

    /// The 4×4 workgroup tiles on GPUs, the pixels variant elsewhere.
    pub fn for_policy(workgroup_tiles: bool) -> MbConvVariant {
        match workgroup_tiles {
            true => MbConvVariant::Tiled,
            false => MbConvVariant::Pixels,
        }
    }

    /// Output pixels per side of a workgroup's tile, a multiple of the quadrant: the pixels
    /// variant's is the largest whose input window fits its workgroup memory.
    pub fn tile(self, kernel: u32, stride: u32) -> u32 {
        match self {
            MbConvVariant::Pixels => ((PIXELS_MAX_SIDE - kernel) / stride + 1) / QUAD * QUAD,
            MbConvVariant::Tiled => QUAD,
        }
    }
}

/// An MBConv block's shape as the fused kernels see it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MbConvShape {
    pub p: MbConvParams,
    pub kernel: u32,
    pub stride: u32,
}

impl MbConvShape {
    /// The params with the quadrant counts filled in from the output size.
    pub fn new(mut p: MbConvParams, kernel: u32, stride: u32) -> MbConvShape {
        p.quads_y = p.out_height.div_ceil(QUAD);
        p.quads_x = p.out_width.div_ceil(QUAD);
        MbConvShape { p, kernel, stride }
    }

    /// Whether the fused kernels run it: channel counts multiples of 4, kernel ≤ 5, stride
    /// ≤ 2 (every expanding block of B0).
    pub fn fits(&self) -> bool {
        let p = &self.p;
        p.in_channels.is_multiple_of(4)
            && p.channels.is_multiple_of(4)
            && (1..=5).contains(&self.kernel)
            && (1..=2).contains(&self.stride)
    }

    /// The depthwise conv this front computes, as the unfused front's depthwise op runs it.
    pub fn depthwise_params(&self) -> DepthwiseParams {
        let p = &self.p;
        DepthwiseParams {
            batch: p.batch,
            height: p.height,
            width: p.width,
            channels: p.channels,
            out_height: p.out_height,
            out_width: p.out_width,
            kernel: self.kernel,
            stride: self.stride,
            pad_top: p.pad_top,
            pad_left: p.pad_left,
            ..Default::default()
        }
    }

    /// Floats of the sums per image: one row of E per output quadrant.
    pub fn sums_per_image(&self) -> usize {
        (self.p.quads_y * self.p.quads_x * self.p.channels) as usize
    }

    fn params(&self, batch: Batch) -> MbConvParams {
        MbConvParams {
            batch: batch.images,
            ..self.p
        }
    }
}

/// The two steps, each an op.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MbConvStage {
    /// Expand → depthwise → sums, in a variant.
    Front(MbConvVariant),
    /// The sums → the SE mean.
    Pool,
}

#[derive(Clone, Debug, PartialEq)]
pub struct MbConvOp {
    /// `batch` is set per dispatch.
    pub shape: MbConvShape,
    pub stage: MbConvStage,
}

impl KernelOp for MbConvOp {
    fn family(&self) -> &'static str {
        "mbconv"
    }

    fn variant(&self) -> &'static str {
        match self.stage {
            MbConvStage::Front(v) => v.name(),
            MbConvStage::Pool => "pool",
        }
    }

    fn pipeline(&self) -> PipelineSpec {
        match self.stage {
            MbConvStage::Front(v) => PipelineSpec {
                shader: &SHADER,
                entry: v.kernel().row.entry,
                constants: vec![
                    ("KERNEL", self.shape.kernel),
                    ("STRIDE", self.shape.stride),
                    ("TILE", v.tile(self.shape.kernel, self.shape.stride)),
                ],
                bindings: v.kernel().row.bindings,
            },
            MbConvStage::Pool => PipelineSpec::plain(&SHADER, "mbconv_pool", POOL_BINDINGS),
        }
    }

    fn uniform(&self, batch: Batch) -> Vec<u8> {
        bytes(&self.shape.params(batch))
    }

    fn grid(&self, batch: Batch) -> Grid {
        let p = self.shape.params(batch);
        match self.stage {
            MbConvStage::Front(v) => {
                let tile = v.tile(self.shape.kernel, self.shape.stride);
                Grid::Tiles {
                    x: (p.channels / 4).div_ceil(v.kernel().groups),
                    y: p.batch * p.out_height.div_ceil(tile) * p.out_width.div_ceil(tile),
                }
            }
            MbConvStage::Pool => Grid::Flat(p.batch * p.channels),
        }
    }

    /// The block's expand and depthwise multiply-adds, as the cost model counts them; the halo
    /// the kernels recompute is not counted.
    fn flops_per_image(&self) -> u64 {
        let p = &self.shape.p;
        match self.stage {
            MbConvStage::Front(_) => {
                let expand = (p.height * p.width) as u64 * (p.in_channels * p.channels) as u64;
                let taps = (self.shape.kernel * self.shape.kernel) as u64;
                let depthwise = (p.out_height * p.out_width * p.channels) as u64 * taps;
                2 * (expand + depthwise)
            }
            MbConvStage::Pool => 0,
        }
    }

    fn bytes_as_f32(&self, batch: Batch) -> u64 {
        let p = self.shape.params(batch);
        let (b, c) = (p.batch as u64, p.channels as u64);
        let sums = b * self.shape.sums_per_image() as u64;
        f32_bytes(match self.stage {
            MbConvStage::Front(_) => {
                let input = b * (p.height * p.width * p.in_channels) as u64;
                let output = b * (p.out_height * p.out_width) as u64 * c;
                let taps = (self.shape.kernel * self.shape.kernel) as u64;
                let weights = (p.in_channels as u64 + 1 + taps + 1) * c;
                input + weights + sums + output
            }
            MbConvStage::Pool => sums + b * c,
        })
    }

    fn candidates(&self, caps: Capabilities) -> Vec<Box<dyn KernelOp>> {
        let MbConvStage::Front(_) = self.stage else {
            return Vec::new();
        };
        let variants: Vec<MbConvVariant> = MbConvVariant::all()
            .filter(|v| v.kernel().row.tuned_on(caps))
            .collect();
        // One variant the adapter would time is nothing to choose.
        if variants.len() < 2 {
            return Vec::new();
        }
        (variants.into_iter())
            .map(|v| -> Box<dyn KernelOp> {
                Box::new(MbConvOp {
                    stage: MbConvStage::Front(v),
                    ..self.clone()
                })
            })
            .collect()
    }
}

pub fn catalogue() -> Vec<Interface> {
    let shape = MbConvShape::new(MbConvParams::default(), 3, 1);
    MbConvVariant::all()
        .map(MbConvStage::Front)
        .chain([MbConvStage::Pool])
        .map(|stage| Interface {
            spec: MbConvOp { shape, stage }.pipeline(),
            params: ParamsLayout::of::<MbConvParams>(),
        })
        .collect()
}
