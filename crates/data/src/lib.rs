//! Data as users keep it: frames from PNG, TIFF, raw streams, FLIR recordings and ROS bags;
//! evaluation datasets (poses.csv, STheReO, TUM); the synthetic scene; the pose writers (the
//! frames `open` found with their poses: [`Posed`]). The
//! only crate that knows a file format.

// The bag readers build C (sqlite, zstd, lz4), which wasm32-unknown-unknown has no compiler
// for: the web build reads frame files and FLIR recordings, not bags.
#[cfg(not(target_arch = "wasm32"))]
pub mod bag;
pub mod dataset;
pub mod flir;
pub mod frame;
pub mod posed;
pub mod raw;
pub mod source;
pub mod stamp;
pub mod synth;
pub mod tum;

pub use frame::FrameFile;
pub use posed::Posed;
pub use source::{open, FrameRef, OpenOptions, Origin};
pub use stamp::Stamp;
