//! `shaders/pooling.wgsl`: the mean over the N tokens.

use super::{bytes, f32_bytes, params, Batch, Interface, KernelOp, ParamsLayout};
use crate::spec::{Access, Grid, PipelineSpec, Shader};

pub static SHADER: Shader = Shader {
    name: "pooling",
    parts: &[include_str!("../../shaders/pooling.wgsl")],
};

params! {
    PoolParams {
        batch: u32,
        tokens: u32,
        dim: u32,
        _pad0: u32,
    }
}

/// Buffers: x [B, N, dim], out [B, dim].
const BINDINGS: &[(u32, Access)] = &[(1, Access::Read), (2, Access::ReadWrite)];

#[derive(Clone, Debug, PartialEq)]
pub struct PoolOp {
    /// `batch` is set per dispatch.
    pub p: PoolParams,
}

impl PoolOp {
    fn params(&self, batch: Batch) -> PoolParams {
        PoolParams {
            batch: batch.images,
            ..self.p
        }
    }
}

impl KernelOp for PoolOp {
    fn family(&self) -> &'static str {
        "pooling"
    }

    fn variant(&self) -> &'static str {
        "column_per_invocation"
    }

    fn pipeline(&self) -> PipelineSpec {
        PipelineSpec::plain(&SHADER, "token_mean", BINDINGS)
    }

    fn uniform(&self, batch: Batch) -> Vec<u8> {
        bytes(&self.params(batch))
    }

    fn grid(&self, batch: Batch) -> Grid {
        let p = self.params(batch);
        Grid::Flat(p.batch * p.dim)
    }

    fn bytes_as_f32(&self, batch: Batch) -> u64 {
        let p = self.params(batch);
        f32_bytes((p.batch * p.dim) as u64 * (p.tokens as u64 + 1))
    }
}

pub fn catalogue() -> Vec<Interface> {
    vec![Interface {
        spec: PoolOp {
            p: PoolParams::default(),
        }
        .pipeline(),
        params: ParamsLayout::of::<PoolParams>(),
    }]
}
