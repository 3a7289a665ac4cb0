//! `shaders/layernorm.wgsl`: LayerNorm over token rows (eps 1e-5, weight and bias).

use super::{bytes, f32_bytes, params, Batch, Interface, KernelOp, ParamsLayout};
use crate::gpu::pipeline::{Access, Grid, PipelineSpec, Shader};

pub static SHADER: Shader = Shader {
    name: "layernorm",
    parts: &[include_str!("../../../shaders/layernorm.wgsl")],
};

params! {
    LayerNormParams {
        rows: u32,
        dim: u32,
        _pad0: u32,
        _pad1: u32,
    }
}

/// Buffers: x [rows, dim], gamma, beta, out.
const BINDINGS: &[(u32, Access)] = &[
    (1, Access::Read),
    (2, Access::Read),
    (3, Access::Read),
    (4, Access::ReadWrite),
];

#[derive(Clone, Debug, PartialEq)]
pub struct LayerNormOp {
    /// `rows` per image; the batch multiplies it.
    pub p: LayerNormParams,
}

impl LayerNormOp {
    fn params(&self, batch: Batch) -> LayerNormParams {
        LayerNormParams {
            rows: self.p.rows * batch.images,
            ..self.p
        }
    }
}

impl KernelOp for LayerNormOp {
    fn family(&self) -> &'static str {
        "layernorm"
    }

    fn variant(&self) -> &'static str {
        "row_per_invocation"
    }

    fn pipeline(&self) -> PipelineSpec {
        PipelineSpec::plain(&SHADER, "layernorm", BINDINGS)
    }

    fn uniform(&self, batch: Batch) -> Vec<u8> {
        bytes(&self.params(batch))
    }

    fn grid(&self, batch: Batch) -> Grid {
        Grid::Flat(self.params(batch).rows)
    }

    fn bytes(&self, batch: Batch) -> u64 {
        let p = self.params(batch);
        f32_bytes(2 * (p.rows * p.dim) as u64 + 2 * p.dim as u64)
    }
}

pub fn catalogue() -> Vec<Interface> {
    vec![Interface {
        spec: LayerNormOp {
            p: LayerNormParams::default(),
        }
        .pipeline(),
        params: ParamsLayout::of::<LayerNormParams>(),
    }]
}
