//! `thermalloc eval`: the paper's error table per sequence, the per-frame errors, a summary and
//! the top-down trajectory plot.

use crate::dataset::{poses_csv, Sequence};
use crate::engine::Engine;
use crate::error::{Error, Result};
use crate::frame::Frame;
use crate::metrics::{mean, median, position_error, rotation_error_deg};
use crate::pose::Pose;
use serde::Serialize;
use std::path::Path;

#[derive(Clone, Debug)]
pub struct FrameResult {
    pub frame: String,
    pub predicted: Pose,
    pub truth: Pose,
    pub position_error: f64,
    pub rotation_error: f64,
}

/// One row of the table (the paper's Table II columns).
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Summary {
    pub sequence: String,
    pub frames: usize,
    pub unmatched_frames: usize,
    pub median_position_m: f64,
    pub median_rotation_deg: f64,
    pub mean_position_m: f64,
    pub mean_rotation_deg: f64,
}

impl Summary {
    pub fn of(sequence: &str, results: &[FrameResult], unmatched: usize) -> Summary {
        let p: Vec<f64> = results.iter().map(|r| r.position_error).collect();
        let r: Vec<f64> = results.iter().map(|r| r.rotation_error).collect();
        Summary {
            sequence: sequence.to_string(),
            frames: results.len(),
            unmatched_frames: unmatched,
            median_position_m: median(&p),
            median_rotation_deg: median(&r),
            mean_position_m: mean(&p),
            mean_rotation_deg: mean(&r),
        }
    }

    /// The paper's "Average" row: the mean of each column over the sequences.
    pub fn average(rows: &[Summary]) -> Summary {
        let col = |f: fn(&Summary) -> f64| mean(&rows.iter().map(f).collect::<Vec<_>>());
        Summary {
            sequence: "average".into(),
            frames: rows.iter().map(|r| r.frames).sum(),
            unmatched_frames: rows.iter().map(|r| r.unmatched_frames).sum(),
            median_position_m: col(|r| r.median_position_m),
            median_rotation_deg: col(|r| r.median_rotation_deg),
            mean_position_m: col(|r| r.mean_position_m),
            mean_rotation_deg: col(|r| r.mean_rotation_deg),
        }
    }
}

pub struct SequenceResult {
    pub sequence: Sequence,
    pub frames: Vec<FrameResult>,
    pub summary: Summary,
}

#[derive(Serialize)]
pub struct Report {
    pub device: String,
    pub frames_per_second: f64,
    pub sequences: Vec<Summary>,
    pub average: Summary,
    #[serde(skip)]
    pub results: Vec<SequenceResult>,
}

/// Runs every sequence through the engine, `batch` frames at a time, with a progress bar.
pub fn evaluate(
    engine: &mut Engine,
    sequences: Vec<Sequence>,
    batch: usize,
    progress: bool,
) -> Result<Report> {
    let total: usize = sequences.iter().map(|s| s.samples.len()).sum();
    let bar = if progress {
        indicatif::ProgressBar::new(total as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{msg:>12} [{bar:40}] {pos}/{len} frames, {per_sec}, eta {eta}",
        )
        .expect("a valid template")
        .progress_chars("=> "),
    );
    let start = std::time::Instant::now();
    let mut results = Vec::new();
    for sequence in sequences {
        bar.set_message(sequence.name.clone());
        let mut frames_out = Vec::with_capacity(sequence.samples.len());
        for chunk in sequence.samples.chunks(batch.max(1)) {
            let frames = chunk
                .iter()
                .map(|s| Frame::load(&s.frame))
                .collect::<Result<Vec<_>>>()?;
            for (s, predicted) in chunk.iter().zip(engine.infer(&frames)?) {
                frames_out.push(FrameResult {
                    frame: s.frame.display().to_string(),
                    predicted,
                    truth: s.truth,
                    position_error: position_error(predicted.position, s.truth.position),
                    rotation_error: rotation_error_deg(predicted.rotation, s.truth.rotation),
                });
            }
            bar.inc(chunk.len() as u64);
        }
        let summary = Summary::of(&sequence.name, &frames_out, sequence.unmatched);
        results.push(SequenceResult {
            sequence,
            frames: frames_out,
            summary,
        });
    }
    bar.finish_and_clear();
    let seconds = start.elapsed().as_secs_f64();
    let sequences: Vec<Summary> = results.iter().map(|r| r.summary.clone()).collect();
    Ok(Report {
        device: engine.device_name(),
        frames_per_second: total as f64 / seconds,
        average: Summary::average(&sequences),
        sequences,
        results,
    })
}

/// The table as the paper prints it.
pub fn render_table(report: &Report) -> String {
    let mut s = format!(
        "{:<20} {:>7} {:>14} {:>14} {:>14} {:>14}\n",
        "sequence", "frames", "median pos (m)", "median rot (°)", "mean pos (m)", "mean rot (°)"
    );
    for r in report
        .sequences
        .iter()
        .chain(std::iter::once(&report.average))
    {
        s.push_str(&format!(
            "{:<20} {:>7} {:>14.3} {:>14.3} {:>14.3} {:>14.3}\n",
            r.sequence,
            r.frames,
            r.median_position_m,
            r.median_rotation_deg,
            r.mean_position_m,
            r.mean_rotation_deg
        ));
    }
    let unmatched: usize = report.sequences.iter().map(|r| r.unmatched_frames).sum();
    if unmatched > 0 {
        s.push_str(&format!(
            "({unmatched} frames had no pose within the tolerance and were skipped)\n"
        ));
    }
    s
}

