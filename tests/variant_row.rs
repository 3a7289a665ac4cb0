//! A GEMM variant added by its table row alone: with the `test-variant-row` feature,
//! `GEMM_KERNELS` has one more row, `vec4_wide_again` (the `gemm_vec4_wide` entry point under a
//! name of its own), and nothing else in the crate or its tests names it. CI runs this module
//! with the kernel and fidelity tests in that build (`.ci/run`): the kernel tests check it on
//! every GEMM shape and the fidelity test runs the default config with
//! `THERMALLOC_GEMM=vec4_wide_again`, because they iterate the table; this module checks that
//! the environment, the tuner and its checks took it up too.
#![cfg(feature = "test-variant-row")]

use crate::common;

use common::*;
use thermalloc::{Engine, EngineOptions, TuneMode, TuningOptions};
use thermalloc_fixtures::{random_model, tiny_config, TINY_SEED};
use thermalloc_gpu::kernels::gemm::GemmVariant;

const ROW: &str = "vec4_wide_again";

#[test]
fn the_added_row_is_a_variant_of_the_table() {
    assert_eq!(GemmVariant::all().last().map(|v| v.name()), Some(ROW));
}

/// Forced by name, it runs the model: the same entry point as vec4_wide, so the same poses to
/// the bit.
#[test]
fn the_environment_forces_it_by_its_name() {
    let infer = |gemm: &str| {
        let out = thermalloc()
            .env("THERMALLOC_TUNE", "off")
            .env("THERMALLOC_GEMM", gemm)
            .args(["infer", "--weights"])
            .arg(fixtures_dir().join("tiny.safetensors"))
            .arg(fixtures_dir().join("frames"))
            .output()
            .unwrap();
        assert_succeeded(&out);
        String::from_utf8(out.stdout).unwrap()
    };
    let again = infer(ROW);
    assert_eq!(parse_poses(&again).len(), 4);
    assert_eq!(again, infer("vec4_wide"));
}

/// The tuner times it on every GEMM of a vec4 shape, and drops it when its output is wrong.
#[test]
fn the_tuner_times_it_and_checks_it() {
    let tune = |wrong: Option<&str>| {
        let options = TuningOptions {
            mode: TuneMode::Full,
            budget: None,
            cache_dir: Some(temp_dir("variant-row")),
            wrong_variant: wrong.map(str::to_string),
            ..Default::default()
        };
        let model = random_model(&tiny_config(), TINY_SEED);
        let engine = Engine::from_model(
            model,
            &EngineOptions {
                tuning: options,
                ..Default::default()
            },
        )
        .unwrap();
        engine.tuning_report().expect("tuned").clone()
    };
    let row_times = |report: &thermalloc::TuneReport| -> Vec<bool> {
        (report.records.iter().filter(|r| r.family == "gemm"))
            .filter_map(|r| r.times.iter().find(|t| t.variant == ROW))
            .map(|t| t.agrees && t.seconds.is_some())
            .collect()
    };
    let timed = row_times(&tune(None));
    assert!(timed.len() > 10, "timed on {} GEMMs", timed.len());
    assert!(timed.iter().all(|&ok| ok), "{timed:?}");
    // Ops of a shape already tried list what that trial timed, which leaves out the dropped.
    let dropped = row_times(&tune(Some(&format!("gemm/{ROW}"))));
    assert!(dropped.len() > 10, "tried on {} GEMMs", dropped.len());
    assert!(dropped.iter().all(|&ok| !ok), "{dropped:?}");
}
