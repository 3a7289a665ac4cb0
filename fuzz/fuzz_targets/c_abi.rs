//! The C ABI's entry points as a C program calls them: an options struct of any size and any
//! strings, then a sequence of infer, stream and free calls with buffers of any shape and
//! contents, each honouring the header's contract (a buffer holds the pixels its sizes say).
//! A failing call must leave a UTF-8 message, a succeeding one none and finite, unit-quaternion
//! poses; a freed stream gives its engine back. The engine runs on the CPU reference with the tiny
//! fixture, built once (a fuzzed options struct is parsed against a missing weights file, so
//! that no input builds an engine or opens an adapter).
#![no_main]

// The ABI compiled into the target itself, so that libFuzzer sees its branches (the crate is a
// cdylib/staticlib, which cannot be a Rust dependency).
#[allow(dead_code, clippy::all)]
#[path = "../../crates/capi/src/lib.rs"]
mod capi;

use capi::thermalloc_status::*;
use capi::*;
use libfuzzer_sys::arbitrary::{Arbitrary, Result, Unstructured};
use libfuzzer_sys::fuzz_target;
use std::ffi::{c_char, CStr, CString};
use std::mem::{offset_of, size_of};
use std::ptr::{null, null_mut};
use std::sync::OnceLock;

const WEIGHTS: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../weights-fixtures/tiny.safetensors\0"
);
const MISSING: &str = "/nonexistent-thermalloc-fuzz/weights.safetensors\0";
/// At most this many pixels a side, frames per call and calls per input, so that a run stays
/// fast.
const MAX_SIDE: u32 = 200;
const MAX_FRAMES: usize = 3;
const MAX_CALLS: usize = 8;
/// The second engine's pixel budget: a 64×64 frame passes, a 65×64 one is refused.
const SMALL_BUDGET: u64 = 64 * 64;

/// A C string the input chooses (NUL-terminated; any other bytes, UTF-8 or not), or NULL.
fn c_string(u: &mut Unstructured) -> Result<Option<CString>> {
    Ok(match u.int_in_range(0..=3u8)? {
        0 => None,
        1 => Some(CString::new(*u.choose(&["gpu", "cpu", "f32", "f16", "lavapipe", ""])?).unwrap()),
        _ => {
            let bytes: Vec<u8> = u
                .arbitrary::<Vec<u8>>()?
                .into_iter()
                .filter(|&b| b != 0)
                .collect();
            Some(CString::new(bytes).unwrap())
        }
    })
}

/// The sizes a caller's header may give a struct: an older one, this one, a newer one, any. (A
/// size past this library's struct is refused before anything past `struct_size` is read.)
fn struct_size(u: &mut Unstructured, sizes: &[usize]) -> Result<u32> {
    Ok(match u.int_in_range(0..=sizes.len())? {
        i if i < sizes.len() => sizes[i] as u32,
        _ => u.arbitrary()?,
    })
}

/// The caller's options, the strings they point to kept alive beside them.
struct Options {
    raw: thermalloc_options,
    _strings: Vec<CString>,
}

fn options(u: &mut Unstructured) -> Result<Option<Options>> {
    if !u.arbitrary::<bool>()? {
        return Ok(None);
    }
    let mut strings = Vec::new();
    let mut ptr = |s: Option<CString>| {
        s.map_or(null(), |s| {
            let p = s.as_ptr();
            strings.push(s);
            p
        })
    };
    let sizes = [
        offset_of!(thermalloc_options, precision),
        offset_of!(thermalloc_options, max_pixels),
        size_of::<thermalloc_options>(),
        size_of::<thermalloc_options>() + 8,
        0,
    ];
    let raw = thermalloc_options {
        struct_size: struct_size(u, &sizes)?,
        backend: ptr(c_string(u)?),
        adapter: ptr(c_string(u)?),
        max_batch: u.int_in_range(0..=5)?,
        precision: ptr(c_string(u)?),
        max_pixels: match u.int_in_range(0..=2u8)? {
            0 => 0,
            1 => u.int_in_range(1..=(MAX_SIDE * MAX_SIDE) as u64)?,
            _ => u.arbitrary()?,
        },
    };
    Ok(Some(Options {
        raw,
        _strings: strings,
    }))
}

