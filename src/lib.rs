//! thermalloc: ThermalLoc thermal-camera relocalization — one frame in, a 6-DoF pose out —
//! on any GPU through wgpu, with a CPU reference of every op.
//!
//! The contract of a weights file is `shared/spec/model.md`; [`model::Model::load`] follows it.

pub mod arch;
pub mod bench;
pub mod config;
pub mod cpu;
pub mod dataset;
pub mod engine;
pub mod error;
pub mod eval;
pub mod fixtures;
pub mod frame;
pub mod gpu;
pub mod kernels;
pub mod metrics;
pub mod model;
pub mod output;
pub mod pose;
pub mod stats;
pub mod synth;
pub mod weights;

pub use config::Config;
pub use engine::{Backend, Engine, EngineOptions};
pub use error::{Error, Result};
pub use frame::Frame;
pub use model::Model;
pub use pose::Pose;
