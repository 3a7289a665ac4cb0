//! The whole model, GPU against the CPU reference: preprocessing per pixel, the backbone's
//! features, the poses, batches against single frames, and batches split to fit.

use crate::common;

use common::*;
use thermalloc::data::frame::synthetic_frame;
use thermalloc::data::frame::Frame;
use thermalloc::model::config::{Config, RawRange};
use thermalloc::FrameFile;
use thermalloc::{Backend, Engine, EngineOptions, Model};
use thermalloc_cpu as cpu;
use thermalloc_fixtures::FIXTURE_FRAMES;
use thermalloc_fixtures::{random_model, tiny_config, TINY_SEED};
use thermalloc_gpu::Runtime;

fn tiny_file() -> std::path::PathBuf {
    fixtures_dir().join("tiny.safetensors")
}

#[test]
fn committed_fixture_is_what_the_generator_makes() {
    let dir = tempdir();
    thermalloc_fixtures::write_fixtures(&dir, false).unwrap();
    let fresh = std::fs::read(dir.join("tiny.safetensors")).unwrap();
    assert!(
        fresh == std::fs::read(tiny_file()).unwrap(),
        "weights-fixtures/tiny.safetensors is stale: run `thermalloc fixtures`"
    );
    for (name, ..) in FIXTURE_FRAMES {
        let a = Frame::load(&dir.join("frames").join(name)).unwrap();
        let b = Frame::load(&fixtures_dir().join("frames").join(name)).unwrap();
        assert_eq!(a, b, "{name} is stale");
    }
}

fn tempdir() -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!(
        "thermalloc-test-{}-{:?}",
        std::process::id(),
        std::thread::current().id()
    ));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn fixture_poses_gpu_match_cpu_reference() {
    let frames = fixture_frames();
    let gpu_opts = untuned();
    let cpu_opts = EngineOptions {
        backend: Backend::Cpu,
        ..untuned()
    };
    let got = Engine::new(&tiny_file(), &gpu_opts)
        .unwrap()
        .infer(&frames)
        .unwrap();
    let want = Engine::new(&tiny_file(), &cpu_opts)
        .unwrap()
        .infer(&frames)
        .unwrap();
    assert_poses_close("tiny fixture, 4 frames", &got, &want, 1e-4);
    // The poses differ from frame to frame: the network is not saturated.
    assert!((got[0].position - got[1].position).length() > 0.1);
}

#[test]
fn backbone_features_match_cpu_reference() {
    let model = Model::load(&tiny_file()).unwrap();
    let frames = fixture_frames();
    let mut engine = Runtime::new_keeping(gpu(), &model, 4, &["input", "head"]).unwrap();
    engine.infer(&frames).unwrap();
    let input = cpu::preprocess_batch(&frames, &model.config);
    let features = cpu::backbone(&model, &input);
    let got = engine.read_tensor("head", frames.len()).unwrap();
    let want: Vec<f64> = features.to_nhwc_f32().iter().map(|&v| v as f64).collect();
    assert_close("backbone features 4x1280x2x3", &got, &want, 1e-4);
}

