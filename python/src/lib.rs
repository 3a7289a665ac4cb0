//! `thermalloc._native`: the library's front door for Python. Frames come as numpy arrays
//! (uint8 or uint16, (H, W) or (N, H, W), any strides) or as file paths; poses go back as a
//! (N, 7) float32 array in the CSV's order. The GIL is released while the engine works.

mod frames;

use frames::{input, is_path, numpy_shape, open_refs, poses_array, push_array, Input};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArray2};
use pyo3::create_exception;
use pyo3::exceptions::{PyRuntimeError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyIterator};
use std::path::PathBuf;
use std::sync::Mutex;
use thermalloc::model::cost::{flops_per_frame, parameter_counts};
use thermalloc::pose::filter::{filter_sequence, filter_with_gaps, FilterOptions};
use thermalloc::FrameFile;
use thermalloc::{
    memory_figures, Backend, EngineOptions, Frame, Pose, Precision, Stream, StreamOptions,
};

create_exception!(
    thermalloc,
    ThermallocError,
    PyRuntimeError,
    "An error of the engine: a bad weights file, frame or adapter, or a GPU failure."
);

create_exception!(
    thermalloc,
    FrameTooLargeError,
    ThermallocError,
    "A frame of more pixels than `max_pixels` allows, refused before its pixels are allocated."
);

fn engine_error(e: thermalloc::Error) -> PyErr {
    match e {
        thermalloc::Error::FrameTooLarge { .. } => FrameTooLargeError::new_err(e.to_string()),
        e => ThermallocError::new_err(e.to_string()),
    }
}

/// `thermalloc.Engine(weights, backend="gpu", adapter=None, max_batch=8)`.
#[pyclass(frozen)]
struct Engine {
    /// None while a stream owns it.
    engine: Mutex<Option<thermalloc::Engine>>,
    device: String,
    capacity: usize,
    config: String,
}

fn streaming() -> PyErr {
    ThermallocError::new_err(
        "the engine is running a stream: exhaust or close the stream first".to_string(),
    )
}

impl Engine {
    /// Runs `f` on the engine, with the GIL released.
    fn with<R: Send>(
        &self,
        py: Python<'_>,
        f: impl FnOnce(&mut thermalloc::Engine) -> thermalloc::Result<R> + Send,
    ) -> PyResult<R> {
        py.detach(|| {
            let mut slot = self.engine.lock().unwrap_or_else(|p| p.into_inner());
            slot.as_mut().map(|e| f(e).map_err(engine_error))
        })
        .unwrap_or_else(|| Err(streaming()))
    }

    fn run(
        &self,
        py: Python<'_>,
        input: Input,
        image_topic: Option<String>,
        filter: bool,
    ) -> PyResult<Vec<Pose>> {
        // Folders, FLIR recordings and bags open into their frames, as on the CLI.
        let (frames, refs) = match input {
            Input::Frames(frames) => (frames, Vec::new()),
            Input::Paths(paths) => (Vec::new(), open_refs(py, paths, image_topic)?),
            Input::Refs(refs) => (Vec::new(), refs),
        };
        self.with(py, |engine| {
            let mut poses = Vec::with_capacity(frames.len() + refs.len());
            if !frames.is_empty() {
                poses = engine.infer(&frames)?;
            }
            engine.infer_refs(&refs, None, |_, pose| poses.push(pose))?;
            if !filter {
                return Ok(poses);
            }
            let options = FilterOptions::for_config(&engine.model().config);
            let mut poses: Vec<Option<Pose>> = poses.into_iter().map(Some).collect();
            filter_with_gaps(&options, &mut poses)?;
            Ok(poses.into_iter().flatten().collect())
        })
    }
}

impl Engine {
    fn model_config(&self) -> PyResult<thermalloc::Config> {
        thermalloc::Config::from_json(&self.config).map_err(engine_error)
    }
}

/// Frames of one item of a stream's iterable: an array (H, W) or (N, H, W), or a path.
fn stream_item(item: &Bound<'_, PyAny>) -> PyResult<Vec<Frame>> {
    let mut out = Vec::new();
    if push_array(item, &mut out)? {
        return Ok(out);
    }
    if is_path(item) {
        let path: PathBuf = item.extract()?;
        return Ok(vec![Frame::load(&path).map_err(engine_error)?]);
    }
    Err(PyTypeError::new_err(format!(
        "a stream item of type {}: expected a numpy array (H, W) or (N, H, W) of uint8 or \
         uint16, or a PNG/TIFF path",
        item.get_type().name()?
    )))
}

