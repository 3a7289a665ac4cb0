//! The C ABI (`include/thermalloc.h`, generated from this file by cbindgen): an engine made from
//! a weights file, frames of raw 8- or 16-bit pixels in, poses out. No panic crosses the
//! boundary; every failure is a non-zero return (or NULL) with a message the caller frees.
#![allow(non_camel_case_types)]

use crate::{Backend, Engine, EngineOptions, Frame, Pose};
use std::ffi::{c_char, c_int, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;

/// An engine: the weights loaded and the graph built once. Use it from one thread at a time.
pub struct thermalloc_engine {
    engine: Engine,
}

/// Options of `thermalloc_engine_new`; a NULL pointer means every default.
#[repr(C)]
pub struct thermalloc_options {
    /// "gpu" or "cpu"; NULL means "gpu".
    pub backend: *const c_char,
    /// A substring of the adapter name, or NULL.
    pub adapter: *const c_char,
    /// 0 means the default.
    pub max_batch: u32,
}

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

/// Runs `body`, turning an error or a panic into a message for `error`.
fn guarded<T>(error: *mut *mut c_char, failed: T, body: impl FnOnce() -> Result<T, String>) -> T {
    match catch_unwind(AssertUnwindSafe(body)) {
        Ok(Ok(value)) => value,
        Ok(Err(message)) => {
            set_error(error, &message);
            failed
        }
        Err(panic) => {
            let what = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            set_error(error, &format!("thermalloc: internal error: {what}"));
            failed
        }
    }
}

/// A C string argument as UTF-8; NULL is `None`.
///
/// # Safety
/// `s` is NULL or a NUL-terminated string.
unsafe fn text<'a>(s: *const c_char, what: &str) -> Result<Option<&'a str>, String> {
    if s.is_null() {
        return Ok(None);
    }
    CStr::from_ptr(s)
        .to_str()
        .map(Some)
        .map_err(|_| format!("{what} is not UTF-8"))
}

/// Loads a weights file and builds its engine. NULL on failure; then *error (when error is not
/// NULL) holds a message to free with `thermalloc_string_free`.
///
/// # Safety
/// `weights_path` is a NUL-terminated path; `options` is NULL or points to a valid
/// `thermalloc_options`; `error` is NULL or a valid `char **`.
#[no_mangle]
pub unsafe extern "C" fn thermalloc_engine_new(
    weights_path: *const c_char,
    options: *const thermalloc_options,
    error: *mut *mut c_char,
) -> *mut thermalloc_engine {
    guarded(error, std::ptr::null_mut(), || {
        let path = text(weights_path, "weights_path")?.ok_or("weights_path is NULL")?;
        let mut o = EngineOptions::default();
        if let Some(opts) = options.as_ref() {
            o.backend = match text(opts.backend, "options.backend")? {
                None | Some("gpu") => Backend::Gpu,
                Some("cpu") => Backend::Cpu,
                Some(other) => {
                    return Err(format!(
                        "options.backend is {other:?}; expected \"gpu\" or \"cpu\""
                    ))
                }
            };
            o.adapter = text(opts.adapter, "options.adapter")?.map(str::to_string);
            if opts.max_batch > 0 {
                o.max_batch = opts.max_batch as usize;
            }
        }
        let engine = Engine::new(Path::new(path), &o).map_err(|e| e.to_string())?;
        Ok(Box::into_raw(Box::new(thermalloc_engine { engine })))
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
    make: fn(&[T], usize, usize, usize) -> crate::Result<Frame>,
) -> Result<Vec<Frame>, String> {
    let (h, w) = (height as usize, width as usize);
    (0..n)
        .map(|i| make(&pixels[i * h * w..][..h * w], w, h, w).map_err(|e| e.to_string()))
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
    make: fn(&[T], usize, usize, usize) -> crate::Result<Frame>,
) -> Result<c_int, String> {
    let engine = engine.as_mut().ok_or("engine is NULL")?;
    if pixels.is_null() {
        return Err("pixels is NULL".into());
    }
    if poses.is_null() {
        return Err("poses is NULL".into());
    }
    if n == 0 || height == 0 || width == 0 {
        return Err(format!(
            "{n} frames of {height}×{width} pixels: every size must be at least 1"
        ));
    }
    let count = n
        .checked_mul(height as usize * width as usize)
        .ok_or("n × height × width overflows")?;
    let pixels = std::slice::from_raw_parts(pixels, count);
    let frames = frames_of(pixels, n, height, width, make)?;
    let got: Vec<Pose> = engine.engine.infer(&frames).map_err(|e| e.to_string())?;
    let out = std::slice::from_raw_parts_mut(poses, n * 7);
    for (chunk, pose) in out.chunks_exact_mut(7).zip(&got) {
        chunk.copy_from_slice(&pose.to_array());
    }
    Ok(0)
}

/// n frames of height × width 16-bit pixels, row-major, contiguous; poses receives n × 7 floats
/// (x, y, z, qw, qx, qy, qz). 0 on success; non-zero on failure, with *error set.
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
) -> c_int {
    guarded(error, 1, || {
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
) -> c_int {
    guarded(error, 1, || {
        infer(engine, pixels, n, height, width, poses, Frame::from_u8_rows)
    })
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