/// A frame buffer of `count` pixels, a pattern from the input repeated (zeros when it is empty).
fn pixels<'a, T: Arbitrary<'a> + Default + Copy>(
    u: &mut Unstructured<'a>,
    count: usize,
) -> Result<Vec<T>> {
    let pattern: Vec<T> = u.arbitrary()?;
    Ok((0..count)
        .map(|i| {
            pattern
                .get(i % pattern.len().max(1))
                .copied()
                .unwrap_or_default()
        })
        .collect())
}

/// A failing call's message: set, UTF-8, not empty; freed.
unsafe fn take_message(status: thermalloc_status, error: *mut c_char) {
    if status == THERMALLOC_OK {
        assert!(error.is_null(), "a message set on success");
        return;
    }
    assert!(!error.is_null(), "{status:?} without a message");
    let text = CStr::from_ptr(error)
        .to_str()
        .expect("the message is UTF-8");
    assert!(!text.is_empty(), "{status:?} with an empty message");
    thermalloc_string_free(error);
}

fn check_pose(pose: &[f32]) {
    assert_eq!(pose.len(), 7);
    assert!(
        pose.iter().all(|v| v.is_finite()),
        "a pose not finite: {pose:?}"
    );
    let norm = pose[3..].iter().map(|q| q * q).sum::<f32>().sqrt();
    assert!(
        (norm - 1.0).abs() < 1e-3,
        "a quaternion of norm {norm}: {pose:?}"
    );
}

/// A frame's sizes: 0 now and then (refused), else 1..=MAX_SIDE.
fn side(u: &mut Unstructured) -> Result<u32> {
    u.int_in_range(0..=MAX_SIDE)
}

/// Engines built once per process (libFuzzer calls the target from one thread): one with the
/// default pixel budget, one whose budget is smaller than the largest frame sent.
struct Engines([*mut thermalloc_engine; 2]);
unsafe impl Send for Engines {}
unsafe impl Sync for Engines {}
static ENGINES: OnceLock<Engines> = OnceLock::new();

unsafe fn engine_with(max_pixels: u64) -> *mut thermalloc_engine {
    let backend = CString::new("cpu").unwrap();
    let o = thermalloc_options {
        struct_size: size_of::<thermalloc_options>() as u32,
        backend: backend.as_ptr(),
        adapter: null(),
        max_batch: 2,
        precision: null(),
        max_pixels,
    };
    let mut engine = null_mut();
    let status = thermalloc_engine_new(WEIGHTS.as_ptr().cast(), &o, &mut engine, null_mut());
    assert_eq!(status, THERMALLOC_OK, "the tiny fixture's engine");
    engine
}

/// One 8×8 frame posed: the engine is free (no stream holds it) and works.
unsafe fn assert_serves(engine: *mut thermalloc_engine) {
    let (pixels, mut pose) = ([7u8; 64], [f32::NAN; 7]);
    let status = thermalloc_infer_u8(
        engine,
        pixels.as_ptr(),
        1,
        8,
        8,
        pose.as_mut_ptr(),
        null_mut(),
    );
    assert_eq!(status, THERMALLOC_OK, "the engine back from its stream");
    check_pose(&pose);
}

unsafe fn run<'a>(u: &mut Unstructured<'a>) -> Result<()> {
    // The options as parsed for a weights file that is not there: every struct is refused as
    // an invalid argument or, parsed, reaches the file and is not found.
    let options = options(u)?;
    let mut engine = null_mut();
    let mut error = null_mut();
    let status = thermalloc_engine_new(
        MISSING.as_ptr().cast(),
        options.as_ref().map_or(null(), |o| &o.raw),
        &mut engine,
        &mut error,
    );
    assert!(
        matches!(status, THERMALLOC_INVALID_ARGUMENT | THERMALLOC_NOT_FOUND),
        "{status:?} for a missing weights file"
    );
    assert!(engine.is_null(), "an engine returned with {status:?}");
    take_message(status, error);

    let engines = ENGINES.get_or_init(|| Engines([engine_with(0), engine_with(SMALL_BUDGET)]));
    let engine = engines.0[u.int_in_range(0..=1)?];
    let mut stream: *mut thermalloc_stream = null_mut();
    let calls = calls(u, engine, &mut stream);
    // Freed whatever the calls did, so that no stream keeps the shared engine from later inputs.
    if !stream.is_null() {
        thermalloc_stream_free(stream);
        assert_serves(engine);
    }
    calls
}

