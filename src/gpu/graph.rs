//! The graph as data: ops with their buffers and per-image shapes, planned once (tensor sizes,
//! liveness, slot reuse) and turned into params for a batch size on demand.

use crate::gpu::context::GpuContext;
use crate::gpu::kernel::{Grid, Kernel};
use crate::kernels::attention::{Attention, AttentionParams, AttentionVariant};
use crate::kernels::depthwise::{Depthwise, DepthwiseParams};
use crate::kernels::gemm::{Gemm, GemmParams, GemmVariant};
use crate::kernels::layernorm::{LayerNorm, LayerNormParams};
use crate::kernels::pooling::{PoolParams, Pooling};
use crate::kernels::pose::{PoseKernel, PoseParams};
use crate::kernels::preprocess::{PreParams, Preprocess};
use crate::kernels::squeeze_excite::{SeParams, SqueezeExcite};
use crate::kernels::stem::{Stem, StemParams};
use crate::kernels::Kernels;

pub type TensorId = usize;

/// The buffers of preprocessing, sized by the frames of a call rather than planned.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum IoBuffer {
    Frames,
    Raw,
    Ranges,
    Pre,
    Tmp,
    Taps,
}

/// What one binding of an op reads or writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Arg {
    /// A planned activation.
    Tensor(TensorId),
    /// A weight buffer, by index.
    Weight(usize),
    Io(IoBuffer),
    /// A one-element buffer for a binding the params switch off.
    Unused,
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
}

/// Per-image params of each kernel; `batch` fields are filled in per batch size.
#[derive(Clone, Debug, PartialEq)]
pub enum OpParams {
    FrameRange(PreParams),
    ScaleContrast(PreParams),
    BlurRows(PreParams),
    BlurColsSharpen(PreParams),
    ResizeNormalize(PreParams),
    Stem(StemParams),
    Depthwise(DepthwiseParams),
    SeMean(SeParams),
    SeReduce(SeParams),
    SeExpand(SeParams),
    /// `m` is rows per image; a gate, when `p.gate_rows` is set, is per image.
    Gemm {
        p: GemmParams,
        residual: Residual,
        variant: GemmVariant,
    },
    /// `rows` is rows per image.
    LayerNorm(LayerNormParams),
    Attention {
        p: AttentionParams,
        variant: AttentionVariant,
    },
    Pool(PoolParams),
    Pose(PoseParams),
}

