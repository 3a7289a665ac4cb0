//! The wgpu device: adapter choice, limits, and the plain buffer helpers everything else uses.

use crate::precision::Precision;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock, Weak};
use thermalloc_core::error::{Error, Result};
use wgpu::util::DeviceExt;

/// The narrowest subgroups the subgroup kernels serve (their workgroups of 8 are one subgroup,
/// or two of 4): every width Vulkan and WebGPU allow.
pub const SUBGROUP_KERNEL_LANES: u32 = 4;

/// Which adapter to open, and the limits to plan with on it.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct DeviceRequest {
    /// A substring of the adapter's name (any case); None: the highest-performance adapter.
    pub adapter: Option<String>,
    /// The adapter at this position of [`list_adapters`]; not with `adapter`.
    pub adapter_index: Option<usize>,
    /// Bytes: lowers the storage-binding and buffer-size limits the engine plans with below the
    /// adapter's, so that how batches are capped and split can be seen (and tested) cheaply on
    /// any adapter. At least 256.
    pub max_binding_bytes: Option<u64>,
    /// Asks for WebGPU's default limits instead of the adapter's (`wgpu::Limits::default()`:
    /// 128 MiB storage bindings, 256 MiB buffers, 16 KiB of workgroup memory, 256 invocations
    /// a workgroup, 8 storage buffers a stage), what a browser grants a page that asks for
    /// nothing more: an engine that runs within them runs there.
    pub webgpu_default_limits: bool,
    /// wgpu's debugging flags: its own validation and, on Vulkan, the Khronos validation layer
    /// where it is installed (`vulkan-validationlayers`), which reports API misuse that a
    /// lenient driver lets pass. Each message goes to the `log` facade (target
    /// `wgpu_hal::vulkan::instance`, warnings and errors) for the application to show or count.
    pub validation: bool,
}

/// The adapter's limits (or WebGPU's defaults), the binding and buffer sizes lowered to
/// `max_binding_bytes`.
fn lowered_limits(adapter: wgpu::Limits, request: &DeviceRequest) -> Result<wgpu::Limits> {
    let mut limits = match request.webgpu_default_limits {
        true => wgpu::Limits::default(),
        false => adapter,
    };
    let Some(bytes) = request.max_binding_bytes else {
        return Ok(limits);
    };
    if bytes < 256 {
        return Err(Error::Invalid(format!(
            "a binding limit of {bytes} bytes: expected at least 256"
        )));
    }
    // A binding's size is a multiple of 4.
    limits.max_storage_buffer_binding_size = bytes.min(limits.max_storage_buffer_binding_size) & !3;
    limits.max_buffer_size = limits.max_buffer_size.min(bytes);
    Ok(limits)
}

#[cfg(target_arch = "wasm32")]
const NO_ADAPTER_HELP: &str = "this browser offers no WebGPU adapter: use a browser with \
WebGPU turned on (Chrome or Edge 113+, Firefox 141+, Safari 26), or the CPU backend";
#[cfg(not(target_arch = "wasm32"))]
const NO_ADAPTER_HELP: &str =
    "no GPU adapter found (Vulkan, Metal or DX12). On Linux without a GPU, \
install the Mesa software rasteriser: `apt-get install mesa-vulkan-drivers` (lavapipe), \
or run with `--backend cpu`.";

pub struct GpuContext {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    pub limits: wgpu::Limits,
    pub features: wgpu::Features,
    /// The first validation or out-of-memory error the device raised, kept until read.
    errors: Arc<Mutex<Option<String>>>,
    /// Why the device was lost, once it is: every later call fails with it.
    lost: Arc<Mutex<Option<String>>>,
    /// GPU objects made through this context, so tests can check that running frames makes none.
    pub created: Created,
    /// The driver's pipeline cache and the file it is kept in, where the adapter has one.
    driver_cache: OnceLock<(wgpu::PipelineCache, PathBuf)>,
    /// Whether `limits` are lower than the adapter's own (a binding limit or WebGPU's
    /// defaults asked for): what is measured here is not the adapter's to keep.
    pub limits_lowered: bool,
}

