//! The library's front door: load a weights file once, then frames in, poses out, on the GPU
//! or on the CPU reference.

use crate::error::Result;
use crate::frame::Frame;
use crate::gpu::{GpuContext, GpuEngine};
use crate::model::Model;
use crate::pose::Pose;
use std::path::Path;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    Gpu,
    Cpu,
}

#[derive(Clone, Debug)]
pub struct EngineOptions {
    pub backend: Backend,
    /// Frames per GPU submission (fewer if the adapter's limits require).
    pub max_batch: usize,
    /// A substring of the adapter name; else `THERMALLOC_ADAPTER`, else the fastest adapter.
    pub adapter: Option<String>,
}

impl Default for EngineOptions {
    fn default() -> Self {
        EngineOptions {
            backend: Backend::Gpu,
            max_batch: 8,
            adapter: None,
        }
    }
}

enum Runner {
    Gpu(Box<GpuEngine>),
    Cpu,
}

pub struct Engine {
    model: Model,
    runner: Runner,
}

impl Engine {
    pub fn new(weights: &Path, options: &EngineOptions) -> Result<Engine> {
        Engine::from_model(Model::load(weights)?, options)
    }

    pub fn from_model(model: Model, options: &EngineOptions) -> Result<Engine> {
        let runner = match options.backend {
            Backend::Cpu => Runner::Cpu,
            Backend::Gpu => {
                let ctx = GpuContext::new(options.adapter.as_deref())?;
                Runner::Gpu(Box::new(GpuEngine::new(ctx, &model, options.max_batch)?))
            }
        };
        Ok(Engine { model, runner })
    }

    pub fn model(&self) -> &Model {
        &self.model
    }

    /// What runs the model: the adapter's name, or the CPU reference.
    pub fn device_name(&self) -> String {
        match &self.runner {
            Runner::Gpu(g) => g.ctx.adapter_name(),
            Runner::Cpu => "CPU reference (f64)".to_string(),
        }
    }

    /// The pose of each frame, in order.
    pub fn infer(&mut self, frames: &[Frame]) -> Result<Vec<Pose>> {
        match &mut self.runner {
            Runner::Gpu(g) => g.infer(frames),
            Runner::Cpu => Ok(crate::cpu::infer(&self.model, frames)),
        }
    }
}
