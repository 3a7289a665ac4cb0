//! The `select` stage's value: the kernel each op of a lowered graph runs. An op runs the
//! kernel its lowering gave it (the fixed policy's pick) unless the timing cache or the tuner
//! chose another variant of it. The graph never changes after lowering; the runtime reads every
//! op's kernel through its picks.

use crate::graph::Graph;
use crate::kernels::KernelOp;

#[derive(Default)]
pub struct Picks {
    chosen: Vec<Option<Box<dyn KernelOp>>>,
}

impl Picks {
    /// The fixed policy: every op runs its lowering's kernel.
    pub fn fixed(graph: &Graph) -> Picks {
        Picks {
            chosen: graph.ops.iter().map(|_| None).collect(),
        }
    }

    /// Op `op` runs `kernel`, a variant of its lowering's.
    pub fn choose(&mut self, op: usize, kernel: Box<dyn KernelOp>) {
        self.chosen[op] = Some(kernel);
    }

    /// The kernel op `op` of `graph` runs.
    pub fn kernel<'a>(&'a self, graph: &'a Graph, op: usize) -> &'a dyn KernelOp {
        match &self.chosen[op] {
            Some(k) => k.as_ref(),
            None => graph.ops[op].kernel.as_ref(),
        }
    }

    /// Whether some op runs another variant than its lowering's.
    pub fn differ_from_fixed(&self, graph: &Graph) -> bool {
        (self.chosen.iter().zip(&graph.ops)).any(|(c, op)| {
            c.as_ref()
                .is_some_and(|k| k.variant() != op.kernel.variant())
        })
    }

    /// Every op's kernel, in graph order.
    pub fn kernels<'a>(&'a self, graph: &'a Graph) -> impl Iterator<Item = &'a dyn KernelOp> {
        (0..graph.ops.len()).map(move |i| self.kernel(graph, i))
    }
}
