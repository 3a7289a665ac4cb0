//! `shaders/peaks.wgsl`: the microbenchmarks behind [`crate::peaks`], one op per limit —
//! multiply-add chains, a buffer copy, texture loads, an empty dispatch. Their outputs are
//! exact, so the tests check them against a CPU reference like any other kernel's.

use super::{bytes, params, Batch, Interface, KernelOp, ParamsLayout};
use crate::spec::{Access, Grid, PipelineSpec, Shader};

pub static SHADER: Shader = Shader {
    name: "peaks",
    parts: &[include_str!("../../shaders/peaks.wgsl")],
};

params! {
    PeakParams {
        count: u32,
        iterations: u32,
        scale: f32,
        step: f32,
    }
}

/// FLOPs of one iteration of one invocation's chains: 8 vec4 multiply-adds.
pub const FLOPS_PER_ITERATION: u64 = 8 * 4 * 2;

/// What a peak op measures.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PeakKind {
    /// `count` invocations each run `iterations` steps of x ← x·scale + step on 8 vec4
    /// chains; buffers: dst [count vec4s].
    Fma { scale: f32, step: f32 },
    /// dst[i] = src[i] for `count` vec4s; buffers: src, dst.
    Copy,
    /// `count` invocations each sum `iterations` texels, `count` apart; buffers: the vec4s
    /// read through a texture, dst [count vec4s].
    TextureLoads,
    /// One workgroup that writes nothing; buffers: dst.
    Empty,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PeakOp {
    pub kind: PeakKind,
    pub count: u32,
    pub iterations: u32,
}

const FMA_BINDINGS: &[(u32, Access)] = &[(2, Access::ReadWrite)];
const COPY_BINDINGS: &[(u32, Access)] = &[(1, Access::Read), (2, Access::ReadWrite)];
const TEXTURE_BINDINGS: &[(u32, Access)] = &[(3, Access::Texels), (2, Access::ReadWrite)];

impl PeakOp {
    pub fn fma(invocations: u32, iterations: u32, scale: f32, step: f32) -> PeakOp {
        PeakOp {
            kind: PeakKind::Fma { scale, step },
            count: invocations,
            iterations,
        }
    }

    pub fn copy(vec4s: u32) -> PeakOp {
        PeakOp {
            kind: PeakKind::Copy,
            count: vec4s,
            iterations: 0,
        }
    }

    pub fn texture_loads(invocations: u32, per_invocation: u32) -> PeakOp {
        PeakOp {
            kind: PeakKind::TextureLoads,
            count: invocations,
            iterations: per_invocation,
        }
    }

    pub fn empty() -> PeakOp {
        PeakOp {
            kind: PeakKind::Empty,
            count: 0,
            iterations: 0,
        }
    }
}

impl KernelOp for PeakOp {
    fn family(&self) -> &'static str {
        "peaks"
    }

    fn variant(&self) -> &'static str {
        "flat"
    }

    fn pipeline(&self) -> PipelineSpec {
        let (entry, bindings) = match self.kind {
            PeakKind::Fma { .. } => ("fma_chains", FMA_BINDINGS),
            PeakKind::Copy => ("copy_vec4s", COPY_BINDINGS),
            PeakKind::TextureLoads => ("texture_loads", TEXTURE_BINDINGS),
            PeakKind::Empty => ("empty_dispatch", FMA_BINDINGS),
        };
        PipelineSpec::plain(&SHADER, entry, bindings)
    }

    fn uniform(&self, _batch: Batch) -> Vec<u8> {
        let (scale, step) = match self.kind {
            PeakKind::Fma { scale, step } => (scale, step),
            _ => (0.0, 0.0),
        };
        bytes(&PeakParams {
            count: self.count,
            iterations: self.iterations,
            scale,
            step,
        })
    }

    fn grid(&self, _batch: Batch) -> Grid {
        Grid::Flat(self.count.max(1))
    }

    fn flops_per_image(&self) -> u64 {
        match self.kind {
            PeakKind::Fma { .. } => {
                self.count as u64 * self.iterations as u64 * FLOPS_PER_ITERATION
            }
            _ => 0,
        }
    }

    /// What the benchmark divides by its time: the vec4s read and written (the texels as
    /// rgba32float).
    fn bytes_as_f32(&self, _batch: Batch) -> u64 {
        let vec4s = self.count as u64;
        16 * match self.kind {
            PeakKind::Fma { .. } => vec4s,
            PeakKind::Copy => 2 * vec4s,
            PeakKind::TextureLoads => vec4s * (self.iterations as u64 + 1),
            PeakKind::Empty => 0,
        }
    }
}

pub fn catalogue() -> Vec<Interface> {
    [
        PeakOp::fma(0, 0, 1.0, 0.0),
        PeakOp::copy(0),
        PeakOp::texture_loads(0, 0),
        PeakOp::empty(),
    ]
    .iter()
    .map(|op| Interface {
        spec: op.pipeline(),
        params: ParamsLayout::of::<PeakParams>(),
    })
    .collect()
}