/// Counts of the GPU objects made through a context.
#[derive(Debug, Default)]
pub struct Created {
    pub buffers: std::sync::atomic::AtomicUsize,
    pub bind_groups: std::sync::atomic::AtomicUsize,
    pub pipelines: std::sync::atomic::AtomicUsize,
}

impl Created {
    pub(crate) fn count(counter: &std::sync::atomic::AtomicUsize) {
        counter.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    }

    /// (buffers, bind groups, pipelines) so far.
    pub fn snapshot(&self) -> (usize, usize, usize) {
        use std::sync::atomic::Ordering::Relaxed;
        (
            self.buffers.load(Relaxed),
            self.bind_groups.load(Relaxed),
            self.pipelines.load(Relaxed),
        )
    }
}

fn backends() -> wgpu::Backends {
    match cfg!(target_arch = "wasm32") {
        true => wgpu::Backends::BROWSER_WEBGPU,
        false => wgpu::Backends::VULKAN | wgpu::Backends::METAL | wgpu::Backends::DX12,
    }
}

/// An adapter of this machine, as [`list_adapters`] numbers them.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct AdapterListing {
    /// Its position in wgpu's enumeration: what `adapter_index` selects.
    pub index: usize,
    pub name: String,
    /// "Vulkan", "Metal" or "Dx12".
    pub backend: String,
    /// "DiscreteGpu", "IntegratedGpu", "VirtualGpu", "Cpu" or "Other".
    pub device_type: String,
}

/// The instance every adapter is enumerated and opened through, so that `list_adapters`'
/// numbering is the one `GpuContext::new` takes.
fn instance(validation: bool) -> wgpu::Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
    desc.backends = backends();
    if validation {
        desc.flags = wgpu::InstanceFlags::debugging();
    }
    wgpu::Instance::new(desc)
}

/// Every adapter on this machine, in the order `adapter_index` counts them.
pub fn list_adapters() -> Vec<AdapterListing> {
    pollster::block_on(instance(false).enumerate_adapters(backends()))
        .iter()
        .enumerate()
        .map(|(index, a)| {
            let i = a.get_info();
            AdapterListing {
                index,
                name: i.name,
                backend: format!("{:?}", i.backend),
                device_type: format!("{:?}", i.device_type),
            }
        })
        .collect()
}

/// The adapter `find` picks among every adapter's name, or an error saying what is missing
/// (`missing` of the names) and what there is.
async fn pick_adapter(
    instance: &wgpu::Instance,
    find: impl FnOnce(&[String]) -> Option<usize>,
    missing: impl FnOnce(&[String]) -> String,
) -> Result<wgpu::Adapter> {
    let mut all = instance.enumerate_adapters(backends()).await;
    let names: Vec<String> = all.iter().map(|a| a.get_info().name).collect();
    match find(&names) {
        Some(at) => Ok(all.swap_remove(at)),
        None if names.is_empty() => Err(Error::NoAdapter(NO_ADAPTER_HELP.to_string())),
        None => Err(Error::NoAdapter(format!(
            "{}; found {names:?}",
            missing(&names)
        ))),
    }
}

/// The contexts open in this process, by what was asked for.
static OPEN: Mutex<Vec<(DeviceRequest, Weak<GpuContext>)>> = Mutex::new(Vec::new());

/// The open context for `request`, once those gone or lost are forgotten.
fn alive(
    open: &mut Vec<(DeviceRequest, Weak<GpuContext>)>,
    request: &DeviceRequest,
) -> Option<Arc<GpuContext>> {
    open.retain(|(_, c)| c.upgrade().is_some_and(|c| c.check_alive().is_ok()));
    (open.iter())
        .find(|(r, _)| r == request)
        .and_then(|(_, c)| c.upgrade())
}

