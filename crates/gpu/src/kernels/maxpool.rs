//! `shaders/maxpool.wgsl`: max-pool with stride and padding (the ResNet stem's 3×3/2 pad 1).

use super::{bytes, f32_bytes, params, Batch, Interface, KernelOp, ParamsLayout};
use crate::spec::{Access, Grid, PipelineSpec, Shader};

pub static SHADER: Shader = Shader {
    name: "maxpool",
    parts: &[include_str!("../../shaders/maxpool.wgsl")],
};

params! {
    MaxPoolParams {
        batch: u32,
        height: u32,
        width: u32,
        channels: u32,
        out_height: u32,
        out_width: u32,
        kernel: u32,
        stride: u32,
        pad: u32,
        _pad0: u32,
        _pad1: u32,
        _pad2: u32,
    }
}

/// Buffers: x NHWC, out NHWC.
const BINDINGS: &[(u32, Access)] = &[(1, Access::Read), (2, Access::ReadWrite)];

#[derive(Clone, Debug, PartialEq)]
pub struct MaxPoolOp {
    /// `batch` is set per dispatch.
    pub p: MaxPoolParams,
}

impl MaxPoolOp {
    fn params(&self, batch: Batch) -> MaxPoolParams {
        MaxPoolParams {
            batch: batch.images,
            ..self.p
        }
    }
}

impl KernelOp for MaxPoolOp {
    fn family(&self) -> &'static str {
        "maxpool"
    }

    fn variant(&self) -> &'static str {
        "element_per_invocation"
    }

    fn pipeline(&self) -> PipelineSpec {
        PipelineSpec::plain(&SHADER, "max_pool", BINDINGS)
    }

    fn uniform(&self, batch: Batch) -> Vec<u8> {
        bytes(&self.params(batch))
    }

    fn grid(&self, batch: Batch) -> Grid {
        let p = self.params(batch);
        Grid::Flat(p.batch * p.out_height * p.out_width * p.channels)
    }

    fn bytes_as_f32(&self, batch: Batch) -> u64 {
        let p = self.params(batch);
        let per_image = (p.height * p.width + p.out_height * p.out_width) * p.channels;
        f32_bytes(p.batch as u64 * per_image as u64)
    }
}

pub fn catalogue() -> Vec<Interface> {
    vec![Interface {
        spec: MaxPoolOp {
            p: MaxPoolParams::default(),
        }
        .pipeline(),
        params: ParamsLayout::of::<MaxPoolParams>(),
    }]
}
