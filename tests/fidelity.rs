//! The f32 GPU path against the f64 reference at the contract's default config (270×480, the
//! full transformer), where error has the most room to grow: every GEMM, attention and
//! depthwise variant of their tables forced (one of each per run), the GPU policy and both
//! fused MBConv variants, within 5e-5 (position relative to position_std, quaternion components
//! absolute); and f16 storage, with and without the fused MBConv, within 5e-3. One frame: error grows with depth, not with the batch (batches are checked at
//! the tiny config), and the engines share the process's pipelines, so each run compiles only
//! the variants it forces.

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

#[test]
fn default_config_gpu_poses_are_within_5e_5_of_the_reference_for_every_variant() {
    let c = Config {
        position_std: [40.0, 25.0, 3.0],
        position_mean: [100.0, -50.0, 2.0],
        ..Config::default()
    };
    let model = random_model(&c, 99);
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
    let policy = |policy: &str, mbconv: Option<&str>| VariantOverrides {
        policy: Some(policy.into()),
        mbconv: mbconv.map(Into::into),
        ..Default::default()
    };
    let fronts = [
        ("GPU policy", policy("gpu", None)),
        ("GPU policy, fused MBConv", policy("gpu", Some("fused"))),
        ("CPU policy, fused MBConv", policy("cpu", Some("fused"))),
    ];
    for (what, variants) in fronts {
        assert_within(what, &infer(variants, Precision::F32), &want, &c, BOUND);
    }
    // f16 storage (f32 accumulation), on the adapter's f16 kernels, with each MBConv front.
    if f16_runs("the default config in f16") {
        for mbconv in ["fused", "unfused"] {
            let f16 = infer(policy("cpu", Some(mbconv)), Precision::F16);
            assert_within(&format!("f16, {mbconv} MBConv"), &f16, &want, &c, F16_BOUND);
        }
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
