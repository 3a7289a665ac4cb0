//! The core of thermalloc, shared by every other crate and knowing no device, file format or
//! backend: the one error type, a frame as a value, poses with their filter and metrics, what
//! a weights file means (the model's config, typed weights and cost), and files written whole.

pub mod error;
pub mod files;
pub mod frame;
pub mod model;
pub mod pose;

pub use error::{Error, Result};
pub use frame::Frame;
pub use model::config::Config;
pub use model::Model;
pub use pose::Pose;

/// The version of thermalloc (every crate of the workspace carries the same one).
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
