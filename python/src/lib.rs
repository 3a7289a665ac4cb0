//! `thermalloc._native`: the library's front door for Python. Frames come as numpy arrays
//! (uint8 or uint16, (H, W) or (N, H, W), any strides) or as file paths; poses go back as a
//! (N, 7) float32 array in the CSV's order. The GIL is released while the engine works.

use numpy::ndarray::{Array2, ArrayViewD};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArrayDyn};
use pyo3::create_exception;
use pyo3::exceptions::{PyRuntimeError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyIterator, PySequence, PyString};
use std::path::PathBuf;
use std::sync::Mutex;
use thermalloc::data::frame::collect_frame_paths;
use thermalloc::model::cost::{flops_per_frame, parameter_counts};
use thermalloc::pose::filter::{filter_sequence, FilterOptions};
use thermalloc::{
    memory_figures, Backend, EngineOptions, Frame, Pose, Precision, Stream, StreamOptions,
};

create_exception!(
    thermalloc,
    ThermallocError,
    PyRuntimeError,
    "An error of the engine: a bad weights file, frame or adapter, or a GPU failure."
);

fn engine_error(e: thermalloc::Error) -> PyErr {
    ThermallocError::new_err(e.to_string())
}

const ACCEPTED: &str = "a numpy array (H, W) or (N, H, W) of uint8 or uint16, a sequence of \
                        such arrays, or a sequence of PNG/TIFF paths";

/// A shape as numpy prints it: `(10,)`, `(2, 3)`.
fn numpy_shape(shape: &[usize]) -> String {
    match shape {
        [one] => format!("({one},)"),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(usize::to_string)
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

/// How a frame is made from pixels of one type: from a borrowed contiguous block (copied into
/// the frame), or from pixels already copied out of a strided array (moved in).
struct Makers<T> {
    rows: fn(&[T], usize, usize, usize) -> thermalloc::Result<Frame>,
    owned: fn(usize, usize, Vec<T>) -> thermalloc::Result<Frame>,
}

/// The frames of one array: (H, W) is one frame, (N, H, W) is N.
fn frames_of_array<T: Copy>(
    a: ArrayViewD<'_, T>,
    make: Makers<T>,
    out: &mut Vec<Frame>,
) -> PyResult<()> {
    let shape = a.shape().to_vec();
    let shown = numpy_shape(&shape);
    let (n, h, w) = match shape[..] {
        [h, w] => (1, h, w),
        [n, h, w] => (n, h, w),
        _ => {
            return Err(PyValueError::new_err(format!(
                "frames of shape {shown}: expected (H, W) or (N, H, W)"
            )))
        }
    };
    if n == 0 || h == 0 || w == 0 {
        return Err(PyValueError::new_err(format!(
            "frames of shape {shown}: every size must be at least 1"
        )));
    }
    // A C-contiguous array is read in place; any other layout is gathered frame by frame, so
    // every pixel is copied once either way.
    match a.as_slice() {
        Some(pixels) => {
            for i in 0..n {
                let frame = (make.rows)(&pixels[i * h * w..][..h * w], w, h, w);
                out.push(frame.map_err(engine_error)?);
            }
        }
        None => {
            let mut pixels = a.iter().copied();
            for _ in 0..n {
                let frame = (make.owned)(w, h, pixels.by_ref().take(h * w).collect());
                out.push(frame.map_err(engine_error)?);
            }
        }
    }
    Ok(())
}

/// Appends the frames of one numpy array, or says why it is not one we take.
fn push_array(obj: &Bound<'_, PyAny>, out: &mut Vec<Frame>) -> PyResult<bool> {
    if let Ok(a) = obj.extract::<PyReadonlyArrayDyn<'_, u16>>() {
        let make = Makers {
            rows: Frame::from_u16_rows,
            owned: Frame::from_u16,
        };
        frames_of_array(a.as_array(), make, out)?;
        return Ok(true);
    }
    if let Ok(a) = obj.extract::<PyReadonlyArrayDyn<'_, u8>>() {
        let make = Makers {
            rows: Frame::from_u8_rows,
            owned: Frame::from_u8,
        };
        frames_of_array(a.as_array(), make, out)?;
        return Ok(true);
    }
    if let Ok(dtype) = obj.getattr("dtype") {
        return Err(PyTypeError::new_err(format!(
            "frames of dtype {}: expected uint8 or uint16",
            dtype.str()?
        )));
    }
    Ok(false)
}

fn is_path(obj: &Bound<'_, PyAny>) -> bool {
    obj.is_instance_of::<PyString>() || obj.hasattr("__fspath__").unwrap_or(false)
}

/// What a call to `infer` was given.
enum Input {
    Frames(Vec<Frame>),
    Paths(Vec<PathBuf>),
}

