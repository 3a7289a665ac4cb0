//! The runtime: the planned graph's buffers, bind groups made once per batch size, and
//! batches of frames run as one compute pass and one submission each, reading back only the
//! B×7 pose numbers; a call of several batches submits each before reading the last one's.

use crate::context::GpuContext;
use crate::graph::{Arg, Graph, IoBuffer, Plan, TensorId};
use crate::kernels::preprocess::FrameInfo;
use crate::kernels::texels::texel_input;
use crate::kernels::{Batch, KernelOp};
use crate::memory::MemoryFigures;
use crate::picks::Picks;
use crate::pipeline::{Bound, Pipeline, Pipelines, TexelInput};
use crate::precision::Precision;
use crate::spec::PipelineSpec;
use crate::texels::Texels;
use std::collections::HashMap;
use std::ops::Range;
use std::sync::Arc;
use thermalloc_core::error::{Error, Result};
use thermalloc_core::frame::Frame;
use thermalloc_core::model::config::Config;
use thermalloc_core::model::preprocess::gaussian_taps;
use thermalloc_core::pose::Pose;

/// A submitted batch whose poses are still to be read.
pub struct InFlight {
    submission: wgpu::SubmissionIndex,
    staging: usize,
    frames: usize,
}

/// The bind groups and uniforms of every op for one batch size.
pub(crate) struct Prepared {
    bind_groups: Vec<Bound>,
    // Kept alive for the bind groups.
    _uniforms: Vec<wgpu::Buffer>,
}

struct IoBuffers {
    frames: wgpu::Buffer,
    ranges: wgpu::Buffer,
    taps: wgpu::Buffer,
    raw: wgpu::Buffer,
    pre: wgpu::Buffer,
    tmp: wgpu::Buffer,
    pixel_capacity: usize,
}

/// What stage `allocate` takes: the lowered graph and its weights, the tensors kept, and the
/// plan for `capacity` frames.
pub(crate) struct Planned {
    pub graph: Graph,
    pub weights: Vec<(String, Vec<f32>)>,
    pub pose: TensorId,
    pub kept: Vec<TensorId>,
    pub plan: Plan,
    pub capacity: usize,
    pub config: Config,
    pub precision: Precision,
}

pub struct Runtime {
    pub ctx: Arc<GpuContext>,
    /// The context's pipelines, which other runtimes on it share.
    pub(crate) cache: Arc<Pipelines>,
    /// Each op's pipeline, in graph order.
    pub(crate) pipelines: Vec<Arc<Pipeline>>,
    /// The kernel each op runs.
    picks: Picks,
    config: Config,
    /// How activations and storage weights are stored.
    pub precision: Precision,
    pub graph: Graph,
    pub plan: Plan,
    /// GPU memory of this engine's plan.
    pub memory: MemoryFigures,
    /// Frames per submission: the requested batch, or fewer where the adapter's limits say so.
    pub capacity: usize,
    weights: Vec<wgpu::Buffer>,
    slots: Vec<wgpu::Buffer>,
    unused: wgpu::Buffer,
    /// The texture the ops that read an operand through one share, where any does.
    texels: Option<Texels>,
    io: IoBuffers,
    pose_tensor: TensorId,
    kept: Vec<TensorId>,
    /// Two readback buffers, so a batch can be submitted while the last one's poses are
    /// still to be read.
    staging: [wgpu::Buffer; 2],
    next_staging: usize,
    /// The dispatches the last batch's pass recorded, as the encoder counted them.
    dispatches_recorded: usize,
    pub(crate) prepared: HashMap<usize, Prepared>,
    /// Reused host-side staging of raw pixels.
    pub(crate) upload: Vec<f32>,
    pub(crate) infos: Vec<FrameInfo>,
}

