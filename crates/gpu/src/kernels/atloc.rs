//! `shaders/atloc.wgsl`: AtLoc's attention core, softmax(φ·θᵀ)·g on one vector per image.

use super::{bytes, f32_bytes, params, Batch, Interface, KernelOp, ParamsLayout};
use crate::spec::{Access, Grid, PipelineSpec, Shader};

pub static SHADER: Shader = Shader {
    name: "atloc",
    parts: &[include_str!("../../shaders/atloc.wgsl")],
};

params! {
    AtLocParams {
        batch: u32,
        d: u32,
        _pad0: u32,
        _pad1: u32,
    }
}

/// Buffers: gtp [B, 3·d] (g, θ, φ), out [B, d].
const BINDINGS: &[(u32, Access)] = &[(1, Access::Read), (2, Access::ReadWrite)];

#[derive(Clone, Debug, PartialEq)]
pub struct AtLocOp {
    /// `batch` is set per dispatch; d = feat_dim / 8.
    pub p: AtLocParams,
}

impl AtLocOp {
    fn params(&self, batch: Batch) -> AtLocParams {
        AtLocParams {
            batch: batch.images,
            ..self.p
        }
    }
}

impl KernelOp for AtLocOp {
    fn family(&self) -> &'static str {
        "atloc"
    }

    fn variant(&self) -> &'static str {
        "row_per_invocation"
    }

    fn pipeline(&self) -> PipelineSpec {
        PipelineSpec::plain(&SHADER, "outer_attention", BINDINGS)
    }

    fn uniform(&self, batch: Batch) -> Vec<u8> {
        bytes(&self.params(batch))
    }

    fn grid(&self, batch: Batch) -> Grid {
        let p = self.params(batch);
        Grid::Flat(p.batch * p.d)
    }

    fn flops_per_image(&self) -> u64 {
        // The d×d outer product and its product with g.
        4 * (self.p.d * self.p.d) as u64
    }

    fn bytes_as_f32(&self, batch: Batch) -> u64 {
        let p = self.params(batch);
        f32_bytes(4 * (p.batch * p.d) as u64)
    }
}

pub fn catalogue() -> Vec<Interface> {
    vec![Interface {
        spec: AtLocOp {
            p: AtLocParams::default(),
        }
        .pipeline(),
        params: ParamsLayout::of::<AtLocParams>(),
    }]
}
