//! GPU memory a model needs, from its planned graph: what `info` reports, with no device.

use crate::gpu::kernels::VariantPolicy;
use crate::gpu::lowering::build_graph;
use crate::gpu::precision::Precision;
use crate::model::Model;

/// GPU memory a model needs, from its planned graph (variants do not change it).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MemoryFigures {
    /// Planned activation slots and preprocessing planes of one frame.
    pub activations_per_frame: u64,
    /// The largest single buffer one frame needs: what the binding limit divides.
    pub largest_buffer_per_frame: u64,
    pub weights: u64,
}

pub fn memory_figures(model: &Model, precision: Precision) -> MemoryFigures {
    let built = build_graph(model, VariantPolicy::default());
    let plan = built.graph.plan(&[built.pose], precision);
    let pixels = model.config.input_height * model.config.input_width;
    MemoryFigures {
        activations_per_frame: plan.activation_bytes_per_frame(pixels),
        largest_buffer_per_frame: plan.largest_buffer_per_frame(pixels),
        weights: (built.weights.iter())
            .zip(
                built
                    .graph
                    .weight_precisions(built.weights.len(), precision),
            )
            .map(|((_, d), stored)| (d.len() * stored.bytes()) as u64)
            .sum(),
    }
}
