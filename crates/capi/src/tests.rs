//! The C ABI from Rust, as a C caller would use it: the committed header is what cbindgen makes
//! of `src/lib.rs` (build.rs), poses equal the library's, and every error path returns an error with a
//! message instead of crashing.

use super::*;
use thermalloc::data::frame::Pixels;
use thermalloc_fixtures::compare::{assert_poses_close, pose_error};
use thermalloc_fixtures::{committed_frames as fixture_frames, dir as fixtures_dir};

/// Before the test harness starts its threads: Mesa gets a private runtime folder, as the
/// command line gives it (`thermalloc::give_mesa_a_runtime_dir`).
#[ctor::ctor]
fn give_mesa_a_runtime_dir() {
    thermalloc::give_mesa_a_runtime_dir();
}

#[test]
fn the_committed_header_is_up_to_date() {
    // What cbindgen made of src/lib.rs in this build (build.rs).
    let generated = include_str!(concat!(env!("OUT_DIR"), "/thermalloc.h"));
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let path = root.join("include/thermalloc.h");
    if std::env::var_os("THERMALLOC_WRITE_HEADER").is_some() {
        std::fs::write(&path, generated).unwrap();
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        committed == generated,
        "include/thermalloc.h is out of date: THERMALLOC_WRITE_HEADER=1 cargo test --release -p thermalloc-capi"
    );
    for declaration in [
        "typedef struct thermalloc_engine thermalloc_engine;",
        "typedef struct thermalloc_options {",
        "typedef enum thermalloc_status {",
        "uint32_t struct_size;",
        "const char *precision;",
        "thermalloc_status thermalloc_engine_new(const char *weights_path,",
        "void thermalloc_engine_free(struct thermalloc_engine *engine);",
        "thermalloc_status thermalloc_infer_u16(struct thermalloc_engine *engine,",
        "thermalloc_status thermalloc_infer_u8(struct thermalloc_engine *engine,",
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

/// The options of this header, every field given.
fn options(backend: *const c_char, adapter: *const c_char) -> thermalloc_options {
    thermalloc_options {
        struct_size: std::mem::size_of::<thermalloc_options>() as u32,
        backend,
        adapter,
        max_batch: 0,
        precision: std::ptr::null(),
        max_pixels: 0,
    }
}

/// `thermalloc_engine_new`'s status and engine (NULL on failure, with the message taken).
fn create(
    weights: *const c_char,
    options: *const thermalloc_options,
) -> (thermalloc_status, *mut thermalloc_engine, Option<String>) {
    let mut engine = std::ptr::dangling_mut();
    let mut error = std::ptr::null_mut();
    let status = unsafe { thermalloc_engine_new(weights, options, &mut engine, &mut error) };
    if status == thermalloc_status::THERMALLOC_OK {
        assert!(!engine.is_null() && error.is_null());
        (status, engine, None)
    } else {
        assert!(engine.is_null(), "a failed call left *engine set");
        (status, engine, Some(take(error)))
    }
}

fn new_engine(backend: &str) -> *mut thermalloc_engine {
    let backend = CString::new(backend).unwrap();
    let (status, engine, error) = create(
        weights().as_ptr(),
        &options(backend.as_ptr(), std::ptr::null()),
    );
    assert_eq!(status, thermalloc_status::THERMALLOC_OK, "{error:?}");
    engine
}

/// Poses of the fixture frames through the C ABI, every slot poisoned first.
fn c_poses(engine: *mut thermalloc_engine, frames: &[thermalloc::Frame]) -> Vec<thermalloc::Pose> {
    frames
        .iter()
        .map(|frame| {
            let mut poses = [f32::NAN; 7];
            let mut error = std::ptr::null_mut();
            let (h, w) = (frame.height as u32, frame.width as u32);
            let out = poses.as_mut_ptr();
            let status = unsafe {
                match &frame.pixels {
                    Pixels::Eight(p) => {
                        thermalloc_infer_u8(engine, p.as_ptr(), 1, h, w, out, &mut error)
                    }
                    Pixels::Sixteen(p) => {
                        thermalloc_infer_u16(engine, p.as_ptr(), 1, h, w, out, &mut error)
                    }
                }
            };
            assert_eq!(status, thermalloc_status::THERMALLOC_OK, "{}", take(error));
            thermalloc::Pose::from_array(poses)
        })
        .collect()
}

#[test]
fn poses_through_the_c_abi_equal_the_library_s() {
    let frames = fixture_frames();
    let mut library = thermalloc::Engine::new(
        &fixtures_dir().join("tiny.safetensors"),
        &thermalloc::EngineOptions::from_env().unwrap(),
    )
    .unwrap();
    let want = library.infer(&frames).unwrap();
    let engine = new_engine("gpu");
    // Both engines tune from the same cache; a budget cut short can leave them different
    // picks, so the poses agree to the kernels' tolerance rather than bit for bit.
    assert_poses_close(
        "C ABI against the library",
        &c_poses(engine, &frames),
        &want,
        1e-5,
    );
    unsafe { thermalloc_engine_free(engine) };
    let version = unsafe { CStr::from_ptr(thermalloc_version()) };
    assert_eq!(version.to_str().unwrap(), env!("CARGO_PKG_VERSION"));
}

/// The options struct of the first versioned header, which ended with `max_batch`.
#[repr(C)]
struct OptionsBeforePrecision {
    struct_size: u32,
    backend: *const c_char,
    adapter: *const c_char,
    max_batch: u32,
}

#[test]
fn options_grow_without_breaking_callers() {
    let frames = fixture_frames();
    let cpu = CString::new("cpu").unwrap();
    let want = thermalloc_cpu::infer(
        &thermalloc::Model::load(&fixtures_dir().join("tiny.safetensors")).unwrap(),
        &frames,
    );
    // An older caller's smaller struct: its fields are read, the newer ones take defaults.
    let old = OptionsBeforePrecision {
        struct_size: std::mem::size_of::<OptionsBeforePrecision>() as u32,
        backend: cpu.as_ptr(),
        adapter: std::ptr::null(),
        max_batch: 2,
    };
    let old_ptr = (&old as *const OptionsBeforePrecision).cast::<thermalloc_options>();
    let (status, engine, error) = create(weights().as_ptr(), old_ptr);
    assert_eq!(status, thermalloc_status::THERMALLOC_OK, "{error:?}");
    // The backend it asked for ran: the f64 reference's poses, not the GPU's.
    assert_eq!(c_poses(engine, &frames), want);
    unsafe { thermalloc_engine_free(engine) };
    // Precision, in this header's struct: f16 on the GPU runs, and is not f32's answer.
    let f16 = CString::new("f16").unwrap();
    let mut half = options(std::ptr::null(), std::ptr::null());
    half.precision = f16.as_ptr();
    let (status, engine, error) = create(weights().as_ptr(), &half);
    assert_eq!(status, thermalloc_status::THERMALLOC_OK, "{error:?}");
    let (p, q) = pose_error(&c_poses(engine, &frames), &want);
    assert!(
        p.max(q) > 1e-6 && p.max(q) < 2e-2,
        "f16 against f64: {p:.2e} {q:.2e}"
    );
    unsafe { thermalloc_engine_free(engine) };
    // A size larger than this library knows, or smaller than the first version: refused.
    for size in [std::mem::size_of::<thermalloc_options>() + 8, 8, 0] {
        let mut o = options(std::ptr::null(), std::ptr::null());
        o.struct_size = size as u32;
        let (status, _, error) = create(weights().as_ptr(), &o);
        assert_eq!(status, thermalloc_status::THERMALLOC_INVALID_ARGUMENT);
        let error = error.unwrap();
        assert!(error.contains(&format!("struct_size is {size}")), "{error}");
    }
}

#[test]
fn every_error_path_returns_its_status_and_a_message() {
    use thermalloc_status::*;
    let null: *const c_char = std::ptr::null();
    let defaults: *const thermalloc_options = std::ptr::null();
    let expect =
        |(status, _, error): (thermalloc_status, *mut thermalloc_engine, Option<String>),
         want: thermalloc_status,
         words: &str| {
            let error = error.expect("a message");
            assert_eq!(status, want, "{error}");
            assert!(error.contains(words), "{error}");
        };
    // Engine creation: NULL path, a missing file, a bad backend or precision, an unsupported
    // precision, a bad adapter, a NULL output pointer.
    expect(
        create(null, defaults),
        THERMALLOC_INVALID_ARGUMENT,
        "weights_path is NULL",
    );
    let missing = CString::new("/no/such/file.safetensors").unwrap();
    expect(
        create(missing.as_ptr(), defaults),
        THERMALLOC_NOT_FOUND,
        "/no/such/file.safetensors",
    );
    // A weights path that is a folder: the read fails, neither missing nor invalid.
    let folder = CString::new(std::env::temp_dir().to_str().unwrap()).unwrap();
    expect(
        create(folder.as_ptr(), defaults),
        THERMALLOC_RUNTIME,
        std::env::temp_dir().to_str().unwrap(),
    );
    let (tpu, cpu, f64_name, f16) = (
        CString::new("tpu").unwrap(),
        CString::new("cpu").unwrap(),
        CString::new("f64").unwrap(),
        CString::new("f16").unwrap(),
    );
    expect(
        create(weights().as_ptr(), &options(tpu.as_ptr(), null)),
        THERMALLOC_INVALID_ARGUMENT,
        "\"tpu\"",
    );
    let mut o = options(null, null);
    o.precision = f64_name.as_ptr();
    expect(
        create(weights().as_ptr(), &o),
        THERMALLOC_INVALID_ARGUMENT,
        "\"f64\"",
    );
    let mut o = options(cpu.as_ptr(), null);
    o.precision = f16.as_ptr();
    expect(
        create(weights().as_ptr(), &o),
        THERMALLOC_UNSUPPORTED,
        "f16",
    );
    let nowhere = CString::new("no-such-adapter-xyz").unwrap();
    expect(
        create(weights().as_ptr(), &options(null, nowhere.as_ptr())),
        THERMALLOC_NO_ADAPTER,
        "no-such-adapter-xyz",
    );
    let mut error = std::ptr::null_mut();
    let status = unsafe {
        thermalloc_engine_new(
            weights().as_ptr(),
            defaults,
            std::ptr::null_mut(),
            &mut error,
        )
    };
    assert_eq!(status, THERMALLOC_INVALID_ARGUMENT);
    assert!(take(error).contains("engine (the output pointer) is NULL"));
    // A NULL error pointer is allowed: the failure is still reported by the status.
    let mut engine = std::ptr::null_mut();
    let status =
        unsafe { thermalloc_engine_new(null, defaults, &mut engine, std::ptr::null_mut()) };
    assert_eq!(status, THERMALLOC_INVALID_ARGUMENT);
    assert!(engine.is_null());

    // Inference: NULL engine, NULL pixels, NULL poses, zero sizes.
    let engine = new_engine("cpu");
    let pixels = [100u8; 12 * 10];
    let mut poses = [f32::NAN; 7];
    let call = |engine, pixels: *const u8, n, h, w, poses: *mut f32| {
        let mut error = std::ptr::null_mut();
        let status = unsafe { thermalloc_infer_u8(engine, pixels, n, h, w, poses, &mut error) };
        assert_eq!(status, THERMALLOC_INVALID_ARGUMENT);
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
    assert!(
        poses.iter().all(|v| v.is_nan()),
        "a failed call wrote poses: {poses:?}"
    );
    let mut error = std::ptr::null_mut();
    let status =
        unsafe { thermalloc_infer_u16(engine, std::ptr::null(), 1, 10, 12, out, &mut error) };
    assert_eq!(status, THERMALLOC_INVALID_ARGUMENT);
    assert!(take(error).contains("pixels is NULL"));
    // The engine still works after the errors: every poisoned number written, a unit
    // quaternion with w ≥ 0, and the library's pose for the same pixels.
    let mut error = std::ptr::null_mut();
    let status = unsafe { thermalloc_infer_u8(engine, p, 1, 10, 12, out, &mut error) };
    assert_eq!(status, THERMALLOC_OK);
    let got = thermalloc::Pose::from_array(poses);
    assert!(poses.iter().all(|v| v.is_finite()), "{poses:?}");
    assert!(
        (got.rotation.length() - 1.0).abs() < 1e-5 && poses[3] >= 0.0,
        "{poses:?}"
    );
    let frame = thermalloc::Frame::from_u8(12, 10, pixels.to_vec()).unwrap();
    let want = thermalloc_cpu::infer(
        &thermalloc::Model::load(&fixtures_dir().join("tiny.safetensors")).unwrap(),
        &[frame],
    );
    assert_eq!(vec![got], want);
    unsafe {
        thermalloc_engine_free(engine);
        thermalloc_engine_free(std::ptr::null_mut());
        thermalloc_string_free(std::ptr::null_mut());
    }
}

#[test]
fn a_stream_through_the_c_abi_poses_each_pushed_frame_in_order() {
    let frames = fixture_frames();
    let engine = new_engine("gpu");
    let want = c_poses(engine, &frames);
    let mut stream = std::ptr::null_mut();
    let mut error = std::ptr::null_mut();
    let options = thermalloc_stream_options {
        struct_size: std::mem::size_of::<thermalloc_stream_options>() as u32,
        max_batch: 2,
        drop_when_behind: 0,
        filter: 0,
    };
    let status = unsafe { thermalloc_stream_open(engine, &options, &mut stream, &mut error) };
    assert_eq!(status, thermalloc_status::THERMALLOC_OK, "{}", take(error));
    // The engine is the stream's meanwhile.
    let mut out = [0f32; 7];
    let busy = unsafe {
        thermalloc_infer_u8(
            engine,
            [0u8; 4].as_ptr(),
            1,
            2,
            2,
            out.as_mut_ptr(),
            &mut error,
        )
    };
    assert_eq!(busy, thermalloc_status::THERMALLOC_INVALID_ARGUMENT);
    assert!(take(error).contains("running a stream"));
    let mut pose = thermalloc_stream_pose {
        frame: u64::MAX,
        pose: [f32::NAN; 7],
        latency_ms: f64::NAN,
        dropped_before: u64::MAX,
        batch: 0,
    };
    let mut pulled = Vec::new();
    for f in frames.iter().cycle().take(2 * frames.len()) {
        let (h, w) = (f.height as u32, f.width as u32);
        let status = unsafe {
            match &f.pixels {
                Pixels::Eight(p) => thermalloc_stream_push_u8(stream, p.as_ptr(), h, w, &mut error),
                Pixels::Sixteen(p) => {
                    thermalloc_stream_push_u16(stream, p.as_ptr(), h, w, &mut error)
                }
            }
        };
        assert_eq!(status, thermalloc_status::THERMALLOC_OK, "{}", take(error));
        // Without waiting: a pose, or not ready yet.
        match unsafe { thermalloc_stream_pull(stream, 0, &mut pose, &mut error) } {
            thermalloc_status::THERMALLOC_OK => pulled.push((pose.frame, pose.pose)),
            thermalloc_status::THERMALLOC_NOT_READY => {}
            other => panic!("{other:?}: {}", take(error)),
        }
    }
    unsafe { thermalloc_stream_close(stream) };
    loop {
        match unsafe { thermalloc_stream_pull(stream, 1, &mut pose, &mut error) } {
            thermalloc_status::THERMALLOC_OK => {
                assert!(pose.latency_ms > 0.0 && (1..=2).contains(&pose.batch));
                assert_eq!(pose.dropped_before, 0);
                pulled.push((pose.frame, pose.pose));
            }
            thermalloc_status::THERMALLOC_END => break,
            other => panic!("{other:?}: {}", take(error)),
        }
    }
    let indices: Vec<u64> = pulled.iter().map(|p| p.0).collect();
    assert_eq!(indices, (0..2 * frames.len() as u64).collect::<Vec<_>>());
    let got: Vec<thermalloc::Pose> = pulled
        .iter()
        .map(|p| thermalloc::Pose::from_array(p.1))
        .collect();
    let want: Vec<thermalloc::Pose> = want.iter().cycle().take(got.len()).copied().collect();
    assert_poses_close("C stream against C infer", &got, &want, 1e-5);
    // Freed, the stream gives the engine back.
    unsafe { thermalloc_stream_free(stream) };
    assert_poses_close(
        "after the stream",
        &c_poses(engine, &frames),
        &want[..frames.len()],
        1e-5,
    );
    unsafe { thermalloc_engine_free(engine) };
}

#[test]
fn a_frame_over_the_pixel_budget_is_too_large_before_it_is_read() {
    let cpu = CString::new("cpu").unwrap();
    let mut o = options(cpu.as_ptr(), std::ptr::null());
    o.max_pixels = 100;
    let (status, engine, error) = create(weights().as_ptr(), &o);
    assert_eq!(status, thermalloc_status::THERMALLOC_OK, "{error:?}");
    let mut poses = [f32::NAN; 7];
    let mut error = std::ptr::null_mut();
    // 11 × 10 is over a budget of 100. The buffer is one pixel long: were it read, the call
    // would read past it, so an answer at all says the size was refused first.
    let one = [0u16];
    let status = unsafe {
        thermalloc_infer_u16(
            engine,
            one.as_ptr(),
            1,
            10,
            11,
            poses.as_mut_ptr(),
            &mut error,
        )
    };
    assert_eq!(status, thermalloc_status::THERMALLOC_TOO_LARGE);
    let message = take(error);
    assert!(
        message.contains("11×10 is 110 pixels, over the budget of 100"),
        "{message}"
    );
    assert!(poses.iter().all(|p| p.is_nan()), "no pose was written");
    // 10 × 10 is within it.
    let frame = thermalloc::data::frame::synthetic_frame(10, 10, true, 3);
    assert!(c_poses(engine, &[frame])
        .iter()
        .all(|p| p.position.is_finite()));
    unsafe { thermalloc_engine_free(engine) };
}