/// Up to `MAX_CALLS` calls on `engine`; a stream they open is left in `stream`.
unsafe fn calls<'a>(
    u: &mut Unstructured<'a>,
    engine: *mut thermalloc_engine,
    stream: &mut *mut thermalloc_stream,
) -> Result<()> {
    let mut closed = false;
    for _ in 0..u.int_in_range(1..=MAX_CALLS)? {
        let mut error = null_mut();
        match u.int_in_range(0..=4u8)? {
            0 => {
                let (n, h, w) = (u.int_in_range(0..=MAX_FRAMES)?, side(u)?, side(u)?);
                let count = n * (h * w) as usize;
                let mut poses = vec![f32::NAN; n * 7];
                let status = if u.arbitrary()? {
                    let p = pixels::<u16>(u, count.max(1))?;
                    thermalloc_infer_u16(
                        engine,
                        p.as_ptr(),
                        n,
                        h,
                        w,
                        poses.as_mut_ptr(),
                        &mut error,
                    )
                } else {
                    let p = pixels::<u8>(u, count.max(1))?;
                    thermalloc_infer_u8(engine, p.as_ptr(), n, h, w, poses.as_mut_ptr(), &mut error)
                };
                take_message(status, error);
                if status == THERMALLOC_OK {
                    poses.chunks(7).for_each(check_pose);
                }
            }
            1 if (*stream).is_null() => {
                let sizes = [size_of::<thermalloc_stream_options>(), 4, 0];
                let o = thermalloc_stream_options {
                    struct_size: struct_size(u, &sizes)?,
                    max_batch: u.int_in_range(0..=4)?,
                    drop_when_behind: u.arbitrary::<bool>()? as u32,
                    filter: u.arbitrary::<bool>()? as u32,
                };
                let given = if u.arbitrary()? {
                    &o as *const _
                } else {
                    null()
                };
                let status = thermalloc_stream_open(engine, given, stream, &mut error);
                take_message(status, error);
                assert_eq!(status == THERMALLOC_OK, !(*stream).is_null());
                closed = false;
            }
            2 if !(*stream).is_null() && !closed => {
                let (h, w) = (side(u)?, side(u)?);
                let count = ((h * w) as usize).max(1);
                let status = if u.arbitrary()? {
                    let p = pixels::<u16>(u, count)?;
                    thermalloc_stream_push_u16(*stream, p.as_ptr(), h, w, &mut error)
                } else {
                    let p = pixels::<u8>(u, count)?;
                    thermalloc_stream_push_u8(*stream, p.as_ptr(), h, w, &mut error)
                };
                take_message(status, error);
            }
            3 if !(*stream).is_null() => {
                // Waiting only once closed: an open stream may never pose a dropped frame.
                let wait = closed && u.arbitrary()?;
                let mut pose = std::mem::zeroed::<thermalloc_stream_pose>();
                let status = thermalloc_stream_pull(*stream, wait as i32, &mut pose, &mut error);
                match status {
                    THERMALLOC_OK => check_pose(&pose.pose),
                    THERMALLOC_NOT_READY => assert!(!wait, "NOT_READY from a waiting pull"),
                    THERMALLOC_END => assert!(closed, "END from an open stream"),
                    _ => take_message(status, error),
                }
            }
            4 if !(*stream).is_null() => {
                thermalloc_stream_close(*stream);
                closed = true;
            }
            _ => {}
        }
    }
    Ok(())
}

fuzz_target!(|data: &[u8]| {
    let _ = unsafe { run(&mut Unstructured::new(data)) };
});
