//! `shaders/gemm.wgsl`: every 1×1 conv and Linear, with bias, activation, SE gate and residual
//! fused.

use crate::gpu::context::GpuContext;
use crate::gpu::kernel::{Access, Grid, Kernel, LazyKernel, PerActivation};
use bytemuck::{Pod, Zeroable};

pub const SOURCE: &str = include_str!("../../shaders/gemm.wgsl");
/// The entry point for adapters with subgroups of at least 8 lanes, compiled after `SOURCE`
/// (its own module, since a module that uses subgroups needs the feature).
pub const SUBGROUP_ENTRY: &str = include_str!("../../shaders/gemm_subgroup.wgsl");

/// The subgroup module's text: gemm.wgsl, then the subgroup entry point.
pub fn subgroup_source() -> String {
    format!("{SOURCE}\n{SUBGROUP_ENTRY}")
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable, PartialEq)]
pub struct GemmParams {
    pub m: u32,
    pub n: u32,
    pub k: u32,
    pub act: u32,
    pub has_bias: u32,
    pub residual_rows: u32,
    pub gate_rows: u32,
    pub _pad: u32,
}

/// Activation codes shared by the kernels (`ACT_*` in `shaders/common.wgsl`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum Act {
    None = 0,
    Silu = 1,
    Gelu = 2,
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
}

/// The environment variable that forces one GEMM variant (`scalar`, `vec4`, `subgroup`)
/// wherever the shape allows it.
pub const GEMM_VARIANT_ENV: &str = "THERMALLOC_GEMM";

/// How kernel variants are picked for an adapter: from its properties, unless forced (the
/// subgroup flag also picks the subgroup attention).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct GemmPolicy {
    /// Take the subgroup kernels: a CPU adapter with subgroups of ≥ 8 lanes, or forced.
    pub subgroups: bool,
    pub forced: Option<GemmVariant>,
}

impl GemmPolicy {
    /// The policy for this adapter, `THERMALLOC_GEMM` applied.
    pub fn for_adapter(ctx: &GpuContext) -> crate::Result<GemmPolicy> {
        let forced = match std::env::var(GEMM_VARIANT_ENV).ok().as_deref() {
            None | Some("") => None,
            Some("scalar") => Some(GemmVariant::Scalar),
            Some("vec4") => Some(GemmVariant::Vec4Wide),
            Some("subgroup") if ctx.has_subgroups_of(8) => Some(GemmVariant::Subgroup),
            Some(other) => {
                return Err(crate::Error::Invalid(format!(
                "{GEMM_VARIANT_ENV}={other:?}: expected scalar, vec4 or subgroup (subgroup needs \
                     subgroups of at least 8 lanes, which {} lacks)",
                ctx.adapter_name()
            )))
            }
        };
        Ok(GemmPolicy::new(
            ctx.info.device_type,
            ctx.has_subgroups_of(8),
            forced,
        ))
    }

    /// The subgroup kernels trade per-lane storage loads for broadcasts, which pays where
    /// every non-uniform load is a loop over the lanes (llvmpipe); on a GPU their
    /// 8-invocation workgroups would leave most of each warp idle.
    pub fn new(
        device: wgpu::DeviceType,
        subgroups_of_8: bool,
        forced: Option<GemmVariant>,
    ) -> GemmPolicy {
        let cpu = device == wgpu::DeviceType::Cpu;
        GemmPolicy {
            subgroups: forced == Some(GemmVariant::Subgroup) || (cpu && subgroups_of_8),
            forced,
        }
    }
}

