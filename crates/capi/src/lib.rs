//! The C ABI (`include/thermalloc.h`, generated from this file by cbindgen): an engine made from
//! a weights file, frames of raw 8- or 16-bit pixels in, poses out. No panic crosses the
//! boundary; every failing call returns a `thermalloc_status` other than `THERMALLOC_OK` and a
//! message the caller frees. `thermalloc_options` starts with its own size, so that it can grow
//! without breaking callers compiled against an older header.
#![allow(non_camel_case_types)]

use std::ffi::{c_char, CStr, CString};
use std::mem::{offset_of, size_of};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;
use thermalloc::data::frame::check_budget;
use thermalloc::error::Error;
use thermalloc::pose::filter::FilterOptions;
use thermalloc::stream::Polled;
use thermalloc::{Backend, Engine, EngineOptions, Frame, Pose, Precision, Stream, StreamOptions};

/// What a call did: `THERMALLOC_OK`, or why it failed.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum thermalloc_status {
    THERMALLOC_OK = 0,
    /// A NULL or malformed argument, a bad weights file, frame or option.
    THERMALLOC_INVALID_ARGUMENT = 1,
    /// A file that is not there.
    THERMALLOC_NOT_FOUND = 2,
    /// No GPU adapter, or none matching `options.adapter`.
    THERMALLOC_NO_ADAPTER = 3,
    /// A valid request this build or adapter cannot do (f16 on the CPU or without SHADER_F16).
    THERMALLOC_UNSUPPORTED = 4,
    /// The GPU failed, or an internal error.
    THERMALLOC_RUNTIME = 5,
    /// `thermalloc_stream_pull` without waiting: no pose is ready yet.
    THERMALLOC_NOT_READY = 6,
    /// `thermalloc_stream_pull`: the stream is closed and every pose was pulled.
    THERMALLOC_END = 7,
    /// A frame of more pixels than `options.max_pixels` allows, refused before it is copied.
    THERMALLOC_TOO_LARGE = 8,
}

use thermalloc_status::*;

/// A failure: its code and message.
struct Failure(thermalloc_status, String);

fn invalid(message: impl Into<String>) -> Failure {
    Failure(THERMALLOC_INVALID_ARGUMENT, message.into())
}

impl From<Error> for Failure {
    fn from(e: Error) -> Failure {
        let status = match &e {
            Error::Io { source, .. } if source.kind() == std::io::ErrorKind::NotFound => {
                THERMALLOC_NOT_FOUND
            }
            Error::Io { .. } | Error::Gpu(_) => THERMALLOC_RUNTIME,
            Error::NoAdapter(_) => THERMALLOC_NO_ADAPTER,
            Error::Unsupported(_) => THERMALLOC_UNSUPPORTED,
            Error::FrameTooLarge { .. } => THERMALLOC_TOO_LARGE,
            Error::WeightsFile { .. }
            | Error::MissingTensor { .. }
            | Error::ShapeMismatch { .. }
            | Error::BadTensor { .. }
            | Error::ConfigJson(_)
            | Error::ConfigField { .. }
            | Error::Frame { .. }
            | Error::Invalid(_) => THERMALLOC_INVALID_ARGUMENT,
        };
        Failure(status, e.to_string())
    }
}

/// An engine: the weights loaded and the graph built once. Use it from one thread at a time.
pub struct thermalloc_engine {
    /// None while a stream owns it.
    engine: Option<Engine>,
}

fn in_stream() -> Failure {
    invalid("the engine is running a stream: free the stream first")
}

/// Options of `thermalloc_engine_new`; a NULL pointer means every default. Set `struct_size`
/// to `sizeof(thermalloc_options)`: a library newer than the caller's header reads only the
/// fields that size covers and gives the rest their defaults.
#[repr(C)]
pub struct thermalloc_options {
    /// `sizeof(thermalloc_options)` as the caller's header has it.
    pub struct_size: u32,
    /// "gpu" or "cpu"; NULL means "gpu".
    pub backend: *const c_char,
    /// A substring of the adapter name, or NULL.
    pub adapter: *const c_char,
    /// 0 means the default.
    pub max_batch: u32,
    /// "f32" or "f16" (GPU storage); NULL means "f32". Added after the first version.
    pub precision: *const c_char,
    /// The most pixels a frame may have (a larger one is `THERMALLOC_TOO_LARGE`); 0 means the
    /// default, 4096 × 4096. Added after `precision`.
    pub max_pixels: u64,
}