impl Runtime {
    /// Stage `allocate`: the planned slots for `capacity` frames, the weights (each stored as
    /// its picked kernel binds it), the preprocessing buffers, and each op's pipeline as `picks`
    /// choose it, compiled now rather than on a first frame.
    pub(crate) fn allocate(
        ctx: Arc<GpuContext>,
        planned: Planned,
        picks: Picks,
    ) -> Result<Runtime> {
        let Planned {
            graph,
            weights: weight_data,
            pose: pose_tensor,
            kept,
            plan,
            capacity,
            config,
            precision,
        } = planned;
        let stored = graph.weight_precisions(&picks, weight_data.len(), precision);
        let texel_vec4s = graph.texel_vec4s(&picks);
        let memory = MemoryFigures::of(&plan, texel_vec4s, &weight_data, &stored, &config);
        let weights = (weight_data.iter().zip(stored))
            .map(|((label, d), stored)| ctx.storage_as(label, d, stored))
            .collect();
        let slots = (plan.slot_bytes.iter().enumerate())
            .map(|(i, &b)| ctx.empty_bytes(&format!("slot{i}"), b * capacity))
            .collect();
        let taps: Vec<f32> = gaussian_taps(config.sigma)
            .iter()
            .map(|&t| t as f32)
            .collect();
        let pixels = config.input_height * config.input_width * capacity;
        let io = IoBuffers {
            frames: ctx.empty_storage("frames", 4 * capacity),
            ranges: ctx.empty_storage("ranges", 2 * capacity),
            taps: ctx.storage("taps", &taps),
            raw: ctx.empty_storage("raw", pixels),
            pre: ctx.empty_storage("pre", pixels),
            tmp: ctx.empty_storage("tmp", pixels),
            pixel_capacity: pixels,
        };
        let mut engine = Runtime {
            // Four floats: a vec4 binding needs 16 bytes.
            unused: ctx.empty_storage("unused", 4),
            texels: None,
            staging: [0, 1].map(|_| ctx.readback_buffer("poses", 7 * capacity)),
            next_staging: 0,
            dispatches_recorded: 0,
            cache: Pipelines::of(&ctx),
            pipelines: Vec::new(),
            picks: Picks::default(),
            config,
            precision,
            graph,
            plan,
            memory,
            capacity,
            weights,
            slots,
            io,
            pose_tensor,
            kept,
            prepared: HashMap::new(),
            upload: Vec::new(),
            infos: Vec::new(),
            ctx,
        };
        engine.adopt(picks)?;
        Ok(engine)
    }

    /// Runs `picks` from now on: each op's pipeline as they choose it (the pipeline cache
    /// keeps those compiled before), the texture they read through grown where they need a
    /// larger one, and bind groups made afresh.
    pub(crate) fn adopt(&mut self, picks: Picks) -> Result<()> {
        let vec4s = self.graph.texel_vec4s(&picks) * self.capacity as u64;
        if vec4s > self.texels.as_ref().map_or(0, |t| t.vec4s) {
            self.texels = Some(Texels::new(&self.ctx, vec4s)?);
        }
        let specs: Vec<PipelineSpec> = picks.kernels(&self.graph).map(|k| k.pipeline()).collect();
        self.cache.compile_all(&self.ctx, &specs, self.precision);
        self.pipelines = (specs.iter())
            .map(|spec| (self.cache).get(&self.ctx, spec, self.precision))
            .collect();
        self.picks = picks;
        self.prepared.clear();
        Ok(())
    }

    /// The picks, for the tuner to add to; the runtime runs them again once they are adopted.
    pub(crate) fn take_picks(&mut self) -> Picks {
        std::mem::take(&mut self.picks)
    }

    /// The kernel op `op` runs.
    pub fn kernel(&self, op: usize) -> &dyn KernelOp {
        self.picks.kernel(&self.graph, op)
    }

    pub fn config(&self) -> &Config {
        &self.config
    }

    pub(crate) fn buffer(&self, arg: Arg) -> &wgpu::Buffer {
        match arg {
            Arg::Tensor(t) => &self.slots[self.plan.slot_of[t]],
            Arg::Weight(w) => &self.weights[w],
            Arg::Unused => &self.unused,
            Arg::Io(io) => match io {
                IoBuffer::Frames => &self.io.frames,
                IoBuffer::Raw => &self.io.raw,
                IoBuffer::Ranges => &self.io.ranges,
                IoBuffer::Pre => &self.io.pre,
                IoBuffer::Tmp => &self.io.tmp,
                IoBuffer::Taps => &self.io.taps,
            },
        }
    }

    fn prepare(&self, batch: usize) -> Prepared {
        let mut uniforms = Vec::new();
        let mut bind_groups = Vec::new();
        let batch = Batch::of(batch as u32);
        for (i, (op, pipeline)) in self.graph.ops.iter().zip(&self.pipelines).enumerate() {
            let kernel = self.kernel(i);
            let uniform = self.ctx.uniform(&op.label, &kernel.uniform(batch));
            let buffers: Vec<&wgpu::Buffer> = op.args.iter().map(|&a| self.buffer(a)).collect();
            let texels = self.texel_input(i, kernel, batch);
            bind_groups.push(pipeline.bind(&self.ctx, &uniform, &buffers, texels));
            uniforms.push(uniform);
        }
        Prepared {
            bind_groups,
            _uniforms: uniforms,
        }
    }

