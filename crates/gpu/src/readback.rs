//! Results read back to the CPU: mapped buffers, waited for (natively) or awaited (the
//! browser's path, where nothing may block), and the tests' and profiler's copies.

use crate::context::{Created, GpuContext};
use crate::precision::Precision;
use thermalloc_core::error::{Error, Result};

impl GpuContext {
    /// The first `count` ticks of a timestamp query set, once written.
    pub fn read_timestamps(&self, queries: &wgpu::QuerySet, count: usize) -> Result<Vec<u64>> {
        // Profiling and tuning only: these two are made per call, on purpose.
        let resolved = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("timestamps"),
            size: 8 * count as u64,
            usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let readback = self.readback_buffer("timestamps", 2 * count);
        let mut enc = self.device.create_command_encoder(&Default::default());
        enc.resolve_query_set(queries, 0..count as u32, &resolved, 0);
        enc.copy_buffer_to_buffer(&resolved, 0, &readback, 0, 8 * count as u64);
        self.queue.submit([enc.finish()]);
        let words = self.read_mapped(&readback, 2 * count)?;
        Ok(words
            .chunks_exact(2)
            .map(|w| w[0].to_bits() as u64 | ((w[1].to_bits() as u64) << 32))
            .collect())
    }

    pub fn readback_buffer(&self, label: &str, floats: usize) -> wgpu::Buffer {
        Created::count(&self.created.buffers);
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: (floats.max(1) * 4) as u64,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    /// Waits for the queue and reads the first `floats` numbers of a MAP_READ buffer.
    pub fn read_mapped(&self, buffer: &wgpu::Buffer, floats: usize) -> Result<Vec<f32>> {
        self.read_mapped_after(buffer, floats, None)
    }

    /// As `read_mapped`, waiting only for `submission` (None: everything submitted), so that
    /// later submissions keep the GPU busy meanwhile.
    pub fn read_mapped_after(
        &self,
        buffer: &wgpu::Buffer,
        floats: usize,
        submission: Option<wgpu::SubmissionIndex>,
    ) -> Result<Vec<f32>> {
        let slice = buffer.slice(..(floats.max(1) * 4) as u64);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.device
            .poll(wgpu::PollType::Wait {
                submission_index: submission,
                timeout: None,
            })
            .map_err(|e| {
                // A lost device fails the submission; its loss, reported once the device has
                // been polled, is the more useful message.
                let _ = self.device.poll(wgpu::PollType::Poll);
                match self.check_alive() {
                    Err(lost) => lost,
                    Ok(()) => Error::Gpu(format!("waiting for the GPU: {e}")),
                }
            })?;
        let mapped = rx
            .recv()
            .map_err(|_| Error::Gpu("the map callback never ran".into()))?;
        self.take_mapped(buffer, floats, mapped)
    }

    /// [`GpuContext::read_mapped`] without blocking: in a browser the buffer is mapped while
    /// the caller awaits (there `poll` waits for nothing; natively it waits for the queue).
    pub async fn read_mapped_async(
        &self,
        buffer: &wgpu::Buffer,
        floats: usize,
    ) -> Result<Vec<f32>> {
        let slice = buffer.slice(..(floats.max(1) * 4) as u64);
        let (tx, rx) = futures_channel::oneshot::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| Error::Gpu(format!("waiting for the GPU: {e}")))?;
        let mapped = rx
            .await
            .map_err(|_| Error::Gpu("the map callback never ran".into()))?;
        self.take_mapped(buffer, floats, mapped)
    }

    /// The first `floats` numbers of a buffer once `mapped` says it is mapped, then unmapped.
    fn take_mapped(
        &self,
        buffer: &wgpu::Buffer,
        floats: usize,
        mapped: std::result::Result<(), wgpu::BufferAsyncError>,
    ) -> Result<Vec<f32>> {
        if let Err(e) = mapped {
            // A lost device is the likely cause, and the more useful message.
            self.check_alive()?;
            return Err(Error::Gpu(format!("reading results back: {e}")));
        }
        let slice = buffer.slice(..(floats.max(1) * 4) as u64);
        let out = {
            let view = slice
                .get_mapped_range()
                .map_err(|e| Error::Gpu(format!("reading results back: {e}")))?;
            bytemuck::cast_slice::<u8, f32>(&view)[..floats].to_vec()
        };
        buffer.unmap();
        self.check()?;
        Ok(out)
    }

    /// Copies a storage buffer back to the CPU (tests and tools; the engine reads only poses).
    pub fn read(&self, buffer: &wgpu::Buffer, floats: usize) -> Result<Vec<f32>> {
        self.read_as(buffer, floats, Precision::F32)
    }

    /// As `read`, for a buffer of numbers stored in `precision`.
    pub fn read_as(
        &self,
        buffer: &wgpu::Buffer,
        count: usize,
        precision: Precision,
    ) -> Result<Vec<f32>> {
        let words = (count * precision.bytes()).div_ceil(4);
        let staging = self.readback_buffer("readback", words);
        let mut enc = self.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(buffer, 0, &staging, 0, (words.max(1) * 4) as u64);
        self.queue.submit([enc.finish()]);
        let raw = self.read_mapped(&staging, words)?;
        Ok(precision.decode(bytemuck::cast_slice(&raw), count))
    }
}