/// The size of the first `thermalloc_options`, which ended with `max_batch`.
const OPTIONS_FIRST_SIZE: usize = offset_of!(thermalloc_options, max_batch) + size_of::<u32>();

fn set_error(error: *mut *mut c_char, message: &str) {
    if error.is_null() {
        return;
    }
    // A message with a NUL byte inside is cut there rather than lost.
    let text = message.split('\0').next().unwrap_or_default();
    let c = CString::new(text).expect("no NUL byte is left");
    // SAFETY: the caller passes either NULL (checked above) or a valid `char **`.
    unsafe { *error = c.into_raw() };
}

/// Runs `body`, turning an error or a panic into its status and a message for `error`.
fn guarded(
    error: *mut *mut c_char,
    body: impl FnOnce() -> Result<(), Failure>,
) -> thermalloc_status {
    let (status, message) = match catch_unwind(AssertUnwindSafe(body)) {
        Ok(Ok(())) => return THERMALLOC_OK,
        Ok(Err(Failure(status, message))) => (status, message),
        Err(panic) => {
            let what = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            let message = format!("thermalloc: internal error: {what}");
            (THERMALLOC_RUNTIME, message)
        }
    };
    set_error(error, &message);
    status
}

/// A C string argument as UTF-8; NULL is `None`.
///
/// # Safety
/// `s` is NULL or a NUL-terminated string.
unsafe fn text<'a>(s: *const c_char, what: &str) -> Result<Option<&'a str>, Failure> {
    if s.is_null() {
        return Ok(None);
    }
    CStr::from_ptr(s)
        .to_str()
        .map(Some)
        .map_err(|_| invalid(format!("{what} is not UTF-8")))
}

/// The engine options a caller's struct gives, reading only the fields its size covers.
///
/// # Safety
/// `o` is NULL or points to `o->struct_size` readable bytes laid out as `thermalloc_options`.
unsafe fn engine_options(o: *const thermalloc_options) -> Result<EngineOptions, Failure> {
    let mut options = EngineOptions::from_env().map_err(Failure::from)?;
    if o.is_null() {
        return Ok(options);
    }
    let size = std::ptr::addr_of!((*o).struct_size).read() as usize;
    let newest = size_of::<thermalloc_options>();
    if size < OPTIONS_FIRST_SIZE || size > newest {
        return Err(invalid(format!(
            "options.struct_size is {size}; set it to sizeof(thermalloc_options) ({newest} in \
             this library; from {OPTIONS_FIRST_SIZE} for older headers)"
        )));
    }
    let backend = text(std::ptr::addr_of!((*o).backend).read(), "options.backend")?;
    options.backend = match backend {
        None => Backend::Gpu,
        Some(b) => b.parse().map_err(invalid)?,
    };
    let adapter = text(std::ptr::addr_of!((*o).adapter).read(), "options.adapter")?;
    options.adapter = adapter.map(str::to_string);
    let max_batch = std::ptr::addr_of!((*o).max_batch).read();
    if max_batch > 0 {
        options.max_batch = max_batch as usize;
    }
    if size >= offset_of!(thermalloc_options, precision) + size_of::<*const c_char>() {
        let precision = text(
            std::ptr::addr_of!((*o).precision).read(),
            "options.precision",
        )?;
        if let Some(p) = precision {
            options.precision = p.parse::<Precision>().map_err(invalid)?;
        }
    }
    if size >= offset_of!(thermalloc_options, max_pixels) + size_of::<u64>() {
        let max_pixels = std::ptr::addr_of!((*o).max_pixels).read();
        if max_pixels > 0 {
            options.max_pixels = usize::try_from(max_pixels).unwrap_or(usize::MAX);
        }
    }
    Ok(options)
}

/// Loads a weights file and builds its engine into *engine. `THERMALLOC_OK`, or the failure's
/// status with *engine NULL and *error (when error is not NULL) a message to free with
/// `thermalloc_string_free`.
///
/// # Safety
/// `weights_path` is a NUL-terminated path; `options` is NULL or points to a
/// `thermalloc_options` of `options->struct_size` bytes; `engine` is a valid
/// `thermalloc_engine **`; `error` is NULL or a valid `char **`.
#[no_mangle]
pub unsafe extern "C" fn thermalloc_engine_new(
    weights_path: *const c_char,
    options: *const thermalloc_options,
    engine: *mut *mut thermalloc_engine,
    error: *mut *mut c_char,
) -> thermalloc_status {
    guarded(error, || {
        if engine.is_null() {
            return Err(invalid("engine (the output pointer) is NULL"));
        }
        *engine = std::ptr::null_mut();
        let path = text(weights_path, "weights_path")?.ok_or(invalid("weights_path is NULL"))?;
        let o = engine_options(options)?;
        let built = Engine::new(Path::new(path), &o)?;
        *engine = Box::into_raw(Box::new(thermalloc_engine {
            engine: Some(built),
        }));
        Ok(())
    })
}

