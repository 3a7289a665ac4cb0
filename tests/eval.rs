//! Datasets in both layouts, `eval` end to end, the plot, `synth`, `preprocess` and `demo`.

mod common;

use common::*;
use std::path::{Path, PathBuf};
use std::process::Command;
use thermalloc::dataset::{self, rotation_from_rpy_deg};
use thermalloc::fixtures::synthetic_frame;
use thermalloc::metrics::{mean, median};
use thermalloc::synth::{write_sequence, SynthOptions};
use thermalloc::Frame;

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("thermalloc-eval-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn thermalloc() -> Command {
    Command::new(env!("CARGO_BIN_EXE_thermalloc"))
}

fn poses_folder(name: &str, csv_rows: &[&str]) -> PathBuf {
    let d = dir(name);
    std::fs::create_dir_all(d.join("f")).unwrap();
    for i in 0..3 {
        synthetic_frame(20, 12, true, i)
            .save_png(&d.join(format!("f/{i}.png")))
            .unwrap();
    }
    let mut csv = String::from("frame,x,y,z,qw,qx,qy,qz\n");
    for r in csv_rows {
        csv.push_str(r);
        csv.push('\n');
    }
    std::fs::write(d.join("poses.csv"), csv).unwrap();
    d
}

#[test]
fn poses_csv_folders_load_and_bad_lines_name_their_line() {
    let good = poses_folder("good", &["f/0.png,1,2,3,1,0,0,0", "f/1.png,4,5,6,0,0,0,-2"]);
    let s = dataset::open(&good, 0.25).unwrap();
    assert_eq!(s.samples.len(), 2);
    assert_eq!(s.samples[0].frame, good.join("f/0.png"));
    // Normalised; with w = 0 exactly the sign is left as it is (§3).
    assert_eq!(
        s.samples[1].truth.rotation.to_array(),
        [0.0, 0.0, -1.0, 0.0]
    );
    let missing = poses_folder(
        "missing",
        &["f/0.png,1,2,3,1,0,0,0", "f/9.png,1,2,3,1,0,0,0"],
    );
    let msg = dataset::open(&missing, 0.25).unwrap_err().to_string();
    assert!(
        msg.contains("poses.csv line 3")
            && msg.contains("f/9.png")
            && msg.contains("does not exist"),
        "{msg}"
    );
    let short = poses_folder("short", &["f/0.png,1,2,3,1,0,0,0", "f/1.png,1,2,3,1,0,0"]);
    let msg = dataset::open(&short, 0.25).unwrap_err().to_string();
    assert!(
        msg.contains("line 3") && msg.contains("expected 8"),
        "{msg}"
    );
    let nan = poses_folder("nan", &["f/0.png,1,two,3,1,0,0,0"]);
    let msg = dataset::open(&nan, 0.25).unwrap_err().to_string();
    assert!(msg.contains("line 2") && msg.contains("\"two\""), "{msg}");
}

#[test]
fn stereo_layout_matches_frames_to_the_nearest_pose() {
    let d = dir("stereo");
    let frames = d.join(dataset::STEREO_FRAMES);
    std::fs::create_dir_all(&frames).unwrap();
    std::fs::create_dir_all(d.join("pose")).unwrap();
    // Frames at 10.0 s, 10.1 s and 12.0 s; poses at 10.05 s and 10.3 s: the last frame is
    // 1.7 s from any pose and is skipped.
    for ns in [10_000_000_000u64, 10_100_000_000, 12_000_000_000] {
        synthetic_frame(16, 8, true, ns)
            .save_png(&frames.join(format!("{ns}.png")))
            .unwrap();
    }
    std::fs::write(
        d.join(dataset::STEREO_POSES),
        "10.05,100,200,30,0,0,90\n10.3,101,201,31,10,20,30\n",
    )
    .unwrap();
    let s = dataset::open(&d, 0.25).unwrap();
    assert_eq!((s.samples.len(), s.unmatched), (2, 1));
    assert_eq!(s.samples[0].truth.position.to_array(), [100.0, 200.0, 30.0]);
    // A 90° yaw: (cos 45°, 0, 0, sin 45°).
    let q = s.samples[1].truth.rotation;
    approx::assert_abs_diff_eq!(q.w, std::f32::consts::FRAC_1_SQRT_2, epsilon = 1e-6);
    approx::assert_abs_diff_eq!(q.z, std::f32::consts::FRAC_1_SQRT_2, epsilon = 1e-6);
    // R = Rz(yaw)·Ry(pitch)·Rx(roll): the x axis under roll 10, pitch 20, yaw 30 (degrees).
    let r = rotation_from_rpy_deg(10.0, 20.0, 30.0);
    let x = r * glam::Vec3::X;
    let (p, y) = (20f32.to_radians(), 30f32.to_radians());
    let want = glam::Vec3::new(p.cos() * y.cos(), p.cos() * y.sin(), -p.sin());
    assert!(x.abs_diff_eq(want, 1e-6), "{x} vs {want}");
    let msg = dataset::open(&dir("empty"), 0.25).unwrap_err().to_string();
    assert!(
        msg.contains("neither poses.csv nor pose/global_pose.csv"),
        "{msg}"
    );
}

fn read_csv(path: &Path) -> Vec<Vec<String>> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(String::from).collect())
        .collect()
}

