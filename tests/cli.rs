//! The `thermalloc` program: CSV output, exit codes, errors that name the problem.

mod common;

use common::*;

fn parse_csv(text: &str) -> Vec<(String, [f32; 7])> {
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("frame,x,y,z,qw,qx,qy,qz"));
    lines
        .map(|l| {
            let cols: Vec<&str> = l.split(',').collect();
            assert_eq!(cols.len(), 8, "{l}");
            let mut v = [0.0; 7];
            for (o, c) in v.iter_mut().zip(&cols[1..]) {
                *o = c.parse().unwrap();
            }
            (cols[0].to_string(), v)
        })
        .collect()
}

#[test]
fn infer_prints_one_row_per_frame_in_order_and_backends_agree() {
    let weights = fixtures_dir().join("tiny.safetensors");
    let frames = fixtures_dir().join("frames");
    let single = frames.join("frame_002_16bit.png");
    let mut rows = Vec::new();
    for backend in ["gpu", "cpu"] {
        let out = thermalloc()
            .args(["infer", "--weights"])
            .arg(&weights)
            .args(["--backend", backend, "--batch", "3"])
            .arg(&single)
            .arg(&frames)
            .output()
            .unwrap();
        assert_succeeded(&out);
        rows.push(parse_csv(&String::from_utf8(out.stdout).unwrap()));
    }
    let names: Vec<&str> = rows[0].iter().map(|r| r.0.as_str()).collect();
    assert_eq!(names.len(), 5);
    assert!(names[0].ends_with("frame_002_16bit.png"));
    assert!(
        names[1].ends_with("frames/frame_000_8bit.png") && names[4].ends_with("frame_003_8bit.png")
    );
    for (g, c) in rows[0].iter().zip(&rows[1]) {
        for (a, b) in g.1.iter().zip(&c.1) {
            assert!(
                (a - b).abs() <= 1e-4 * b.abs().max(1.0),
                "{}: {a} vs {b}",
                g.0
            );
        }
    }
}

#[test]
fn infer_writes_the_out_file() {
    let out_path = std::env::temp_dir().join(format!("thermalloc-cli-{}.csv", std::process::id()));
    let status = thermalloc()
        .args(["infer", "--weights"])
        .arg(fixtures_dir().join("tiny.safetensors"))
        .arg("--out")
        .arg(&out_path)
        .arg(fixtures_dir().join("frames/frame_000_8bit.png"))
        .status()
        .unwrap();
    assert!(status.success());
    assert_eq!(
        parse_csv(&std::fs::read_to_string(&out_path).unwrap()).len(),
        1
    );
}

