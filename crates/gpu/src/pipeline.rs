//! Compute pipelines and the one cache that makes them: a pipeline is keyed by (shader, entry
//! point, override constants, precision) and compiled the first time something asks for it,
//! never otherwise. Each has an explicit bind-group layout: binding 0 is the params uniform,
//! then the buffers in the order its kernel family lists them. A pipeline that reads a buffer
//! through `textureLoad` ([`Access::Texels`]) is bound with the copy that fills its texture
//! ([`TexelInput`]), and encoding it dispatches both. It knows pipelines as plain data
//! ([`crate::spec`]), never a kernel family.

use crate::context::{Created, GpuContext};
use crate::precision::Precision;
use crate::spec::{texel_binding, Access, Grid, PipelineSpec};
use crate::texels::Texels;
use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, Weak};

/// A compiled compute pipeline with its bind-group layout.
pub struct Pipeline {
    pub label: &'static str,
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
    bindings: &'static [(u32, Access)],
}

/// What fills the texture of a pipeline's [`Access::Texels`] binding before it runs: the copy
/// pipeline (`kernels::texels` makes it), its params, its grid, and the texture.
pub struct TexelInput<'a> {
    pub texels: &'a Texels,
    pub copy: Arc<Pipeline>,
    pub params: wgpu::Buffer,
    pub grid: Grid,
}

/// A pipeline's bind group, and that of the copy that runs before it where it reads a buffer
/// through a texture.
pub struct Bound {
    group: wgpu::BindGroup,
    copy: Option<BoundCopy>,
}

struct BoundCopy {
    pipeline: Arc<Pipeline>,
    group: wgpu::BindGroup,
    grid: Grid,
    _params: wgpu::Buffer,
}