/// predictions.csv, errors.csv, summary.json and trajectory.png in `out`, each written whole.
pub fn write_outputs(report: &Report, out: &Path) -> Result<()> {
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let write = |name: &str, bytes: &[u8]| crate::output::write_atomically(&out.join(name), bytes);
    let all = report.results.iter().flat_map(|r| &r.frames);
    write(
        "predictions.csv",
        poses_csv(all.clone().map(|f| (f.frame.as_str(), f.predicted))).as_bytes(),
    )?;
    let mut errors = String::from("sequence,frame,position_error_m,rotation_error_deg\n");
    for r in &report.results {
        for f in &r.frames {
            errors.push_str(&format!(
                "{},{},{},{}\n",
                r.summary.sequence, f.frame, f.position_error, f.rotation_error
            ));
        }
    }
    write("errors.csv", errors.as_bytes())?;
    let json = serde_json::to_string_pretty(report).expect("serialisable");
    write("summary.json", json.as_bytes())?;
    let tmp = out.join(format!("trajectory.png.partial-{}.png", std::process::id()));
    plot_trajectories(report, &tmp, PLOT_PANEL)?;
    std::fs::rename(&tmp, out.join("trajectory.png")).map_err(|e| Error::io(out, e))
}

/// The size of one panel of the trajectory plot; panels stand side by side.
pub const PLOT_PANEL: (u32, u32) = (640, 600);

/// Top-down view (x, y in metres): ground truth black, prediction red, start and end marked.
pub fn plot_trajectories(report: &Report, path: &Path, panel: (u32, u32)) -> Result<()> {
    use plotters::prelude::*;
    // A font shipped in the binary, so the plot needs none on the machine.
    let _ =
        plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular());
    let n = report.results.len().max(1) as u32;
    let fail = |e: &dyn std::fmt::Display| {
        Error::Invalid(format!("{}: cannot draw the plot: {e}", path.display()))
    };
    let root = BitMapBackend::new(path, (panel.0 * n, panel.1)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| fail(&e))?;
    for (area, r) in root
        .split_evenly((1, n as usize))
        .iter()
        .zip(&report.results)
    {
        let pts = |f: fn(&FrameResult) -> Pose| -> Vec<(f64, f64)> {
            r.frames
                .iter()
                .map(|x| (f(x).position.x as f64, f(x).position.y as f64))
                .collect()
        };
        let (truth, pred) = (pts(|f| f.truth), pts(|f| f.predicted));
        let xs = truth.iter().chain(&pred).map(|p| p.0);
        let ys = truth.iter().chain(&pred).map(|p| p.1);
        let (x0, x1) = (
            xs.clone().fold(f64::INFINITY, f64::min),
            xs.fold(f64::NEG_INFINITY, f64::max),
        );
        let (y0, y1) = (
            ys.clone().fold(f64::INFINITY, f64::min),
            ys.fold(f64::NEG_INFINITY, f64::max),
        );
        let pad = ((x1 - x0).max(y1 - y0) * 0.05).max(1.0);
        let mut chart = ChartBuilder::on(area)
            .caption(
                format!(
                    "{} — median {:.2} m, {:.2}°",
                    r.summary.sequence, r.summary.median_position_m, r.summary.median_rotation_deg
                ),
                ("sans-serif", 18),
            )
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(48)
            .build_cartesian_2d(x0 - pad..x1 + pad, y0 - pad..y1 + pad)
            .map_err(|e| fail(&e))?;
        chart
            .configure_mesh()
            .x_desc("x (m)")
            .y_desc("y (m)")
            .label_style(("sans-serif", 13))
            .draw()
            .map_err(|e| fail(&e))?;
        chart
            .draw_series(LineSeries::new(truth.clone(), BLACK.stroke_width(2)))
            .map_err(|e| fail(&e))?
            .label("ground truth")
            .legend(|(x, y)| PathElement::new([(x, y), (x + 16, y)], BLACK.stroke_width(2)));
        chart
            .draw_series(pred.iter().map(|&p| Circle::new(p, 2, RED.filled())))
            .map_err(|e| fail(&e))?
            .label("prediction")
            .legend(|(x, y)| Circle::new((x + 8, y), 3, RED.filled()));
        if let (Some(&first), Some(&last)) = (truth.first(), truth.last()) {
            chart
                .draw_series([TriangleMarker::new(first, 9, GREEN.filled())])
                .map_err(|e| fail(&e))?
                .label("start")
                .legend(|(x, y)| TriangleMarker::new((x + 8, y), 6, GREEN.filled()));
            chart
                .draw_series([Cross::new(last, 8, BLUE.stroke_width(3))])
                .map_err(|e| fail(&e))?
                .label("end")
                .legend(|(x, y)| Cross::new((x + 8, y), 5, BLUE.stroke_width(2)));
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 13))
            .draw()
            .map_err(|e| fail(&e))?;
    }
    root.present().map_err(|e| fail(&e))
}
