//! Bad input gets a clear error and never a panic; GPU failures are errors; the engine is safe
//! to share behind a lock; outputs are never half-written.

mod common;

use common::*;
use std::path::PathBuf;
use std::process::Command;
use thermalloc::fixtures::{random_model, synthetic_frame, tiny_config, TINY_SEED};
use thermalloc::frame::MAX_FRAME_SIDE;
use thermalloc::gpu::GpuEngine;
use thermalloc::{Config, Engine, EngineOptions, Frame};

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("thermalloc-robust-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn frame_error(path: &std::path::Path) -> String {
    Frame::load(path).unwrap_err().to_string()
}

#[test]
fn bad_frames_say_what_was_expected() {
    let d = dir("frames");
    let good = d.join("good.png");
    synthetic_frame(20, 10, true, 1).save_png(&good).unwrap();
    let bytes = std::fs::read(&good).unwrap();
    let cut = d.join("cut.png");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let msg = frame_error(&cut);
    assert!(
        msg.contains("cut.png") && msg.contains("cannot decode"),
        "{msg}"
    );
    let text = d.join("text.png");
    std::fs::write(&text, "not an image").unwrap();
    assert!(frame_error(&text).contains("text.png"));
    let rgb = d.join("rgb.png");
    image::RgbImage::new(4, 4).save(&rgb).unwrap();
    let msg = frame_error(&rgb);
    assert!(
        msg.contains("single-channel") && msg.contains("Rgb8"),
        "{msg}"
    );
    let rgba = d.join("rgba.png");
    image::RgbaImage::new(4, 4).save(&rgba).unwrap();
    assert!(frame_error(&rgba).contains("Rgba8"));
    let huge = d.join("huge.png");
    image::GrayImage::new(MAX_FRAME_SIDE as u32 + 1, 1)
        .save(&huge)
        .unwrap();
    let msg = frame_error(&huge);
    assert!(msg.contains("huge.png") && msg.contains("limit"), "{msg}");
    let msg = Frame::from_u8(0, 5, vec![]).unwrap_err().to_string();
    assert!(msg.contains("0×5 has no pixels"), "{msg}");
    let msg = Frame::from_u16(3, 3, vec![0; 8]).unwrap_err().to_string();
    assert!(msg.contains("8 pixels given for a 3×3 frame"), "{msg}");
}

#[test]
fn a_constant_sixteen_bit_frame_has_a_defined_pose() {
    let model = random_model(&tiny_config(), TINY_SEED);
    let frames = vec![Frame::from_u16(96, 64, vec![9000; 96 * 64]).unwrap()];
    let got = GpuEngine::new(gpu(), &model, 1)
        .unwrap()
        .infer(&frames)
        .unwrap();
    let want = thermalloc::cpu::infer(&model, &frames);
    assert!(got[0].to_array().iter().all(|v| v.is_finite()));
    assert_poses_close("constant frame", &got, &want, 1e-4);
}

#[test]
fn an_input_too_large_for_the_adapter_names_the_limit() {
    let config = Config {
        input_height: 8192,
        input_width: 8192,
        ..tiny_config()
    };
    let model = random_model(&config, 1);
    let err = GpuEngine::new(gpu(), &model, 1)
        .err()
        .expect("8192×8192 exceeds lavapipe's 128 MiB bindings");
    let msg = err.to_string();
    assert!(
        msg.contains("max_storage_buffer_binding_size") && msg.contains("8192×8192"),
        "{msg}"
    );
}

#[test]
fn a_lost_device_is_an_error_and_a_new_engine_works() {
    let model = random_model(&tiny_config(), TINY_SEED);
    let frames = vec![synthetic_frame(96, 64, true, 3)];
    let mut engine = GpuEngine::new(gpu(), &model, 1).unwrap();
    let before = engine.infer(&frames).unwrap();
    engine.ctx.device.destroy();
    let msg = engine.infer(&frames).unwrap_err().to_string();
    assert!(msg.contains("lost"), "{msg}");
    let again = GpuEngine::new(gpu(), &model, 1)
        .unwrap()
        .infer(&frames)
        .unwrap();
    assert_eq!(before, again);
}

