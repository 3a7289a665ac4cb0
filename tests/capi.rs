//! The C ABI from Rust, as a C caller would use it: the committed header is what cbindgen makes
//! of `src/capi.rs`, poses equal the library's, and every error path returns an error with a
//! message instead of crashing.

mod common;

use common::*;
use std::ffi::{c_char, CStr, CString};
use thermalloc::capi::*;
use thermalloc::data::frame::Pixels;

#[test]
fn the_committed_header_is_up_to_date() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let config = cbindgen::Config::from_file(root.join("cbindgen.toml")).unwrap();
    let mut generated = Vec::new();
    cbindgen::Builder::new()
        .with_config(config)
        .with_src(root.join("src/capi.rs"))
        .generate()
        .expect("cbindgen reads src/capi.rs")
        .write(&mut generated);
    let generated = String::from_utf8(generated).unwrap();
    let path = root.join("include/thermalloc.h");
    if std::env::var_os("THERMALLOC_WRITE_HEADER").is_some() {
        std::fs::write(&path, &generated).unwrap();
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        committed == generated,
        "include/thermalloc.h is out of date: THERMALLOC_WRITE_HEADER=1 cargo test --test capi"
    );
    for declaration in [
        "typedef struct thermalloc_engine thermalloc_engine;",
        "typedef struct thermalloc_options {",
        "struct thermalloc_engine *thermalloc_engine_new(const char *weights_path,",
        "void thermalloc_engine_free(struct thermalloc_engine *engine);",
        "int thermalloc_infer_u16(struct thermalloc_engine *engine,",
        "int thermalloc_infer_u8(struct thermalloc_engine *engine,",
        "size_t n,",
        "void thermalloc_string_free(char *s);",
        "const char *thermalloc_version(void);",
    ] {
        assert!(
            generated.contains(declaration),
            "{declaration}\n{generated}"
        );
    }
}

/// Takes the message an error left, and frees it.
fn take(error: *mut c_char) -> String {
    assert!(!error.is_null(), "an error without a message");
    let text = unsafe { CStr::from_ptr(error) }
        .to_str()
        .unwrap()
        .to_string();
    unsafe { thermalloc_string_free(error) };
    text
}

fn weights() -> CString {
    CString::new(fixtures_dir().join("tiny.safetensors").to_str().unwrap()).unwrap()
}

fn new_engine(backend: &str) -> *mut thermalloc_engine {
    let backend = CString::new(backend).unwrap();
    let options = thermalloc_options {
        backend: backend.as_ptr(),
        adapter: std::ptr::null(),
        max_batch: 0,
    };
    let mut error = std::ptr::null_mut();
    let engine = unsafe { thermalloc_engine_new(weights().as_ptr(), &options, &mut error) };
    assert!(!engine.is_null(), "{}", take(error));
    engine
}

#[test]
fn poses_through_the_c_abi_equal_the_library_s() {
    let frames = fixture_frames();
    let mut library = thermalloc::Engine::new(
        &fixtures_dir().join("tiny.safetensors"),
        &thermalloc::EngineOptions::default(),
    )
    .unwrap();
    let want = library.infer(&frames).unwrap();
    let engine = new_engine("gpu");
    for (frame, want) in frames.iter().zip(&want) {
        let mut poses = [f32::NAN; 7];
        let mut error = std::ptr::null_mut();
        let (h, w) = (frame.height as u32, frame.width as u32);
        let rc = unsafe {
            match &frame.pixels {
                Pixels::Eight(p) => {
                    thermalloc_infer_u8(engine, p.as_ptr(), 1, h, w, poses.as_mut_ptr(), &mut error)
                }
                Pixels::Sixteen(p) => thermalloc_infer_u16(
                    engine,
                    p.as_ptr(),
                    1,
                    h,
                    w,
                    poses.as_mut_ptr(),
                    &mut error,
                ),
            }
        };
        assert_eq!(rc, 0, "{}", take(error));
        // Both engines tune from the same cache; a budget cut short can leave them different
        // picks, so the poses agree to the kernels' tolerance rather than bit for bit.
        let got = thermalloc::Pose::from_array(poses);
        assert_poses_close("C ABI against the library", &[got], &[*want], 1e-5);
    }
    unsafe { thermalloc_engine_free(engine) };
    let version = unsafe { CStr::from_ptr(thermalloc_version()) };
    assert_eq!(version.to_str().unwrap(), env!("CARGO_PKG_VERSION"));
}