/// Frees an engine; NULL is a no-op.
///
/// # Safety
/// `engine` is NULL or came from `thermalloc_engine_new` and is not used again.
#[no_mangle]
pub unsafe extern "C" fn thermalloc_engine_free(engine: *mut thermalloc_engine) {
    if !engine.is_null() {
        let _ = catch_unwind(AssertUnwindSafe(|| drop(Box::from_raw(engine))));
    }
}

/// The frames of a contiguous block, one per `height × width` pixels.
fn frames_of<T: Copy>(
    pixels: &[T],
    n: usize,
    height: u32,
    width: u32,
    make: fn(&[T], usize, usize, usize) -> thermalloc::Result<Frame>,
) -> Result<Vec<Frame>, Failure> {
    let (h, w) = (height as usize, width as usize);
    (0..n)
        .map(|i| Ok(make(&pixels[i * h * w..][..h * w], w, h, w)?))
        .collect()
}

/// The shared body of the two infer calls.
///
/// # Safety
/// As `thermalloc_infer_u16`.
unsafe fn infer<T: Copy>(
    engine: *mut thermalloc_engine,
    pixels: *const T,
    n: usize,
    height: u32,
    width: u32,
    poses: *mut f32,
    make: fn(&[T], usize, usize, usize) -> thermalloc::Result<Frame>,
) -> Result<(), Failure> {
    let engine = engine.as_mut().ok_or(invalid("engine is NULL"))?;
    if pixels.is_null() {
        return Err(invalid("pixels is NULL"));
    }
    if poses.is_null() {
        return Err(invalid("poses is NULL"));
    }
    if n == 0 || height == 0 || width == 0 {
        return Err(invalid(format!(
            "{n} frames of {height}×{width} pixels: every size must be at least 1"
        )));
    }
    let count = n
        .checked_mul(height as usize * width as usize)
        .ok_or(invalid("n × height × width overflows"))?;
    let engine = engine.engine.as_mut().ok_or_else(in_stream)?;
    check_budget(
        Path::new("pixels"),
        width as usize,
        height as usize,
        engine.max_pixels(),
    )?;
    let pixels = std::slice::from_raw_parts(pixels, count);
    let frames = frames_of(pixels, n, height, width, make)?;
    let got: Vec<Pose> = engine.infer(&frames)?;
    let out = std::slice::from_raw_parts_mut(poses, n * 7);
    for (chunk, pose) in out.chunks_exact_mut(7).zip(&got) {
        chunk.copy_from_slice(&pose.to_array());
    }
    Ok(())
}

/// n frames of height × width 16-bit pixels, row-major, contiguous; poses receives n × 7 floats
/// (x, y, z, qw, qx, qy, qz). `THERMALLOC_OK`, or the failure's status with *error set.
///
/// # Safety
/// `engine` came from `thermalloc_engine_new`; `pixels` holds n·height·width values; `poses`
/// has room for n·7 floats; `error` is NULL or a valid `char **`.
#[no_mangle]
pub unsafe extern "C" fn thermalloc_infer_u16(
    engine: *mut thermalloc_engine,
    pixels: *const u16,
    n: usize,
    height: u32,
    width: u32,
    poses: *mut f32,
    error: *mut *mut c_char,
) -> thermalloc_status {
    guarded(error, || {
        infer(
            engine,
            pixels,
            n,
            height,
            width,
            poses,
            Frame::from_u16_rows,
        )
    })
}

/// As `thermalloc_infer_u16`, for 8-bit pixels.
///
/// # Safety
/// As `thermalloc_infer_u16`.
#[no_mangle]
pub unsafe extern "C" fn thermalloc_infer_u8(
    engine: *mut thermalloc_engine,
    pixels: *const u8,
    n: usize,
    height: u32,
    width: u32,
    poses: *mut f32,
    error: *mut *mut c_char,
) -> thermalloc_status {
    guarded(error, || {
        infer(engine, pixels, n, height, width, poses, Frame::from_u8_rows)
    })
}

