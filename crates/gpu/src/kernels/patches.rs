//! `shaders/patches.wgsl`: Patch-First's rearrangement of the feature map into patch tokens.

use super::{bytes, f32_bytes, params, Batch, Interface, KernelOp, ParamsLayout};
use crate::spec::{Access, Grid, PipelineSpec, Shader};

pub static SHADER: Shader = Shader {
    name: "patches",
    parts: &[include_str!("../../shaders/patches.wgsl")],
};

params! {
    PatchParams {
        batch: u32,
        height: u32,
        width: u32,
        channels: u32,
        patch_h: u32,
        patch_w: u32,
        _pad0: u32,
        _pad1: u32,
    }
}

/// Buffers: x NHWC [h, w, C], out [N, p1·p2·C].
const BINDINGS: &[(u32, Access)] = &[(1, Access::Read), (2, Access::ReadWrite)];

#[derive(Clone, Debug, PartialEq)]
pub struct PatchOp {
    /// `batch` is set per dispatch; height and width are multiples of the patch sides.
    pub p: PatchParams,
}

impl PatchOp {
    fn params(&self, batch: Batch) -> PatchParams {
        PatchParams {
            batch: batch.images,
            ..self.p
        }
    }
}

impl KernelOp for PatchOp {
    fn family(&self) -> &'static str {
        "patches"
    }

    fn variant(&self) -> &'static str {
        "gather"
    }

    fn pipeline(&self) -> PipelineSpec {
        PipelineSpec::plain(&SHADER, "patches", BINDINGS)
    }

    fn uniform(&self, batch: Batch) -> Vec<u8> {
        bytes(&self.params(batch))
    }

    fn grid(&self, batch: Batch) -> Grid {
        let p = self.params(batch);
        Grid::Flat(p.batch * p.height * p.width * p.channels)
    }

    fn bytes_as_f32(&self, batch: Batch) -> u64 {
        let p = self.params(batch);
        f32_bytes(2 * (p.batch * p.height * p.width * p.channels) as u64)
    }
}

pub fn catalogue() -> Vec<Interface> {
    vec![Interface {
        spec: PatchOp {
            p: PatchParams::default(),
        }
        .pipeline(),
        params: ParamsLayout::of::<PatchParams>(),
    }]
}
