//! `bench --profile`: one batch with a GPU timestamp around every dispatch.

use crate::runtime::Runtime;
use thermalloc_core::error::{Error, Result};
use thermalloc_core::frame::Frame;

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

impl Runtime {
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
        let ticks = self.ctx.read_timestamps(&queries, ops + 1)?;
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
                family: self.kernel(i).family(),
                kernel: self.pipelines[i].label,
                variant: self.kernel(i).variant(),
                seconds: ticks[i + 1].saturating_sub(ticks[i]) as f64 * period * 1e-9,
                flops: self.kernel(i).flops_per_image() * b,
                bytes: self.kernel(i).bytes(batch, self.precision),
            })
            .collect())
    }
}
