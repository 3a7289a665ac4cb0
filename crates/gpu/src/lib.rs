//! The GPU backend, with its WGSL kernels in `shaders/` beside this crate: the device ([`context`]), the pipeline cache ([`pipeline`]), the stored
//! number format ([`precision`]), the kernel families ([`kernels`]), the graph as data
//! ([`graph`]), the model lowered to it ([`lowering`]) and the memory it plans ([`memory`]), the
//! kernel each op runs ([`picks`]), the runtime that runs batches ([`runtime`], [`profile`]),
//! the tuner that times each op's variants on the adapter ([`tuning`]), the texture of the
//! kernels that read an operand through one ([`texels`]), and the stages from a model to a
//! runtime ([`build`]); and the adapter's own peaks, measured ([`peaks`]).

pub mod build;
pub mod context;
pub mod graph;
pub mod kernels;
pub mod lowering;
pub mod memory;
pub mod peaks;
pub mod picks;
pub mod pipeline;
pub mod precision;
pub mod profile;
pub mod readback;
pub mod runtime;
pub mod spec;
pub mod texels;
pub mod trials;
pub mod tuning;

pub use context::GpuContext;
pub use peaks::Peaks;
pub use precision::Precision;
pub use profile::OpTiming;
pub use runtime::Runtime;
