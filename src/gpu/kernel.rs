//! One compute pipeline with its explicit bind-group layout: binding 0 is the params uniform,
//! then the storage buffers in binding order.

use crate::gpu::context::{Created, GpuContext};
use std::sync::OnceLock;

/// The common prelude (dispatch convention, activations) every kernel file is compiled with.
pub const COMMON: &str = include_str!("../../shaders/common.wgsl");

/// The full WGSL text of a kernel file.
pub fn with_prelude(source: &str) -> String {
    format!("{COMMON}\n{source}")
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Access {
    Read,
    ReadWrite,
    /// A uniform buffer beside the params (small, read by every lane alike).
    Uniform,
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

pub struct Kernel {
    pub label: &'static str,
    pub pipeline: wgpu::ComputePipeline,
    pub layout: wgpu::BindGroupLayout,
    /// Binding number and access of each buffer after the params, in the order `bind` takes them.
    pub storage: Vec<(u32, Access)>,
}

impl Kernel {
    pub fn new(
        ctx: &GpuContext,
        label: &'static str,
        source: &str,
        entry: &str,
        storage: &[(u32, Access)],
    ) -> Kernel {
        Kernel::with_constants(ctx, label, source, entry, storage, &[])
    }

    /// As `new`, with values for the shader's `override` constants.
    pub fn with_constants(
        ctx: &GpuContext,
        label: &'static str,
        source: &str,
        entry: &str,
        storage: &[(u32, Access)],
        constants: &[(&str, f64)],
    ) -> Kernel {
        let device = &ctx.device;
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(label),
            source: wgpu::ShaderSource::Wgsl(with_prelude(source).into()),
        });
        let mut entries = vec![wgpu::BindGroupLayoutEntry {
            binding: 0,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Uniform,
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        }];
        for &(binding, access) in storage {
            entries.push(wgpu::BindGroupLayoutEntry {
                binding,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: match access {
                        Access::Uniform => wgpu::BufferBindingType::Uniform,
                        _ => wgpu::BufferBindingType::Storage {
                            read_only: access == Access::Read,
                        },
                    },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            });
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
        Created::count(&ctx.created.pipelines);
        let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(label),
            layout: Some(&pipeline_layout),
            module: &module,
            entry_point: Some(entry),
            compilation_options: wgpu::PipelineCompilationOptions {
                constants,
                // Nothing reads workgroup memory before writing it.
                zero_initialize_workgroup_memory: false,
            },
            cache: None,
        });
        Kernel {
            label,
            pipeline,
            layout,
            storage: storage.to_vec(),
        }
    }

    /// A bind group of the params uniform and the storage buffers in `storage` order.
    pub fn bind(
        &self,
        ctx: &GpuContext,
        params: &wgpu::Buffer,
        buffers: &[&wgpu::Buffer],
    ) -> wgpu::BindGroup {
        assert_eq!(
            buffers.len(),
            self.storage.len(),
            "{}: wrong buffer count",
            self.label
        );
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: params.as_entire_binding(),
        }];
        for (&(binding, _), buf) in self.storage.iter().zip(buffers) {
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

    /// Runs once on its own: the plain path kernel tests and tools use.
    pub fn run(
        &self,
        ctx: &GpuContext,
        params: &[u8],
        grid: Grid,
        buffers: &[&wgpu::Buffer],
    ) -> crate::Result<()> {
        let uniform = ctx.uniform(self.label, params);
        let bg = self.bind(ctx, &uniform, buffers);
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            self.encode(&mut pass, &bg, grid);
        }
        ctx.queue.submit([enc.finish()]);
        ctx.check()
    }
}

/// A kernel compiled on first use: an engine runs few of the variants a family offers, and
/// compiling is most of an engine's build time on llvmpipe.
pub struct LazyKernel {
    label: &'static str,
    source: String,
    entry: &'static str,
    storage: Vec<(u32, Access)>,
    constants: Vec<(&'static str, f64)>,
    kernel: OnceLock<Kernel>,
}

impl LazyKernel {
    pub fn new(
        label: &'static str,
        source: &str,
        entry: &'static str,
        storage: &[(u32, Access)],
        constants: &[(&'static str, f64)],
    ) -> LazyKernel {
        LazyKernel {
            label,
            source: source.to_string(),
            entry,
            storage: storage.to_vec(),
            constants: constants.to_vec(),
            kernel: OnceLock::new(),
        }
    }

    pub fn get(&self, ctx: &GpuContext) -> &Kernel {
        self.kernel.get_or_init(|| {
            let (label, entry) = (self.label, self.entry);
            Kernel::with_constants(
                ctx,
                label,
                &self.source,
                entry,
                &self.storage,
                &self.constants,
            )
        })
    }

    /// The same kernel with one more override constant, not yet compiled.
    fn with_constant(&self, name: &'static str, value: f64) -> LazyKernel {
        let mut constants = self.constants.clone();
        constants.push((name, value));
        LazyKernel::new(
            self.label,
            &self.source,
            self.entry,
            &self.storage,
            &constants,
        )
    }
}

/// A kernel once per activation code (`ACT` in `shaders/common.wgsl`, `Act` here), so each
/// pipeline has its activation fixed at compile time.
pub struct PerActivation([LazyKernel; 3]);

impl PerActivation {
    pub fn new(kernel: LazyKernel) -> PerActivation {
        PerActivation([0u32, 1, 2].map(|act| kernel.with_constant("ACT", act as f64)))
    }

    /// The pipeline for an activation code of the params structs (`Act as u32`).
    pub fn get(&self, ctx: &GpuContext, act: u32) -> &Kernel {
        self.0[act as usize].get(ctx)
    }
}
