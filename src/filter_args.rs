//! The pose filter's flags `infer`, `eval` and `stream` share.

use thermalloc::pose::filter::FilterOptions;
use thermalloc::Config;

#[derive(clap::Args)]
pub struct FilterArgs {
    /// Smooth poses over time: a causal constant-velocity filter that rejects a frame's pose
    /// too far from the prediction (noises from the weights' position_std).
    #[arg(long)]
    pub filter: bool,
    /// The filter's σ of a per-frame position, metres, every axis (default 0.3 × the RMS of position_std).
    #[arg(long, value_name = "METRES", requires = "filter")]
    pub filter_position_noise: Option<f64>,
    /// The filter's σ of a per-frame rotation, degrees (default 5).
    #[arg(long, value_name = "DEGREES", requires = "filter")]
    pub filter_rotation_noise: Option<f64>,
    /// σ of the velocity's random walk, metres per frame per √frame (default 0.008 × the RMS of position_std).
    #[arg(long, value_name = "METRES", requires = "filter")]
    pub filter_position_process: Option<f64>,
    /// σ of the angular velocity's random walk, degrees per frame per √frame (default 2).
    #[arg(long, value_name = "DEGREES", requires = "filter")]
    pub filter_rotation_process: Option<f64>,
}

impl FilterArgs {
    /// The filter's options for a model, or None without `--filter`.
    pub fn options(&self, config: &Config) -> thermalloc::Result<Option<FilterOptions>> {
        if !self.filter {
            return Ok(None);
        }
        let mut o = FilterOptions::for_config(config);
        if let Some(v) = self.filter_position_noise {
            o.position_noise = [v; 3];
        }
        if let Some(v) = self.filter_position_process {
            o.position_process = [v; 3];
        }
        if let Some(v) = self.filter_rotation_noise {
            o.rotation_noise_deg = v;
        }
        if let Some(v) = self.filter_rotation_process {
            o.rotation_process_deg = v;
        }
        o.validate()?;
        Ok(Some(o))
    }
}
