//! The tuner's structural choice: each expanding MBConv block's front fused or not, timed from
//! GPU profiles of both graphs (`thermalloc_gpu::tuning::fronts`). A side timed 1000× slower
//! (the `slow_variant` knob) makes the choice known in advance whatever this machine's noise:
//! the engine then runs the faster side's graph, gives the reference's poses, keeps the choice in
//! the timing cache, and a later build takes it from there without profiling.

use crate::common;

use common::*;
use thermalloc::data::frame::synthetic_frame;
use thermalloc::{Engine, EngineOptions, Frame, TuneMode, TuningOptions};
use thermalloc_fixtures::{random_model, tiny_config, TINY_SEED};

/// Expanding blocks of B0 (all but the first): each has a front to choose.
const FRONTS: usize = 15;

fn frames() -> Vec<Frame> {
    (0..2)
        .map(|i| synthetic_frame(96, 64, true, 500 + i))
        .collect()
}

/// The other families forced, so that the per-op tuner, which `tuning.rs` tests, times nothing.
fn forced_families() -> thermalloc::VariantOverrides {
    thermalloc::VariantOverrides {
        gemm: Some("vec4_narrow".into()),
        depthwise: Some("scalar".into()),
        attention: Some("vec4".into()),
        ..Default::default()
    }
}

/// One frame a batch: the fused graph is slow on llvmpipe, and the choice is the knob's.
fn engine(mode: TuneMode, slow: Option<&str>, dir: &std::path::Path) -> Engine {
    let options = EngineOptions {
        max_batch: 1,
        variants: forced_families(),
        tuning: TuningOptions {
            mode,
            budget: None,
            cache_dir: Some(dir.to_path_buf()),
            slow_variant: slow.map(str::to_string),
            ..Default::default()
        },
        ..Default::default()
    };
    Engine::from_model(random_model(&tiny_config(), TINY_SEED), &options).unwrap()
}

/// The blocks whose front the engine runs fused (an `mbconv` op in its graph).
fn fused_blocks(e: &Engine) -> Vec<String> {
    (e.variants().into_iter())
        .filter(|(_, family, _)| *family == "mbconv")
        .filter_map(|(op, _, _)| Some(op.strip_suffix(".mbconv")?.to_string()))
        .collect()
}

#[test]
fn the_tuner_runs_each_mbconv_front_the_way_it_timed_faster() {
    let reference = thermalloc_cpu::infer(&random_model(&tiny_config(), TINY_SEED), &frames());
    for (slow, fused) in [("mbconv/unfused", true), ("mbconv/fused", false)] {
        let dir = temp_dir(&format!("fronts-{fused}"));
        let mut first = engine(TuneMode::Full, Some(slow), &dir);
        let choices = first.tuning_report().unwrap().fronts.clone();
        assert_eq!(choices.len(), FRONTS, "{choices:?}");
        for c in &choices {
            assert_eq!(c.fused, fused, "{slow} slowed: {c:?}");
            let (f, u) = (c.fused_seconds.unwrap(), c.unfused_seconds.unwrap());
            assert!(f > 0.0 && u > 0.0 && (f < u) == fused, "{c:?}");
        }
        let want: Vec<String> = match fused {
            true => choices.iter().map(|c| c.front.block.clone()).collect(),
            false => Vec::new(),
        };
        assert_eq!(fused_blocks(&first), want);
        assert_poses_close(slow, &first.infer(&frames()).unwrap(), &reference, 1e-4);
        // A later build takes every choice from the cache, the knob gone, and runs the same.
        let again = engine(TuneMode::Cached, None, &dir);
        let cached = &again.tuning_report().unwrap().fronts;
        assert!(cached
            .iter()
            .all(|c| c.fused == fused && c.fused_seconds.is_none()));
        assert_eq!(fused_blocks(&again), want);
    }
    // Forced, or tuning off: nothing is timed and the choice is the forced one.
    let dir = temp_dir("fronts-forced");
    let forced = Engine::from_model(
        random_model(&tiny_config(), TINY_SEED),
        &EngineOptions {
            max_batch: 1,
            variants: thermalloc::VariantOverrides {
                mbconv: Some("unfused".into()),
                ..forced_families()
            },
            tuning: TuningOptions {
                mode: TuneMode::Full,
                budget: None,
                cache_dir: Some(dir),
                slow_variant: Some("mbconv/unfused".into()),
                ..Default::default()
            },
            ..Default::default()
        },
    )
    .unwrap();
    assert!(forced.tuning_report().unwrap().fronts.is_empty());
    assert!(fused_blocks(&forced).is_empty());
}
