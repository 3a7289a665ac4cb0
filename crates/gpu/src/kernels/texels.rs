//! `shaders/texels.wgsl`: a buffer of vec4s copied into a texture, vec4 i to `texel_at(i)`, for
//! an entry point that reads its operand through `textureLoad` ([`Access::Texels`]). The
//! copy is bound with such an entry point ([`texel_input`]) and dispatched right before it.

use super::{bytes, params, Batch, Interface, KernelOp, ParamsLayout};
use crate::context::GpuContext;
use crate::pipeline::{Pipeline, Pipelines, TexelInput};
use crate::spec::{Access, Grid, PipelineSpec, Shader};
use crate::texels::Texels;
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

/// The copy of the first `vec4s` vec4s of a buffer stored in `precision` into `texels`, for a
/// pipeline that reads that buffer through them.
pub fn texel_input<'a>(
    ctx: &GpuContext,
    pipelines: &Pipelines,
    texels: &'a Texels,
    vec4s: u32,
    precision: Precision,
) -> TexelInput<'a> {
    assert!(vec4s as u64 <= texels.vec4s, "texels too small");
    let op = TexelCopyOp { vec4s };
    TexelInput {
        texels,
        copy: pipelines.get(ctx, &op.pipeline(), precision),
        params: ctx.uniform("texels", &op.uniform(Batch::of(1))),
        grid: op.grid(Batch::of(1)),
    }
}

/// A texture for the whole buffer `pipeline` reads through one (`precision` numbers), and how
/// many vec4s that is; None for a pipeline that reads none.
pub fn texels_for(
    ctx: &GpuContext,
    pipeline: &Pipeline,
    buffers: &[&wgpu::Buffer],
    precision: Precision,
) -> thermalloc_core::Result<Option<(Texels, u32)>> {
    let Some(i) = pipeline.texel_binding() else {
        return Ok(None);
    };
    let vec4s = buffers[i].size() / (4 * precision.bytes() as u64);
    Ok(Some((Texels::new(ctx, vec4s)?, vec4s as u32)))
}
