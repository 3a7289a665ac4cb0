//! The `thermalloc` program: CSV output, exit codes, errors that name the problem.

use crate::common;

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
    for (g, c) in pairs(&rows[0], &rows[1]) {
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
        (
            "THERMALLOC_GEMM",
            "scalar, vec4_narrow, vec4_wide, vec4_columns, subgroup, tiled",
        ),
        ("THERMALLOC_DEPTHWISE", "scalar, vec4, tiled"),
        ("THERMALLOC_ATTENTION", "scalar, vec4, subgroup, tiled"),
        ("THERMALLOC_CONV", "implicit, im2col"),
        ("THERMALLOC_MBCONV", "fused, unfused"),
        ("THERMALLOC_POLICY", "gpu, cpu"),
    ] {
        let (code, err) = infer_tiny_with_env(var, "bogus");
        assert_eq!(code, Some(1));
        assert!(err.contains(var) && err.contains(names), "{err}");
    }
}

/// `bench --json` run as a subprocess, with the wall seconds the whole process took.
fn bench_json(env: &[(&str, &str)], args: &[&str]) -> (serde_json::Value, f64) {
    let started = std::time::Instant::now();
    let out = thermalloc()
        .envs(env.iter().copied())
        .args(["bench", "--json", "--weights"])
        .arg(fixtures_dir().join("tiny.safetensors"))
        .args(args)
        .output()
        .unwrap();
    let wall = started.elapsed().as_secs_f64();
    assert_succeeded(&out);
    (serde_json::from_slice(&out.stdout).unwrap(), wall)
}

fn num(v: &serde_json::Value, key: &str) -> f64 {
    v[key]
        .as_f64()
        .unwrap_or_else(|| panic!("{key} missing: {v}"))
}

/// The figures against clocks bench does not keep: the process's own wall time bounds the
/// seconds it says it timed, and the GPU's timestamps (the profile) bound each frame from
/// below, since a frame's wall time holds its GPU work.
fn assert_timings_hold(v: &serde_json::Value, wall: f64, frames_each: usize) {
    let profile = &v["profile"];
    let gpu_ms_per_frame = num(profile, "gpu_ms_total") / num(profile, "batch");
    assert_eq!(num(profile, "batch") as usize, frames_each);
    let mut seconds = 0.0;
    for mode in ["rotating_inputs", "same_inputs"] {
        let t = &v[mode];
        let batches = num(t, "batches") as usize;
        assert_eq!(
            num(t, "frames_timed") as usize,
            batches * frames_each,
            "{mode}: {t}"
        );
        let median = num(t, "ms_per_frame_median");
        assert!(
            median >= 0.5 * gpu_ms_per_frame,
            "{mode}: {median} ms per frame, but the GPU alone takes {gpu_ms_per_frame} ms: {t}"
        );
        // Frames/s (from the median call) agrees with the frames timed over the seconds they
        // took (the mean) within 2× (a frame count taken from the batch asked for, not the
        // frames each call ran, is off by the cap), and is no less than those frames within
        // the process's whole wall time, a clock outside it, allow.
        let (fps, timed) = (num(t, "frames_per_second"), num(t, "seconds_timed"));
        let frames = num(t, "frames_timed");
        let mean = frames / timed;
        assert!(
            (0.5 * mean..=2.0 * mean).contains(&fps),
            "{mode}: {fps} frames/s from the median, {mean} from {frames} frames in {timed} s: {t}"
        );
        assert!(
            2.0 * fps >= frames / wall,
            "{mode}: {fps} frames/s, but {frames} frames ran within {wall} s: {t}"
        );
        seconds += timed;
    }
    assert!(seconds < wall, "{seconds} s timed in a {wall} s process");
}

#[test]
fn bench_json_counts_what_it_ran_and_its_times_hold_against_other_clocks() {
    let (v, wall) = bench_json(&[], &["--batch", "2", "--frames", "4", "--profile"]);
    assert!(!v["adapter"].as_str().unwrap().is_empty());
    assert_eq!(v["precision"], "f32");
    assert_eq!(
        (
            num(&v, "batch_requested"),
            num(&v, "batch"),
            num(&v, "frames_timed")
        ),
        (2.0, 2.0, 4.0)
    );
    assert_eq!((num(&v, "height"), num(&v, "width")), (64.0, 96.0));
    // tests/info.rs counts the tiny config's FLOPs by hand: 95,972,192.
    assert_eq!((num(&v, "gflop_per_frame") * 1e9).round(), 95_972_192.0);
    assert_timings_hold(&v, wall, 2);
    assert_eq!(v["streamed"]["frames"], 4);
    let ops = v["profile"]["ops"].as_array().unwrap();
    assert!(ops.iter().any(|o| o["op"] == "stem") && ops.iter().any(|o| o["op"] == "pose"));
}

