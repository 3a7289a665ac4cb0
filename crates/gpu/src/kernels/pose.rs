//! `shaders/pose.wgsl`: the head outputs to the final [B, 7] poses (§3's output pose).

use super::{bytes, f32_bytes, params, Batch, Interface, KernelOp, ParamsLayout};
use crate::spec::{Access, Grid, PipelineSpec, Shader};

pub static SHADER: Shader = Shader {
    name: "pose",
    parts: &[include_str!("../../shaders/pose.wgsl")],
};

params! {
    PoseParams {
        batch: u32,
        /// 0: quaternion (4 outputs), 1: log quaternion (3 outputs).
        log_quaternion: u32,
        _pad0: u32,
        _pad1: u32,
        position_mean: [f32; 4],
        position_std: [f32; 4],
    }
}

/// Buffers: position [B, 3], rotation [B, 4 or 3], out [B, 7].
const BINDINGS: &[(u32, Access)] = &[(1, Access::Read), (2, Access::Read), (3, Access::ReadWrite)];

#[derive(Clone, Debug, PartialEq)]
pub struct PoseOp {
    /// `batch` is set per dispatch.
    pub p: PoseParams,
}

impl PoseOp {
    fn params(&self, batch: Batch) -> PoseParams {
        PoseParams {
            batch: batch.images,
            ..self.p
        }
    }
}

impl KernelOp for PoseOp {
    fn family(&self) -> &'static str {
        "pose"
    }

    fn always_f32(&self) -> bool {
        true
    }

    fn variant(&self) -> &'static str {
        "pose_per_invocation"
    }

    fn pipeline(&self) -> PipelineSpec {
        PipelineSpec::plain(&SHADER, "pose", BINDINGS)
    }

    fn uniform(&self, batch: Batch) -> Vec<u8> {
        bytes(&self.params(batch))
    }

    fn grid(&self, batch: Batch) -> Grid {
        Grid::Flat(batch.images)
    }

    fn bytes_as_f32(&self, batch: Batch) -> u64 {
        f32_bytes(14 * batch.images as u64)
    }
}

pub fn catalogue() -> Vec<Interface> {
    vec![Interface {
        spec: PoseOp {
            p: PoseParams::default(),
        }
        .pipeline(),
        params: ParamsLayout::of::<PoseParams>(),
    }]
}