/// Preprocessing per pixel for every option of §4: both bit depths, minmax and fixed ranges,
/// a constant 16-bit frame, no sharpening, a blur radius wider than the frame, up- and
/// down-scaling and no resize.
#[test]
fn preprocessing_matches_cpu_per_pixel() {
    let frames = vec![
        synthetic_frame(96, 64, false, 11),
        synthetic_frame(120, 80, true, 12),
        synthetic_frame(33, 21, true, 13),
        Frame::from_u16(40, 30, vec![777; 1200]).unwrap(),
        synthetic_frame(5, 4, false, 14),
        synthetic_frame(200, 131, true, 15),
    ];
    let configs = [
        tiny_config(),
        Config {
            raw_range: RawRange::Fixed {
                lo: 4500.0,
                hi: 11000.0,
            },
            contrast: 0.8,
            brightness: 30.0,
            sharpen: 2.5,
            sigma: 2.5,
            ..tiny_config()
        },
        Config {
            sharpen: 0.0,
            pixel_mean: [0.5, 0.4, 0.3],
            pixel_std: [0.2, 0.3, 0.4],
            ..tiny_config()
        },
        Config {
            input_height: 37,
            input_width: 45,
            sigma: 0.4,
            ..tiny_config()
        },
    ];
    for config in configs {
        let model = random_model(&config, 5);
        let mut engine = Runtime::new_keeping(gpu(), &model, frames.len(), &["input"]).unwrap();
        engine.infer(&frames).unwrap();
        let got = engine.read_tensor("input", frames.len()).unwrap();
        let (h, w) = (config.input_height, config.input_width);
        let want = cpu::preprocess_batch(&frames, &config);
        let want: Vec<f64> = want.to_nhwc_f32().iter().map(|&v| v as f64).collect();
        // Absolute on the normalised scale (~±2.5): 1e-4 of 255 grey levels is 4e-7.
        let worst = common::worst(pairs(&got, &want).map(|(g, w)| (*g as f64 - w).abs()));
        assert!(worst < 2e-5, "{h}x{w} {config:?}: max abs error {worst:e}");
        eprintln!("preprocess {h}x{w}: max abs error {worst:.3e}");
        // The constant frame is defined (P = 0), not NaN.
        assert!(got.iter().all(|v| v.is_finite()));
    }
}

#[test]
fn the_async_path_gives_the_blocking_paths_poses() {
    // The web build's only path, run here: the model from bytes, the device opened and the
    // poses read back through futures, in submissions of 2.
    let frames: Vec<Frame> = (0..5)
        .map(|i| synthetic_frame(97 + 2 * i, 63 + i, i % 2 == 1, 40 + i as u64))
        .collect();
    let options = EngineOptions {
        max_batch: 2,
        ..untuned()
    };
    let want = Engine::new(&tiny_file(), &options)
        .unwrap()
        .infer(&frames)
        .unwrap();
    let bytes = std::fs::read(tiny_file()).unwrap();
    let model = Model::from_bytes(std::path::Path::new("tiny"), bytes).unwrap();
    let mut awaited = pollster::block_on(Engine::from_model_async(model, &options)).unwrap();
    let got = pollster::block_on(awaited.infer_async(&frames)).unwrap();
    assert_eq!(got.len(), frames.len());
    assert_eq!(got, want, "the awaited poses are the blocking path's");
    let reference = cpu::infer(&random_model(&tiny_config(), TINY_SEED), &frames);
    assert_poses_close("5 frames, awaited", &got, &reference, 1e-4);
    // A weights file's bytes cut short: the error names what they were called.
    let cut = std::fs::read(tiny_file()).unwrap()[..500].to_vec();
    let err = Model::from_bytes(std::path::Path::new("upload.safetensors"), cut).unwrap_err();
    assert!(err.to_string().contains("upload.safetensors"), "{err}");
}

#[test]
fn a_batch_equals_its_frames_one_at_a_time() {
    let model = random_model(&tiny_config(), TINY_SEED);
    let frames: Vec<Frame> = (0..5)
        .map(|i| synthetic_frame(96 + i, 64 + 2 * i, i % 2 == 0, i as u64))
        .collect();
    let mut engine = Runtime::new(gpu(), &model, 8).unwrap();
    let batched = engine.infer(&frames).unwrap();
    let single: Vec<_> = frames
        .iter()
        .flat_map(|f| engine.infer(std::slice::from_ref(f)).unwrap())
        .collect();
    assert_eq!(
        batched, single,
        "a frame's pose must not depend on its batch"
    );
    // Split into submissions of 2: the same poses again.
    let mut small = Runtime::new(gpu(), &model, 2).unwrap();
    assert_eq!(small.capacity, 2);
    assert_eq!(small.infer(&frames).unwrap(), batched);
    let want = cpu::infer(&model, &frames);
    assert_poses_close("5 frames, batched", &batched, &want, 1e-4);
}

