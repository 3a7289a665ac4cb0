//! The engine flags `infer`, `eval` and `bench` share.

use thermalloc::{Backend, EngineOptions, Precision};

#[derive(clap::Args)]
pub struct EngineArgs {
    /// gpu (the wgpu engine) or cpu (the f64 reference).
    #[arg(long, default_value = "gpu")]
    pub backend: Backend,
    /// Frames per GPU submission.
    #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u32).range(1..=4096))]
    pub batch: u32,
    /// How the GPU stores activations and weights; accumulation is f32 in both. f16 needs the
    /// adapter's SHADER_F16. f32 or f16.
    #[arg(long, default_value = "f32")]
    pub precision: Precision,
    /// The most pixels a frame may have: a file whose header says more is refused before its
    /// pixels are allocated.
    #[arg(long, default_value_t = thermalloc::data::frame::DEFAULT_MAX_PIXELS)]
    pub max_pixels: usize,
}

impl EngineArgs {
    /// The environment's options, these flags over them.
    pub fn options(&self) -> thermalloc::Result<EngineOptions> {
        Ok(EngineOptions {
            backend: self.backend,
            max_batch: self.batch as usize,
            precision: self.precision,
            max_pixels: self.max_pixels,
            ..EngineOptions::from_env()?
        })
    }
}
