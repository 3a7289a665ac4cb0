//! The top-down trajectory plot of `eval` and `demo`.

use crate::eval::{FrameResult, Report};
use std::path::Path;
use thermalloc::{Error, Pose, Result};

/// The size of one panel of the trajectory plot; panels stand side by side.
pub const PLOT_PANEL: (u32, u32) = (640, 600);

/// Top-down view (x, y in metres): ground truth black, prediction red, start and end marked;
/// written to `path` whole or not at all.
pub fn plot_trajectories(report: &Report, path: &Path, panel: (u32, u32)) -> Result<()> {
    let (width, height) = (panel.0 * report.results.len().max(1) as u32, panel.1);
    let mut rgb = vec![0u8; 3 * width as usize * height as usize];
    draw(report, path, panel, &mut rgb)?;
    let png = thermalloc::data::frame::rgb_png(width, height, rgb)?;
    thermalloc::files::write_atomically(path, &png)
}

/// The plot drawn into an RGB buffer of its size.
fn draw(report: &Report, path: &Path, panel: (u32, u32), rgb: &mut [u8]) -> Result<()> {
    use plotters::prelude::*;
    // A font shipped in the binary, so the plot needs none on the machine.
    let _ =
        plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular());
    let n = report.results.len().max(1) as u32;
    let fail = |e: &dyn std::fmt::Display| {
        Error::Invalid(format!("{}: cannot draw the plot: {e}", path.display()))
    };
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