impl GpuContext {
    /// Opens the adapter named by `wanted` (a substring), or the `index`-th of
    /// [`list_adapters`], else the highest-performance one, with its own limits.
    pub fn new(wanted: Option<&str>, index: Option<usize>) -> Result<GpuContext> {
        GpuContext::open(&DeviceRequest {
            adapter: wanted.map(str::to_string),
            adapter_index: index,
            max_binding_bytes: None,
            ..Default::default()
        })
    }

    /// The context of this process for `request`: the one already open while any engine holds
    /// it (and its device is not lost), else a new one. Engines on one context share its device
    /// and its pipelines; they also share its error reports, so an out-of-memory error that one
    /// engine's work raised may fail another's next call.
    pub fn shared(request: &DeviceRequest) -> Result<Arc<GpuContext>> {
        // Held while opening, so that threads asking at once open one device.
        let mut open = OPEN.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(ctx) = alive(&mut open, request) {
            return Ok(ctx);
        }
        let ctx = Arc::new(GpuContext::open(request)?);
        open.push((request.clone(), Arc::downgrade(&ctx)));
        Ok(ctx)
    }

    /// [`GpuContext::shared`] without blocking, as a browser's one thread must: the device is
    /// opened while the caller awaits.
    pub async fn shared_async(request: &DeviceRequest) -> Result<Arc<GpuContext>> {
        if let Some(ctx) = alive(&mut OPEN.lock().unwrap_or_else(|p| p.into_inner()), request) {
            return Ok(ctx);
        }
        let ctx = Arc::new(GpuContext::open_async(request).await?);
        let mut open = OPEN.lock().unwrap_or_else(|p| p.into_inner());
        // Another task may have opened one meanwhile: the first stays the shared one.
        if let Some(first) = alive(&mut open, request) {
            return Ok(first);
        }
        open.push((request.clone(), Arc::downgrade(&ctx)));
        Ok(ctx)
    }

    /// Opens the adapter `request` names, with the limits it asks for.
    pub fn open(request: &DeviceRequest) -> Result<GpuContext> {
        pollster::block_on(GpuContext::open_async(request))
    }

