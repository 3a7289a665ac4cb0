//! Data as users keep it: frames (PNG, TIFF), evaluation datasets (poses.csv, STheReO, TUM),
//! the synthetic scene, test frames, and output files written whole.

pub mod bag;
pub mod dataset;
pub mod files;
pub mod flir;
pub mod frame;
pub mod raw;
pub mod synth;
pub mod test_frames;
pub mod tum;
