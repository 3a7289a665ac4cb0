//! thermalloc: ThermalLoc thermal-camera relocalization — one frame in, a 6-DoF pose out —
//! on any GPU through wgpu, with a CPU reference of every op.
//!
//! The front door is [`Engine`] (and [`Stream`] for live cameras); the contract of a weights
//! file is `shared/spec/model.md`, which [`Model::load`] follows. What it re-exports: [`model`]
//! (what a weights file means, as data), [`data`] (frames, datasets, bags and recordings),
//! [`pose`] (poses, the filter and metrics) and [`files`]. The backends it runs on, the CPU
//! reference and the GPU engine, are crates of their own and not part of this API.

pub mod adapters;
pub mod engine;
pub mod stream;

pub use thermalloc_core::{error, files, model, pose};
pub use thermalloc_data as data;

pub use adapters::{
    adapter_peaks, list_adapters, memory_figures, probe_adapter, shader_compiler_errors,
    AdapterReport,
};
pub use data::frame::{Frame, FrameFile};
pub use data::{FrameRef, OpenOptions};
pub use engine::{
    default_cache_dir, sharpened_8bit, AdapterListing, Backend, Engine, EngineOptions,
    MemoryFigures, OpTiming, Peaks, PickSource, Precision, TuneMode, TuneRecord, TuneReport,
    TuningOptions, VariantOverrides, FRAMES_WORTH_TUNING,
};
pub use error::{Error, Result};
pub use model::config::Config;
pub use model::Model;
pub use pose::Pose;
pub use stream::{Feeder, Stream, StreamOptions, StreamPose, StreamStats};
pub use thermalloc_core::VERSION;

/// Mesa prints `error: XDG_RUNTIME_DIR is invalid or not set` on every Vulkan start without
/// one (a fresh container, CI): a program gives it a private 0700 folder when the environment
/// has none. Call it first thing in `main`, before any thread starts (it sets the variable);
/// the command line and the test suites do, the library itself never does.
pub fn give_mesa_a_runtime_dir() {
    #[cfg(unix)]
    {
        use std::os::unix::fs::{DirBuilderExt, MetadataExt, PermissionsExt};
        let set =
            std::env::var_os("XDG_RUNTIME_DIR").is_some_and(|d| std::path::Path::new(&d).is_dir());
        if set {
            return;
        }
        let Ok(uid) = std::fs::metadata("/proc/self").map(|m| m.uid()) else {
            return;
        };
        let dir = std::env::temp_dir().join(format!("thermalloc-runtime-{uid}"));
        let _ = std::fs::DirBuilder::new().mode(0o700).create(&dir);
        let private = std::fs::symlink_metadata(&dir)
            .is_ok_and(|m| m.is_dir() && m.uid() == uid && m.permissions().mode() & 0o777 == 0o700);
        if private {
            // The caller runs this before any thread or Vulkan call.
            std::env::set_var("XDG_RUNTIME_DIR", &dir);
        }
    }
}
