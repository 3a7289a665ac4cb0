//! GPU memory a model needs, from a planned graph: an engine's own (`Engine::memory_figures`),
//! or, with no device, the plan an adapter's policy makes (what `info` reports).

use crate::gpu::graph::{Graph, Plan};
use crate::gpu::kernels::VariantPolicy;
use crate::gpu::lowering::build_graph;
use crate::gpu::precision::Precision;
use crate::model::Model;

/// GPU memory of one planned graph.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub struct MemoryFigures {
    /// Planned activation slots and preprocessing planes of one frame.
    pub activations_per_frame: u64,
    /// The largest single buffer one frame needs: what the binding limit divides.
    pub largest_buffer_per_frame: u64,
    pub weights: u64,
}

impl MemoryFigures {
    /// The figures of `plan` for `graph`, whose weights are `weight_floats` long.
    pub(crate) fn of(
        graph: &Graph,
        plan: &Plan,
        weight_floats: &[usize],
        input_pixels: usize,
        precision: Precision,
    ) -> MemoryFigures {
        let stored = graph.weight_precisions(weight_floats.len(), precision);
        MemoryFigures {
            activations_per_frame: plan.activation_bytes_per_frame(input_pixels),
            largest_buffer_per_frame: plan.largest_buffer_per_frame(input_pixels),
            weights: (weight_floats.iter().zip(stored))
                .map(|(&n, s)| (n * s.bytes()) as u64)
                .sum(),
        }
    }
}

/// The figures of the graph `policy` lowers the model to, planned as an engine plans it.
pub fn memory_figures(model: &Model, policy: VariantPolicy, precision: Precision) -> MemoryFigures {
    let built = build_graph(model, policy);
    let plan = built.graph.plan(&[built.pose], precision);
    let floats: Vec<usize> = built.weights.iter().map(|(_, d)| d.len()).collect();
    let c = &model.config;
    MemoryFigures::of(
        &built.graph,
        &plan,
        &floats,
        c.input_height * c.input_width,
        precision,
    )
}
