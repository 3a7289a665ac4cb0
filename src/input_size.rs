//! The `--height H --width W` pair of `bench`, `tune` and `info`: a model's figures at another
//! input size than its config's.

use std::path::Path;
use thermalloc::Model;

#[derive(clap::Args)]
pub struct InputSize {
    /// Another input height than the config's, with --width (the position embedding is
    /// zeroed: speed and sizes only).
    #[arg(long, requires = "width", value_parser = clap::value_parser!(u32).range(1..=8192))]
    height: Option<u32>,
    #[arg(long, requires = "height", value_parser = clap::value_parser!(u32).range(1..=8192))]
    width: Option<u32>,
}

impl InputSize {
    /// (height, width) where both were given.
    pub fn get(&self) -> Option<(usize, usize)> {
        self.height
            .zip(self.width)
            .map(|(h, w)| (h as usize, w as usize))
    }

    /// The model of a weights file, at this size where one was given.
    pub fn load(&self, weights: &Path) -> thermalloc::Result<Model> {
        let model = Model::load(weights)?;
        match self.get() {
            Some((h, w)) => model.resized_for_figures(h, w),
            None => Ok(model),
        }
    }
}