/// A live stream on an engine (`thermalloc_stream_open`): frames pushed as a camera gives
/// them, poses pulled in frame order as each is ready. Push from one thread and pull from
/// another, or both from one.
pub struct thermalloc_stream {
    stream: Stream,
    /// The engine the stream borrows, given back by `thermalloc_stream_free`.
    owner: *mut thermalloc_engine,
    /// The engine's pixel budget, checked before a pushed frame is copied.
    max_pixels: usize,
}

/// Options of `thermalloc_stream_open`; NULL means every default.
#[repr(C)]
pub struct thermalloc_stream_options {
    /// `sizeof(thermalloc_stream_options)` as the caller's header has it.
    pub struct_size: u32,
    /// Frames per micro-batch at most; 0 means the engine's batch.
    pub max_batch: u32,
    /// Non-zero: behind the camera, skip the oldest waiting frames instead of posing them all.
    pub drop_when_behind: u32,
    /// Non-zero: filter the poses over time (the causal pose filter, the weights' defaults).
    pub filter: u32,
}

/// One frame's pose from `thermalloc_stream_pull`.
#[repr(C)]
pub struct thermalloc_stream_pose {
    /// The frame's index among the frames pushed, from 0.
    pub frame: u64,
    /// x, y, z, qw, qx, qy, qz.
    pub pose: [f32; 7],
    /// From the push to the pose being ready.
    pub latency_ms: f64,
    /// Frames dropped since the pose before this one.
    pub dropped_before: u64,
    /// The size of the batch it ran in.
    pub batch: u32,
}

/// Starts a stream on `engine` into *stream; the engine serves only the stream until
/// `thermalloc_stream_free`.
///
/// # Safety
/// `engine` came from `thermalloc_engine_new` and outlives the stream; `options` is NULL or
/// points to `options->struct_size` bytes; `stream` is a valid `thermalloc_stream **`;
/// `error` is NULL or a valid `char **`.
#[no_mangle]
pub unsafe extern "C" fn thermalloc_stream_open(
    engine: *mut thermalloc_engine,
    options: *const thermalloc_stream_options,
    stream: *mut *mut thermalloc_stream,
    error: *mut *mut c_char,
) -> thermalloc_status {
    guarded(error, || {
        if stream.is_null() {
            return Err(invalid("stream (the output pointer) is NULL"));
        }
        *stream = std::ptr::null_mut();
        let owner = engine;
        let engine = engine.as_mut().ok_or(invalid("engine is NULL"))?;
        let mut o = StreamOptions::default();
        if !options.is_null() {
            let size = std::ptr::addr_of!((*options).struct_size).read() as usize;
            let newest = size_of::<thermalloc_stream_options>();
            if size != newest {
                return Err(invalid(format!(
                    "options.struct_size is {size}; set it to sizeof(thermalloc_stream_options) \
                     ({newest} in this library)"
                )));
            }
            let options = &*options;
            o.max_batch = (options.max_batch > 0).then_some(options.max_batch as usize);
            o.drop_when_behind = options.drop_when_behind != 0;
            if options.filter != 0 {
                let config = &engine.engine.as_ref().ok_or_else(in_stream)?.model().config;
                o.filter = Some(FilterOptions::for_config(config));
            }
        }
        let taken = engine.engine.take().ok_or_else(in_stream)?;
        let max_pixels = taken.max_pixels();
        let opened = Stream::new(taken, o)?;
        *stream = Box::into_raw(Box::new(thermalloc_stream {
            stream: opened,
            owner,
            max_pixels,
        }));
        Ok(())
    })
}

/// The shared body of the two push calls.
///
/// # Safety
/// As `thermalloc_stream_push_u16`.
unsafe fn push<T: Copy>(
    stream: *mut thermalloc_stream,
    pixels: *const T,
    height: u32,
    width: u32,
    make: fn(&[T], usize, usize, usize) -> thermalloc::Result<Frame>,
) -> Result<(), Failure> {
    let stream = stream.as_ref().ok_or(invalid("stream is NULL"))?;
    if pixels.is_null() {
        return Err(invalid("pixels is NULL"));
    }
    if height == 0 || width == 0 {
        return Err(invalid(format!(
            "a frame of {height}×{width} pixels: every size must be at least 1"
        )));
    }
    let (h, w) = (height as usize, width as usize);
    check_budget(Path::new("pixels"), w, h, stream.max_pixels)?;
    let frame = make(std::slice::from_raw_parts(pixels, h * w), w, h, w)?;
    Ok(stream.stream.push(frame)?)
}

