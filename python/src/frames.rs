//! Frames in: numpy arrays, sequences of them, paths, and encoded PNG/TIFF bytes; poses out.

use crate::engine_error;
use numpy::ndarray::{Array2, ArrayViewD};
use numpy::{IntoPyArray, PyArray2, PyReadonlyArrayDyn};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PySequence, PyString};
use std::path::{Path, PathBuf};
use thermalloc::data::frame::{Pixels, DEFAULT_MAX_PIXELS};
use thermalloc::FrameFile;
use thermalloc::{Frame, OpenOptions, Pose};

const ACCEPTED: &str = "a numpy array (H, W) or (N, H, W) of uint8 or uint16, a sequence of \
                        such arrays, a sequence of PNG/TIFF paths, or of thermalloc.FrameRef";

/// A shape as numpy prints it: `(10,)`, `(2, 3)`.
pub(crate) fn numpy_shape(shape: &[usize]) -> String {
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
pub(crate) fn push_array(obj: &Bound<'_, PyAny>, out: &mut Vec<Frame>) -> PyResult<bool> {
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

pub(crate) fn is_path(obj: &Bound<'_, PyAny>) -> bool {
    obj.is_instance_of::<PyString>() || obj.hasattr("__fspath__").unwrap_or(false)
}

/// What a call to `infer` was given.
pub(crate) enum Input {
    Frames(Vec<Frame>),
    Paths(Vec<PathBuf>),
    Refs(Vec<thermalloc::FrameRef>),
}

pub(crate) fn input(frames: &Bound<'_, PyAny>) -> PyResult<Input> {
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
    if list.get_item(0)?.is_instance_of::<FrameRef>() {
        let refs = list
            .iter()
            .map(|r| Ok(r.cast::<FrameRef>()?.get().inner.clone()))
            .collect::<PyResult<Vec<_>>>()
            .map_err(|_: PyErr| {
                PyTypeError::new_err("a sequence of FrameRefs holds something else")
            })?;
        return Ok(Input::Refs(refs));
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

pub(crate) fn poses_array<'py>(py: Python<'py>, poses: &[Pose]) -> Bound<'py, PyArray2<f32>> {
    let flat: Vec<f32> = poses.iter().flat_map(|p| p.to_array()).collect();
    Array2::from_shape_vec((poses.len(), 7), flat)
        .expect("7 numbers a pose")
        .into_pyarray(py)
}

/// A frame's pixels as numpy: (H, W) uint8 or uint16.
fn frame_array<'py>(py: Python<'py>, frame: Frame) -> Bound<'py, PyAny> {
    let shape = (frame.height, frame.width);
    match frame.pixels {
        Pixels::Eight(p) => Array2::from_shape_vec(shape, p)
            .expect("checked size")
            .into_pyarray(py)
            .into_any(),
        Pixels::Sixteen(p) => Array2::from_shape_vec(shape, p)
            .expect("checked size")
            .into_pyarray(py)
            .into_any(),
    }
}

/// `thermalloc.decode(data, name="<bytes>", max_pixels=DEFAULT_MAX_PIXELS)`: the pixels of
/// PNG, TIFF, FFF or FLIR radiometric JPEG bytes, (H, W) uint8 or uint16; `name` names them in
/// errors; a header of more than `max_pixels` raises `FrameTooLargeError` before any pixel is
/// allocated.
#[pyfunction]
#[pyo3(signature = (data, name = "<bytes>", max_pixels = DEFAULT_MAX_PIXELS))]
pub(crate) fn decode<'py>(
    py: Python<'py>,
    data: &[u8],
    name: &str,
    max_pixels: usize,
) -> PyResult<Bound<'py, PyAny>> {
    let frame = py
        .detach(|| Frame::decode_within(data, Path::new(name), max_pixels))
        .map_err(engine_error)?;
    Ok(frame_array(py, frame))
}

