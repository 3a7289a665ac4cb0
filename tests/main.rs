//! The integration tests, one crate: one build and one link instead of one per file, and the
//! fixtures each part builds (`common`) built once per process. A module per part; run one
//! with `cargo test --test suite kernels::`.

mod common;

/// Before the test harness starts its threads: Mesa gets a private runtime folder, as the
/// command line gives it (`thermalloc::give_mesa_a_runtime_dir`).
#[ctor::ctor]
fn give_mesa_a_runtime_dir() {
    thermalloc::give_mesa_a_runtime_dir();
}

mod cli;
mod datasets;
mod device;
mod eval;
mod fidelity;
mod flir;
mod frames;
mod fronts;
mod fuzz;
mod info;
mod kernels;
mod layout;
mod loader;
mod model;
mod peaks;
mod reference;
mod shaders;
mod soak;
mod sources;
mod stream;
mod system_kernels;
mod systems;
mod tuning;
mod validation;
mod variant_row;
mod variants;
