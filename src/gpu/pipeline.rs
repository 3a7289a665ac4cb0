//! Compute pipelines and the one cache that makes them: a pipeline is keyed by (shader, entry
//! point, override constants) and compiled the first time something asks for it, never
//! otherwise. Each has an explicit bind-group layout: binding 0 is the params uniform, then
//! the buffers in the order its kernel family lists them.

use crate::gpu::context::{Created, GpuContext};
use crate::gpu::precision::Precision;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// The common prelude (dispatch convention, activations) every shader module starts with.
pub const COMMON: &str = include_str!("../../shaders/common.wgsl");

/// One WGSL module: the prelude, then its parts (a family's file; for a subgroup module the
/// family's file and then its subgroup entry points, since only that module needs the feature).
#[derive(Debug, PartialEq, Eq, Hash)]
pub struct Shader {
    /// The file it is named after, without `.wgsl`.
    pub name: &'static str,
    pub parts: &'static [&'static str],
}

impl Shader {
    /// The full text naga and wgpu compile, with `real` the precision's number type.
    pub fn text(&self, precision: Precision) -> String {
        let mut text = precision.header().to_string();
        text.push_str(COMMON);
        for part in self.parts {
            text.push('\n');
            text.push_str(part);
        }
        text
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Access {
    Read,
    ReadWrite,
    /// A uniform buffer beside the params (small, read by every lane alike).
    Uniform,
}

/// What an op runs: an entry point of a shader with its override constants, and the binding
/// number and access of each buffer after the params, in the order the op's arguments come.
#[derive(Clone, Debug, PartialEq)]
pub struct PipelineSpec {
    pub shader: &'static Shader,
    pub entry: &'static str,
    pub constants: Vec<(&'static str, u32)>,
    pub bindings: &'static [(u32, Access)],
}

impl PipelineSpec {
    /// An entry point without override constants.
    pub fn plain(
        shader: &'static Shader,
        entry: &'static str,
        bindings: &'static [(u32, Access)],
    ) -> PipelineSpec {
        PipelineSpec {
            shader,
            entry,
            constants: Vec::new(),
            bindings,
        }
    }
}

/// How many workgroups a dispatch needs, before folding into x and y.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Grid {
    /// One invocation per number, 64 to a workgroup.
    Flat(u32),
    /// `Flat(n)` once per frame of the batch (z = frame).
    PerFrame { invocations: u32, frames: u32 },
    /// One workgroup per frame.
    WorkgroupPerFrame(u32),
    /// Explicit workgroup counts (x: column tiles, y: row tiles, folded into y and z; shaders
    /// read the row tile with `tile_row`).
    Tiles { x: u32, y: u32 },
}

impl Grid {
    /// The first row of this grid's workgroups only (one frame, one row of tiles): a dispatch
    /// that writes part of its output, for the tuner's test of a broken variant.
    pub fn first_row(self) -> Grid {
        match self {
            Grid::Flat(n) => Grid::Flat(n.min(64)),
            Grid::PerFrame { invocations, .. } => Grid::PerFrame {
                invocations: invocations.min(64),
                frames: 1,
            },
            Grid::WorkgroupPerFrame(_) => Grid::WorkgroupPerFrame(1),
            Grid::Tiles { x, .. } => Grid::Tiles { x, y: 1 },
        }
    }

    /// Workgroup counts (x, y, z) with x and y ≤ 65535.
    pub fn workgroups(self) -> [u32; 3] {
        let fold = |invocations: u32, z: u32| {
            let groups = invocations.div_ceil(64).max(1);
            let x = groups.min(65535);
            [x, groups.div_ceil(x), z]
        };
        match self {
            Grid::Flat(n) => fold(n, 1),
            Grid::PerFrame {
                invocations,
                frames,
            } => fold(invocations, frames),
            Grid::WorkgroupPerFrame(frames) => [1, 1, frames],
            Grid::Tiles { x, y } => {
                let rows = y.clamp(1, 65535);
                [x.max(1), rows, y.div_ceil(rows).max(1)]
            }
        }
    }
}

/// A compiled compute pipeline with its bind-group layout.
pub struct Pipeline {
    pub label: &'static str,
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
    bindings: &'static [(u32, Access)],
}

impl Pipeline {
    fn compile(ctx: &GpuContext, spec: &PipelineSpec, precision: Precision) -> Pipeline {
        let device = &ctx.device;
        let label = spec.entry;
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(spec.shader.name),
            source: wgpu::ShaderSource::Wgsl(spec.shader.text(precision).into()),
        });
        let entry = |binding, ty| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty,
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        };
        let mut entries = vec![entry(0, wgpu::BufferBindingType::Uniform)];
        for &(binding, access) in spec.bindings {
            entries.push(entry(
                binding,
                match access {
                    Access::Uniform => wgpu::BufferBindingType::Uniform,
                    _ => wgpu::BufferBindingType::Storage {
                        read_only: access == Access::Read,
                    },
                },
            ));
        }
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some(label),
            entries: &entries,
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some(label),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let constants: Vec<(&str, f64)> = spec
            .constants
            .iter()
            .map(|&(name, v)| (name, v as f64))
            .collect();
        Created::count(&ctx.created.pipelines);
        let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(label),
            layout: Some(&pipeline_layout),
            module: &module,
            entry_point: Some(spec.entry),
            compilation_options: wgpu::PipelineCompilationOptions {
                constants: &constants,
                // Nothing reads workgroup memory before writing it.
                zero_initialize_workgroup_memory: false,
            },
            cache: ctx.pipeline_cache(),
        });
        Pipeline {
            label,
            pipeline,
            layout,
            bindings: spec.bindings,
        }
    }

    /// A bind group of the params uniform and the buffers in binding-list order.
    pub fn bind(
        &self,
        ctx: &GpuContext,
        params: &wgpu::Buffer,
        buffers: &[&wgpu::Buffer],
    ) -> wgpu::BindGroup {
        assert_eq!(
            buffers.len(),
            self.bindings.len(),
            "{}: wrong buffer count",
            self.label
        );
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: params.as_entire_binding(),
        }];
        for (&(binding, _), buf) in self.bindings.iter().zip(buffers) {
            entries.push(wgpu::BindGroupEntry {
                binding,
                resource: buf.as_entire_binding(),
            });
        }
        Created::count(&ctx.created.bind_groups);
        ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(self.label),
            layout: &self.layout,
            entries: &entries,
        })
    }

    pub fn encode(
        &self,
        pass: &mut wgpu::ComputePass<'_>,
        bind_group: &wgpu::BindGroup,
        grid: Grid,
    ) {
        let [x, y, z] = grid.workgroups();
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, bind_group, &[]);
        pass.dispatch_workgroups(x, y, z);
    }
}