#[test]
fn every_error_path_returns_an_error_with_a_message() {
    let mut error = std::ptr::null_mut();
    // Engine creation: NULL path, a missing file, a bad backend, a bad adapter.
    let engine = unsafe { thermalloc_engine_new(std::ptr::null(), std::ptr::null(), &mut error) };
    assert!(engine.is_null());
    assert!(take(error).contains("weights_path is NULL"));
    let missing = CString::new("/no/such/file.safetensors").unwrap();
    let engine = unsafe { thermalloc_engine_new(missing.as_ptr(), std::ptr::null(), &mut error) };
    assert!(engine.is_null());
    assert!(take(error).contains("/no/such/file.safetensors"));
    let tpu = CString::new("tpu").unwrap();
    let options = thermalloc_options {
        backend: tpu.as_ptr(),
        adapter: std::ptr::null(),
        max_batch: 0,
    };
    let engine = unsafe { thermalloc_engine_new(weights().as_ptr(), &options, &mut error) };
    assert!(engine.is_null());
    assert!(take(error).contains("\"tpu\""));
    let nowhere = CString::new("no-such-adapter-xyz").unwrap();
    let options = thermalloc_options {
        backend: std::ptr::null(),
        adapter: nowhere.as_ptr(),
        max_batch: 0,
    };
    let engine = unsafe { thermalloc_engine_new(weights().as_ptr(), &options, &mut error) };
    assert!(engine.is_null());
    assert!(take(error).contains("no-such-adapter-xyz"));
    // A NULL error pointer is allowed: the failure is still reported by the return value.
    let engine =
        unsafe { thermalloc_engine_new(std::ptr::null(), std::ptr::null(), std::ptr::null_mut()) };
    assert!(engine.is_null());

    // Inference: NULL engine, NULL pixels, NULL poses, zero sizes.
    let engine = new_engine("cpu");
    let pixels = [100u8; 12 * 10];
    let mut poses = [0f32; 7];
    let call = |engine, pixels: *const u8, n, h, w, poses: *mut f32| {
        let mut error = std::ptr::null_mut();
        let rc = unsafe { thermalloc_infer_u8(engine, pixels, n, h, w, poses, &mut error) };
        assert_ne!(rc, 0);
        take(error)
    };
    let p = pixels.as_ptr();
    let out = poses.as_mut_ptr();
    assert!(call(std::ptr::null_mut(), p, 1, 10, 12, out).contains("engine is NULL"));
    assert!(call(engine, std::ptr::null(), 1, 10, 12, out).contains("pixels is NULL"));
    assert!(call(engine, p, 1, 10, 12, std::ptr::null_mut()).contains("poses is NULL"));
    for (n, h, w) in [(0, 10, 12), (1, 0, 12), (1, 10, 0)] {
        assert!(call(engine, p, n, h, w, out).contains("at least 1"));
    }
    let mut error = std::ptr::null_mut();
    let rc = unsafe { thermalloc_infer_u16(engine, std::ptr::null(), 1, 10, 12, out, &mut error) };
    assert_ne!(rc, 0);
    assert!(take(error).contains("pixels is NULL"));
    // The engine still works after the errors.
    let mut error = std::ptr::null_mut();
    let rc = unsafe { thermalloc_infer_u8(engine, p, 1, 10, 12, out, &mut error) };
    assert_eq!(rc, 0);
    assert!(poses[3] >= 0.0);
    unsafe {
        thermalloc_engine_free(engine);
        thermalloc_engine_free(std::ptr::null_mut());
        thermalloc_string_free(std::ptr::null_mut());
    }
}
