//! `shaders/layernorm.wgsl`: LayerNorm over token rows (eps 1e-5, weight and bias).

use super::{bytes, f32_bytes, params, Batch, Interface, KernelOp, ParamsLayout};
use crate::spec::{Access, Grid, PipelineSpec, Shader};

pub static SHADER: Shader = Shader {
    name: "layernorm",
    parts: &[include_str!("../../shaders/layernorm.wgsl")],
};

params! {
    LayerNormParams {
        rows: u32,
        dim: u32,
        /// layernorm_add: rows of the per-image table added after the norm.
        residual_rows: u32,
        _pad1: u32,
    }
}

/// Buffers: x [rows, dim], gamma, beta, out; and with an add, the table [residual_rows, dim].
const BINDINGS: &[(u32, Access)] = &[
    (1, Access::Read),
    (2, Access::Read),
    (3, Access::Read),
    (4, Access::ReadWrite),
];
const ADD_BINDINGS: &[(u32, Access)] = &[
    (1, Access::Read),
    (2, Access::Read),
    (3, Access::Read),
    (4, Access::ReadWrite),
    (5, Access::Read),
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
        match self.p.residual_rows {
            0 => "row_per_invocation",
            _ => "row_per_invocation_add",
        }
    }

    fn pipeline(&self) -> PipelineSpec {
        match self.p.residual_rows {
            0 => PipelineSpec::plain(&SHADER, "layernorm", BINDINGS),
            _ => PipelineSpec::plain(&SHADER, "layernorm_add", ADD_BINDINGS),
        }
    }

    fn uniform(&self, batch: Batch) -> Vec<u8> {
        bytes(&self.params(batch))
    }

    fn grid(&self, batch: Batch) -> Grid {
        Grid::Flat(self.params(batch).rows)
    }

    fn bytes_as_f32(&self, batch: Batch) -> u64 {
        let p = self.params(batch);
        f32_bytes(2 * (p.rows * p.dim) as u64 + 2 * p.dim as u64)
    }
}

pub fn catalogue() -> Vec<Interface> {
    [0, 1]
        .into_iter()
        .map(|residual_rows| Interface {
            spec: LayerNormOp {
                p: LayerNormParams {
                    residual_rows,
                    ..Default::default()
                },
            }
            .pipeline(),
            params: ParamsLayout::of::<LayerNormParams>(),
        })
        .collect()
}
