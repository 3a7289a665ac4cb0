//! Compute pipelines and the one cache that makes them: a pipeline is keyed by (shader, entry
//! point, override constants) and compiled the first time something asks for it, never
//! otherwise. Each has an explicit bind-group layout: binding 0 is the params uniform, then
//! the buffers in the order its kernel family lists them. A pipeline that reads a buffer through
//! `textureLoad` ([`Access::Texels`]) comes with the copy that fills its texture, and binding it
//! gives both ([`Bound`]).

use crate::context::{Created, GpuContext};
use crate::kernels::texels::TexelCopyOp;
use crate::kernels::{Batch, KernelOp};
use crate::precision::Precision;
use crate::texels::Texels;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// The common prelude (dispatch convention, activations) every shader module starts with.
pub const COMMON: &str = include_str!("../shaders/common.wgsl");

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
    /// A buffer of vec4s read through `textureLoad`: the buffer given for it is copied into a
    /// [`Texels`] texture right before the dispatch, and the texture is bound.
    Texels,
    /// The rgba32float storage texture that copy writes.
    TexelsOut,
}

/// Which of a binding list's buffers (by position) is read through a texture.
pub fn texel_binding(bindings: &[(u32, Access)]) -> Option<usize> {
    bindings.iter().position(|b| b.1 == Access::Texels)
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
    /// The copy that fills the texture of its [`Access::Texels`] binding, where it has one.
    texel_copy: Option<Arc<Pipeline>>,
}

/// The vec4s to copy into `texels` for a pipeline's [`Access::Texels`] binding.
pub struct TexelInput<'a> {
    pub texels: &'a Texels,
    pub vec4s: u32,
}

/// A pipeline's bind group, and that of the copy that runs before it where it reads a buffer
/// through a texture.
pub struct Bound {
    group: wgpu::BindGroup,
    copy: Option<BoundCopy>,
}

struct BoundCopy {
    group: wgpu::BindGroup,
    grid: Grid,
    _uniform: wgpu::Buffer,
}

impl Pipeline {
    fn compile(
        ctx: &GpuContext,
        spec: &PipelineSpec,
        precision: Precision,
        texel_copy: Option<Arc<Pipeline>>,
    ) -> Pipeline {
        let device = &ctx.device;
        let label = spec.entry;
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(spec.shader.name),
            source: wgpu::ShaderSource::Wgsl(spec.shader.text(precision).into()),
        });
        let entry = |binding, ty| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty,
            count: None,
        };
        let buffer = |ty| wgpu::BindingType::Buffer {
            ty,
            has_dynamic_offset: false,
            min_binding_size: None,
        };
        let mut entries = vec![entry(0, buffer(wgpu::BufferBindingType::Uniform))];
        for &(binding, access) in spec.bindings {
            entries.push(entry(
                binding,
                match access {
                    Access::Uniform => buffer(wgpu::BufferBindingType::Uniform),
                    Access::Read | Access::ReadWrite => buffer(wgpu::BufferBindingType::Storage {
                        read_only: access == Access::Read,
                    }),
                    Access::Texels => wgpu::BindingType::Texture {
                        sample_type: wgpu::TextureSampleType::Float { filterable: false },
                        view_dimension: wgpu::TextureViewDimension::D2,
                        multisampled: false,
                    },
                    Access::TexelsOut => wgpu::BindingType::StorageTexture {
                        access: wgpu::StorageTextureAccess::WriteOnly,
                        format: wgpu::TextureFormat::Rgba32Float,
                        view_dimension: wgpu::TextureViewDimension::D2,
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
            cache: ctx.driver_cache(),
        });
        Pipeline {
            label,
            pipeline,
            layout,
            bindings: spec.bindings,
            texel_copy,
        }
    }

    /// Which of its buffers (by position in the binding list) it reads through a texture.
    pub fn texel_binding(&self) -> Option<usize> {
        texel_binding(self.bindings)
    }

    fn group(
        &self,
        ctx: &GpuContext,
        params: &wgpu::Buffer,
        resources: Vec<wgpu::BindingResource<'_>>,
    ) -> wgpu::BindGroup {
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: params.as_entire_binding(),
        }];
        for (&(binding, _), resource) in self.bindings.iter().zip(resources) {
            entries.push(wgpu::BindGroupEntry { binding, resource });
        }
        Created::count(&ctx.created.bind_groups);
        ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(self.label),
            layout: &self.layout,
            entries: &entries,
        })
    }

    /// The params uniform and the buffers in binding-list order, bound; a buffer read
    /// through a texture is bound as `texels`, which the copy bound with it fills first.
    pub fn bind(
        &self,
        ctx: &GpuContext,
        params: &wgpu::Buffer,
        buffers: &[&wgpu::Buffer],
        texels: Option<TexelInput<'_>>,
    ) -> Bound {
        assert_eq!(
            buffers.len(),
            self.bindings.len(),
            "{}: wrong buffer count",
            self.label
        );
        let staged = self.texel_binding();
        let resources = (buffers.iter().enumerate())
            .map(|(i, buf)| match (Some(i) == staged, &texels) {
                (true, Some(t)) => wgpu::BindingResource::TextureView(&t.texels.view),
                _ => buf.as_entire_binding(),
            })
            .collect();
        let group = self.group(ctx, params, resources);
        let copy = match (staged, &self.texel_copy, texels) {
            (Some(i), Some(copy), Some(t)) => {
                assert!(
                    t.vec4s as u64 <= t.texels.vec4s,
                    "{}: texels too small",
                    self.label
                );
                let op = TexelCopyOp { vec4s: t.vec4s };
                let uniform = ctx.uniform("texels", &op.uniform(Batch::of(1)));
                let resources = vec![
                    buffers[i].as_entire_binding(),
                    wgpu::BindingResource::TextureView(&t.texels.view),
                ];
                Some(BoundCopy {
                    group: copy.group(ctx, &uniform, resources),
                    grid: op.grid(Batch::of(1)),
                    _uniform: uniform,
                })
            }
            (None, _, None) => None,
            _ => panic!(
                "{}: texels given where not read, or needed and not given",
                self.label
            ),
        };
        Bound { group, copy }
    }

    /// Dispatches it (after the copy into its texture, where it reads one).
    pub fn encode(&self, pass: &mut wgpu::ComputePass<'_>, bound: &Bound, grid: Grid) {
        if let (Some(copy), Some(bound_copy)) = (&self.texel_copy, &bound.copy) {
            copy.dispatch(pass, &bound_copy.group, bound_copy.grid);
        }
        self.dispatch(pass, &bound.group, grid);
    }

    fn dispatch(&self, pass: &mut wgpu::ComputePass<'_>, group: &wgpu::BindGroup, grid: Grid) {
        let [x, y, z] = grid.workgroups();
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, group, &[]);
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
pub struct Pipelines {
    compiled: Mutex<HashMap<Key, Arc<Pipeline>>>,
}