#[test]
fn the_engine_can_be_shared_behind_a_lock() {
    fn is_send<T: Send>() {}
    is_send::<Engine>();
    let weights = fixtures_dir().join("tiny.safetensors");
    let engine = std::sync::Mutex::new(Engine::new(&weights, &EngineOptions::default()).unwrap());
    let frames: Vec<Frame> = (0..4)
        .map(|i| synthetic_frame(96, 64, i % 2 == 0, 40 + i))
        .collect();
    let sequential = engine.lock().unwrap().infer(&frames).unwrap();
    let concurrent: Vec<_> = std::thread::scope(|s| {
        let handles: Vec<_> = frames
            .iter()
            .map(|f| {
                s.spawn(|| {
                    engine
                        .lock()
                        .unwrap()
                        .infer(std::slice::from_ref(f))
                        .unwrap()[0]
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    assert_eq!(concurrent, sequential);
}

fn thermalloc() -> Command {
    Command::new(env!("CARGO_BIN_EXE_thermalloc"))
}

#[test]
fn a_bad_frame_stops_infer_or_is_skipped_with_keep_going() {
    let d = dir("keep-going");
    synthetic_frame(96, 64, false, 1)
        .save_png(&d.join("a.png"))
        .unwrap();
    std::fs::write(d.join("b.png"), "broken").unwrap();
    synthetic_frame(96, 64, true, 2)
        .save_png(&d.join("c.png"))
        .unwrap();
    let weights = fixtures_dir().join("tiny.safetensors");
    let out_path = d.join("poses.csv");
    std::fs::write(&out_path, "previous output\n").unwrap();
    let run = |extra: &[&str]| {
        thermalloc()
            .args(["infer", "--weights"])
            .arg(&weights)
            .arg("--out")
            .arg(&out_path)
            .args(extra)
            .arg(&d)
            .output()
            .unwrap()
    };
    let out = run(&[]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("b.png"));
    // The failed run left the previous output as it was, and no temporary file.
    assert_eq!(
        std::fs::read_to_string(&out_path).unwrap(),
        "previous output\n"
    );
    assert!(std::fs::read_dir(&d).unwrap().all(|e| !e
        .unwrap()
        .file_name()
        .to_string_lossy()
        .contains("partial")));
    let out = run(&["--keep-going"]);
    assert_succeeded(&out);
    assert!(String::from_utf8_lossy(&out.stderr).contains("1 bad frames skipped"));
    let csv = std::fs::read_to_string(&out_path).unwrap();
    assert_eq!(csv.lines().count(), 3, "{csv}");
    assert!(csv.contains("a.png") && csv.contains("c.png") && !csv.contains("b.png"));
}

#[test]
fn batches_past_the_binding_limit_are_split_and_a_frame_past_it_is_refused() {
    let model = random_model(&tiny_config(), TINY_SEED);
    let mut engine = GpuEngine::new(gpu(), &model, 8).unwrap();
    let limit = engine.ctx.max_binding_bytes() as usize / 4;
    // Two frames that each fit the limit but not together (lavapipe: 128 MiB, 33.5M floats).
    let (w, h) = (6000, limit / 6000 * 3 / 5);
    let big: Vec<Frame> = (0..2)
        .map(|i| synthetic_frame(w, h, true, 70 + i))
        .collect();
    let together = engine.infer(&big).unwrap();
    let apart: Vec<_> = big
        .iter()
        .map(|f| engine.infer(std::slice::from_ref(f)).unwrap()[0])
        .collect();
    assert_eq!(together, apart);
    let too_big = Frame::from_u16(
        8192,
        limit / 8192 + 1,
        vec![1000; 8192 * (limit / 8192 + 1)],
    )
    .unwrap();
    let msg = engine.infer(&[too_big]).unwrap_err().to_string();
    assert!(
        msg.contains("max_storage_buffer_binding_size") && msg.contains("8192×"),
        "{msg}"
    );
}

#[test]
fn an_adapter_that_is_not_there_is_named_with_what_is() {
    let msg = thermalloc::gpu::GpuContext::new(Some("no-such-adapter-xyz"))
        .err()
        .unwrap()
        .to_string();
    assert!(
        msg.contains("no-such-adapter-xyz") && msg.contains("llvmpipe"),
        "{msg}"
    );
}