/// A batch above what the adapter's limits allow runs as submissions of the engine's
/// capacity: bench times and divides by those, and says so.
#[test]
fn a_capped_batch_is_timed_by_the_frames_each_call_ran() {
    // The binding limit lowered to a few of the tiny model's frames (its largest buffer is
    // 0.56 MiB a frame), so that the capped batch is small and the test quick.
    let limit = [("THERMALLOC_MAX_BINDING_BYTES", "2097152")];
    let info = thermalloc()
        .envs(limit)
        .args(["info", "--weights"])
        .arg(fixtures_dir().join("tiny.safetensors"))
        .output()
        .unwrap();
    assert_succeeded(&info);
    let text = String::from_utf8(info.stdout).unwrap();
    let allowed: usize = (text.lines())
        .find_map(|l| l.split("largest batch the limits allow: ").nth(1))
        .and_then(|rest| rest.split_whitespace().next()?.parse().ok())
        .unwrap_or_else(|| panic!("no largest batch in\n{text}"));
    let asked = 4096;
    assert!(
        (2..asked).contains(&allowed),
        "{allowed} frames a batch under a 2 MiB binding limit"
    );
    let (v, wall) = bench_json(&limit, &["--batch", "4096", "--frames", "1", "--profile"]);
    assert_eq!(
        (
            num(&v, "batch_requested"),
            num(&v, "batch"),
            num(&v, "frames_timed")
        ),
        (asked as f64, allowed as f64, allowed as f64)
    );
    assert_timings_hold(&v, wall, allowed);
    // A limit that is not a number of bytes is refused by name.
    let (code, stderr) = infer_tiny_with_env("THERMALLOC_MAX_BINDING_BYTES", "2 MiB");
    assert_eq!(code, Some(1), "{stderr}");
    assert!(
        stderr.contains("THERMALLOC_MAX_BINDING_BYTES=\"2 MiB\""),
        "{stderr}"
    );
}

/// The profile's byte counts follow the precision: halved in f16 but for the f32 planes of
/// preprocessing and the f32 poses; a GEMM reading A through a texture moves its f32 texels in
/// both, so more than half of its f32 bytes in f16.
#[test]
fn f16_profiles_count_half_the_bytes() {
    let bytes =
        |precision: &str, gemm: &str| -> std::collections::BTreeMap<String, (String, u64)> {
            let out = thermalloc()
                .env("THERMALLOC_TUNE", "off")
                .env("THERMALLOC_GEMM", gemm)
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
    let (full, half) = (bytes("f32", "vec4_wide"), bytes("f16", "vec4_wide"));
    assert_eq!(full.len(), half.len());
    for (op, (family, b)) in &full {
        let f32_family = family == "pose" || family == "preprocess";
        let want = if f32_family { *b } else { b / 2 };
        assert_eq!(half[op].1, want, "{op}");
    }
    let (full, half) = (bytes("f32", "texture"), bytes("f16", "texture"));
    let mut textured = 0;
    for (op, (family, b)) in &full {
        if family == "gemm" && half[op].1 != b / 2 {
            assert!(
                half[op].1 > b / 2 && half[op].1 < *b,
                "{op}: {} of {b}",
                half[op].1
            );
            textured += 1;
        }
    }
    assert!(textured > 0, "no GEMM read A through a texture");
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

/// Every output file is written whole or not at all: a write cut off part-way (here by a file
/// size limit, which holds for root too, unlike a read-only folder) leaves the file that was
/// there untouched.
#[test]
fn outputs_cut_off_part_way_leave_the_old_file_whole() {
    let dir = temp_dir("atomic-outputs");
    let frame = fixtures_dir().join("frames/frame_002_16bit.png");
    let weights = fixtures_dir().join("tiny.safetensors");
    let preprocessed = dir.join("side.png");
    let fixtures = dir.join("fixtures");
    let synth = dir.join("synth");
    std::fs::create_dir_all(fixtures.join("frames")).unwrap();
    std::fs::create_dir_all(synth.join("frames")).unwrap();
    let old = b"the previous output, 64 bytes long, which must survive the run.\n";
    let targets = [
        preprocessed.clone(),
        fixtures.join("tiny.safetensors"),
        synth.join("frames/000000.png"),
    ];
    for t in &targets {
        std::fs::write(t, old).unwrap();
    }
    let runs: [Vec<std::ffi::OsString>; 3] = [
        vec![
            "preprocess".into(),
            "--weights".into(),
            weights.into(),
            frame.into(),
            "--out".into(),
            preprocessed.into(),
        ],
        vec!["fixtures".into(), "--out".into(), fixtures.into()],
        vec![
            "synth".into(),
            "--out".into(),
            synth.into(),
            "--frames".into(),
            "1".into(),
        ],
    ];
    for (args, target) in runs.iter().zip(&targets) {
        // ulimit -f counts 512-byte blocks in sh: writes past 1 KiB fail (SIGXFSZ).
        let out = std::process::Command::new("sh")
            .arg("-c")
            .arg("ulimit -f 2 && exec \"$0\" \"$@\"")
            .arg(env!("CARGO_BIN_EXE_thermalloc"))
            .args(args)
            .env("THERMALLOC_TUNE", "off")
            .output()
            .unwrap();
        assert!(!out.status.success(), "{args:?} wrote past the size limit");
        assert_eq!(
            std::fs::read(target).unwrap(),
            old,
            "{args:?} left {} cut off",
            target.display()
        );
    }
}