/// `thermalloc.load(path)`: the pixels of a frame file (PNG, TIFF, a one-frame FLIR `.fff`),
/// (H, W) uint8 or uint16; a recording's or a bag's frames are `thermalloc.open`'s.
#[pyfunction]
#[pyo3(signature = (path, max_pixels = DEFAULT_MAX_PIXELS))]
pub(crate) fn load(py: Python<'_>, path: PathBuf, max_pixels: usize) -> PyResult<Bound<'_, PyAny>> {
    let frame = py
        .detach(|| Frame::load_within(&path, max_pixels))
        .map_err(engine_error)?;
    Ok(frame_array(py, frame))
}

/// One frame not yet decoded, as `thermalloc.open` finds it: its `name` (`rec.seq#3`,
/// `run.mcap#0` or the file's path), `stamp` (seconds, or None) and where it is. It holds no
/// pixels and pickles (or `to_json`) to another process, which loads it without reading the
/// rest of its recording or bag.
#[pyclass(frozen, module = "thermalloc")]
pub(crate) struct FrameRef {
    pub(crate) inner: thermalloc::FrameRef,
}

#[pymethods]
impl FrameRef {
    #[getter]
    fn name(&self) -> &str {
        &self.inner.name
    }

    #[getter]
    fn stamp(&self) -> Option<f64> {
        self.inner.stamp.map(|s| s.seconds())
    }

    /// The pixels, (H, W) uint8 or uint16, within `max_pixels`.
    #[pyo3(signature = (max_pixels = DEFAULT_MAX_PIXELS))]
    fn load<'py>(&self, py: Python<'py>, max_pixels: usize) -> PyResult<Bound<'py, PyAny>> {
        let frame = py
            .detach(|| self.inner.load_within(max_pixels))
            .map_err(engine_error)?;
        Ok(frame_array(py, frame))
    }

    fn to_json(&self) -> String {
        self.inner.to_json()
    }

    #[staticmethod]
    fn from_json(text: &str) -> PyResult<FrameRef> {
        let inner = thermalloc::FrameRef::from_json(text).map_err(engine_error)?;
        Ok(FrameRef { inner })
    }

    fn __reduce__<'py>(slf: &Bound<'py, Self>) -> PyResult<(Bound<'py, PyAny>, (String,))> {
        let from_json = slf.get_type().getattr("from_json")?;
        Ok((from_json, (slf.get().inner.to_json(),)))
    }

    fn __repr__(&self) -> String {
        format!("FrameRef({:?})", self.inner.name)
    }
}

/// The frames that paths and folders name, as the CLI opens them (folders in name order,
/// recordings and bags into their frames; a bag's frames from `image_topic`, else its only
/// image topic).
pub(crate) fn open_refs(
    py: Python<'_>,
    inputs: Vec<PathBuf>,
    image_topic: Option<String>,
) -> PyResult<Vec<thermalloc::FrameRef>> {
    let options = OpenOptions { image_topic };
    py.detach(|| thermalloc::data::open(&inputs, &options))
        .map_err(engine_error)
}

/// `thermalloc.open(inputs, image_topic=None)`: the frames `inputs` hold, as `FrameRef`s.
#[pyfunction]
#[pyo3(signature = (inputs, image_topic = None))]
pub(crate) fn open(
    py: Python<'_>,
    inputs: Vec<PathBuf>,
    image_topic: Option<String>,
) -> PyResult<Vec<FrameRef>> {
    let refs = open_refs(py, inputs, image_topic)?;
    Ok(refs.into_iter().map(|inner| FrameRef { inner }).collect())
}

/// `thermalloc.frame_paths(inputs, image_topic=None)`: the names of `thermalloc.open`'s frames
/// (`rec.seq#0`, `run.mcap#0`, a file's path).
#[pyfunction]
#[pyo3(signature = (inputs, image_topic = None))]
pub(crate) fn frame_paths(
    py: Python<'_>,
    inputs: Vec<PathBuf>,
    image_topic: Option<String>,
) -> PyResult<Vec<String>> {
    let refs = open_refs(py, inputs, image_topic)?;
    Ok(refs.into_iter().map(|r| r.name).collect())
}
