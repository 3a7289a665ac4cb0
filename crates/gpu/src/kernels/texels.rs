//! `shaders/texels.wgsl`: a buffer of vec4s copied into a texture, vec4 i to `texel_at(i)`, for
//! an entry point that reads its operand through `textureLoad` ([`Access::Texels`]). The
//! pipeline cache compiles it beside any such entry point, and binding one runs it first.

use super::{bytes, params, Batch, Interface, KernelOp, ParamsLayout};
use crate::pipeline::{Access, Grid, PipelineSpec, Shader};
use crate::Precision;

pub static SHADER: Shader = Shader {
    name: "texels",
    parts: &[include_str!("../../shaders/texels.wgsl")],
};

params! {
    TexelParams {
        vec4s: u32,
        _pad0: u32,
        _pad1: u32,
        _pad2: u32,
    }
}

/// Buffers: src [vec4s], then the rgba32float texture it fills.
const BINDINGS: &[(u32, Access)] = &[(1, Access::Read), (2, Access::TexelsOut)];

/// Copies `vec4s` vec4s, whatever the batch (it is made for the batch it stages).
#[derive(Clone, Debug, PartialEq)]
pub struct TexelCopyOp {
    pub vec4s: u32,
}

impl KernelOp for TexelCopyOp {
    fn family(&self) -> &'static str {
        "texels"
    }

    fn variant(&self) -> &'static str {
        "flat"
    }

    fn pipeline(&self) -> PipelineSpec {
        PipelineSpec::plain(&SHADER, "to_texels", BINDINGS)
    }

    fn uniform(&self, _batch: Batch) -> Vec<u8> {
        bytes(&TexelParams {
            vec4s: self.vec4s,
            ..Default::default()
        })
    }

    fn grid(&self, _batch: Batch) -> Grid {
        Grid::Flat(self.vec4s)
    }

    fn bytes_as_f32(&self, _batch: Batch) -> u64 {
        2 * 16 * self.vec4s as u64
    }

    /// The source in the stored precision, the texels always f32.
    fn bytes(&self, batch: Batch, precision: Precision) -> u64 {
        self.bytes_as_f32(batch) / 8 * (precision.bytes() as u64 + 4)
    }
}

pub fn catalogue() -> Vec<Interface> {
    vec![Interface {
        spec: TexelCopyOp { vec4s: 0 }.pipeline(),
        params: ParamsLayout::of::<TexelParams>(),
    }]
}
