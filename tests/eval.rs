//! `eval` end to end (its table reproduced from its per-frame errors, the plot), the bundled
//! model on the held-out pass, and the `preprocess` and `demo` commands.

use crate::common;

use common::*;
use std::path::Path;
use thermalloc::data::frame::synthetic_frame;
use thermalloc::data::synth::{write_sequence, SynthOptions};
use thermalloc::pose::metrics::{mean, median};
use thermalloc::Frame;
use thermalloc::FrameFile;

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
    let root = temp_dir("e2e");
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
    // One 640×600 panel per sequence (the CLI's PLOT_PANEL), side by side.
    assert_eq!((plot.width(), plot.height()), (2 * 640, 600));
}

#[test]
fn preprocess_and_demo_run() {
    let d = temp_dir("cli");
    let frame = d.join("f.png");
    synthetic_frame(50, 30, true, 9).save(&frame).unwrap();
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
    let seq = temp_dir("held-out");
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
        let out = temp_dir(&format!("held-out-{weights}"));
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
