//! The top-down trajectory plot of `eval` and `demo`, and the roofline of `bench --profile`.

use crate::eval::{FrameResult, Report};
use crate::profile::{Profile, Rates};
use std::path::Path;
use thermalloc::{Error, Peaks, Pose, Result};

/// The size of one panel of the trajectory plot; panels stand side by side.
pub const PLOT_PANEL: (u32, u32) = (640, 600);

/// Top-down view (x, y in metres): ground truth black, prediction red, start and end marked;
/// written to `path` whole or not at all.
pub fn plot_trajectories(report: &Report, path: &Path, panel: (u32, u32)) -> Result<()> {
    let (width, height) = (panel.0 * report.results.len().max(1) as u32, panel.1);
    let mut rgb = vec![0u8; 3 * width as usize * height as usize];
    draw(report, path, panel, &mut rgb)?;
    write_png(path, width, height, rgb)
}

fn write_png(path: &Path, width: u32, height: u32, rgb: Vec<u8>) -> Result<()> {
    let png = thermalloc::data::frame::rgb_png(width, height, rgb)?;
    thermalloc::files::write_atomically(path, &png)
}

/// A font shipped in the binary, so that a plot needs none on the machine.
fn register_font() {
    use plotters::prelude::FontStyle;
    let _ =
        plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular());
}

fn failure(path: &Path) -> impl Fn(&dyn std::fmt::Display) -> Error + '_ {
    move |e| Error::Invalid(format!("{}: cannot draw the plot: {e}", path.display()))
}

/// The size of the roofline plot.
const ROOFLINE: (u32, u32) = (900, 600);

/// The adapter's roofline (log-log: FLOPs per byte against GFLOP/s, the f32 multiply-add peak
/// and the copy bandwidth's slope) with each kernel of the profile a point; kernels without
/// FLOPs (copies, pooling) have no place on it and are left out. Written whole or not at all.
pub fn plot_roofline(profile: &Profile, peaks: &Peaks, path: &Path) -> Result<()> {
    use plotters::prelude::*;
    register_font();
    let fail = failure(path);
    let mut rgb = vec![0u8; 3 * ROOFLINE.0 as usize * ROOFLINE.1 as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, ROOFLINE).into_drawing_area();
        root.fill(&WHITE).map_err(|e| fail(&e))?;
        let kernels: Vec<_> = (profile.families.iter())
            .filter(|f| f.rates.flops > 0 && f.rates.gflops > 0.0)
            .collect();
        let lowest = |of: fn(&Rates) -> f64, start: f64| {
            let low = kernels.iter().map(|f| of(&f.rates)).fold(start, f64::min);
            (low / 4.0).max(1e-3)
        };
        // From below the lowest kernel (and the ridge point) to well past the ridge.
        let ridge = peaks.fma_f32_gflops / peaks.copy_gbps;
        let x_range = lowest(|r| r.intensity, ridge)..(ridge * 100.0).max(1e3);
        let y_range = lowest(|r| r.gflops, peaks.fma_f32_gflops)..peaks.fma_f32_gflops * 3.0;
        let mut chart = ChartBuilder::on(&root)
            .caption(
                format!(
                    "{} — {:.1} GFLOP/s f32, {:.1} GB/s copy; batch {}",
                    peaks.adapter, peaks.fma_f32_gflops, peaks.copy_gbps, profile.batch
                ),
                ("sans-serif", 18),
            )
            .margin(16)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(x_range.clone().log_scale(), y_range.log_scale())
            .map_err(|e| fail(&e))?;
        chart
            .configure_mesh()
            .x_desc("FLOPs per byte moved")
            .y_desc("GFLOP/s")
            .label_style(("sans-serif", 13))
            .draw()
            .map_err(|e| fail(&e))?;
        let (x0, x1) = (x_range.start, x_range.end);
        let roof: Vec<(f64, f64)> = (0..=200)
            .map(|i| x0 * (x1 / x0).powf(i as f64 / 200.0))
            .map(|x| (x, peaks.roofline_gflops(x)))
            .collect();
        chart
            .draw_series(LineSeries::new(roof, BLACK.stroke_width(2)))
            .map_err(|e| fail(&e))?
            .label("roofline: min(peak, intensity × bandwidth)")
            .legend(|(x, y)| PathElement::new([(x, y), (x + 16, y)], BLACK.stroke_width(2)));
        for (i, f) in kernels.iter().enumerate() {
            let colour = Palette99::pick(i).to_rgba();
            let at = (f.rates.intensity, f.rates.gflops);
            chart
                .draw_series([Circle::new(at, 5, colour.filled())])
                .map_err(|e| fail(&e))?
                .label(format!(
                    "{} ({:.1} % of the time)",
                    f.kernel,
                    100.0 * f.share
                ))
                .legend(move |(x, y)| Circle::new((x + 8, y), 4, colour.filled()));
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 12))
            .draw()
            .map_err(|e| fail(&e))?;
        root.present().map_err(|e| fail(&e))?;
    }
    write_png(path, ROOFLINE.0, ROOFLINE.1, rgb)
}

/// The plot drawn into an RGB buffer of its size.
fn draw(report: &Report, path: &Path, panel: (u32, u32), rgb: &mut [u8]) -> Result<()> {
    use plotters::prelude::*;
    register_font();
    let n = report.results.len().max(1) as u32;
    let fail = failure(path);
    let root = BitMapBackend::with_buffer(rgb, (panel.0 * n, panel.1)).into_drawing_area();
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