#[test]
fn errors_name_the_problem_with_exit_codes() {
    let out = thermalloc()
        .args(["infer", "--weights", "/nonexistent/w.safetensors", "x.png"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/w.safetensors"));
    let out = thermalloc()
        .args(["infer", "--weights"])
        .arg(fixtures_dir().join("tiny.safetensors"))
        .arg("/nonexistent/frame.png")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/frame.png"));
    let out = thermalloc().args(["infer", "--bogus"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    // An unknown forced variant lists the valid ones.
    for (var, names) in [
        ("THERMALLOC_GEMM", "scalar, vec4, subgroup, tiled"),
        ("THERMALLOC_DEPTHWISE", "scalar, vec4, tiled"),
        ("THERMALLOC_ATTENTION", "scalar, vec4, subgroup, tiled"),
    ] {
        let out = thermalloc()
            .env(var, "bogus")
            .args(["infer", "--weights"])
            .arg(fixtures_dir().join("tiny.safetensors"))
            .arg(fixtures_dir().join("frames"))
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(1));
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(var) && err.contains(names), "{err}");
    }
}

#[test]
fn bench_json_has_the_figures_and_a_profile_that_adds_up() {
    let weights = fixtures_dir().join("tiny.safetensors");
    let out = thermalloc()
        .args(["bench", "--weights"])
        .arg(&weights)
        .args(["--batch", "2", "--frames", "4", "--profile", "--json"])
        .output()
        .unwrap();
    assert_succeeded(&out);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let num = |key: &str| {
        v[key]
            .as_f64()
            .unwrap_or_else(|| panic!("{key} missing: {v}"))
    };
    assert!(!v["adapter"].as_str().unwrap().is_empty());
    assert_eq!(v["precision"], "f32");
    assert_eq!(v["dispatches"], profile_ops(&v));
    assert_eq!(
        (num("batch"), num("height"), num("width")),
        (2.0, 64.0, 96.0)
    );
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * b.abs();
    let (gflop, fps, median) = (
        num("gflop_per_frame"),
        num("frames_per_second"),
        num("ms_per_frame_median"),
    );
    assert!(
        gflop > 0.05 && gflop < 0.2,
        "tiny is ~0.1 GFLOP per frame: {gflop}"
    );
    assert!(close(fps * median, 1e3) && close(num("gflops_per_second"), gflop * fps));
    assert!(num("ms_per_frame_p90") >= median);
    assert_eq!(v["streamed"]["frames"], 4);
    let profile = &v["profile"];
    let ops = profile["ops"].as_array().unwrap();
    let total = profile["gpu_ms_total"].as_f64().unwrap();
    let op_ms: f64 = ops.iter().map(|o| o["ms"].as_f64().unwrap()).sum();
    let family_ms: f64 = profile["families"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["ms"].as_f64().unwrap())
        .sum();
    assert!(total > 0.0 && (op_ms - total).abs() < 1e-6 * total);
    assert!((family_ms - total).abs() < 1e-6 * total);
    assert!(ops.iter().any(|o| o["op"] == "stem") && ops.iter().any(|o| o["op"] == "pose"));
}

/// The profile's byte counts follow the precision: halved in f16 but for the f32 planes of
/// preprocessing and the f32 poses.
#[test]
fn f16_profiles_count_half_the_bytes() {
    let bytes = |precision: &str| -> std::collections::BTreeMap<String, (String, u64)> {
        let out = thermalloc()
            .args(["bench", "--weights"])
            .arg(fixtures_dir().join("tiny.safetensors"))
            .args(["--batch", "2", "--frames", "2", "--profile", "--json"])
            .args(["--precision", precision])
            .output()
            .unwrap();
        assert_succeeded(&out);
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(v["precision"], precision);
        let ops = v["profile"]["ops"].as_array().unwrap();
        ops.iter()
            .map(|o| {
                let name = |k: &str| o[k].as_str().unwrap().to_string();
                (name("op"), (name("family"), o["bytes"].as_u64().unwrap()))
            })
            .collect()
    };
    let (full, half) = (bytes("f32"), bytes("f16"));
    assert_eq!(full.len(), half.len());
    for (op, (family, b)) in &full {
        let f32_family = family == "pose" || family == "preprocess";
        let want = if f32_family { *b } else { b / 2 };
        assert_eq!(half[op].1, want, "{op}");
    }
}

fn profile_ops(v: &serde_json::Value) -> usize {
    v["profile"]["ops"].as_array().map_or(0, |o| o.len())
}

/// Without XDG_RUNTIME_DIR (a fresh container, CI) Mesa would print an `error:` line on every
/// Vulkan start; the command line gives it a private folder, so a good run prints none.
#[test]
fn a_run_without_a_runtime_dir_prints_no_error_line() {
    let out = thermalloc()
        .env_remove("XDG_RUNTIME_DIR")
        .args(["infer", "--weights"])
        .arg(fixtures_dir().join("tiny.safetensors"))
        .arg(fixtures_dir().join("frames/frame_000_8bit.png"))
        .output()
        .unwrap();
    assert_succeeded(&out);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("error"), "{stderr}");
    assert_eq!(String::from_utf8_lossy(&out.stdout).lines().count(), 2);
}
