//! `shaders/stem.wgsl`: the dense 3×3 stem conv (3 → 32 channels) with folded BN and the
//! pipeline's activation.

use super::{bytes, f32_bytes, params, Act, Batch, Interface, KernelOp, ParamsLayout};
use crate::spec::{Access, Grid, PipelineSpec, Shader};

pub static SHADER: Shader = Shader {
    name: "stem",
    parts: &[include_str!("../../shaders/stem.wgsl")],
};

/// The shape the shader is written for (`TAPS`, `IN`, `OUT4` there).
pub const KERNEL: usize = 3;
pub const IN_CHANNELS: usize = 3;
pub const OUT_CHANNELS: usize = 32;

params! {
    StemParams {
        batch: u32,
        height: u32,
        width: u32,
        out_height: u32,
        out_width: u32,
        stride: u32,
        pad_top: u32,
        pad_left: u32,
    }
}

/// Buffers: x NHWC, weight [k, k, in, out] and bias [out] (uniform buffers), out NHWC.
const BINDINGS: &[(u32, Access)] = &[
    (1, Access::Read),
    (2, Access::Uniform),
    (3, Access::Uniform),
    (4, Access::ReadWrite),
];

#[derive(Clone, Debug, PartialEq)]
pub struct StemOp {
    /// `batch` is set per dispatch.
    pub p: StemParams,
    pub act: Act,
}

impl StemOp {
    fn params(&self, batch: Batch) -> StemParams {
        StemParams {
            batch: batch.images,
            ..self.p
        }
    }

    /// PyTorch's [out, in, k, k] as the kernel's [k, k, in, out].
    pub fn layout_weight(w: &[f32]) -> Vec<f32> {
        let (out_ch, in_ch, k) = (OUT_CHANNELS, IN_CHANNELS, KERNEL);
        let mut t = vec![0.0; w.len()];
        for o in 0..out_ch {
            for i in 0..in_ch {
                for ky in 0..k {
                    for kx in 0..k {
                        t[((ky * k + kx) * in_ch + i) * out_ch + o] =
                            w[((o * in_ch + i) * k + ky) * k + kx];
                    }
                }
            }
        }
        t
    }
}

impl KernelOp for StemOp {
    fn family(&self) -> &'static str {
        "stem"
    }

    fn variant(&self) -> &'static str {
        "2px_x_32ch"
    }

    fn pipeline(&self) -> PipelineSpec {
        PipelineSpec {
            shader: &SHADER,
            entry: "stem_conv",
            constants: vec![self.act.constant()],
            bindings: BINDINGS,
        }
    }

    fn uniform(&self, batch: Batch) -> Vec<u8> {
        bytes(&self.params(batch))
    }

    fn grid(&self, batch: Batch) -> Grid {
        let p = self.params(batch);
        Grid::Flat(p.batch * p.out_height * p.out_width.div_ceil(2))
    }

    fn flops_per_image(&self) -> u64 {
        let p = &self.p;
        2 * (p.out_height * p.out_width) as u64
            * (OUT_CHANNELS * KERNEL * KERNEL * IN_CHANNELS) as u64
    }

    fn bytes_as_f32(&self, batch: Batch) -> u64 {
        let p = self.params(batch);
        let b = p.batch as u64;
        let input = b * (p.height * p.width) as u64 * IN_CHANNELS as u64;
        let output = b * (p.out_height * p.out_width) as u64 * OUT_CHANNELS as u64;
        let weights = (KERNEL * KERNEL * IN_CHANNELS * OUT_CHANNELS + OUT_CHANNELS) as u64;
        f32_bytes(input + weights + output)
    }
}

pub fn catalogue() -> Vec<Interface> {
    vec![Interface {
        spec: StemOp {
            p: StemParams::default(),
            act: Act::Silu,
        }
        .pipeline(),
        params: ParamsLayout::of::<StemParams>(),
    }]
}