type Key = (
    &'static str,
    &'static str,
    Vec<(&'static str, u32)>,
    Precision,
);

/// Every pipeline of a context, compiled on first use.
#[derive(Default)]
pub struct PipelineCache {
    compiled: Mutex<HashMap<Key, Arc<Pipeline>>>,
}

impl PipelineCache {
    pub fn get(
        &self,
        ctx: &GpuContext,
        spec: &PipelineSpec,
        precision: Precision,
    ) -> Arc<Pipeline> {
        let key = (
            spec.shader.name,
            spec.entry,
            spec.constants.clone(),
            precision,
        );
        let mut compiled = self.compiled.lock().unwrap_or_else(|p| p.into_inner());
        compiled
            .entry(key)
            .or_insert_with(|| Arc::new(Pipeline::compile(ctx, spec, precision)))
            .clone()
    }

    /// Runs one op on its own for `batch`, buffers in its binding order and stored in
    /// `precision`: the plain path that kernel tests and benchmarks use (a uniform and a bind
    /// group made per call).
    pub fn run(
        &self,
        ctx: &GpuContext,
        precision: Precision,
        op: &dyn crate::gpu::kernels::KernelOp,
        batch: crate::gpu::kernels::Batch,
        buffers: &[&wgpu::Buffer],
    ) -> crate::Result<()> {
        let pipeline = self.get(ctx, &op.pipeline(), precision);
        let uniform = ctx.uniform(pipeline.label, &op.uniform(batch));
        let bind_group = pipeline.bind(ctx, &uniform, buffers);
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            pipeline.encode(&mut pass, &bind_group, op.grid(batch));
        }
        ctx.queue.submit([enc.finish()]);
        ctx.check()
    }
}
