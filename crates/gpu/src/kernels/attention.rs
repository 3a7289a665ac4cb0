//! `shaders/attention.wgsl` (and `attention_subgroup.wgsl`): fused multi-head attention on the
//! to_qkv output, online softmax, no N×N matrix.

use super::{
    bytes, f32_bytes, params, Batch, Capabilities, Interface, KernelOp, ParamsLayout,
    VariantPolicy, VariantRow,
};
use crate::spec::{Access, Grid, PipelineSpec, Shader};

const ATTENTION_WGSL: &str = include_str!("../../shaders/attention.wgsl");

pub static SHADER: Shader = Shader {
    name: "attention",
    parts: &[ATTENTION_WGSL],
};

/// The entry point for subgroups of ≥ 4 lanes, after attention.wgsl in a module of its own.
pub static SUBGROUP_SHADER: Shader = Shader {
    name: "attention_subgroup",
    parts: &[
        ATTENTION_WGSL,
        include_str!("../../shaders/attention_subgroup.wgsl"),
    ],
};

params! {
    AttentionParams {
        batch: u32,
        tokens: u32,
        heads: u32,
        dim_head: u32,
        /// dim_head^-0.5.
        scale: f32,
        _pad0: u32,
        _pad1: u32,
        _pad2: u32,
    }
}

/// The head widths of the fast paths (q and the running output in 4×4 matrices).
pub const FAST_DIM_HEADS: [u32; 3] = [16, 32, 64];

/// Buffers of every variant: qkv [B·N, 3·inner], out [B·N, inner].
const SCALAR_BINDINGS: &[(u32, Access)] = &[(1, Access::Read), (2, Access::ReadWrite)];
const VEC4_BINDINGS: &[(u32, Access)] = &[(3, Access::Read), (4, Access::ReadWrite)];

/// Which attention kernel an op runs: a row of [`ATTENTION_KERNELS`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AttentionVariant {
    Scalar,
    Vec4,
    Subgroup,
    Tiled,
}

/// The head widths a variant runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Heads {
    Any,
    /// [`FAST_DIM_HEADS`] (q and the running output in 4×4 matrices; `BLOCKS` = dim_head/16).
    Fast,
    AtMost64,
}

/// One attention variant: what the engine, `THERMALLOC_ATTENTION`, the tuner, the profiles
/// and the tests know of it. A new variant is a WGSL entry point and a row here (and a case of
/// [`AttentionVariant`] naming the row).
pub struct AttentionKernel {
    pub variant: AttentionVariant,
    /// What every family's row says: name, entry point, adapter needs.
    pub row: VariantRow,
    heads: Heads,
    /// Queries per workgroup in the `Tiles` dispatch; 0: one query per invocation, flat.
    queries_per_workgroup: u32,
}

pub static ATTENTION_KERNELS: [AttentionKernel; 4] = [
    AttentionKernel {
        variant: AttentionVariant::Scalar,
        row: VariantRow {
            name: "scalar",
            summary: "any dim_head, one query per invocation",
            shader: &SHADER,
            entry: "attention",
            bindings: SCALAR_BINDINGS,
            subgroups: false,
            tuned_on_cpu: true,
        },
        heads: Heads::Any,
        queries_per_workgroup: 0,
    },
    AttentionKernel {
        variant: AttentionVariant::Vec4,
        row: VariantRow {
            name: "vec4",
            summary: "dim_head 16, 32 or 64, q and the running output in matrices",
            shader: &SHADER,
            entry: "attention_vec4",
            bindings: VEC4_BINDINGS,
            subgroups: false,
            tuned_on_cpu: true,
        },
        heads: Heads::Fast,
        queries_per_workgroup: 0,
    },
    AttentionKernel {
        variant: AttentionVariant::Subgroup,
        row: VariantRow {
            name: "subgroup",
            summary: "8 queries of one head per workgroup, keys and values broadcast",
            shader: &SUBGROUP_SHADER,
            entry: "attention_subgroup",
            bindings: VEC4_BINDINGS,
            subgroups: true,
            tuned_on_cpu: true,
        },
        heads: Heads::Fast,
        queries_per_workgroup: 8,
    },
    AttentionKernel {
        variant: AttentionVariant::Tiled,
        row: VariantRow {
            name: "tiled",
            summary: "for GPUs, dim_head ≤ 64: 64 queries per workgroup, keys and values \
                      through workgroup memory 16 tokens at a time",
            shader: &SHADER,
            entry: "attention_tiled",
            bindings: SCALAR_BINDINGS,
            subgroups: false,
            tuned_on_cpu: false,
        },
        heads: Heads::AtMost64,
        queries_per_workgroup: 64,
    },
];

