//! GPU memory a model needs, from a planned graph: an engine's own (`Engine::memory_figures`),
//! or, with no device, the plan an adapter's policy makes (`build::memory_figures`, what
//! `info` reports).

use crate::graph::Plan;
use crate::precision::Precision;
use thermalloc_core::model::config::Config;

/// GPU memory of one planned graph.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub struct MemoryFigures {
    /// Planned activation slots, preprocessing planes and the texels (of the kernels that read
    /// an operand through a texture) of one frame.
    pub activations_per_frame: u64,
    /// The largest single buffer one frame needs: what the binding limit divides.
    pub largest_buffer_per_frame: u64,
    pub weights: u64,
}

impl MemoryFigures {
    /// The figures of `plan`, with `texel_vec4s` per frame (what
    /// [`crate::graph::Graph::texel_vec4s`] gives), and of `weights` stored as `stored`
    /// says (what [`crate::graph::Graph::weight_precisions`] gives), at `config`'s input
    /// size.
    pub(crate) fn of(
        plan: &Plan,
        texel_vec4s: u64,
        weights: &[(String, Vec<f32>)],
        stored: &[Precision],
        config: &Config,
    ) -> MemoryFigures {
        let pixels = config.input_height * config.input_width;
        MemoryFigures {
            activations_per_frame: plan.activation_bytes_per_frame(pixels) + 16 * texel_vec4s,
            largest_buffer_per_frame: plan.largest_buffer_per_frame(pixels),
            weights: (weights.iter().zip(stored))
                .map(|((_, d), s)| (d.len() * s.bytes()) as u64)
                .sum(),
        }
    }
}
