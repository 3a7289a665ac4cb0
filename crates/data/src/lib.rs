//! Data as users keep it: frames from PNG, TIFF, raw streams, FLIR recordings and ROS bags;
//! evaluation datasets (poses.csv, STheReO, TUM); the synthetic scene; the pose writers (the
//! frames `open` found with their poses: [`Posed`]). The
//! only crate that knows a file format.

pub mod bag;
pub mod dataset;
pub mod flir;
pub mod frame;
pub mod posed;
pub mod raw;
pub mod source;
pub mod synth;
pub mod tum;

pub use frame::FrameFile;
pub use posed::Posed;
pub use source::{open, FrameRef, OpenOptions, Origin};
