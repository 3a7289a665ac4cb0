//! Under validation (wgpu's own and the Khronos layer's, `THERMALLOC_VALIDATION=1`): the whole
//! model on the fixed and the GPU policy, at the tiny and the default config, and a stream
//! through the front door raise no message, and give the poses they give without it. The
//! layer's messages come through the `log` facade from `wgpu_hal`'s messenger, which only a
//! validated instance has, so other tests running beside these cannot add to them.

use crate::common;

use common::*;
use std::sync::{Arc, Mutex};
use thermalloc::data::frame::synthetic_frame;
use thermalloc::{Config, Engine, EngineOptions, Frame, Stream, StreamOptions};
use thermalloc_fixtures::{random_model, tiny_config, TINY_SEED};
use thermalloc_gpu::context::DeviceRequest;
use thermalloc_gpu::GpuContext;

/// The validation messenger's warnings and errors, as they came.
static MESSAGES: Mutex<Vec<String>> = Mutex::new(Vec::new());

/// Under `InstanceFlags::DEBUG` naga names the source language of each SPIR-V module WGSL
/// (`OpSource` 10, SPIR-V 1.6 revision 2); Debian 12's layer (1.3.239) predates that value and
/// calls every module invalid for it. That one message is not about this engine's use of the
/// API and is left out; any other is counted.
const OLD_LAYER_ON_WGSL: &str = "Invalid source language operand: 10";

struct Capture;

impl log::Log for Capture {
    fn enabled(&self, m: &log::Metadata) -> bool {
        m.level() <= log::Level::Warn && m.target() == "wgpu_hal::vulkan::instance"
    }

    fn log(&self, record: &log::Record) {
        let text = record.args().to_string();
        // A message's queue, command-buffer and object lines come as records of their own.
        let context = text.starts_with('\t');
        if self.enabled(record.metadata()) && !context && !text.contains(OLD_LAYER_ON_WGSL) {
            let mut messages = MESSAGES.lock().unwrap_or_else(|p| p.into_inner());
            messages.push(format!("{}: {text}", record.level()));
        }
    }

    fn flush(&self) {}
}

/// The capture installed (before any validated instance: the messenger's severities follow
/// the log level at its creation).
fn capture() {
    static CAPTURE: Capture = Capture;
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        log::set_logger(&CAPTURE).expect("no other logger in the suite");
        log::set_max_level(log::LevelFilter::Warn);
    });
}

fn assert_no_messages(what: &str) {
    let messages = MESSAGES.lock().unwrap_or_else(|p| p.into_inner());
    assert!(
        messages.is_empty(),
        "{what}: {} validation messages:\n{}",
        messages.len(),
        messages.join("\n")
    );
}

/// The Khronos layer is in this process (a validated instance without it would check only
/// what wgpu checks).
fn assert_layer_loaded() {
    let maps = std::fs::read_to_string("/proc/self/maps").unwrap();
    assert!(
        maps.contains("libVkLayer_khronos_validation"),
        "the Khronos validation layer is not loaded: `apt-get install vulkan-validationlayers` \
         (.ci/setup installs it)"
    );
}

#[test]
fn the_whole_model_and_a_stream_raise_no_validation_message() {
    capture();
    let request = DeviceRequest {
        validation: true,
        ..Default::default()
    };
    let validated = Arc::new(GpuContext::open(&request).unwrap());
    assert_layer_loaded();
    let tiny = random_model(&tiny_config(), TINY_SEED);
    let frames: Vec<Frame> = (0..3)
        .map(|i| synthetic_frame(96 + i, 64, i % 2 == 0, 50 + i as u64))
        .collect();
    for policy in [None, Some("gpu")] {
        let got = runtime_poses(validated.clone(), &tiny, policy, &frames).0;
        assert_eq!(
            got,
            runtime_poses(gpu(), &tiny, policy, &frames).0,
            "{policy:?}"
        );
        assert_no_messages(&format!("tiny config, {policy:?} policy"));
    }
    let default = random_model(&Config::default(), 97);
    let frames = [synthetic_frame(480, 270, true, 42)];
    let got = runtime_poses(validated, &default, None, &frames).0;
    assert_eq!(got, runtime_poses(gpu(), &default, None, &frames).0);
    assert_no_messages("default config");
    // A stream through the front door, THERMALLOC_VALIDATION's option.
    let options = EngineOptions {
        validation: true,
        max_batch: 2,
        ..untuned()
    };
    let engine = Engine::from_model(tiny, &options).unwrap();
    let mut stream = Stream::new(engine, StreamOptions::default()).unwrap();
    let frames = fixture_frames();
    for f in frames.iter().cycle().take(5) {
        stream.push(f.clone()).unwrap();
    }
    stream.close();
    let pulled: Vec<_> = std::iter::from_fn(|| stream.pull()).collect();
    assert_eq!(pulled.len(), 5);
    assert!(pulled.iter().all(|p| p.is_ok()), "{pulled:?}");
    stream.finish().unwrap();
    assert_no_messages("a stream");
}
