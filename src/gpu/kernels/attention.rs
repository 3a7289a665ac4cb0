//! `shaders/attention.wgsl` (and `attention_subgroup.wgsl`): fused multi-head attention on the
//! to_qkv output, online softmax, no N×N matrix.

use super::{
    bytes, f32_bytes, params, Batch, Capabilities, Interface, KernelOp, ParamsLayout, VariantPolicy,
};
use crate::gpu::pipeline::{Access, Grid, PipelineSpec, Shader};

const ATTENTION_WGSL: &str = include_str!("../../../shaders/attention.wgsl");

pub static SHADER: Shader = Shader {
    name: "attention",
    parts: &[ATTENTION_WGSL],
};

/// The entry point for subgroups of ≥ 8 lanes, after attention.wgsl in a module of its own.
pub static SUBGROUP_SHADER: Shader = Shader {
    name: "attention_subgroup",
    parts: &[
        ATTENTION_WGSL,
        include_str!("../../../shaders/attention_subgroup.wgsl"),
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

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AttentionVariant {
    /// Any dim_head, one query per invocation.
    Scalar,
    /// dim_head 16, 32 or 64.
    Vec4,
    /// The same for subgroups of ≥ 8 lanes: 8 queries per subgroup, keys and values broadcast.
    Subgroup,
    /// For GPUs, dim_head ≤ 64: a workgroup per block of 64 queries, keys and values in
    /// workgroup memory 16 tokens at a time.
    Tiled,
}

impl AttentionVariant {
    pub const ALL: [AttentionVariant; 4] = [
        AttentionVariant::Scalar,
        AttentionVariant::Vec4,
        AttentionVariant::Subgroup,
        AttentionVariant::Tiled,
    ];

    /// Whether this variant runs a head of `dim_head` features.
    pub fn fits(self, dim_head: u32) -> bool {
        match self {
            AttentionVariant::Scalar => true,
            AttentionVariant::Vec4 | AttentionVariant::Subgroup => {
                FAST_DIM_HEADS.contains(&dim_head)
            }
            AttentionVariant::Tiled => dim_head <= 64,
        }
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
        match self {
            AttentionVariant::Scalar => "scalar",
            AttentionVariant::Vec4 => "vec4",
            AttentionVariant::Subgroup => "subgroup",
            AttentionVariant::Tiled => "tiled",
        }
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
        let blocks = vec![("BLOCKS", self.p.dim_head / 16)];
        let (shader, entry, bindings, constants) = match self.variant {
            AttentionVariant::Scalar => (&SHADER, "attention", SCALAR_BINDINGS, Vec::new()),
            AttentionVariant::Vec4 => (&SHADER, "attention_vec4", VEC4_BINDINGS, blocks),
            AttentionVariant::Subgroup => (
                &SUBGROUP_SHADER,
                "attention_subgroup",
                VEC4_BINDINGS,
                blocks,
            ),
            AttentionVariant::Tiled => (&SHADER, "attention_tiled", SCALAR_BINDINGS, Vec::new()),
        };
        PipelineSpec {
            shader,
            entry,
            constants,
            bindings,
        }
    }

    fn uniform(&self, batch: Batch) -> Vec<u8> {
        bytes(&self.params(batch))
    }

    fn grid(&self, batch: Batch) -> Grid {
        let p = self.params(batch);
        match self.variant {
            AttentionVariant::Subgroup => Grid::Tiles {
                x: 1,
                y: p.batch * p.heads * p.tokens.div_ceil(8),
            },
            AttentionVariant::Tiled => Grid::Tiles {
                x: 1,
                y: p.batch * p.heads * p.tokens.div_ceil(64),
            },
            _ => Grid::Flat(p.batch * p.heads * p.tokens),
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
        let mut variants = vec![AttentionVariant::Scalar, AttentionVariant::Vec4];
        if caps.subgroups {
            variants.push(AttentionVariant::Subgroup);
        }
        // The workgroup tiles only where they can win (GPUs), as for the GEMM.
        if caps.gpu {
            variants.push(AttentionVariant::Tiled);
        }
        variants
            .into_iter()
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
    AttentionVariant::ALL
        .iter()
        .map(|&variant| Interface {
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