/// Pushes one frame of height × width 16-bit pixels (row-major, copied before the call
/// returns), captured now.
///
/// # Safety
/// `stream` came from `thermalloc_stream_open`; `pixels` holds height·width values; `error`
/// is NULL or a valid `char **`.
#[no_mangle]
pub unsafe extern "C" fn thermalloc_stream_push_u16(
    stream: *mut thermalloc_stream,
    pixels: *const u16,
    height: u32,
    width: u32,
    error: *mut *mut c_char,
) -> thermalloc_status {
    guarded(error, || {
        push(stream, pixels, height, width, Frame::from_u16_rows)
    })
}

/// As `thermalloc_stream_push_u16`, for 8-bit pixels.
///
/// # Safety
/// As `thermalloc_stream_push_u16`.
#[no_mangle]
pub unsafe extern "C" fn thermalloc_stream_push_u8(
    stream: *mut thermalloc_stream,
    pixels: *const u8,
    height: u32,
    width: u32,
    error: *mut *mut c_char,
) -> thermalloc_status {
    guarded(error, || {
        push(stream, pixels, height, width, Frame::from_u8_rows)
    })
}

/// No more frames: the ones waiting are posed, then `thermalloc_stream_pull` says
/// `THERMALLOC_END`.
///
/// # Safety
/// `stream` came from `thermalloc_stream_open`, and no other call on it runs meanwhile.
#[no_mangle]
pub unsafe extern "C" fn thermalloc_stream_close(stream: *mut thermalloc_stream) {
    if let Some(s) = stream.as_mut() {
        let _ = catch_unwind(AssertUnwindSafe(|| s.stream.close()));
    }
}

/// The next pose in frame order into *pose: with `wait` non-zero, waits for it; else
/// `THERMALLOC_NOT_READY` when none is ready. `THERMALLOC_END` once the stream is closed and
/// every pose was pulled; another status (with *error) when the engine failed.
///
/// # Safety
/// `stream` came from `thermalloc_stream_open`; `pose` is a valid pointer; `error` is NULL or
/// a valid `char **`.
#[no_mangle]
pub unsafe extern "C" fn thermalloc_stream_pull(
    stream: *mut thermalloc_stream,
    wait: i32,
    pose: *mut thermalloc_stream_pose,
    error: *mut *mut c_char,
) -> thermalloc_status {
    let mut outcome = THERMALLOC_OK;
    let status = guarded(error, || {
        let s = stream.as_ref().ok_or(invalid("stream is NULL"))?;
        let out = pose.as_mut().ok_or(invalid("pose is NULL"))?;
        let pulled = match wait != 0 {
            true => s.stream.pull(),
            false => match s.stream.poll() {
                Polled::Pose(p) => Some(p),
                Polled::NotReady => {
                    outcome = THERMALLOC_NOT_READY;
                    return Ok(());
                }
                Polled::End => None,
            },
        };
        let Some(pulled) = pulled else {
            outcome = THERMALLOC_END;
            return Ok(());
        };
        let p = pulled?;
        *out = thermalloc_stream_pose {
            frame: p.frame,
            pose: p.pose.to_array(),
            latency_ms: p.latency.as_secs_f64() * 1e3,
            dropped_before: p.dropped_before,
            batch: p.batch as u32,
        };
        Ok(())
    });
    match status {
        THERMALLOC_OK => outcome,
        failed => failed,
    }
}

/// Ends a stream (frames still waiting are posed and discarded) and gives its engine back;
/// NULL is a no-op.
///
/// # Safety
/// `stream` is NULL or came from `thermalloc_stream_open` and is not used again; its engine
/// was not freed.
#[no_mangle]
pub unsafe extern "C" fn thermalloc_stream_free(stream: *mut thermalloc_stream) {
    if stream.is_null() {
        return;
    }
    let _ = catch_unwind(AssertUnwindSafe(|| {
        let s = Box::from_raw(stream);
        let owner = s.owner;
        if let Ok((engine, _)) = s.stream.finish() {
            if let Some(owner) = owner.as_mut() {
                owner.engine = Some(engine);
            }
        }
    }));
}

/// Frees a message; NULL is a no-op.
///
/// # Safety
/// `s` is NULL or a message this library returned, not freed before.
#[no_mangle]
pub unsafe extern "C" fn thermalloc_string_free(s: *mut c_char) {
    if !s.is_null() {
        drop(CString::from_raw(s));
    }
}

/// The library's version; static, do not free.
#[no_mangle]
pub extern "C" fn thermalloc_version() -> *const c_char {
    concat!(env!("CARGO_PKG_VERSION"), "\0").as_ptr().cast()
}

#[cfg(test)]
mod tests;