impl OpParams {
    pub fn kernel<'a>(&self, k: &'a Kernels, ctx: &GpuContext) -> &'a Kernel {
        match self {
            OpParams::FrameRange(_) => &k.preprocess.frame_range,
            OpParams::ScaleContrast(_) => &k.preprocess.scale_contrast,
            OpParams::BlurRows(_) => &k.preprocess.blur_rows,
            OpParams::BlurColsSharpen(_) => &k.preprocess.blur_cols_sharpen,
            OpParams::ResizeNormalize(_) => &k.preprocess.resize_normalize,
            OpParams::Stem(p) => k.stem.kernel(ctx, p),
            OpParams::Depthwise(p) => k.depthwise.kernel(ctx, p),
            OpParams::SeMean(_) => &k.se.mean,
            OpParams::SeReduce(_) => &k.se.reduce,
            OpParams::SeExpand(_) => &k.se.expand,
            OpParams::Gemm { p, variant, .. } => k.gemm.kernel(ctx, *variant, p),
            OpParams::LayerNorm(_) => &k.layernorm.kernel,
            OpParams::Attention { p, variant } => k.attention.kernel(ctx, p, *variant),
            OpParams::Pool(_) => &k.pooling.kernel,
            OpParams::Pose(_) => &k.pose.kernel,
        }
    }

    /// The uniform bytes for `batch` images.
    pub fn bytes(&self, batch: u32) -> Vec<u8> {
        let b = batch;
        let bytes = |x: &[u8]| x.to_vec();
        match self.clone() {
            OpParams::FrameRange(p)
            | OpParams::ScaleContrast(p)
            | OpParams::BlurRows(p)
            | OpParams::BlurColsSharpen(p)
            | OpParams::ResizeNormalize(p) => bytes(bytemuck::bytes_of(&p)),
            OpParams::Stem(mut p) => {
                p.batch = b;
                bytes(bytemuck::bytes_of(&p))
            }
            OpParams::Depthwise(mut p) => {
                p.batch = b;
                bytes(bytemuck::bytes_of(&p))
            }
            OpParams::SeMean(mut p) | OpParams::SeReduce(mut p) | OpParams::SeExpand(mut p) => {
                p.batch = b;
                bytes(bytemuck::bytes_of(&p))
            }
            OpParams::Gemm {
                mut p, residual, ..
            } => {
                p.m *= b;
                p.residual_rows = match residual {
                    Residual::None => 0,
                    Residual::Same => u32::MAX,
                    Residual::PerImage { rows } => rows,
                };
                bytes(bytemuck::bytes_of(&p))
            }
            OpParams::LayerNorm(mut p) => {
                p.rows *= b;
                bytes(bytemuck::bytes_of(&p))
            }
            OpParams::Attention { mut p, .. } => {
                p.batch = b;
                bytes(bytemuck::bytes_of(&p))
            }
            OpParams::Pool(mut p) => {
                p.batch = b;
                bytes(bytemuck::bytes_of(&p))
            }
            OpParams::Pose(mut p) => {
                p.batch = b;
                bytes(bytemuck::bytes_of(&p))
            }
        }
    }

    /// The dispatch for `batch` images whose largest frame has `max_pixels` pixels.
    pub fn grid(&self, batch: u32, max_pixels: u32) -> Grid {
        let b = batch;
        match self {
            OpParams::FrameRange(_) => Grid::WorkgroupPerFrame(b),
            OpParams::ScaleContrast(_) | OpParams::BlurRows(_) | OpParams::BlurColsSharpen(_) => {
                Preprocess::pixel_grid(max_pixels, b)
            }
            OpParams::ResizeNormalize(p) => Preprocess::pixel_grid(p.out_height * p.out_width, b),
            OpParams::Stem(p) => Stem::grid(&StemParams { batch: b, ..*p }),
            OpParams::Depthwise(p) => Depthwise::grid(&DepthwiseParams { batch: b, ..*p }),
            OpParams::SeMean(p) | OpParams::SeExpand(p) => {
                SqueezeExcite::channel_grid(&SeParams { batch: b, ..*p })
            }
            OpParams::SeReduce(p) => SqueezeExcite::squeeze_grid(&SeParams { batch: b, ..*p }),
            OpParams::Gemm { p, variant, .. } => {
                Gemm::grid(&GemmParams { m: p.m * b, ..*p }, *variant)
            }
            OpParams::LayerNorm(p) => LayerNorm::grid(&LayerNormParams {
                rows: p.rows * b,
                ..*p
            }),
            OpParams::Attention { p, variant } => {
                Attention::grid(&AttentionParams { batch: b, ..*p }, *variant)
            }
            OpParams::Pool(p) => Pooling::grid(&PoolParams { batch: b, ..*p }),
            OpParams::Pose(p) => PoseKernel::grid(&PoseParams { batch: b, ..*p }),
        }
    }

    /// Multiply-adds ×2 per image, for the throughput report.
    pub fn flops_per_image(&self) -> u64 {
        let f = |x: u32| x as u64;
        match self {
            OpParams::Stem(p) => {
                2 * f(p.out_height * p.out_width * p.out_channels)
                    * f(p.kernel * p.kernel * p.in_channels)
            }
            OpParams::Depthwise(p) => {
                2 * f(p.out_height * p.out_width * p.channels) * f(p.kernel * p.kernel)
            }
            OpParams::SeReduce(p) | OpParams::SeExpand(p) => 2 * f(p.channels) * f(p.squeeze),
            OpParams::Gemm { p, .. } => 2 * f(p.m) * f(p.n) * f(p.k),
            OpParams::Attention { p, .. } => {
                4 * f(p.heads) * f(p.tokens) * f(p.tokens) * f(p.dim_head)
            }
            _ => 0,
        }
    }
}

pub struct Op {
    pub label: String,
    pub params: OpParams,
    /// One per storage binding of the op's kernel, in its order.
    pub args: Vec<Arg>,
}

pub struct TensorInfo {
    pub label: String,
    pub floats_per_image: usize,
}

/// Ops in execution order and the activations they pass.
#[derive(Default)]
pub struct Graph {
    pub ops: Vec<Op>,
    pub tensors: Vec<TensorInfo>,
}

/// Which slot holds each tensor, and each slot's size per image.
#[derive(Debug, PartialEq)]
pub struct Plan {
    pub slot_of: Vec<usize>,
    pub slot_floats: Vec<usize>,
}