impl Pipelines {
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
        // Before the lock: the copy is a pipeline of this cache too.
        let texel_copy = (texel_binding(spec.bindings).is_some())
            .then(|| self.get(ctx, &TexelCopyOp { vec4s: 0 }.pipeline(), precision));
        let mut compiled = self.compiled.lock().unwrap_or_else(|p| p.into_inner());
        compiled
            .entry(key)
            .or_insert_with(|| Arc::new(Pipeline::compile(ctx, spec, precision, texel_copy)))
            .clone()
    }

    /// Runs one op on its own for `batch`, buffers in its binding order and stored in
    /// `precision`: the plain path that kernel tests and benchmarks use (a uniform, a bind
    /// group and any texture made per call).
    pub fn run(
        &self,
        ctx: &GpuContext,
        precision: Precision,
        op: &dyn KernelOp,
        batch: Batch,
        buffers: &[&wgpu::Buffer],
    ) -> thermalloc_core::Result<()> {
        let pipeline = self.get(ctx, &op.pipeline(), precision);
        let uniform = ctx.uniform(pipeline.label, &op.uniform(batch));
        let texels = texels_for(ctx, &pipeline, buffers, precision)?;
        let input = texels.as_ref().map(|(texels, vec4s)| TexelInput {
            texels,
            vec4s: *vec4s,
        });
        let bind_group = pipeline.bind(ctx, &uniform, buffers, input);
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            pipeline.encode(&mut pass, &bind_group, op.grid(batch));
        }
        ctx.queue.submit([enc.finish()]);
        ctx.check()
    }
}

/// A texture for the whole buffer a pipeline reads through one (`precision` numbers), and how
/// many vec4s that is; None for a pipeline that reads none.
pub fn texels_for(
    ctx: &GpuContext,
    pipeline: &Pipeline,
    buffers: &[&wgpu::Buffer],
    precision: Precision,
) -> thermalloc_core::Result<Option<(Texels, u32)>> {
    let Some(i) = pipeline.texel_binding() else {
        return Ok(None);
    };
    let vec4s = buffers[i].size() / (4 * precision.bytes() as u64);
    Ok(Some((Texels::new(ctx, vec4s)?, vec4s as u32)))
}
