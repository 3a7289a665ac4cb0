//! `shaders/squeeze_excite.wgsl`: SE mean, reduce (+SiLU) and expand (+sigmoid) to the gate
//! the project GEMM applies; reduce and expand fused into one dispatch (excite) where the
//! squeeze width fits in workgroup memory.

use super::{bytes, f32_bytes, params, Batch, Interface, KernelOp, ParamsLayout};
use crate::spec::{Access, Grid, PipelineSpec, Shader};

pub static SHADER: Shader = Shader {
    name: "squeeze_excite",
    parts: &[include_str!("../../shaders/squeeze_excite.wgsl")],
};

params! {
    SeParams {
        batch: u32,
        pixels: u32,
        channels: u32,
        squeeze: u32,
    }
}

/// The three steps, each an entry point.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SeStage {
    /// x NHWC → pooled [B, C].
    Mean,
    /// The same for GPUs: a workgroup of 256 per (image, 64 channels), partial sums reduced
    /// in workgroup memory.
    MeanTiled,
    /// pooled, w1 [S, C], b1 → hidden [B, S].
    Reduce,
    /// hidden, w2 [C, S], b2 → gate [B, C].
    Expand,
    /// Reduce then expand in one workgroup per image: pooled, w1, b1, w2, b2 → gate.
    Excite,
}

/// The widest squeeze `Excite` holds in workgroup memory (`SE_MAX_SQUEEZE`; B0's is 48).
pub const MAX_EXCITE_SQUEEZE: u32 = 256;

impl SeStage {
    pub const ALL: [SeStage; 5] = [
        SeStage::Mean,
        SeStage::MeanTiled,
        SeStage::Reduce,
        SeStage::Expand,
        SeStage::Excite,
    ];
}

#[derive(Clone, Debug, PartialEq)]
pub struct SeOp {
    /// `batch` is set per dispatch.
    pub p: SeParams,
    pub stage: SeStage,
}

impl SeOp {
    fn params(&self, batch: Batch) -> SeParams {
        SeParams {
            batch: batch.images,
            ..self.p
        }
    }
}

impl KernelOp for SeOp {
    fn family(&self) -> &'static str {
        "squeeze_excite"
    }

    fn variant(&self) -> &'static str {
        self.pipeline().entry
    }

    fn pipeline(&self) -> PipelineSpec {
        use Access::*;
        let (entry, bindings): (_, &'static [(u32, Access)]) = match self.stage {
            SeStage::Mean => ("se_mean", &[(1, Read), (2, ReadWrite)]),
            SeStage::MeanTiled => ("se_mean_tiled", &[(1, Read), (2, ReadWrite)]),
            SeStage::Reduce => (
                "se_reduce",
                &[(3, Read), (4, Read), (5, Read), (6, ReadWrite)],
            ),
            SeStage::Expand => (
                "se_expand",
                &[(7, Read), (8, Read), (9, Read), (10, ReadWrite)],
            ),
            SeStage::Excite => (
                "se_excite",
                &[
                    (3, Read),
                    (4, Read),
                    (5, Read),
                    (8, Read),
                    (9, Read),
                    (10, ReadWrite),
                ],
            ),
        };
        PipelineSpec::plain(&SHADER, entry, bindings)
    }

    fn uniform(&self, batch: Batch) -> Vec<u8> {
        bytes(&self.params(batch))
    }

    fn grid(&self, batch: Batch) -> Grid {
        let p = self.params(batch);
        match self.stage {
            SeStage::Mean | SeStage::Expand => Grid::Flat(p.batch * p.channels),
            SeStage::Reduce => Grid::Flat(p.batch * p.squeeze),
            SeStage::Excite => Grid::WorkgroupPerFrame(p.batch),
            SeStage::MeanTiled => Grid::Tiles {
                x: p.channels.div_ceil(64),
                y: p.batch,
            },
        }
    }

    fn flops_per_image(&self) -> u64 {
        match self.stage {
            SeStage::Mean | SeStage::MeanTiled => 0,
            SeStage::Reduce | SeStage::Expand => 2 * self.p.channels as u64 * self.p.squeeze as u64,
            SeStage::Excite => 4 * self.p.channels as u64 * self.p.squeeze as u64,
        }
    }

    fn bytes_as_f32(&self, batch: Batch) -> u64 {
        let p = self.params(batch);
        let (b, c, s) = (p.batch as u64, p.channels as u64, p.squeeze as u64);
        f32_bytes(match self.stage {
            SeStage::Mean | SeStage::MeanTiled => b * c * (p.pixels as u64 + 1),
            SeStage::Reduce => b * (c + s) + c * s + s,
            SeStage::Expand => b * (c + s) + c * s + c,
            SeStage::Excite => 2 * b * c + 2 * c * s + c + s,
        })
    }
}

pub fn catalogue() -> Vec<Interface> {
    SeStage::ALL
        .iter()
        .map(|&stage| Interface {
            spec: SeOp {
                p: SeParams::default(),
                stage,
            }
            .pipeline(),
            params: ParamsLayout::of::<SeParams>(),
        })
        .collect()
}
