//! The device side: limits too small for an input or a batch, a lost device, an adapter that
//! is not there, and one engine shared by threads behind a lock.

use crate::common;

use common::*;
use thermalloc::data::frame::synthetic_frame;
use thermalloc::{Config, Engine, EngineOptions, Frame};
use thermalloc_fixtures::{random_model, tiny_config, TINY_SEED};
use thermalloc_gpu::Runtime;

#[test]
fn an_input_too_large_for_the_adapter_names_the_limit() {
    let config = Config {
        input_height: 8192,
        input_width: 8192,
        ..tiny_config()
    };
    let model = random_model(&config, 1);
    let err = Runtime::new(gpu(), &model, 1)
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
    let mut engine = Runtime::new(own_gpu(), &model, 1).unwrap();
    let before = engine.infer(&frames).unwrap();
    engine.ctx.device.destroy();
    let msg = engine.infer(&frames).unwrap_err().to_string();
    assert!(msg.contains("lost"), "{msg}");
    let again = Runtime::new(own_gpu(), &model, 1)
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
    let engine = std::sync::Mutex::new(Engine::new(&weights, &untuned()).unwrap());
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

#[test]
fn batches_past_the_binding_limit_are_split_and_a_frame_past_it_is_refused() {
    let model = random_model(&tiny_config(), TINY_SEED);
    // A 2 MiB binding limit (lavapipe's own is 128 MiB): the same splits at 1/64 of the pixels.
    let small = thermalloc_gpu::context::DeviceRequest {
        max_binding_bytes: Some(2 << 20),
        ..Default::default()
    };
    let ctx = thermalloc_gpu::GpuContext::open(&small).unwrap();
    let mut engine = Runtime::new(ctx, &model, 8).unwrap();
    let limit = engine.ctx.max_binding_bytes() as usize / 4;
    // Two frames that each fit the limit but not together.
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

/// WebGPU's default limits, what a browser grants a page that asks for nothing more: the
/// default config (its batch capped by the 128 MiB bindings) and the GPU policy's kernels
/// (workgroup-memory tiles of up to 15.5 KiB, 256 invocations) run within them, and give the
/// poses they give with the adapter's own limits.
#[test]
fn the_engine_runs_within_webgpu_default_limits() {
    use thermalloc_gpu::context::DeviceRequest;
    let webgpu = DeviceRequest {
        webgpu_default_limits: true,
        ..Default::default()
    };
    let small = std::sync::Arc::new(thermalloc_gpu::GpuContext::open(&webgpu).unwrap());
    let limits = &small.limits;
    assert_eq!(
        (
            limits.max_storage_buffer_binding_size,
            limits.max_compute_workgroup_storage_size,
            limits.max_compute_invocations_per_workgroup,
            limits.max_storage_buffers_per_shader_stage,
        ),
        (128 << 20, 16 << 10, 256, 8)
    );
    let default = random_model(&Config::default(), 98);
    let frames = [synthetic_frame(480, 270, true, 41)];
    let (within, _) = runtime_poses(small.clone(), &default, None, &frames);
    assert_eq!(within, runtime_poses(gpu(), &default, None, &frames).0);
    let tiny = random_model(&tiny_config(), TINY_SEED);
    let frames: Vec<Frame> = (0..3).map(|i| synthetic_frame(96, 64, true, i)).collect();
    let (within, capacity) = runtime_poses(small, &tiny, Some("gpu"), &frames);
    assert_eq!(capacity, 3);
    assert_eq!(within, runtime_poses(gpu(), &tiny, Some("gpu"), &frames).0);
}

#[test]
fn an_adapter_that_is_not_there_is_named_with_what_is() {
    let msg = thermalloc_gpu::GpuContext::new(Some("no-such-adapter-xyz"), None)
        .err()
        .unwrap()
        .to_string();
    assert!(
        msg.contains("no-such-adapter-xyz") && msg.contains("llvmpipe"),
        "{msg}"
    );
}

#[test]
fn an_adapter_index_opens_the_adapter_listed_there_and_no_other() {
    use thermalloc_gpu::GpuContext;
    let listed = thermalloc::list_adapters();
    assert!(!listed.is_empty(), "lavapipe is listed");
    for (i, a) in listed.iter().enumerate() {
        assert_eq!(a.index, i);
        let ctx = GpuContext::new(None, Some(i)).expect("a listed adapter opens");
        assert!(
            ctx.adapter_name().starts_with(&a.name),
            "{} against {a:?}",
            ctx.adapter_name()
        );
    }
    let past = listed.len();
    let msg = GpuContext::new(None, Some(past)).err().unwrap().to_string();
    assert!(
        msg.contains(&format!("adapter index {past}")) && msg.contains(&listed[0].name),
        "{msg}"
    );
    let msg = GpuContext::new(Some("llvmpipe"), Some(0))
        .err()
        .unwrap()
        .to_string();
    assert!(msg.contains("both an adapter name"), "{msg}");
}

#[test]
fn f16_needs_shader_f16_and_the_gpu() {
    use thermalloc::{Backend, Precision, TuneMode};
    use thermalloc_gpu::tuning::TuningOptions;
    let model = random_model(&tiny_config(), TINY_SEED);
    let off = TuningOptions {
        mode: TuneMode::Off,
        ..Default::default()
    };
    // An adapter without the feature, as the engine sees one.
    let mut ctx = own_gpu();
    ctx.features.remove(wgpu::Features::SHADER_F16);
    let f16 = thermalloc_gpu::build::BuildOptions {
        max_batch: 1,
        precision: Precision::F16,
        tuning: off,
        ..Default::default()
    };
    let msg = Runtime::build(ctx, &model, &f16)
        .err()
        .expect("f16 without SHADER_F16")
        .to_string();
    assert!(msg.contains("f16") && msg.contains("SHADER_F16"), "{msg}");
    let options = EngineOptions {
        backend: Backend::Cpu,
        precision: Precision::F16,
        ..Default::default()
    };
    let msg = Engine::from_model(model, &options)
        .err()
        .expect("f16 on the CPU reference")
        .to_string();
    assert!(msg.contains("f16") && msg.contains("CPU"), "{msg}");
}