/// The poses of `Engine.stream(frames)`, `(index, pose)` as each is ready; the engine is the
/// stream's until it is exhausted or closed.
#[pyclass]
struct PoseStream {
    owner: Py<Engine>,
    stream: Option<Stream>,
    frames: Py<PyIterator>,
    exhausted: bool,
    /// Frames pushed whose poses are not yet yielded, and how many may be: frames are taken
    /// from the iterable only while fewer wait.
    outstanding: usize,
    limit: usize,
}

impl PoseStream {
    /// Ends the stream and gives the engine back.
    fn end(&mut self) -> PyResult<()> {
        if let Some(stream) = self.stream.take() {
            let (engine, _) = stream.finish().map_err(engine_error)?;
            let mut slot = (self.owner.get().engine.lock()).unwrap_or_else(|p| p.into_inner());
            *slot = Some(engine);
        }
        Ok(())
    }

    fn yielded<'py>(
        &mut self,
        py: Python<'py>,
        pulled: thermalloc::Result<thermalloc::StreamPose>,
    ) -> PyResult<Option<(u64, Bound<'py, PyArray1<f32>>)>> {
        self.outstanding -= 1;
        match pulled {
            Ok(p) => Ok(Some((p.frame, p.pose.to_array().to_vec().into_pyarray(py)))),
            Err(e) => {
                // The stream stopped on the engine's failure: end it, give the engine back.
                let _ = self.end();
                Err(engine_error(e))
            }
        }
    }
}

#[pymethods]
impl PoseStream {
    fn __iter__(slf: PyRef<'_, Self>) -> PyRef<'_, Self> {
        slf
    }

    fn __next__<'py>(
        &mut self,
        py: Python<'py>,
    ) -> PyResult<Option<(u64, Bound<'py, PyArray1<f32>>)>> {
        loop {
            let Some(stream) = self.stream.as_mut() else {
                return Ok(None);
            };
            if let Some(pulled) = stream.try_pull() {
                return self.yielded(py, pulled);
            }
            if !self.exhausted && self.outstanding < self.limit {
                let mut frames = self.frames.bind(py).clone();
                match frames.next() {
                    Some(item) => {
                        for frame in stream_item(&item?)? {
                            stream.push(frame).map_err(engine_error)?;
                            self.outstanding += 1;
                        }
                    }
                    None => {
                        self.exhausted = true;
                        stream.close();
                    }
                }
                continue;
            }
            // Wait for the next pose with the GIL released.
            let stream = self.stream.take().expect("checked above");
            let (stream, pulled) = py.detach(move || {
                let pulled = stream.pull();
                (stream, pulled)
            });
            self.stream = Some(stream);
            match pulled {
                Some(pulled) => return self.yielded(py, pulled),
                None => {
                    self.end()?;
                    return Ok(None);
                }
            }
        }
    }

    /// Stops taking frames, drops the poses not yet yielded and gives the engine back.
    fn close(&mut self, py: Python<'_>) -> PyResult<()> {
        let stream = self.stream.take();
        let finished = py.detach(move || stream.map(Stream::finish));
        if let Some(finished) = finished {
            let (engine, _) = finished.map_err(engine_error)?;
            let mut slot = (self.owner.get().engine.lock()).unwrap_or_else(|p| p.into_inner());
            *slot = Some(engine);
        }
        Ok(())
    }
}

impl Drop for PoseStream {
    fn drop(&mut self) {
        let _ = self.end();
    }
}

/// What `thermalloc info` reports, as JSON.
fn info_json(engine: &thermalloc::Engine) -> String {
    let m = engine.model();
    let p = parameter_counts(m);
    let mem = engine
        .memory_figures()
        .unwrap_or_else(|| memory_figures(m, engine.precision(), None));
    let config: serde_json::Value = serde_json::from_str(&m.config.to_json()).expect("JSON");
    serde_json::json!({
        "backbone_naming": m.naming_name(),
        "config": config,
        "tokens": m.tokens(),
        "grid": [m.feature_size.0, m.feature_size.1],
        "parameters": {
            "backbone": p.backbone,
            "bridge": p.bridge,
            "transformer": p.transformer,
            "heads": p.heads,
            "total": p.total(),
        },
        "flops_per_frame": flops_per_frame(&m.config),
        "memory_bytes": {
            "activations_per_frame": mem.activations_per_frame,
            "largest_buffer_per_frame": mem.largest_buffer_per_frame,
            "weights": mem.weights,
        },
        "device": engine.device_name(),
        "batch": engine.capacity(),
        "unused_keys": m.unused_keys,
    })
    .to_string()
}

