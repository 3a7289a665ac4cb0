//! thermalloc: ThermalLoc thermal-camera relocalization — one frame in, a 6-DoF pose out —
//! on any GPU through wgpu, with a CPU reference of every op.
//!
//! The front door is [`Engine`]; the contract of a weights file is `shared/spec/model.md`,
//! which [`Model::load`] follows. The parts: [`model`] (what a weights file means, as data),
//! [`data`] (frames and datasets), [`pose`] (poses and metrics), [`cpu`] (the reference) and
//! [`gpu`] (the engine); the command line is `src/bin/thermalloc/`.

pub mod capi;
pub mod cpu;
pub mod data;
pub mod engine;
pub mod error;
pub mod gpu;
pub mod model;
pub mod pose;
pub mod stream;

pub use data::frame::Frame;
pub use engine::{
    list_adapters, memory_figures, probe_adapter, sharpened_8bit, AdapterListing, AdapterReport,
    Backend, Engine, EngineOptions, MemoryFigures, OpTiming, PickSource, Precision, TuneMode,
    TuneRecord, TuneReport, TuningOptions,
};
pub use error::{Error, Result};

/// The crate's version.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
pub use model::config::Config;
pub use model::Model;
pub use pose::Pose;
pub use stream::{Feeder, Stream, StreamOptions, StreamPose, StreamStats};
