//! `shaders/gemm.wgsl` (and `gemm_subgroup.wgsl`): every 1×1 conv and Linear, with bias,
//! activation, SE gate and residual fused.

use super::{
    bytes, f32_bytes, params, Act, Adapter, Batch, Interface, KernelOp, ParamsLayout, VariantPolicy,
};
use crate::gpu::pipeline::{Access, Grid, PipelineSpec, Shader};

const GEMM_WGSL: &str = include_str!("../../../shaders/gemm.wgsl");

pub static SHADER: Shader = Shader {
    name: "gemm",
    parts: &[GEMM_WGSL],
};

/// The entry point for adapters with subgroups of at least 8 lanes, after gemm.wgsl in a
/// module of its own (a module that uses subgroups needs the feature).
pub static SUBGROUP_SHADER: Shader = Shader {
    name: "gemm_subgroup",
    parts: &[
        GEMM_WGSL,
        include_str!("../../../shaders/gemm_subgroup.wgsl"),
    ],
};

params! {
    /// `m` rows of `k` times a [k, n] weight. Per image in the graph; the batch multiplies `m`.
    GemmParams {
        m: u32,
        n: u32,
        k: u32,
        has_bias: u32,
        /// 0: no residual; else the residual row of output row r is r % residual_rows.
        residual_rows: u32,
        /// 0: no gate; else row r is scaled per k by gate[r / gate_rows, k] (the SE gate).
        gate_rows: u32,
        _pad0: u32,
        _pad1: u32,
    }
}

/// How a GEMM's residual input is indexed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Residual {
    None,
    /// Same shape as the output.
    Same,
    /// Broadcast over the batch: `rows` rows per image (the position embedding).
    PerImage {
        rows: u32,
    },
    /// Same shape as the output, added before the activation: a ResNet block's
    /// relu(conv + shortcut). The `SHORTCUT` pipeline constant.
    Shortcut,
}

/// Which GEMM kernel an op runs, chosen from its shape.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GemmVariant {
    /// Any shape: a 4×4 tile of scalar loads.
    Scalar,
    /// k and n multiples of 4, n/4 not a multiple of 4: 4 rows × 8 columns per invocation.
    Vec4Narrow,
    /// k and n/4 multiples of 4: 8 rows × 32 columns per invocation.
    Vec4Wide,
    /// k and n multiples of 4, subgroups of ≥ 8 lanes: 8 rows × 32 columns, weights loaded
    /// once per subgroup and broadcast.
    Subgroup,
    /// k and n multiples of 4, for GPUs: 64 × 64 blocks through workgroup memory, 256
    /// invocations of 4 × 4 outputs each.
    Tiled,
}

/// Buffers of every variant: a [m, k], w [k, n], bias [n], gate, residual, ln [2, k],
/// out [m, n].
const SCALAR_BINDINGS: &[(u32, Access)] = &[
    (1, Access::Read),
    (2, Access::Read),
    (3, Access::Read),
    (4, Access::Read),
    (5, Access::Read),
    (13, Access::Read),
    (6, Access::ReadWrite),
];
const VEC4_BINDINGS: &[(u32, Access)] = &[
    (7, Access::Read),
    (8, Access::Read),
    (9, Access::Read),
    (10, Access::Read),
    (11, Access::Read),
    (14, Access::Read),
    (12, Access::ReadWrite),
];

impl GemmVariant {
    pub const ALL: [GemmVariant; 5] = [
        GemmVariant::Scalar,
        GemmVariant::Vec4Narrow,
        GemmVariant::Vec4Wide,
        GemmVariant::Subgroup,
        GemmVariant::Tiled,
    ];

    /// The variant for an n×k weight: the fastest the shape and the policy allow.
    pub fn choose(n: usize, k: usize, policy: VariantPolicy) -> GemmVariant {
        let vec4 = n.is_multiple_of(4) && k.is_multiple_of(4);
        let narrow = !(n / 4).is_multiple_of(4);
        match policy.forced_gemm {
            _ if !vec4 => GemmVariant::Scalar,
            Some(GemmVariant::Vec4Wide) if narrow => GemmVariant::Vec4Narrow,
            Some(v) => v,
            None if policy.subgroups => GemmVariant::Subgroup,
            None if policy.workgroup_tiles => GemmVariant::Tiled,
            None if narrow => GemmVariant::Vec4Narrow,
            None => GemmVariant::Vec4Wide,
        }
    }