#[pymethods]
impl Engine {
    #[new]
    #[pyo3(signature = (
        weights, backend = "gpu", adapter = None, max_batch = 8, precision = "f32",
        adapter_index = None, max_pixels = None
    ))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        weights: PathBuf,
        backend: &str,
        adapter: Option<String>,
        max_batch: usize,
        precision: &str,
        adapter_index: Option<usize>,
        max_pixels: Option<usize>,
    ) -> PyResult<Engine> {
        let precision: Precision = precision.parse().map_err(PyValueError::new_err)?;
        let backend: Backend = backend.parse().map_err(PyValueError::new_err)?;
        if max_batch == 0 {
            return Err(PyValueError::new_err("max_batch 0: expected at least 1"));
        }
        let defaults = EngineOptions::from_env().map_err(engine_error)?;
        // THERMALLOC_ADAPTER names an adapter only where the caller names none by index.
        let defaults_adapter = defaults.adapter.clone().filter(|_| adapter_index.is_none());
        let options = EngineOptions {
            backend,
            max_batch,
            adapter: adapter.or(defaults_adapter),
            adapter_index,
            precision,
            max_pixels: max_pixels.unwrap_or(defaults.max_pixels),
            ..defaults
        };
        let engine = py
            .detach(|| thermalloc::Engine::new(&weights, &options))
            .map_err(engine_error)?;
        Ok(Engine {
            device: engine.device_name(),
            capacity: engine.capacity(),
            config: engine.model().config.to_json(),
            engine: Mutex::new(Some(engine)),
        })
    }

    /// Poses of frames: (N, 7) float32, x, y, z, qw, qx, qy, qz; with `filter`, smoothed over
    /// the frames in order by the causal pose filter.
    #[pyo3(signature = (frames, filter = false))]
    fn infer<'py>(
        &self,
        py: Python<'py>,
        frames: &Bound<'py, PyAny>,
        filter: bool,
    ) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let poses = self.run(py, input(frames)?, None, filter)?;
        Ok(poses_array(py, &poses))
    }

    /// `(index, pose)` for each frame of an iterable (a camera generator), in order, as each
    /// pose is ready: frames that come while a batch runs are batched together.
    #[pyo3(signature = (frames, max_batch = None, drop_when_behind = false, filter = false))]
    fn stream(
        slf: &Bound<'_, Self>,
        frames: &Bound<'_, PyAny>,
        max_batch: Option<usize>,
        drop_when_behind: bool,
        filter: bool,
    ) -> PyResult<PoseStream> {
        let frames = frames.try_iter()?.unbind();
        let engine = (slf.get().engine.lock().unwrap_or_else(|p| p.into_inner()))
            .take()
            .ok_or_else(streaming)?;
        let filter = filter.then(|| FilterOptions::for_config(&engine.model().config));
        let batch = max_batch
            .unwrap_or(engine.capacity())
            .min(engine.capacity());
        let options = StreamOptions {
            max_batch,
            drop_when_behind,
            filter,
        };
        let stream = Stream::new(engine, options).map_err(engine_error)?;
        Ok(PoseStream {
            owner: slf.clone().unbind(),
            stream: Some(stream),
            frames,
            exhausted: false,
            outstanding: 0,
            limit: 2 * batch.max(1),
        })
    }

    /// Poses of PNG or TIFF files, folders of them, and every frame of FLIR `.fff`/`.seq`
    /// recordings and of bags (on `image_topic`, else the bag's only image topic), decoded
    /// `max_batch` at a time.
    #[pyo3(signature = (paths, filter = false, image_topic = None))]
    fn infer_files<'py>(
        &self,
        py: Python<'py>,
        paths: Vec<PathBuf>,
        filter: bool,
        image_topic: Option<String>,
    ) -> PyResult<Bound<'py, PyArray2<f32>>> {
        if paths.is_empty() {
            return Err(PyValueError::new_err(
                "an empty list of paths: expected at least one PNG or TIFF path",
            ));
        }
        let poses = self.run(py, Input::Paths(paths), image_topic, filter)?;
        Ok(poses_array(py, &poses))
    }

    /// The adapter's name, or the CPU reference.
    #[getter]
    fn device(&self) -> &str {
        &self.device
    }

    /// Frames per submission: `max_batch`, or fewer where the adapter's limits say so.
    #[getter]
    fn capacity(&self) -> usize {
        self.capacity
    }

    /// Poses (N, 7) smoothed by the causal pose filter, in order; `frames` (N integers,
    /// increasing) are their frame numbers where frames are missing between them.
    #[pyo3(signature = (poses, frames = None))]
    fn filter<'py>(
        &self,
        py: Python<'py>,
        poses: PyReadonlyArray2<'py, f32>,
        frames: Option<Vec<u64>>,
    ) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let poses = poses.as_array();
        if poses.ncols() != 7 {
            return Err(PyValueError::new_err(format!(
                "poses of shape {}: expected (N, 7), x, y, z, qw, qx, qy, qz",
                numpy_shape(poses.shape())
            )));
        }
        let frames = frames.unwrap_or_else(|| (0..poses.nrows() as u64).collect());
        if frames.len() != poses.nrows() {
            return Err(PyValueError::new_err(format!(
                "{} frame numbers for {} poses",
                frames.len(),
                poses.nrows()
            )));
        }
        if let Some(w) = frames.windows(2).position(|w| w[1] <= w[0]) {
            return Err(PyValueError::new_err(format!(
                "frames[{}] = {} follows {}: frame numbers must increase",
                w + 1,
                frames[w + 1],
                frames[w]
            )));
        }
        let poses: Vec<Pose> = poses
            .rows()
            .into_iter()
            .map(|r| Pose::from_array(std::array::from_fn(|i| r[i])))
            .collect();
        let options = FilterOptions::for_config(&self.model_config()?);
        let filtered = filter_sequence(&options, frames.into_iter().zip(poses))
            .map_err(engine_error)?
            .iter()
            .map(|f| f.pose)
            .collect::<Vec<_>>();
        Ok(poses_array(py, &filtered))
    }

    /// §2 of the contract, resolved (the file's fields and the defaults).
    #[getter]
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        py.import("json")?.call_method1("loads", (&self.config,))
    }

    /// What `thermalloc info` reports: naming, config, tokens, parameters, FLOPs, memory.
    fn info<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let info = self.with(py, |engine| Ok(info_json(engine)))?;
        py.import("json")?.call_method1("loads", (info,))
    }
}