impl GemmVariant {
    /// The variant for an n×k weight: the fastest the shape and the policy allow.
    pub fn choose(n: usize, k: usize, policy: GemmPolicy) -> GemmVariant {
        let tiled = n.is_multiple_of(4) && k.is_multiple_of(4);
        let narrow = !(n / 4).is_multiple_of(4);
        match policy.forced {
            _ if !tiled => GemmVariant::Scalar,
            Some(GemmVariant::Vec4Wide) if narrow => GemmVariant::Vec4Narrow,
            Some(v) => v,
            None if policy.subgroups => GemmVariant::Subgroup,
            None if narrow => GemmVariant::Vec4Narrow,
            None => GemmVariant::Vec4Wide,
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

pub struct Gemm {
    pub scalar: PerActivation,
    pub vec4_narrow: PerActivation,
    pub vec4_wide: PerActivation,
    /// None where the adapter has no subgroups of ≥ 8 lanes.
    pub subgroup: Option<PerActivation>,
}

impl Gemm {
    /// Buffers, for every variant: a [m, k], w [k, n], bias [n], gate, residual, out [m, n].
    pub fn new(ctx: &GpuContext) -> Gemm {
        use Access::*;
        let vec4 = [
            (7, Read),
            (8, Read),
            (9, Read),
            (10, Read),
            (11, Read),
            (12, ReadWrite),
        ];
        Gemm {
            scalar: PerActivation::new(LazyKernel::new(
                "gemm",
                SOURCE,
                "gemm",
                &[
                    (1, Read),
                    (2, Read),
                    (3, Read),
                    (4, Read),
                    (5, Read),
                    (6, ReadWrite),
                ],
                &[],
            )),
            vec4_narrow: PerActivation::new(LazyKernel::new(
                "gemm_vec4x2",
                SOURCE,
                "gemm_vec4_narrow",
                &vec4,
                &[],
            )),
            vec4_wide: PerActivation::new(LazyKernel::new(
                "gemm_vec4x8",
                SOURCE,
                "gemm_vec4_wide",
                &vec4,
                &[],
            )),
            subgroup: ctx.has_subgroups_of(8).then(|| {
                PerActivation::new(LazyKernel::new(
                    "gemm_subgroup",
                    &subgroup_source(),
                    "gemm_subgroup",
                    &vec4,
                    &[],
                ))
            }),
        }
    }

    /// The pipeline of a variant for `p`'s activation.
    pub fn kernel(&self, ctx: &GpuContext, v: GemmVariant, p: &GemmParams) -> &Kernel {
        let per_act = match v {
            GemmVariant::Scalar => &self.scalar,
            GemmVariant::Vec4Narrow => &self.vec4_narrow,
            GemmVariant::Vec4Wide => &self.vec4_wide,
            GemmVariant::Subgroup => self
                .subgroup
                .as_ref()
                .expect("subgroup GEMM chosen without subgroups"),
        };
        per_act.get(ctx, p.act)
    }

    pub fn grid(p: &GemmParams, v: GemmVariant) -> Grid {
        match v {
            GemmVariant::Scalar => Grid::Flat(p.m.div_ceil(4) * p.n.div_ceil(4)),
            _ => Grid::Tiles {
                x: (p.n / 4).div_ceil(v.column_vec4s()),
                y: p.m.div_ceil(v.rows_per_invocation() * v.workgroup_size()),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wgpu::DeviceType::{Cpu, DiscreteGpu};

    #[test]
    fn subgroup_kernels_for_cpu_adapters_or_when_forced() {
        let policy = |device, has8, forced| GemmPolicy::new(device, has8, forced).subgroups;
        assert!(policy(Cpu, true, None));
        assert!(!policy(Cpu, false, None));
        assert!(!policy(DiscreteGpu, true, None));
        assert!(policy(DiscreteGpu, true, Some(GemmVariant::Subgroup)));
        let gpu = GemmPolicy::new(DiscreteGpu, true, None);
        assert_eq!(GemmVariant::choose(80, 480, gpu), GemmVariant::Vec4Wide);
        assert_eq!(GemmVariant::choose(24, 480, gpu), GemmVariant::Vec4Narrow);
        assert_eq!(GemmVariant::choose(7, 480, gpu), GemmVariant::Scalar);
    }
}
