//! Datasets in both layouts (a poses.csv folder, STheReO), and the synthetic sequences of `synth`.

mod common;

use common::*;
use std::path::{Path, PathBuf};
use thermalloc::data::dataset::{self, rotation_from_rpy_deg};
use thermalloc::data::synth::{write_sequence, SynthOptions};
use thermalloc::data::test_frames::synthetic_frame;
use thermalloc::Frame;

fn poses_folder(name: &str, csv_rows: &[&str]) -> PathBuf {
    let d = temp_dir(name);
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
    let d = temp_dir("stereo");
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
    let msg = dataset::open(&temp_dir("empty"), 0.25)
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("neither poses.csv nor pose/global_pose.csv"),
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