#[test]
fn eval_writes_a_table_that_its_errors_reproduce() {
    let root = dir("e2e");
    let (a, b) = (root.join("pass0"), root.join("pass1"));
    for (path, pass, frames) in [(&a, 0, 10), (&b, 1, 7)] {
        write_sequence(
            path,
            &SynthOptions {
                frames,
                pass,
                width: 96,
                height: 64,
                ..Default::default()
            },
        )
        .unwrap();
    }
    let out = root.join("out");
    let run = thermalloc()
        .args(["eval", "--batch", "4", "--weights"])
        .arg(fixtures_dir().join("tiny.safetensors"))
        .arg("--dataset")
        .arg(&a)
        .arg("--dataset")
        .arg(&b)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let table = String::from_utf8(run.stdout).unwrap();
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    let errors = read_csv(&out.join("errors.csv"));
    assert_eq!(errors.len(), 17);
    assert_eq!(read_csv(&out.join("predictions.csv")).len(), 17);
    let mut medians = Vec::new();
    for (i, name) in ["pass0", "pass1"].iter().enumerate() {
        let rows: Vec<&Vec<String>> = errors.iter().filter(|r| r[0] == *name).collect();
        let p: Vec<f64> = rows.iter().map(|r| r[2].parse().unwrap()).collect();
        let r: Vec<f64> = rows.iter().map(|r| r[3].parse().unwrap()).collect();
        let s = &summary["sequences"][i];
        assert_eq!(s["frames"], rows.len());
        for (key, want) in [
            ("median_position_m", median(&p)),
            ("median_rotation_deg", median(&r)),
            ("mean_position_m", mean(&p)),
            ("mean_rotation_deg", mean(&r)),
        ] {
            approx::assert_relative_eq!(s[key].as_f64().unwrap(), want, max_relative = 1e-12);
        }
        // The printed row carries the same numbers to 3 decimals.
        let row = format!("{:.3} {:>14.3}", median(&p), median(&r));
        assert!(table.contains(&row), "{row:?} not in\n{table}");
        medians.push(median(&p));
    }
    approx::assert_relative_eq!(
        summary["average"]["median_position_m"].as_f64().unwrap(),
        mean(&medians),
        max_relative = 1e-12
    );
    let plot = image::open(out.join("trajectory.png")).unwrap();
    let (w, h) = thermalloc::eval::PLOT_PANEL;
    assert_eq!((plot.width(), plot.height()), (2 * w, h));
}

#[test]
fn synth_is_deterministic_and_passes_differ() {
    let o = SynthOptions {
        frames: 3,
        width: 40,
        height: 24,
        ..Default::default()
    };
    let (a, b, c) = (dir("synth-a"), dir("synth-b"), dir("synth-c"));
    write_sequence(&a, &o).unwrap();
    write_sequence(&b, &o).unwrap();
    write_sequence(
        &c,
        &SynthOptions {
            pass: 1,
            ..o.clone()
        },
    )
    .unwrap();
    let frame = |d: &Path| Frame::load(&d.join("frames/000001.png")).unwrap();
    assert_eq!(frame(&a), frame(&b));
    assert_eq!(
        std::fs::read(a.join("poses.csv")).unwrap(),
        std::fs::read(b.join("poses.csv")).unwrap()
    );
    assert_ne!(
        std::fs::read(a.join("poses.csv")).unwrap(),
        std::fs::read(c.join("poses.csv")).unwrap()
    );
    let f = frame(&a);
    let thermalloc::frame::Pixels::Sixteen(px) = &f.pixels else {
        panic!("16-bit frames")
    };
    assert!(px.iter().all(|&v| v < 1 << 14), "14-bit values");
    assert!(
        px.iter().max().unwrap() - px.iter().min().unwrap() > 500,
        "a scene, not a flat field"
    );
    assert_eq!(dataset::open(&a, 0.25).unwrap().samples.len(), 3);
}

#[test]
fn preprocess_and_demo_run() {
    let d = dir("cli");
    let frame = d.join("f.png");
    synthetic_frame(50, 30, true, 9).save_png(&frame).unwrap();
    let out = d.join("side.png");
    let run = thermalloc()
        .args(["preprocess", "--sharpen", "2", "--weights"])
        .arg(fixtures_dir().join("tiny.safetensors"))
        .arg(&frame)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(String::from_utf8_lossy(&run.stdout).contains("sharpen 2"));
    let side = Frame::load(&out).unwrap();
    assert_eq!((side.width, side.height), (100, 30));
    let run = thermalloc()
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["demo", "--frames", "6", "--out"])
        .arg(d.join("demo"))
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let text = String::from_utf8(run.stdout).unwrap();
    assert!(
        text.contains("synthetic-pass2") && text.contains("frames/s") && text.contains("held out"),
        "{text}"
    );
    assert!(d.join("demo/trajectory.png").is_file());
}

/// The bundled model localizes on the pass it never saw: far below the untrained fixture's
/// errors (tens of metres, ~120°) on the same frames.
#[test]
fn the_bundled_model_localizes_on_the_held_out_pass() {
    let seq = dir("held-out");
    write_sequence(
        &seq,
        &SynthOptions {
            frames: 48,
            pass: 2,
            ..Default::default()
        },
    )
    .unwrap();
    let run = |weights: &str| {
        let out = dir(&format!("held-out-{weights}"));
        let r = thermalloc()
            .args(["eval", "--weights"])
            .arg(fixtures_dir().join(weights))
            .arg("--dataset")
            .arg(&seq)
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
        let s: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap())
                .unwrap();
        (
            s["average"]["median_position_m"].as_f64().unwrap(),
            s["average"]["median_rotation_deg"].as_f64().unwrap(),
        )
    };
    let trained = run("synth-trained.safetensors");
    let untrained = run("tiny.safetensors");
    eprintln!("held-out pass 2: trained {trained:?}, untrained {untrained:?}");
    assert!(trained.0 < 15.0 && trained.1 < 20.0, "{trained:?}");
    assert!(
        trained.0 * 3.0 < untrained.0 && trained.1 * 3.0 < untrained.1,
        "{trained:?} vs {untrained:?}"
    );
}
