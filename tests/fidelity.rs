//! The f32 GPU path against the f64 reference at the contract's default config (270×480, the
//! full transformer), where error has the most room to grow: every GEMM, attention and
//! depthwise variant of their tables forced (one of each per run), the GPU policy and the tuned
//! engine, within 5e-5 (position relative to position_std, quaternion components absolute); and f16 storage
//! against f32 within 5e-3.

use crate::common;

use common::*;
use thermalloc::data::frame::synthetic_frame;
use thermalloc::model::Naming;
use thermalloc::Config;
use thermalloc::FrameFile;
use thermalloc_fixtures::{random_model, save, state_dict};
use thermalloc_gpu::kernels::attention::ATTENTION_KERNELS;
use thermalloc_gpu::kernels::depthwise::DEPTHWISE_KERNELS;
use thermalloc_gpu::kernels::gemm::GEMM_KERNELS;
use thermalloc_gpu::kernels::VariantRow;

const BOUND: f64 = 5e-5;

#[test]
fn default_config_gpu_poses_are_within_5e_5_of_the_reference_for_every_variant() {
    let dir = temp_dir("fidelity");
    let c = Config {
        position_std: [40.0, 25.0, 3.0],
        position_mean: [100.0, -50.0, 2.0],
        ..Config::default()
    };
    let weights = dir.join("default.safetensors");
    save(
        &weights,
        &state_dict(&random_model(&c, 99), Naming::Torchvision),
        Some(&c),
    )
    .unwrap();
    let frames: Vec<_> = (0..2)
        .map(|i| {
            let p = dir.join(format!("f{i}.png"));
            synthetic_frame(480, 270, i == 0, 40 + i).save(&p).unwrap();
            p
        })
        .collect();
    let infer = |env: &[(&str, &str)], backend: &str, precision: &str| {
        let mut cmd = thermalloc();
        for (k, v) in env {
            cmd.env(k, v);
        }
        let out = cmd
            .env("THERMALLOC_CACHE_DIR", dir.join("cache"))
            .args(["infer", "--backend", backend, "--precision", precision])
            .arg("--weights")
            .arg(&weights)
            .args(&frames)
            .output()
            .unwrap();
        assert_succeeded(&out);
        parse_poses(&String::from_utf8(out.stdout).unwrap())
    };
    let want = infer(&[], "cpu", "f32");
    let off = ("THERMALLOC_TUNE", "off");
    // Every GEMM, attention and depthwise variant of their tables the adapter can run, three at
    // a time: run i forces the i-th of each table (cycling the shorter ones), so each variant
    // is checked end to end within the bound in as few runs as the longest table has rows.
    let has8 = gpu().has_subgroups_of(8);
    let runnable = |rows: Vec<&'static VariantRow>| -> Vec<&str> {
        (rows.into_iter().filter(|r| r.runs_with(has8)))
            .map(|r| r.name)
            .collect()
    };
    let tables = [
        (
            "GEMM",
            "THERMALLOC_GEMM",
            runnable(GEMM_KERNELS.iter().map(|k| &k.row).collect()),
        ),
        (
            "attention",
            "THERMALLOC_ATTENTION",
            runnable(ATTENTION_KERNELS.iter().map(|k| &k.row).collect()),
        ),
        (
            "depthwise",
            "THERMALLOC_DEPTHWISE",
            runnable(DEPTHWISE_KERNELS.iter().map(|k| &k.row).collect()),
        ),
    ];
    let longest = tables.iter().map(|t| t.2.len()).max().unwrap();
    let mut runs: Vec<(String, Vec<(&str, &str)>)> = (0..longest)
        .map(|i| {
            let chosen = tables.iter().map(|(family, var, names)| {
                let name = names[i % names.len()];
                (format!("{name} {family}"), (*var, name))
            });
            let (what, env): (Vec<String>, Vec<(&str, &str)>) = chosen.unzip();
            (what.join(", "), [vec![off], env].concat())
        })
        .collect();
    for (what, env) in [
        // Every GPU choice at once: tiled GEMM, depthwise, attention and SE mean.
        ("GPU policy", vec![off, ("THERMALLOC_POLICY", "gpu")]),
        ("tuned", vec![("THERMALLOC_TUNE", "full")]),
    ] {
        runs.push((what.to_string(), env));
    }
    for (what, env) in runs {
        let got = infer(&env, "gpu", "f32");
        assert_within(&what, &got, &want, &c, BOUND);
    }
    // f16 storage (f32 accumulation) against f32, on the adapter's f16 kernels.
    let f32_poses = infer(&[off], "gpu", "f32");
    let f16_poses = infer(&[off], "gpu", "f16");
    assert_within("f16 against f32", &f16_poses, &f32_poses, &c, F16_BOUND);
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