/// `thermalloc.adapters()`: this machine's adapters, in the order `adapter_index` counts them.
#[pyfunction]
fn adapters(py: Python<'_>) -> PyResult<Vec<Bound<'_, PyDict>>> {
    let listed = py.detach(thermalloc::list_adapters);
    listed
        .into_iter()
        .map(|a| {
            let d = PyDict::new(py);
            d.set_item("index", a.index)?;
            d.set_item("name", a.name)?;
            d.set_item("backend", a.backend)?;
            d.set_item("device_type", a.device_type)?;
            Ok(d)
        })
        .collect()
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    // The library's warnings (a stale timing cache, a variant dropped) go to Python's logging.
    pyo3_log::init();
    m.add_class::<Engine>()?;
    m.add_function(wrap_pyfunction!(frames::decode, m)?)?;
    m.add_function(wrap_pyfunction!(frames::load, m)?)?;
    m.add_function(wrap_pyfunction!(frames::frame_paths, m)?)?;
    m.add_function(wrap_pyfunction!(frames::open, m)?)?;
    m.add_class::<frames::FrameRef>()?;
    m.add_function(wrap_pyfunction!(adapters, m)?)?;
    m.add_class::<PoseStream>()?;
    m.add("ThermallocError", m.py().get_type::<ThermallocError>())?;
    m.add(
        "FrameTooLargeError",
        m.py().get_type::<FrameTooLargeError>(),
    )?;
    m.add(
        "DEFAULT_MAX_PIXELS",
        thermalloc::data::frame::DEFAULT_MAX_PIXELS,
    )?;
    m.add("__version__", thermalloc::VERSION)?;
    Ok(())
}
