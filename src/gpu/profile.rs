//! `bench --profile`: one batch with a GPU timestamp around every dispatch.

use crate::data::frame::Frame;
use crate::error::{Error, Result};
use crate::gpu::runtime::GpuEngine;

/// GPU time of one op of a profiled batch.
#[derive(Clone, Debug)]
pub struct OpTiming {
    pub label: String,
    /// Its kernel family (the shader file's stem), entry point and variant.
    pub family: &'static str,
    pub kernel: &'static str,
    pub variant: &'static str,
    pub seconds: f64,
    pub flops: u64,
    pub bytes: u64,
}

impl GpuEngine {
    /// Runs one batch (at most `capacity` frames) with a GPU timestamp around every op.
    pub fn profile(&mut self, frames: &[Frame]) -> Result<Vec<OpTiming>> {
        if !self.ctx.has_timestamps() {
            return Err(Error::Gpu(format!(
                "{} has no timestamp queries inside passes: no per-op profile",
                self.ctx.adapter_name()
            )));
        }
        let frames = &frames[..frames.len().min(self.capacity)];
        self.upload(frames)?;
        let ops = self.graph.ops.len();
        let queries = self.ctx.device.create_query_set(&wgpu::QuerySetDescriptor {
            label: Some("profile"),
            ty: wgpu::QueryType::Timestamp,
            count: ops as u32 + 1,
        });
        let submitted = self.submit(Some(&queries));
        self.read_poses(submitted)?;
        // Profiling only: these two are made per profiled batch, on purpose.
        let resolved = self.ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("timestamps"),
            size: 8 * (ops as u64 + 1),
            usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let readback = self.ctx.readback_buffer("timestamps", 2 * (ops + 1));
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        enc.resolve_query_set(&queries, 0..ops as u32 + 1, &resolved, 0);
        enc.copy_buffer_to_buffer(&resolved, 0, &readback, 0, 8 * (ops as u64 + 1));
        self.ctx.queue.submit([enc.finish()]);
        let words = self.ctx.read_mapped(&readback, 2 * (ops + 1))?;
        let ticks: Vec<u64> = words
            .chunks_exact(2)
            .map(|w| w[0].to_bits() as u64 | ((w[1].to_bits() as u64) << 32))
            .collect();
        let period = self.ctx.queue.get_timestamp_period() as f64;
        let batch = self.uploaded_batch();
        let b = batch.images as u64;
        Ok(self
            .graph
            .ops
            .iter()
            .enumerate()
            .map(|(i, op)| OpTiming {
                label: op.label.clone(),
                family: op.kernel.family(),
                kernel: self.pipelines[i].label,
                variant: op.kernel.variant(),
                seconds: ticks[i + 1].saturating_sub(ticks[i]) as f64 * period * 1e-9,
                flops: op.kernel.flops_per_image() * b,
                bytes: op.kernel.bytes(batch),
            })
            .collect())
    }
}