    /// Whether this variant can run an n×k weight.
    pub fn fits(self, n: u32, k: u32) -> bool {
        self == GemmVariant::Scalar || (n.is_multiple_of(4) && k.is_multiple_of(4))
    }

    pub fn name(self) -> &'static str {
        match self {
            GemmVariant::Scalar => "scalar",
            GemmVariant::Vec4Narrow => "vec4_narrow",
            GemmVariant::Vec4Wide => "vec4_wide",
            GemmVariant::Subgroup => "subgroup",
            GemmVariant::Tiled => "tiled",
        }
    }

    fn entry(self) -> (&'static Shader, &'static str, &'static [(u32, Access)]) {
        match self {
            GemmVariant::Scalar => (&SHADER, "gemm", SCALAR_BINDINGS),
            GemmVariant::Vec4Narrow => (&SHADER, "gemm_vec4_narrow", VEC4_BINDINGS),
            GemmVariant::Vec4Wide => (&SHADER, "gemm_vec4_wide", VEC4_BINDINGS),
            GemmVariant::Subgroup => (&SUBGROUP_SHADER, "gemm_subgroup", VEC4_BINDINGS),
            GemmVariant::Tiled => (&SHADER, "gemm_tiled", VEC4_BINDINGS),
        }
    }

    fn column_vec4s(self) -> u32 {
        match self {
            GemmVariant::Vec4Wide | GemmVariant::Subgroup => 8,
            _ => 2,
        }
    }

    fn workgroup_size(self) -> u32 {
        match self {
            GemmVariant::Subgroup => 8,
            _ => 64,
        }
    }

    fn rows_per_invocation(self) -> u32 {
        match self {
            GemmVariant::Subgroup | GemmVariant::Vec4Wide => 8,
            _ => 4,
        }
    }
}

/// out = act(A · w + bias) + residual, A = a, gate ⊙ a or LayerNorm(a).
#[derive(Clone, Debug, PartialEq)]
pub struct GemmOp {
    /// `m` and `gate_rows` per image; `residual_rows` is set from `residual`.
    pub p: GemmParams,
    pub act: Act,
    pub residual: Residual,
    /// Rows of a LayerNorm-ed on the way in (ln = [gamma, beta], eps 1e-5): the `NORM`
    /// pipeline constant.
    pub norm: bool,
    pub variant: GemmVariant,
}

impl GemmOp {
    /// The params for `batch` images.
    pub fn params(&self, batch: Batch) -> GemmParams {
        GemmParams {
            m: self.p.m * batch.images,
            residual_rows: match self.residual {
                Residual::None => 0,
                Residual::Same | Residual::Shortcut => u32::MAX,
                Residual::PerImage { rows } => rows,
            },
            ..self.p
        }
    }
}

