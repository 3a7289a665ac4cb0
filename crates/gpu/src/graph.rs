//! The graph as data: ops with their buffers and per-image shapes, planned once (tensor sizes,
//! liveness, slot reuse). Each op is its kernel family's [`KernelOp`]; nothing here knows a
//! family.

use crate::kernels::KernelOp;
use crate::picks::Picks;
use crate::precision::Precision;
use crate::spec::{texel_binding, Access};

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

pub struct Op {
    pub label: String,
    pub kernel: Box<dyn KernelOp>,
    /// One per storage binding of the op's kernel, in its order.
    pub args: Vec<Arg>,
}

pub struct TensorInfo {
    pub label: String,
    pub floats_per_image: usize,
    /// Stored as f32 whatever the graph's precision (the poses).
    pub always_f32: bool,
}

impl TensorInfo {
    /// How its numbers are stored in a graph of `precision`.
    pub fn stored_as(&self, precision: Precision) -> Precision {
        if self.always_f32 {
            Precision::F32
        } else {
            precision
        }
    }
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
    pub slot_bytes: Vec<usize>,
}

impl Graph {
    pub fn tensor(&mut self, label: impl Into<String>, floats_per_image: usize) -> TensorId {
        self.tensors.push(TensorInfo {
            label: label.into(),
            floats_per_image,
            always_f32: false,
        });
        self.tensors.len() - 1
    }

    /// A tensor stored as f32 in a graph of any precision.
    pub fn always_f32_tensor(
        &mut self,
        label: impl Into<String>,
        floats_per_image: usize,
    ) -> TensorId {
        let t = self.tensor(label, floats_per_image);
        self.tensors[t].always_f32 = true;
        t
    }

    pub fn tensor_id(&self, label: &str) -> thermalloc_core::Result<TensorId> {
        self.tensors
            .iter()
            .position(|t| t.label == label)
            .ok_or_else(|| {
                thermalloc_core::Error::Invalid(format!("the graph has no tensor named {label}"))
            })
    }

    pub fn push(
        &mut self,
        label: impl Into<String>,
        kernel: impl KernelOp + 'static,
        args: Vec<Arg>,
    ) {
        self.ops.push(Op {
            label: label.into(),
            kernel: Box::new(kernel),
            args,
        });
    }

    /// How each of `weights` weight buffers is stored in a graph of `precision`: f32 where the
    /// op's picked kernel binds it as a uniform (a uniform array's elements are 16-byte aligned,
    /// so the kernels that want one take f32 vec4s), else `precision`.
    pub fn weight_precisions(
        &self,
        picks: &Picks,
        weights: usize,
        precision: Precision,
    ) -> Vec<Precision> {
        let mut stored = vec![precision; weights];
        for (op, kernel) in self.ops.iter().zip(picks.kernels(self)) {
            let bindings = kernel.pipeline().bindings;
            for (arg, &(_, access)) in op.args.iter().zip(bindings) {
                if let (Arg::Weight(w), Access::Uniform) = (arg, access) {
                    stored[*w] = Precision::F32;
                }
            }
        }
        stored
    }

    /// Vec4s per image that op `op` reads through a texture when it runs `kernel` (0 where
    /// it reads none): the tensor bound at its [`Access::Texels`] binding.
    pub fn texel_vec4s_per_image(&self, op: usize, kernel: &dyn KernelOp) -> u64 {
        match texel_binding(kernel.pipeline().bindings).map(|i| self.ops[op].args[i]) {
            Some(Arg::Tensor(t)) => self.tensors[t].floats_per_image as u64 / 4,
            _ => 0,
        }
    }

    /// The most vec4s per image any op reads through a texture under `picks`: what the one
    /// texture they share holds per frame.
    pub fn texel_vec4s(&self, picks: &Picks) -> u64 {
        (picks.kernels(self).enumerate())
            .map(|(i, k)| self.texel_vec4s_per_image(i, k))
            .max()
            .unwrap_or(0)
    }

    /// FLOPs of one image as the ops count them (the cost model's figure, plus any op that
    /// does work the model does not, such as an identity `to_out`).
    pub fn flops_per_image(&self) -> u64 {
        self.ops.iter().map(|o| o.kernel.flops_per_image()).sum()
    }