fn input(frames: &Bound<'_, PyAny>) -> PyResult<Input> {
    let mut out = Vec::new();
    if push_array(frames, &mut out)? {
        return Ok(Input::Frames(out));
    }
    let type_name = || -> PyResult<String> { Ok(frames.get_type().name()?.to_string()) };
    // A str is a Sequence too (of characters): one path is refused, not read letter by letter.
    let sequence = match is_path(frames) {
        true => None,
        false => frames.cast::<PySequence>().ok(),
    };
    let Some(sequence) = sequence else {
        return Err(PyTypeError::new_err(format!(
            "frames of type {}: expected {ACCEPTED}",
            type_name()?
        )));
    };
    let list = sequence.to_list()?;
    if list.is_empty() {
        return Err(PyValueError::new_err(format!(
            "an empty sequence of frames: expected {ACCEPTED}"
        )));
    }
    if is_path(&list.get_item(0)?) {
        let paths = list
            .iter()
            .map(|p| p.extract::<PathBuf>())
            .collect::<PyResult<Vec<_>>>()
            .map_err(|_| PyTypeError::new_err("a sequence of paths holds something else"))?;
        return Ok(Input::Paths(paths));
    }
    for (i, item) in list.iter().enumerate() {
        if !push_array(&item, &mut out)? {
            return Err(PyTypeError::new_err(format!(
                "frames[{i}] of type {}: expected {ACCEPTED}",
                item.get_type().name()?
            )));
        }
    }
    Ok(Input::Frames(out))
}

fn poses_array<'py>(py: Python<'py>, poses: &[Pose]) -> Bound<'py, PyArray2<f32>> {
    let flat: Vec<f32> = poses.iter().flat_map(|p| p.to_array()).collect();
    Array2::from_shape_vec((poses.len(), 7), flat)
        .expect("7 numbers a pose")
        .into_pyarray(py)
}

/// `thermalloc.Engine(weights, backend="gpu", adapter=None, max_batch=8)`.
#[pyclass(frozen)]
struct Engine {
    /// None while a stream owns it.
    engine: Mutex<Option<thermalloc::Engine>>,
    device: String,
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

    fn run(&self, py: Python<'_>, input: Input, filter: bool) -> PyResult<Vec<Pose>> {
        self.with(py, |engine| {
            let poses = match input {
                Input::Frames(frames) => engine.infer(&frames)?,
                Input::Paths(paths) => {
                    // Folders and FLIR recordings expand into their frames, as on the CLI.
                    let paths = collect_frame_paths(&paths)?;
                    let mut poses = Vec::with_capacity(paths.len());
                    engine.infer_files(&paths, None, |_, pose| poses.push(pose))?;
                    poses
                }
            };
            if !filter {
                return Ok(poses);
            }
            let options = FilterOptions::for_config(&engine.model().config);
            let frames = (0..).zip(poses);
            Ok(filter_sequence(&options, frames)?
                .iter()
                .map(|f| f.pose)
                .collect())
        })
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
    let mem = memory_figures(m, engine.precision());
    let config: serde_json::Value = serde_json::from_str(&m.config.to_json()).expect("JSON");
    serde_json::json!({
        "backbone_naming": m.naming_name(),
        "config": config,
        "tokens": m.tokens(),
        "grid": [m.grid.0, m.grid.1],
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
    #[pyo3(signature = (weights, backend = "gpu", adapter = None, max_batch = 8, precision = "f32"))]
    fn new(
        py: Python<'_>,
        weights: PathBuf,
        backend: &str,
        adapter: Option<String>,
        max_batch: usize,
        precision: &str,
    ) -> PyResult<Engine> {
        let precision: Precision = precision.parse().map_err(PyValueError::new_err)?;
        let backend: Backend = backend.parse().map_err(PyValueError::new_err)?;
        if max_batch == 0 {
            return Err(PyValueError::new_err("max_batch 0: expected at least 1"));
        }
        let options = EngineOptions {
            backend,
            max_batch,
            adapter,
            tuning: None,
            precision,
        };
        let engine = py
            .detach(|| thermalloc::Engine::new(&weights, &options))
            .map_err(engine_error)?;
        Ok(Engine {
            device: engine.device_name(),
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
        let poses = self.run(py, input(frames)?, filter)?;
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
    /// recordings, decoded `max_batch` at a time.
    #[pyo3(signature = (paths, filter = false))]
    fn infer_files<'py>(
        &self,
        py: Python<'py>,
        paths: Vec<PathBuf>,
        filter: bool,
    ) -> PyResult<Bound<'py, PyArray2<f32>>> {
        if paths.is_empty() {
            return Err(PyValueError::new_err(
                "an empty list of paths: expected at least one PNG or TIFF path",
            ));
        }
        let poses = self.run(py, Input::Paths(paths), filter)?;
        Ok(poses_array(py, &poses))
    }

    /// The adapter's name, or the CPU reference.
    #[getter]
    fn device(&self) -> &str {
        &self.device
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

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Engine>()?;
    m.add_class::<PoseStream>()?;
    m.add("ThermallocError", m.py().get_type::<ThermallocError>())?;
    m.add("__version__", thermalloc::VERSION)?;
    Ok(())
}
