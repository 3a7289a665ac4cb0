//! The f32 GPU path against the f64 reference at full depth (the contract's B0 and 6-layer
//! transformer, dim 512), where error has the most room to grow: at the default config's
//! 270×480 the adapter's own picks, in f32 within 5e-5 (position relative to position_std,
//! quaternion components absolute) and in f16 storage within 5e-3; and at an odd 109×173 (24
//! tokens: attention's tiles partial) every GEMM, attention and depthwise variant of their tables
//! forced (one of each per run), the GPU policy and both fused MBConv variants. Error grows with
//! depth, not with the width of the image (the kernel tests cover each variant's shapes) nor the
//! batch (batches are checked at the tiny config): one frame each, and the engines share the
//! process's pipelines, so each run compiles only the variants it forces.

use crate::common;

use common::*;
use thermalloc::data::frame::synthetic_frame;
use thermalloc::{Config, Precision, VariantOverrides};
use thermalloc_fixtures::random_model;
use thermalloc_gpu::kernels::attention::ATTENTION_KERNELS;
use thermalloc_gpu::kernels::depthwise::DEPTHWISE_KERNELS;
use thermalloc_gpu::kernels::gemm::GEMM_KERNELS;
use thermalloc_gpu::kernels::VariantRow;

const BOUND: f64 = 5e-5;

/// A model of the contract's default config with a position scale of its own, at `height`×`width`.
fn full_depth(height: usize, width: usize) -> (Config, thermalloc::Model) {
    let c = Config {
        position_std: [40.0, 25.0, 3.0],
        position_mean: [100.0, -50.0, 2.0],
        input_height: height,
        input_width: width,
        ..Config::default()
    };
    let model = random_model(&c, 99);
    (c, model)
}

fn policy(policy: &str, mbconv: Option<&str>) -> VariantOverrides {
    VariantOverrides {
        policy: Some(policy.into()),
        mbconv: mbconv.map(Into::into),
        ..Default::default()
    }
}

#[test]
fn default_config_gpu_poses_are_within_5e_5_of_the_reference() {
    let (c, model) = full_depth(270, 480);
    let frames = [synthetic_frame(480, 270, true, 40)];
    let want = pose_rows(&thermalloc_cpu::infer(&model, &frames));
    let infer = |variants, precision| gpu_rows(&model, &frames, variants, precision);
    let picks = infer(VariantOverrides::default(), Precision::F32);
    assert_within("the adapter's picks", &picks, &want, &c, BOUND);
    if f16_runs("the default config in f16") {
        let f16 = infer(VariantOverrides::default(), Precision::F16);
        assert_within("f16", &f16, &want, &c, F16_BOUND);
    }
}

#[test]
fn every_variant_at_full_depth_is_within_5e_5_of_the_reference() {
    let (c, model) = full_depth(109, 173);
    assert_eq!(c.tokens_for(c.input_height, c.input_width), 24);
    // A frame of the default size: the resize runs too.
    let frames = [synthetic_frame(480, 270, true, 40)];
    let want = pose_rows(&thermalloc_cpu::infer(&model, &frames));
    let infer = |variants, precision| gpu_rows(&model, &frames, variants, precision);
    // Every GEMM, attention and depthwise variant of their tables the adapter can run, three at
    // a time: run i forces the i-th of each table (cycling the shorter ones), so each variant
    // is checked end to end within the bound in as few runs as the longest table has rows.
    let subgroup_kernels = gpu().runs_subgroup_kernels();
    let runnable = |rows: Vec<&'static VariantRow>| -> Vec<&str> {
        let (runs, not): (Vec<_>, Vec<_>) = rows
            .into_iter()
            .partition(|r| r.runs_with(subgroup_kernels));
        for r in not {
            not_run(&format!(
                "the default config on {}: needs subgroups",
                r.name
            ));
        }
        runs.into_iter().map(|r| r.name).collect()
    };
    let tables = [
        runnable(GEMM_KERNELS.iter().map(|k| &k.row).collect()),
        runnable(ATTENTION_KERNELS.iter().map(|k| &k.row).collect()),
        runnable(DEPTHWISE_KERNELS.iter().map(|k| &k.row).collect()),
    ];
    let longest = tables.iter().map(Vec::len).max().unwrap();
    for i in 0..longest {
        let [gemm, attention, depthwise] = tables.each_ref().map(|names| names[i % names.len()]);
        let forced = VariantOverrides {
            gemm: Some(gemm.into()),
            attention: Some(attention.into()),
            depthwise: Some(depthwise.into()),
            ..Default::default()
        };
        let what = format!("{gemm} GEMM, {attention} attention, {depthwise} depthwise");
        assert_within(&what, &infer(forced, Precision::F32), &want, &c, BOUND);
    }
    // Every GPU choice at once: tiled GEMM, depthwise, attention and SE mean, and fusion;
    // then the fused MBConv front (not the default) in each policy's variant, and in f16.
    let fronts = [
        ("GPU policy", policy("gpu", None)),
        ("GPU policy, fused MBConv", policy("gpu", Some("fused"))),
        ("CPU policy, fused MBConv", policy("cpu", Some("fused"))),
    ];
    for (what, variants) in fronts {
        assert_within(what, &infer(variants, Precision::F32), &want, &c, BOUND);
    }
    if f16_runs("the fused MBConv front in f16") {
        let f16 = infer(policy("cpu", Some("fused")), Precision::F16);
        assert_within("f16, fused MBConv", &f16, &want, &c, F16_BOUND);
    }
}

const F16_BOUND: f64 = 5e-3;

#[track_caller]
fn assert_within(what: &str, got: &[[f64; 7]], want: &[[f64; 7]], c: &Config, bound: f64) {
    let worst = rows_error(got, want, c.position_std);
    eprintln!(
        "{what}: position {:.2e} (of the std), quaternion {:.2e}",
        worst.0, worst.1
    );
    assert!(
        worst.0 <= bound && worst.1 <= bound,
        "{what}: position {:.2e}, quaternion {:.2e} over {bound:.0e}",
        worst.0,
        worst.1
    );
}