impl AttentionVariant {
    /// Every variant, in table order (the portable reference first).
    pub fn all() -> impl Iterator<Item = AttentionVariant> {
        ATTENTION_KERNELS.iter().map(|k| k.variant)
    }

    pub fn kernel(self) -> &'static AttentionKernel {
        &ATTENTION_KERNELS[self as usize]
    }

    /// Whether this variant runs a head of `dim_head` features.
    pub fn fits(self, dim_head: u32) -> bool {
        match self.kernel().heads {
            Heads::Any => true,
            Heads::Fast => FAST_DIM_HEADS.contains(&dim_head),
            Heads::AtMost64 => dim_head <= 64,
        }
    }

    /// Whether an adapter that runs (or does not run) the subgroup kernels can run it.
    pub fn runs_with(self, subgroup_kernels: bool) -> bool {
        self.kernel().row.runs_with(subgroup_kernels)
    }

    /// The variant forced where it fits; else the workgroup tiles on GPUs, the subgroup path
    /// where the policy takes subgroups, the vec4 one, where each fits; else the any-width one.
    pub fn choose(dim_head: u32, policy: VariantPolicy) -> AttentionVariant {
        let preferred = match policy.forced_attention {
            Some(v) => v,
            None if policy.workgroup_tiles => AttentionVariant::Tiled,
            None if policy.subgroups => AttentionVariant::Subgroup,
            None => AttentionVariant::Vec4,
        };
        [preferred, AttentionVariant::Vec4]
            .into_iter()
            .find(|v| v.fits(dim_head))
            .unwrap_or(AttentionVariant::Scalar)
    }

    pub fn name(self) -> &'static str {
        self.kernel().row.name
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct AttentionOp {
    /// `batch` is set per dispatch.
    pub p: AttentionParams,
    pub variant: AttentionVariant,
}

impl AttentionOp {
    fn params(&self, batch: Batch) -> AttentionParams {
        AttentionParams {
            batch: batch.images,
            ..self.p
        }
    }
}

impl KernelOp for AttentionOp {
    fn family(&self) -> &'static str {
        "attention"
    }

    fn variant(&self) -> &'static str {
        self.variant.name()
    }

    fn pipeline(&self) -> PipelineSpec {
        let kernel = self.variant.kernel();
        let constants = match kernel.heads {
            Heads::Fast => vec![("BLOCKS", self.p.dim_head / 16)],
            Heads::Any | Heads::AtMost64 => Vec::new(),
        };
        PipelineSpec {
            shader: kernel.row.shader,
            entry: kernel.row.entry,
            constants,
            bindings: kernel.row.bindings,
        }
    }

    fn uniform(&self, batch: Batch) -> Vec<u8> {
        bytes(&self.params(batch))
    }

    fn grid(&self, batch: Batch) -> Grid {
        let p = self.params(batch);
        match self.variant.kernel().queries_per_workgroup {
            0 => Grid::Flat(p.batch * p.heads * p.tokens),
            queries => Grid::Tiles {
                x: 1,
                y: p.batch * p.heads * p.tokens.div_ceil(queries),
            },
        }
    }

    fn flops_per_image(&self) -> u64 {
        let p = &self.p;
        4 * p.heads as u64 * p.tokens as u64 * p.tokens as u64 * p.dim_head as u64
    }

    fn bytes_as_f32(&self, batch: Batch) -> u64 {
        let p = self.params(batch);
        let rows = (p.batch * p.tokens) as u64;
        f32_bytes(rows * 4 * (p.heads * p.dim_head) as u64)
    }

    fn candidates(&self, caps: Capabilities) -> Vec<Box<dyn KernelOp>> {
        if !FAST_DIM_HEADS.contains(&self.p.dim_head) {
            return Vec::new();
        }
        AttentionVariant::all()
            .filter(|v| v.kernel().row.tuned_on(caps))
            .filter(|v| v.fits(self.p.dim_head))
            .map(|variant| -> Box<dyn KernelOp> {
                Box::new(AttentionOp {
                    variant,
                    ..self.clone()
                })
            })
            .collect()
    }
}

pub fn catalogue() -> Vec<Interface> {
    AttentionVariant::all()
        .map(|variant| Interface {
            spec: AttentionOp {
                p: AttentionParams {
                    dim_head: 16,
                    ..Default::default()
                },
                variant,
            }
            .pipeline(),
            params: ParamsLayout::of::<AttentionParams>(),
        })
        .collect()
}