impl KernelOp for GemmOp {
    fn family(&self) -> &'static str {
        "gemm"
    }

    fn variant(&self) -> &'static str {
        self.variant.name()
    }

    fn pipeline(&self) -> PipelineSpec {
        let (shader, entry, bindings) = self.variant.entry();
        PipelineSpec {
            shader,
            entry,
            constants: vec![
                self.act.constant(),
                ("NORM", self.norm as u32),
                ("SHORTCUT", (self.residual == Residual::Shortcut) as u32),
            ],
            bindings,
        }
    }

    fn uniform(&self, batch: Batch) -> Vec<u8> {
        bytes(&self.params(batch))
    }

    fn grid(&self, batch: Batch) -> Grid {
        let p = self.params(batch);
        let v = self.variant;
        match v {
            GemmVariant::Scalar => Grid::Flat(p.m.div_ceil(4) * p.n.div_ceil(4)),
            GemmVariant::Tiled => Grid::Tiles {
                x: (p.n / 4).div_ceil(16),
                y: p.m.div_ceil(64),
            },
            _ => Grid::Tiles {
                x: (p.n / 4).div_ceil(v.column_vec4s()),
                y: p.m.div_ceil(v.rows_per_invocation() * v.workgroup_size()),
            },
        }
    }

    fn flops_per_image(&self) -> u64 {
        2 * self.p.m as u64 * self.p.n as u64 * self.p.k as u64
    }

    fn bytes(&self, batch: Batch) -> u64 {
        let p = self.params(batch);
        let (m, n, k) = (p.m as u64, p.n as u64, p.k as u64);
        let residual = match self.residual {
            Residual::None => 0,
            Residual::Same | Residual::Shortcut => m * n,
            Residual::PerImage { rows } => rows as u64 * n,
        };
        let gate = if p.gate_rows > 0 {
            batch.images as u64 * k
        } else {
            0
        };
        f32_bytes(m * k + k * n + p.has_bias as u64 * n + gate + residual + m * n)
    }

    fn candidates(&self, adapter: Adapter) -> Vec<Box<dyn KernelOp>> {
        let runs = |v: &GemmVariant| match v {
            GemmVariant::Subgroup => adapter.subgroups,
            GemmVariant::Tiled => adapter.gpu,
            _ => true,
        };
        let fitting: Vec<GemmVariant> = GemmVariant::ALL
            .into_iter()
            .filter(|v| v.fits(self.p.n, self.p.k) && runs(v))
            .collect();
        if fitting.len() < 2 {
            return Vec::new();
        }
        fitting
            .into_iter()
            .map(|variant| -> Box<dyn KernelOp> {
                Box::new(GemmOp {
                    variant,
                    ..self.clone()
                })
            })
            .collect()
    }
}

pub fn catalogue() -> Vec<Interface> {
    GemmVariant::ALL
        .iter()
        .map(|v| Interface {
            spec: GemmOp {
                p: GemmParams::default(),
                act: Act::None,
                residual: Residual::None,
                norm: false,
                variant: *v,
            }
            .pipeline(),
            params: ParamsLayout::of::<GemmParams>(),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use wgpu::DeviceType::{Cpu, DiscreteGpu};

    #[test]
    fn subgroup_kernels_for_cpu_adapters_or_when_forced() {
        let policy = |device, has8, forced| VariantPolicy::new(device, has8, forced).subgroups;
        assert!(policy(Cpu, true, None));
        assert!(!policy(Cpu, false, None));
        assert!(!policy(DiscreteGpu, true, None));
        assert!(policy(DiscreteGpu, true, Some(GemmVariant::Subgroup)));
        let gpu = VariantPolicy::new(DiscreteGpu, true, None);
        assert_eq!(GemmVariant::choose(80, 480, gpu), GemmVariant::Tiled);
        assert_eq!(GemmVariant::choose(24, 480, gpu), GemmVariant::Tiled);
        assert_eq!(GemmVariant::choose(7, 480, gpu), GemmVariant::Scalar);
        let cpu = VariantPolicy::new(Cpu, false, None);
        assert_eq!(GemmVariant::choose(80, 480, cpu), GemmVariant::Vec4Wide);
        assert_eq!(GemmVariant::choose(24, 480, cpu), GemmVariant::Vec4Narrow);
    }

    #[test]
    fn the_batch_multiplies_rows_and_the_residual_is_indexed_as_asked() {
        let op = GemmOp {
            p: GemmParams {
                m: 6,
                n: 8,
                k: 4,
                ..Default::default()
            },
            act: Act::Silu,
            residual: Residual::PerImage { rows: 6 },
            norm: false,
            variant: GemmVariant::Vec4Narrow,
        };
        let p = op.params(Batch::of(3));
        assert_eq!((p.m, p.residual_rows), (18, 6));
        assert_eq!(op.flops_per_image(), 2 * 6 * 8 * 4);
        assert_eq!(
            op.pipeline().constants,
            vec![("ACT", 1), ("NORM", 0), ("SHORTCUT", 0)]
        );
    }
}