/// Override constants the adapter decides, given to every module that declares one (a
/// pipeline cache belongs to one device, so they need no place in its key): the narrowest
/// subgroups the driver may run, which the subgroup kernels branch on once compiled.
fn adapter_constants(ctx: &GpuContext) -> [(&'static str, f64); 1] {
    [("SUBGROUP_MIN_LANES", ctx.info.subgroup_min_size as f64)]
}

impl Pipeline {
    /// Compiles `spec` as a runtime does and says what the device rejected, if anything: its
    /// own shader compiler's message (Tint's in a browser, naga's natively).
    pub async fn compile_error(
        ctx: &GpuContext,
        spec: &PipelineSpec,
        precision: Precision,
    ) -> Option<String> {
        let scope = ctx.device.push_error_scope(wgpu::ErrorFilter::Validation);
        drop(Pipeline::compile(ctx, spec, precision));
        scope.pop().await.map(|e| e.to_string())
    }

    fn compile(ctx: &GpuContext, spec: &PipelineSpec, precision: Precision) -> Pipeline {
        let device = &ctx.device;
        let label = spec.entry;
        let text = spec.shader.text(precision);
        let declared = (adapter_constants(ctx).into_iter())
            .filter(|(name, _)| text.contains(&format!("override {name}:")));
        let constants: Vec<(&str, f64)> = (spec.constants.iter())
            .map(|&(name, v)| (name, v as f64))
            .chain(declared)
            .collect();
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(spec.shader.name),
            source: wgpu::ShaderSource::Wgsl(text.into()),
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
        let copy = match (staged, texels) {
            (Some(i), Some(t)) => {
                let resources = vec![
                    buffers[i].as_entire_binding(),
                    wgpu::BindingResource::TextureView(&t.texels.view),
                ];
                Some(BoundCopy {
                    group: t.copy.group(ctx, &t.params, resources),
                    pipeline: t.copy,
                    grid: t.grid,
                    _params: t.params,
                })
            }
            (None, None) => None,
            _ => panic!(
                "{}: texels given where not read, or needed and not given",
                self.label
            ),
        };
        Bound { group, copy }
    }

    /// Dispatches it (after the copy into its texture, where it reads one), and says how many
    /// dispatches it recorded into the pass.
    pub fn encode(&self, pass: &mut wgpu::ComputePass<'_>, bound: &Bound, grid: Grid) -> usize {
        let copied = match &bound.copy {
            Some(copy) => copy.pipeline.dispatch(pass, &copy.group, copy.grid),
            None => 0,
        };
        copied + self.dispatch(pass, &bound.group, grid)
    }

    /// Dispatches it without the copy into its texture, which reads as the last copy left it:
    /// the peaks' repeated texture loads.
    pub fn encode_without_copy(
        &self,
        pass: &mut wgpu::ComputePass<'_>,
        bound: &Bound,
        grid: Grid,
    ) -> usize {
        self.dispatch(pass, &bound.group, grid)
    }

    /// Records one dispatch: 1.
    fn dispatch(
        &self,
        pass: &mut wgpu::ComputePass<'_>,
        group: &wgpu::BindGroup,
        grid: Grid,
    ) -> usize {
        let [x, y, z] = grid.workgroups();
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, group, &[]);
        pass.dispatch_workgroups(x, y, z);
        1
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

/// The pipelines of each context alive in this process (those of a context gone are dropped at
/// the next call).
static OF_CONTEXT: Mutex<Vec<(Weak<GpuContext>, Arc<Pipelines>)>> = Mutex::new(Vec::new());

impl Pipelines {
    /// The one set of pipelines of `ctx`, shared by every runtime on it and kept as long as
    /// the context: a pipeline compiled for one engine is not compiled again for the next.
    pub fn of(ctx: &Arc<GpuContext>) -> Arc<Pipelines> {
        let mut all = OF_CONTEXT.lock().unwrap_or_else(|p| p.into_inner());
        all.retain(|(c, _)| c.strong_count() > 0);
        let found = (all.iter()).find(|(c, _)| std::ptr::eq(c.as_ptr(), Arc::as_ptr(ctx)));
        match found {
            Some((_, p)) => p.clone(),
            None => {
                let made = Arc::new(Pipelines::default());
                all.push((Arc::downgrade(ctx), made.clone()));
                made
            }
        }
    }

    pub fn get(
        &self,
        ctx: &GpuContext,
        spec: &PipelineSpec,
        precision: Precision,
    ) -> Arc<Pipeline> {
        let mut compiled = self.compiled.lock().unwrap_or_else(|p| p.into_inner());
        compiled
            .entry(key_of(spec, precision))
            .or_insert_with(|| Arc::new(Pipeline::compile(ctx, spec, precision)))
            .clone()
    }

    /// Compiles those of `specs` not compiled yet, on as many threads as the machine has
    /// cores: a driver compiles each pipeline on the calling thread (llvmpipe spends 0.25–0.45
    /// s on each GEMM's), and wgpu's device may be called from several at once.
    pub fn compile_all<'a>(
        &self,
        ctx: &GpuContext,
        specs: impl IntoIterator<Item = &'a PipelineSpec>,
        precision: Precision,
    ) {
        let mut missing: Vec<(Key, &PipelineSpec)> = Vec::new();
        {
            let compiled = self.compiled.lock().unwrap_or_else(|p| p.into_inner());
            for spec in specs {
                let key = key_of(spec, precision);
                if !compiled.contains_key(&key) && !missing.iter().any(|(k, _)| *k == key) {
                    missing.push((key, spec));
                }
            }
        }
        // The longest shaders first, so that no thread is left with a long one at the end.
        missing
            .sort_by_cached_key(|(_, spec)| std::cmp::Reverse(spec.shader.text(precision).len()));
        // A browser has one thread (and `available_parallelism` says nothing there).
        let threads = match cfg!(target_arch = "wasm32") {
            true => 1,
            false => std::thread::available_parallelism().map_or(1, |n| n.get()),
        };
        let next = AtomicUsize::new(0);
        // A worker: the next pipeline no worker has taken, until none is left.
        let work = || {
            let mut mine = Vec::new();
            while let Some((key, spec)) = missing.get(next.fetch_add(1, Ordering::Relaxed)) {
                mine.push((
                    key.clone(),
                    Arc::new(Pipeline::compile(ctx, spec, precision)),
                ));
            }
            mine
        };
        let made: Vec<(Key, Arc<Pipeline>)> = match threads {
            1 => work(),
            _ => std::thread::scope(|scope| {
                let workers: Vec<_> = (0..threads.min(missing.len()))
                    .map(|_| scope.spawn(work))
                    .collect();
                (workers.into_iter())
                    .flat_map(|w| w.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
                    .collect()
            }),
        };
        let mut compiled = self.compiled.lock().unwrap_or_else(|p| p.into_inner());
        for (key, pipeline) in made {
            compiled.entry(key).or_insert(pipeline);
        }
    }
}

fn key_of(spec: &PipelineSpec, precision: Precision) -> Key {
    (
        spec.shader.name,
        spec.entry,
        spec.constants.clone(),
        precision,
    )
}
