//! Datasets in both layouts (a poses.csv folder, STheReO), and the synthetic sequences of `synth`.

use crate::common;

use common::*;
use std::path::{Path, PathBuf};
use thermalloc::data::dataset::{self, rotation_from_rpy_deg};
use thermalloc::data::frame::synthetic_frame;
use thermalloc::data::synth::{write_sequence, SynthOptions};
use thermalloc::FrameFile;
use thermalloc::{Frame, FrameRef};

fn poses_folder(name: &str, csv_rows: &[&str]) -> PathBuf {
    let d = temp_dir(name);
    std::fs::create_dir_all(d.join("f")).unwrap();
    for i in 0..3 {
        synthetic_frame(20, 12, true, i)
            .save(&d.join(format!("f/{i}.png")))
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
    assert_eq!(s.samples[0].frame, FrameRef::file(&good.join("f/0.png")));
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
    let d = temp_dir("stereo");
    let frames = d.join(dataset::STEREO_FRAMES);
    std::fs::create_dir_all(&frames).unwrap();
    std::fs::create_dir_all(d.join("pose")).unwrap();
    // Frames at 10.0 s, 10.1 s and 12.0 s; poses at 10.05 s and 10.3 s: the last frame is
    // 1.7 s from any pose and is skipped.
    for ns in [10_000_000_000u64, 10_100_000_000, 12_000_000_000] {
        synthetic_frame(16, 8, true, ns)
            .save(&frames.join(format!("{ns}.png")))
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
    let msg = dataset::open(&temp_dir("empty"), 0.25)
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("none of poses.csv, pose/global_pose.csv, groundtruth.txt, poses.txt"),
        "{msg}"
    );
}

#[test]
fn synth_is_deterministic_and_passes_differ() {
    let o = SynthOptions {
        frames: 3,
        width: 40,
        height: 24,
        ..Default::default()
    };
    let (a, b, c) = (
        temp_dir("synth-a"),
        temp_dir("synth-b"),
        temp_dir("synth-c"),
    );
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
    let thermalloc::data::frame::Pixels::Sixteen(px) = &f.pixels else {
        panic!("16-bit frames")
    };
    assert!(px.iter().all(|&v| v < 1 << 14), "14-bit values");
    assert!(
        px.iter().max().unwrap() - px.iter().min().unwrap() > 500,
        "a scene, not a flat field"
    );
    assert_eq!(dataset::open(&a, 0.25).unwrap().samples.len(), 3);
}

/// A TUM folder made from a poses.csv folder: the same frames, renamed by timestamps under
/// `thermal/`, and the same poses, as the same decimal text, in `groundtruth.txt`.
fn tum_twin(csv_dir: &Path, name: &str) -> PathBuf {
    let d = temp_dir(name);
    std::fs::create_dir_all(d.join("thermal")).unwrap();
    let mut gt = String::from("# ground truth\n# timestamp tx ty tz qx qy qz qw\n");
    let csv = std::fs::read_to_string(csv_dir.join("poses.csv")).unwrap();
    for (i, line) in csv.lines().skip(1).enumerate() {
        let f: Vec<&str> = line.split(',').collect();
        let t = format!("{:.6}", 1630106835.0 + 0.1 * i as f64);
        std::fs::copy(csv_dir.join(f[0]), d.join(format!("thermal/{t}.png"))).unwrap();
        let (x, y, z, qw, qx, qy, qz) = (f[1], f[2], f[3], f[4], f[5], f[6], f[7]);
        gt.push_str(&format!("{t} {x} {y} {z} {qx} {qy} {qz} {qw}\n"));
    }
    std::fs::write(d.join("groundtruth.txt"), gt).unwrap();
    d
}

#[test]
fn a_tum_folder_evaluates_with_the_numbers_of_its_poses_csv_twin() {
    let csv_dir = temp_dir("tum-src");
    let o = SynthOptions {
        frames: 6,
        width: 48,
        height: 32,
        ..Default::default()
    };
    write_sequence(&csv_dir, &o).unwrap();
    let tum = tum_twin(&csv_dir, "tum");
    // Not frames of the trajectory: a name that is no timestamp, and a frame 5 s after the end.
    synthetic_frame(48, 32, true, 1)
        .save(&tum.join("calibration.png"))
        .unwrap();
    synthetic_frame(48, 32, true, 2)
        .save(&tum.join("thermal/1630106845.000000.png"))
        .unwrap();
    let seq = dataset::open(&tum, 0.05).unwrap();
    assert_eq!((seq.samples.len(), seq.unmatched), (6, 1));
    let summary = |dir: &Path, out: &str| {
        let out = temp_dir(out);
        let run = thermalloc()
            .args(["eval", "--tolerance", "0.05", "--weights"])
            .arg(fixtures_dir().join("tiny.safetensors"))
            .arg("--dataset")
            .arg(dir)
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        assert_succeeded(&run);
        let text = std::fs::read_to_string(out.join("summary.json")).unwrap();
        serde_json::from_str::<serde_json::Value>(&text).unwrap()["sequences"][0].clone()
    };
    let (a, b) = (
        summary(&csv_dir, "tum-eval-csv"),
        summary(&tum, "tum-eval-tum"),
    );
    for key in [
        "frames",
        "median_position_m",
        "median_rotation_deg",
        "mean_position_m",
        "mean_rotation_deg",
    ] {
        assert_eq!(a[key], b[key], "{key}");
    }
    assert_eq!(b["unmatched_frames"], 1);
}

#[test]
fn tum_trajectories_are_read_and_written() {
    let d = temp_dir("tum-bad");
    std::fs::write(
        d.join("poses.txt"),
        "# t x y z qx qy qz qw\n1.0 0 0 0 0 0 0 1\n2.0 1 2 3\n",
    )
    .unwrap();
    synthetic_frame(16, 8, false, 1)
        .save(&d.join("1.0.png"))
        .unwrap();
    let msg = dataset::open(&d, 0.25).unwrap_err().to_string();
    assert!(
        msg.contains("poses.txt line 3") && msg.contains("found 4"),
        "{msg}"
    );
    // `infer --format tum` names each pose by its frame's timestamp; it reads back as the CSV.
    let src = temp_dir("tum-infer-src");
    write_sequence(
        &src,
        &SynthOptions {
            frames: 3,
            width: 40,
            height: 24,
            ..Default::default()
        },
    )
    .unwrap();
    let tum = tum_twin(&src, "tum-infer");
    let infer = |format: &str| {
        let out = thermalloc()
            .args(["infer", "--format", format, "--weights"])
            .arg(fixtures_dir().join("tiny.safetensors"))
            .arg(tum.join("thermal"))
            .output()
            .unwrap();
        assert_succeeded(&out);
        String::from_utf8(out.stdout).unwrap()
    };
    let text = infer("tum");
    assert!(
        text.starts_with("# timestamp tx ty tz qx qy qz qw\n1630106835.000000 "),
        "{text}"
    );
    let path = tum.join("predicted.txt");
    std::fs::write(&path, &text).unwrap();
    let read = thermalloc::data::tum::read_trajectory(&path).unwrap();
    let csv: Vec<[f32; 7]> = infer("csv")
        .lines()
        .skip(1)
        .map(|l| {
            let v: Vec<f32> = l.split(',').skip(1).map(|x| x.parse().unwrap()).collect();
            v.try_into().unwrap()
        })
        .collect();
    assert_eq!(
        (read.len(), csv.len()),
        (3, 3),
        "the trajectory and the CSV, a row a frame"
    );
    for ((t, pose), row) in read.iter().zip(&csv) {
        assert!(*t >= 1630106835.0);
        // Positions exactly; rotations re-normalised on reading, so to an f32 rounding.
        let got = pose.to_array();
        assert_eq!(got[..3], row[..3]);
        for (g, w) in got[3..].iter().zip(&row[3..]) {
            assert!((g - w).abs() < 1e-6, "{got:?} against {row:?}");
        }
    }
}