    /// What op `op` running `kernel` for `batch` copies into the engine's texture, where it
    /// reads an operand through one (`adopt` sized the texture for it).
    pub(crate) fn texel_input(
        &self,
        op: usize,
        kernel: &dyn KernelOp,
        batch: Batch,
    ) -> Option<TexelInput<'_>> {
        let per_image = self.graph.texel_vec4s_per_image(op, kernel);
        (per_image > 0).then(|| {
            texel_input(
                &self.ctx,
                &self.cache,
                self.texels.as_ref().expect("adopt sizes the texture"),
                (per_image * batch.images as u64) as u32,
                self.precision,
            )
        })
    }

    /// Makes room for this many raw pixels; a rare reallocation that drops the bind groups.
    fn reserve_pixels(&mut self, pixels: usize) {
        if pixels <= self.io.pixel_capacity {
            return;
        }
        let cap = pixels.next_power_of_two();
        self.io.raw = self.ctx.empty_storage("raw", cap);
        self.io.pre = self.ctx.empty_storage("pre", cap);
        self.io.tmp = self.ctx.empty_storage("tmp", cap);
        self.io.pixel_capacity = cap;
        self.prepared.clear();
    }

    /// Poses of any number of frames: at most `capacity` per submission, and fewer where
    /// their raw pixels would pass the adapter's binding limit. Each batch is uploaded and
    /// submitted before the previous one's poses are read, so the host's share of a batch
    /// (pixel conversion, upload) overlaps the GPU's work on the one before.
    pub fn infer(&mut self, frames: &[Frame]) -> Result<Vec<Pose>> {
        let mut out = Vec::with_capacity(frames.len());
        let mut in_flight: Option<InFlight> = None;
        for range in self.batches(frames)? {
            self.upload(&frames[range])?;
            let submitted = self.submit(None);
            if let Some(previous) = in_flight.replace(submitted) {
                out.extend(self.read_poses(previous)?);
            }
        }
        if let Some(last) = in_flight {
            out.extend(self.read_poses(last)?);
        }
        Ok(out)
    }

    /// [`Runtime::infer`] without blocking (a browser's one thread): each batch's poses are
    /// awaited before the next is uploaded.
    pub async fn infer_async(&mut self, frames: &[Frame]) -> Result<Vec<Pose>> {
        let mut out = Vec::with_capacity(frames.len());
        for range in self.batches(frames)? {
            self.upload(&frames[range])?;
            let batch = self.submit(None);
            let values = (self.ctx)
                .read_mapped_async(&self.staging[batch.staging], batch.frames * 7)
                .await?;
            out.extend(poses_of(&values));
        }
        Ok(out)
    }

    /// Uploads and submits the first frames of `frames` that fit one submission, and says how
    /// many it took. Two may be outstanding (there are two readback buffers): read one with
    /// `read_poses` before submitting a third.
    pub fn submit_first(&mut self, frames: &[Frame]) -> Result<(InFlight, usize)> {
        let Some(range) = self.batches(frames)?.into_iter().next() else {
            return Err(Error::Invalid("a submission of no frames".into()));
        };
        self.upload(&frames[range.clone()])?;
        Ok((self.submit(None), range.len()))
    }

    /// The frames of each submission, in order.
    fn batches(&self, frames: &[Frame]) -> Result<Vec<Range<usize>>> {
        let limit = self.ctx.max_binding_bytes() as usize / 4;
        let mut batches = Vec::new();
        let mut start = 0;
        while start < frames.len() {
            let mut end = start;
            let mut pixels = 0;
            while end < frames.len()
                && end - start < self.capacity
                && pixels + frames[end].pixel_count() <= limit
            {
                pixels += frames[end].pixel_count();
                end += 1;
            }
            if end == start {
                let f = &frames[start];
                return Err(Error::Invalid(format!(
                    "a {}×{} frame needs {} bytes, above this adapter's max_storage_buffer_binding_size of {} bytes",
                    f.width,
                    f.height,
                    f.pixel_count() * 4,
                    limit * 4
                )));
            }
            batches.push(start..end);
            start = end;
        }
        Ok(batches)
    }

    /// Stages a batch's pixels and frame table on the queue.
    pub(crate) fn upload(&mut self, frames: &[Frame]) -> Result<()> {
        self.ctx.check_alive()?;
        let limit = self.ctx.max_binding_bytes() as usize / 4;
        self.upload.clear();
        self.infos.clear();
        for f in frames {
            self.infos.push(FrameInfo {
                width: f.width as u32,
                height: f.height as u32,
                offset: self.upload.len() as u32,
                sixteen_bit: f.is_sixteen_bit() as u32,
            });
            self.upload.extend(f.values_f32());
        }
        // `infer` splits batches by this limit; `profile` checks it here.
        if self.upload.len() > limit {
            return Err(Error::Invalid(format!(
                "{} raw pixels in one batch exceed the adapter's binding limit of {limit} floats",
                self.upload.len()
            )));
        }
        self.reserve_pixels(self.upload.len());
        self.ctx
            .queue
            .write_buffer(&self.io.frames, 0, bytemuck::cast_slice(&self.infos));
        self.ctx
            .queue
            .write_buffer(&self.io.raw, 0, bytemuck::cast_slice(&self.upload));
        self.ensure_prepared(frames.len());
        Ok(())
    }

    /// The bind groups and uniforms of a batch of `b` frames, made once per picks.
    fn ensure_prepared(&mut self, b: usize) {
        if !self.prepared.contains_key(&b) {
            let p = self.prepare(b);
            self.prepared.insert(b, p);
        }
    }

    /// Encodes the whole graph for the uploaded batch as one compute pass and submits it, with
    /// a timestamp around every dispatch when `timestamps` is given; the poses go to the next
    /// of the two readback buffers.
    pub(crate) fn submit(&mut self, timestamps: Option<&wgpu::QuerySet>) -> InFlight {
        let b = self.infos.len();
        let batch = self.uploaded_batch();
        let prepared = &self.prepared[&b];
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("thermalloc batch"),
                timestamp_writes: None,
            });
            let mut recorded = 0;
            for (i, (pipeline, bg)) in self.pipelines.iter().zip(&prepared.bind_groups).enumerate()
            {
                if let Some(q) = timestamps {
                    pass.write_timestamp(q, i as u32);
                }
                recorded += pipeline.encode(&mut pass, bg, self.kernel(i).grid(batch));
            }
            self.dispatches_recorded = recorded;
            if let Some(q) = timestamps {
                pass.write_timestamp(q, self.graph.ops.len() as u32);
            }
        }
        let staging = self.next_staging;
        self.next_staging = 1 - staging;
        let pose = self.buffer(Arg::Tensor(self.pose_tensor));
        enc.copy_buffer_to_buffer(pose, 0, &self.staging[staging], 0, (b * 7 * 4) as u64);
        InFlight {
            submission: self.ctx.queue.submit([enc.finish()]),
            staging,
            frames: b,
        }
    }

    /// Waits for a submitted batch and reads its poses.
    /// The batch now uploaded, as its ops are dispatched for it.
    pub(crate) fn uploaded_batch(&self) -> Batch {
        Batch {
            images: self.infos.len() as u32,
            max_pixels: self
                .infos
                .iter()
                .map(|f| f.width * f.height)
                .max()
                .unwrap_or(0),
        }
    }

    pub fn read_poses(&self, batch: InFlight) -> Result<Vec<Pose>> {
        let values = self.ctx.read_mapped_after(
            &self.staging[batch.staging],
            batch.frames * 7,
            Some(batch.submission),
        )?;
        Ok(poses_of(&values))
    }

    /// Runs the last batch again on the inputs already on the GPU (benchmarks).
    pub fn rerun(&mut self) -> Result<Vec<Pose>> {
        if self.infos.is_empty() {
            return Err(Error::Invalid("rerun before any batch was run".into()));
        }
        // Picks adopted since the upload (the tuner's whole-model runs) bind anew.
        self.ensure_prepared(self.infos.len());
        let submitted = self.submit(None);
        self.read_poses(submitted)
    }

    /// Reads back a tensor named in `new_keeping` after a run, for `batch` images.
    pub fn read_tensor(&self, label: &str, batch: usize) -> Result<Vec<f32>> {
        let t = self.graph.tensor_id(label)?;
        if !self.kept.contains(&t) {
            return Err(Error::Invalid(format!(
                "tensor {label} was not kept; its slot is reused"
            )));
        }
        let info = &self.graph.tensors[t];
        self.ctx.read_as(
            self.buffer(Arg::Tensor(t)),
            info.floats_per_image * batch,
            info.stored_as(self.precision),
        )
    }
}