#[test]
fn activation_slots_are_reused() {
    let model = random_model(&tiny_config(), TINY_SEED);
    let engine = Runtime::new(gpu(), &model, 1).unwrap();
    let tensors = engine.graph.tensors.len();
    let slots = engine.plan.slot_bytes.len();
    assert!(slots * 4 < tensors, "{slots} slots for {tensors} tensors");
    // No two tensors alive at once share a slot (the pose output stays live to the end)...
    let mut live = vec![(usize::MAX, 0); tensors];
    for (i, op) in engine.graph.ops.iter().enumerate() {
        for arg in &op.args {
            if let thermalloc_gpu::graph::Arg::Tensor(t) = *arg {
                live[t] = (live[t].0.min(i), live[t].1.max(i));
            }
        }
    }
    let pose = engine.graph.tensor_id("pose").unwrap();
    live[pose].1 = usize::MAX;
    for a in 0..tensors {
        for b in a + 1..tensors {
            let overlap = live[a].0 <= live[b].1 && live[b].0 <= live[a].1;
            assert!(
                !(overlap && engine.plan.slot_of[a] == engine.plan.slot_of[b]),
                "{} and {} are alive together in one slot",
                engine.graph.tensors[a].label,
                engine.graph.tensors[b].label
            );
        }
    }
    // ...and the planned memory is far below the sum of all tensors.
    let planned: usize = engine.plan.slot_bytes.iter().sum();
    let all: usize = engine
        .graph
        .tensors
        .iter()
        .map(|t| 4 * t.floats_per_image)
        .sum();
    assert!(planned * 2 < all, "planned {planned} bytes of {all}");
}

#[test]
fn an_engine_compiles_each_pipeline_its_picks_run_once_and_a_second_engine_none() {
    let model = random_model(&tiny_config(), TINY_SEED);
    // Its own context: another test's pipelines must not count.
    let ctx = std::sync::Arc::new(own_gpu());
    let mut first = Runtime::new(ctx.clone(), &model, 2).unwrap();
    let distinct: std::collections::HashSet<_> = (0..first.graph.ops.len())
        .map(|op| {
            let spec = first.kernel(op).pipeline();
            (spec.shader.name, spec.entry, spec.constants)
        })
        .collect();
    assert!(distinct.len() > 10, "{distinct:?}");
    let compiled = || ctx.created.snapshot().2;
    assert_eq!(compiled(), distinct.len());
    let frames: Vec<Frame> = (0..2)
        .map(|i| synthetic_frame(96, 64, i == 1, 90 + i as u64))
        .collect();
    let poses = first.infer(&frames).unwrap();
    let after_first_run = compiled();
    let mut second = Runtime::new(ctx.clone(), &model, 2).unwrap();
    assert_eq!(second.infer(&frames).unwrap(), poses);
    assert_eq!(compiled(), after_first_run, "pipelines compiled again");
}

#[test]
fn running_frames_creates_no_gpu_objects() {
    let model = random_model(&tiny_config(), TINY_SEED);
    // Its own context: another test's objects must not count.
    let mut engine = Runtime::new(own_gpu(), &model, 4).unwrap();
    let frames: Vec<Frame> = (0..4)
        .map(|i| synthetic_frame(96, 64, i % 2 == 1, 60 + i as u64))
        .collect();
    // The first batch of each size prepares its bind groups and uniforms, once.
    engine.infer(&frames).unwrap();
    engine.infer(&frames[..3]).unwrap();
    let three_batches: Vec<Frame> = frames.iter().cycle().take(12).cloned().collect();
    let before = engine.ctx.created.snapshot();
    for _ in 0..3 {
        engine.infer(&frames).unwrap();
        engine.infer(&three_batches).unwrap();
        engine.infer(&frames[..3]).unwrap();
        engine.rerun().unwrap();
    }
    assert_eq!(
        engine.ctx.created.snapshot(),
        before,
        "(buffers, bind groups, pipelines) made per frame"
    );
    // A frame larger than any so far grows the pixel buffers once, then no more.
    let big = vec![synthetic_frame(400, 300, true, 1)];
    engine.infer(&big).unwrap();
    let after_growth = engine.ctx.created.snapshot();
    assert!(after_growth.0 > before.0);
    engine.infer(&big).unwrap();
    assert_eq!(engine.ctx.created.snapshot(), after_growth);
}