    /// [`GpuContext::open`], awaited.
    pub async fn open_async(request: &DeviceRequest) -> Result<GpuContext> {
        let instance = instance(request.validation);
        let (wanted, index) = (&request.adapter, request.adapter_index);
        let adapter = match (&wanted, index) {
            (Some(name), Some(i)) => {
                return Err(Error::Invalid(format!(
                    "both an adapter name ({name:?}) and an adapter index ({i}) given: give one"
                )))
            }
            (None, None) => instance
                .request_adapter(&wgpu::RequestAdapterOptions {
                    power_preference: wgpu::PowerPreference::HighPerformance,
                    ..Default::default()
                })
                .await
                .map_err(|_| Error::NoAdapter(NO_ADAPTER_HELP.to_string()))?,
            (Some(name), None) => {
                let wanted = name.to_lowercase();
                pick_adapter(
                    &instance,
                    |names| {
                        names
                            .iter()
                            .position(|n| n.to_lowercase().contains(&wanted))
                    },
                    |_| format!("no adapter name contains {name:?}"),
                )
                .await?
            }
            (None, Some(i)) => {
                pick_adapter(
                    &instance,
                    |names| (i < names.len()).then_some(i),
                    |names| format!("adapter index {i} is past the {} adapters", names.len()),
                )
                .await?
            }
        };
        let info = adapter.get_info();
        let limits = lowered_limits(adapter.limits(), request)?;
        // Timestamps where the adapter has them, for `bench --profile`; f16 for that precision.
        let features = adapter.features()
            & (wgpu::Features::TIMESTAMP_QUERY
                | wgpu::Features::TIMESTAMP_QUERY_INSIDE_PASSES
                | wgpu::Features::SUBGROUP
                | wgpu::Features::SHADER_F16
                | wgpu::Features::PIPELINE_CACHE);
        let (device, queue) = adapter
            .request_device(&wgpu::DeviceDescriptor {
                label: Some("thermalloc"),
                required_features: features,
                required_limits: limits.clone(),
                ..Default::default()
            })
            .await
            .map_err(|e| Error::Gpu(format!("cannot open {}: {e}", info.name)))?;
        let errors: Arc<Mutex<Option<String>>> = Arc::default();
        let sink = errors.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            let mut slot = sink.lock().unwrap_or_else(|p| p.into_inner());
            slot.get_or_insert_with(|| e.to_string());
        }));
        let lost: Arc<Mutex<Option<String>>> = Arc::default();
        let lost_sink = lost.clone();
        device.set_device_lost_callback(move |reason, message| {
            let mut slot = lost_sink.lock().unwrap_or_else(|p| p.into_inner());
            *slot = Some(format!(
                "the GPU device was lost ({reason:?}): {message}; build a new engine"
            ));
        });
        Ok(GpuContext {
            device,
            queue,
            info,
            limits,
            features,
            errors,
            lost,
            created: Created::default(),
            driver_cache: OnceLock::new(),
            limits_lowered: request.max_binding_bytes.is_some() || request.webgpu_default_limits,
        })
    }

    /// Opens the driver's pipeline cache kept in `dir` (where the adapter has one), so that
    /// pipelines compiled before, by this or an earlier process, are not compiled again.
    pub fn open_driver_cache(&self, dir: &Path) {
        if !self.features.contains(wgpu::Features::PIPELINE_CACHE) {
            return;
        }
        let Some(name) = wgpu::util::pipeline_cache_key(&self.info) else {
            return;
        };
        let file = dir.join(name);
        let data = std::fs::read(&file).ok();
        // SAFETY: the data is what `get_data` wrote for an adapter of this cache key, and
        // `fallback` makes the driver start empty when it rejects it.
        let cache = unsafe {
            self.device
                .create_pipeline_cache(&wgpu::PipelineCacheDescriptor {
                    label: Some("thermalloc"),
                    data: data.as_deref(),
                    fallback: true,
                })
        };
        let _ = self.driver_cache.set((cache, file));
    }

    /// The open pipeline cache, for pipeline creation.
    pub fn driver_cache(&self) -> Option<&wgpu::PipelineCache> {
        self.driver_cache.get().map(|(c, _)| c)
    }

    /// Writes the pipeline cache back to its file (whole or not at all).
    pub fn save_driver_cache(&self) -> Result<()> {
        match self.driver_cache.get() {
            Some((cache, file)) => match cache.get_data() {
                Some(data) => {
                    if let Some(dir) = file.parent() {
                        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
                    }
                    thermalloc_core::files::write_atomically(file, &data)
                }
                None => Ok(()),
            },
            None => Ok(()),
        }
    }

    /// Waits for one submission.
    pub fn wait_for(&self, submission: wgpu::SubmissionIndex) -> Result<()> {
        self.device
            .poll(wgpu::PollType::Wait {
                submission_index: Some(submission),
                timeout: None,
            })
            .map_err(|e| Error::Gpu(format!("waiting for the GPU: {e}")))?;
        self.check()
    }

    /// Whether per-dispatch GPU timestamps can be taken.
    pub fn has_timestamps(&self) -> bool {
        self.features.contains(
            wgpu::Features::TIMESTAMP_QUERY | wgpu::Features::TIMESTAMP_QUERY_INSIDE_PASSES,
        )
    }

    /// Whether subgroup operations exist with at least `lanes` lanes per subgroup.
    pub fn has_subgroups_of(&self, lanes: u32) -> bool {
        self.features.contains(wgpu::Features::SUBGROUP) && self.info.subgroup_min_size >= lanes
    }

    /// Whether the subgroup kernels run here: subgroups of [`SUBGROUP_KERNEL_LANES`] lanes or
    /// more, whatever the width the driver picks at run time (they read it there).
    pub fn runs_subgroup_kernels(&self) -> bool {
        self.has_subgroups_of(SUBGROUP_KERNEL_LANES)
    }

    /// Err, naming the missing feature, unless kernels can store numbers in `precision`.
    pub fn supports(&self, precision: Precision) -> Result<()> {
        if self.features.contains(precision.feature()) {
            Ok(())
        } else {
            Err(Error::Unsupported(format!(
                "{} precision needs the adapter feature SHADER_F16, which {} lacks; use f32",
                precision.name(),
                self.adapter_name()
            )))
        }
    }

    /// "name (backend)": what the benchmarks and errors report.
    pub fn adapter_name(&self) -> String {
        // A browser names its adapter only where the user allowed it.
        let name = match self.info.name.is_empty() {
            true => "unnamed adapter",
            false => &self.info.name,
        };
        format!("{name} ({:?})", self.info.backend)
    }

    /// Err once the device is lost.
    pub fn check_alive(&self) -> Result<()> {
        match self.lost.lock().unwrap_or_else(|p| p.into_inner()).as_ref() {
            Some(why) => Err(Error::Gpu(why.clone())),
            None => Ok(()),
        }
    }

    /// The error the device raised since the last check (or its loss), as an `Err`.
    pub fn check(&self) -> Result<()> {
        self.check_alive()?;
        let mut slot = self.errors.lock().unwrap_or_else(|p| p.into_inner());
        match slot.take() {
            Some(e) => Err(Error::Gpu(e)),
            None => Ok(()),
        }
    }

    /// The largest buffer one binding may see.
    pub fn max_binding_bytes(&self) -> u64 {
        self.limits
            .max_storage_buffer_binding_size
            .min(self.limits.max_buffer_size)
    }

    /// A buffer holding `data`, bindable as storage or (when small) as a uniform buffer.
    pub fn storage(&self, label: &str, data: &[f32]) -> wgpu::Buffer {
        self.storage_as(label, data, Precision::F32)
    }

    /// As `storage`, the numbers stored in `precision`.
    pub fn storage_as(&self, label: &str, data: &[f32], precision: Precision) -> wgpu::Buffer {
        // A zero-sized binding is invalid: empty data gets one element.
        let data: &[f32] = if data.is_empty() { &[0.0] } else { data };
        Created::count(&self.created.buffers);
        self.device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents: &precision.encode(data),
                usage: wgpu::BufferUsages::STORAGE
                    | wgpu::BufferUsages::UNIFORM
                    | wgpu::BufferUsages::COPY_DST
                    | wgpu::BufferUsages::COPY_SRC,
            })
    }

    pub fn empty_storage(&self, label: &str, floats: usize) -> wgpu::Buffer {
        self.empty_bytes(label, floats * 4)
    }

    /// Fills a buffer with all-ones bytes: NaN in f32 and in f16, so that whatever a kernel
    /// leaves unwritten fails a comparison.
    pub fn poison(&self, buffer: &wgpu::Buffer) {
        let nan = vec![0xffu8; buffer.size() as usize];
        self.queue.write_buffer(buffer, 0, &nan);
    }

    /// An uninitialised storage buffer of at least `bytes` (whole 16-byte vec4s, at least one).
    pub fn empty_bytes(&self, label: &str, bytes: usize) -> wgpu::Buffer {
        Created::count(&self.created.buffers);
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: bytes.max(1).next_multiple_of(16) as u64,
            usage: wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::COPY_DST
                | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        })
    }

    pub fn uniform(&self, label: &str, bytes: &[u8]) -> wgpu::Buffer {
        Created::count(&self.created.buffers);
        self.device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents: bytes,
                usage: wgpu::BufferUsages::UNIFORM,
            })
    }
}
