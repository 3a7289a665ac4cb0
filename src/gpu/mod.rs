//! The GPU backend: device, kernels, the planned graph and the engine that runs it.

pub mod context;
pub mod engine;
pub mod graph;
pub mod kernel;

pub use context::GpuContext;
pub use engine::GpuEngine;