impl Runtime {
    /// Dispatches per batch: one per op, and one more per op that reads an operand through a
    /// texture (the copy into it).
    /// The dispatches the last submitted batch recorded into its pass (0 before the first):
    /// counted where they are encoded, apart from the graph's count in [`Runtime::dispatches`].
    pub fn dispatches_recorded(&self) -> usize {
        self.dispatches_recorded
    }

    pub fn dispatches(&self) -> usize {
        let copies = (self.picks.kernels(&self.graph).enumerate())
            .filter(|&(i, k)| self.graph.texel_vec4s_per_image(i, k) > 0)
            .count();
        self.graph.ops.len() + copies
    }

    /// The variant each op runs: (op label, family, variant).
    pub fn variants(&self) -> Vec<(&str, &'static str, &'static str)> {
        let kernels = self.picks.kernels(&self.graph);
        (self.graph.ops.iter().zip(kernels))
            .map(|(op, k)| (op.label.as_str(), k.family(), k.variant()))
            .collect()
    }
}

/// The poses in a readback of 7 numbers each.
fn poses_of(values: &[f32]) -> Vec<Pose> {
    (values.chunks_exact(7))
        .map(|c| Pose::from_array([c[0], c[1], c[2], c[3], c[4], c[5], c[6]]))
        .collect()
}