impl Graph {
    pub fn tensor(&mut self, label: impl Into<String>, floats_per_image: usize) -> TensorId {
        self.tensors.push(TensorInfo {
            label: label.into(),
            floats_per_image,
        });
        self.tensors.len() - 1
    }

    pub fn tensor_id(&self, label: &str) -> crate::Result<TensorId> {
        self.tensors
            .iter()
            .position(|t| t.label == label)
            .ok_or_else(|| crate::Error::Invalid(format!("the graph has no tensor named {label}")))
    }

    pub fn push(&mut self, label: impl Into<String>, params: OpParams, args: Vec<Arg>) {
        self.ops.push(Op {
            label: label.into(),
            params,
            args,
        });
    }

    pub fn flops_per_image(&self) -> u64 {
        self.ops.iter().map(|o| o.params.flops_per_image()).sum()
    }

    /// Assigns tensors to reusable slots: a tensor takes a slot from its first use to its last,
    /// then the slot is free for a later tensor (the best-fitting free slot, grown if need be).
    /// `keep` tensors stay live to the end.
    pub fn plan(&self, keep: &[TensorId]) -> Plan {
        let n = self.tensors.len();
        let mut first = vec![usize::MAX; n];
        let mut last = vec![0; n];
        for (i, op) in self.ops.iter().enumerate() {
            for arg in &op.args {
                if let Arg::Tensor(t) = *arg {
                    first[t] = first[t].min(i);
                    last[t] = last[t].max(i);
                }
            }
        }
        for &t in keep {
            last[t] = usize::MAX;
        }
        let mut slot_of = vec![usize::MAX; n];
        let mut slot_floats: Vec<usize> = Vec::new();
        let mut free: Vec<usize> = Vec::new();
        for i in 0..self.ops.len() {
            for t in (0..n).filter(|&t| first[t] == i) {
                let need = self.tensors[t].floats_per_image;
                let fitting = free
                    .iter()
                    .enumerate()
                    .filter(|(_, &s)| slot_floats[s] >= need)
                    .min_by_key(|(_, &s)| slot_floats[s]);
                let largest = free.iter().enumerate().max_by_key(|(_, &s)| slot_floats[s]);
                let slot = match fitting.or(largest) {
                    Some((pos, &s)) => {
                        free.swap_remove(pos);
                        s
                    }
                    None => {
                        slot_floats.push(0);
                        slot_floats.len() - 1
                    }
                };
                slot_floats[slot] = slot_floats[slot].max(need);
                slot_of[t] = slot;
            }
            for t in (0..n).filter(|&t| last[t] == i) {
                free.push(slot_of[t]);
            }
        }
        Plan {
            slot_of,
            slot_floats,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pool(graph: &mut Graph, src: TensorId, dst: TensorId) {
        graph.push(
            "p",
            OpParams::Pool(PoolParams::default()),
            vec![Arg::Tensor(src), Arg::Tensor(dst)],
        );
    }

    #[test]
    fn dead_tensors_give_their_slot_to_later_ones() {
        let mut g = Graph::default();
        let a = g.tensor("a", 100);
        let b = g.tensor("b", 50);
        let c = g.tensor("c", 80);
        let d = g.tensor("d", 10);
        g.push(
            "a",
            OpParams::Pool(PoolParams::default()),
            vec![Arg::Io(IoBuffer::Raw), Arg::Tensor(a)],
        );
        pool(&mut g, a, b);
        pool(&mut g, b, c);
        pool(&mut g, c, d);
        let plan = g.plan(&[d]);
        // a and c never live together; nor do b and d.
        assert_eq!(plan.slot_of[a], plan.slot_of[c]);
        assert_eq!(plan.slot_of[b], plan.slot_of[d]);
        assert_ne!(plan.slot_of[a], plan.slot_of[b]);
        assert_eq!(plan.slot_floats.len(), 2);
        assert_eq!(plan.slot_floats[plan.slot_of[a]], 100);
    }

    #[test]
    fn kept_tensors_are_never_reused() {
        let mut g = Graph::default();
        let a = g.tensor("a", 4);
        let b = g.tensor("b", 4);
        let c = g.tensor("c", 4);
        g.push(
            "a",
            OpParams::Pool(PoolParams::default()),
            vec![Arg::Io(IoBuffer::Raw), Arg::Tensor(a)],
        );
        pool(&mut g, a, b);
        pool(&mut g, b, c);
        let plan = g.plan(&[a, c]);
        assert_ne!(plan.slot_of[a], plan.slot_of[c]);
    }
}