    /// Assigns tensors to reusable slots: a tensor takes a slot from its first use to its last,
    /// then the slot is free for a later tensor (the best-fitting free slot, grown if need be).
    /// `keep` tensors stay live to the end. Sizes are in bytes of `precision`.
    pub fn plan(&self, keep: &[TensorId], precision: Precision) -> Plan {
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
        let mut slot_bytes: Vec<usize> = Vec::new();
        let mut free: Vec<usize> = Vec::new();
        for i in 0..self.ops.len() {
            for t in (0..n).filter(|&t| first[t] == i) {
                let info = &self.tensors[t];
                let need = info.floats_per_image * info.stored_as(precision).bytes();
                let fitting = free
                    .iter()
                    .enumerate()
                    .filter(|(_, &s)| slot_bytes[s] >= need)
                    .min_by_key(|(_, &s)| slot_bytes[s]);
                let largest = free.iter().enumerate().max_by_key(|(_, &s)| slot_bytes[s]);
                let slot = match fitting.or(largest) {
                    Some((pos, &s)) => {
                        free.swap_remove(pos);
                        s
                    }
                    None => {
                        slot_bytes.push(0);
                        slot_bytes.len() - 1
                    }
                };
                slot_bytes[slot] = slot_bytes[slot].max(need);
                slot_of[t] = slot;
            }
            for t in (0..n).filter(|&t| last[t] == i) {
                free.push(slot_of[t]);
            }
        }
        Plan {
            slot_of,
            slot_bytes,
        }
    }
}

impl Plan {
    /// Bytes of GPU memory one frame needs: the planned activation slots plus the three
    /// preprocessing planes (f32) at the input size.
    pub fn activation_bytes_per_frame(&self, input_pixels: usize) -> u64 {
        let slots: usize = self.slot_bytes.iter().sum();
        (slots + 3 * 4 * input_pixels) as u64
    }

    /// The largest single buffer one frame needs (a slot or a preprocessing plane): what a
    /// storage-binding limit divides into the batch that fits.
    pub fn largest_buffer_per_frame(&self, input_pixels: usize) -> u64 {
        let slot = self.slot_bytes.iter().max().copied().unwrap_or(4);
        slot.max(4 * input_pixels) as u64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::pooling::PoolOp;

    fn op() -> PoolOp {
        PoolOp {
            p: Default::default(),
        }
    }

    fn pool(graph: &mut Graph, src: TensorId, dst: TensorId) {
        graph.push("p", op(), vec![Arg::Tensor(src), Arg::Tensor(dst)]);
    }

    #[test]
    fn dead_tensors_give_their_slot_to_later_ones() {
        let mut g = Graph::default();
        let a = g.tensor("a", 100);
        let b = g.tensor("b", 50);
        let c = g.tensor("c", 80);
        let d = g.tensor("d", 10);
        g.push("a", op(), vec![Arg::Io(IoBuffer::Raw), Arg::Tensor(a)]);
        pool(&mut g, a, b);
        pool(&mut g, b, c);
        pool(&mut g, c, d);
        let plan = g.plan(&[d], Precision::F32);
        // a and c never live together; nor do b and d.
        assert_eq!(plan.slot_of[a], plan.slot_of[c]);
        assert_eq!(plan.slot_of[b], plan.slot_of[d]);
        assert_ne!(plan.slot_of[a], plan.slot_of[b]);
        assert_eq!(plan.slot_bytes.len(), 2);
        assert_eq!(plan.slot_bytes[plan.slot_of[a]], 400);
        assert_eq!(
            g.plan(&[d], Precision::F16).slot_bytes[plan.slot_of[a]],
            200
        );
    }

    #[test]
    fn kept_tensors_are_never_reused() {
        let mut g = Graph::default();
        let a = g.tensor("a", 4);
        let b = g.tensor("b", 4);
        let c = g.tensor("c", 4);
        g.push("a", op(), vec![Arg::Io(IoBuffer::Raw), Arg::Tensor(a)]);
        pool(&mut g, a, b);
        pool(&mut g, b, c);
        let plan = g.plan(&[a, c], Precision::F32);
        assert_ne!(plan.slot_of[a], plan.slot_of[c]);
    }
}
