//! `thermalloc eval`: the paper's error table per sequence, the per-frame errors, a summary and
//! the top-down trajectory plot.

use crate::engine_args::EngineArgs;
use crate::filter_args::FilterArgs;
use crate::plot::{plot_trajectories, PLOT_PANEL};
use serde::Serialize;
use std::path::{Path, PathBuf};
use thermalloc::data::bag;
use thermalloc::data::dataset::{self, poses_csv, Sequence, DEFAULT_TOLERANCE_S};
use thermalloc::data::{FrameRef, Origin};
use thermalloc::files::write_atomically;
use thermalloc::pose::filter::{filter_with_gaps, FilterOptions};
use thermalloc::pose::metrics::{position_error, rotation_error_deg, Summary};
use thermalloc::{Engine, EngineOptions, Error, Pose, Result};

#[derive(clap::Args)]
pub struct Args {
    #[arg(long)]
    weights: PathBuf,
    /// A sequence folder; give several for several rows.
    #[arg(long = "dataset", required = true)]
    datasets: Vec<PathBuf>,
    #[arg(long, default_value = "eval-output")]
    out: PathBuf,
    #[command(flatten)]
    engine: EngineArgs,
    /// Errors of the filtered poses (predictions.csv holds them; per_frame.csv the engine's own).
    #[command(flatten)]
    filter: FilterArgs,
    /// STheReO and bags: frames further than this from every pose are skipped (seconds).
    #[arg(long, default_value_t = DEFAULT_TOLERANCE_S)]
    tolerance: f64,
    #[command(flatten)]
    topics: BagTopics,
}

/// Which topics of a bag `--dataset` holds frames and ground truth.
#[derive(clap::Args, Default)]
pub struct BagTopics {
    /// A bag's image topic (default: its only sensor_msgs/Image or CompressedImage topic).
    #[arg(long)]
    image_topic: Option<String>,
    /// A bag's ground truth: PoseStamped, PoseWithCovarianceStamped or Odometry (default: the
    /// only such topic), matched to each frame by header stamp within --tolerance.
    #[arg(long)]
    pose_topic: Option<String>,
}

pub fn run(a: Args) -> Result<()> {
    let report = evaluate_into(
        &a.weights,
        &a.datasets,
        &a.out,
        &a.engine.options()?,
        a.tolerance,
        Some(&a.filter),
        &a.topics,
    )?;
    print!("{}", render_table(&report));
    println!(
        "{:.2} frames/s on {}; outputs in {}",
        report.frames_per_second,
        report.device,
        a.out.display()
    );
    Ok(())
}

/// Opens the datasets, evaluates them with a progress bar and writes the outputs into `out`.
pub fn evaluate_into(
    weights: &Path,
    datasets: &[PathBuf],
    out: &Path,
    options: &EngineOptions,
    tolerance: f64,
    filter: Option<&FilterArgs>,
    topics: &BagTopics,
) -> Result<Report> {
    let open = |d: &PathBuf| match bag::is_bag(d) {
        true => bag::sequence(
            d,
            topics.image_topic.as_deref(),
            topics.pose_topic.as_deref(),
            tolerance,
        ),
        false => dataset::open(d, tolerance),
    };
    let sequences = datasets.iter().map(open).collect::<Result<Vec<_>>>()?;
    let mut engine = Engine::new(weights, options)?;
    let filter = match filter {
        Some(f) => f.options(&engine.model().config)?,
        None => None,
    };
    let report = evaluate(&mut engine, sequences, filter.as_ref())?;
    write_outputs(&report, out)?;
    Ok(report)
}

#[derive(Clone, Debug)]
pub struct FrameResult {
    pub frame: String,
    /// A bag frame's header stamp (the poses go back into a bag with it).
    pub bag_stamp: Option<bag::Stamp>,
    pub predicted: Pose,
    /// The engine's own pose, where `predicted` is filtered.
    pub per_frame: Option<Pose>,
    pub truth: Pose,
    pub position_error: f64,
    pub rotation_error: f64,
}

pub struct SequenceResult {
    pub frames: Vec<FrameResult>,
    pub summary: Summary,
}

#[derive(Serialize)]
pub struct Report {
    pub device: String,
    pub frames_per_second: f64,
    /// The pose filter's options, where the poses were filtered.
    pub filter: Option<FilterOptions>,
    pub sequences: Vec<Summary>,
    pub average: Summary,
    /// Where the poses were filtered, the average of the engine's own poses: what the filter
    /// gained.
    pub unfiltered: Option<Summary>,
    #[serde(skip)]
    pub results: Vec<SequenceResult>,
}

/// Runs every sequence through the engine, with a progress bar; each sequence filtered on its
/// own where a filter is given.
fn evaluate(
    engine: &mut Engine,
    sequences: Vec<Sequence>,
    filter: Option<&FilterOptions>,
) -> Result<Report> {
    let total: usize = sequences.iter().map(|s| s.samples.len()).sum();
    let bar = indicatif::ProgressBar::new(total as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{msg:>12} [{bar:40}] {pos}/{len} frames, {per_sec}, eta {eta}",
        )
        .expect("a valid template")
        .progress_chars("=> "),
    );
    let start = std::time::Instant::now();
    let mut results = Vec::new();
    let mut unfiltered = Vec::new();
    for sequence in sequences {
        bar.set_message(sequence.name.clone());
        let mut frames_out = Vec::with_capacity(sequence.samples.len());
        let refs: Vec<FrameRef> = sequence.samples.iter().map(|s| s.frame.clone()).collect();
        engine.infer_refs(&refs, None, |i, predicted| {
            let s = &sequence.samples[i];
            let in_bag = matches!(s.frame.origin, Origin::Bag(_));
            frames_out.push(FrameResult {
                frame: s.frame.name.clone(),
                bag_stamp: s.frame.stamp.filter(|_| in_bag),
                predicted,
                per_frame: None,
                truth: s.truth,
                position_error: position_error(predicted.position, s.truth.position),
                rotation_error: rotation_error_deg(predicted.rotation, s.truth.rotation),
            });
            bar.inc(1);
        })?;
        let errors = |frames: &[FrameResult], f: fn(&FrameResult) -> f64| {
            frames.iter().map(f).collect::<Vec<_>>()
        };
        let summary_of = |frames: &[FrameResult]| {
            Summary::of(
                &sequence.name,
                &errors(frames, |r| r.position_error),
                &errors(frames, |r| r.rotation_error),
                sequence.unmatched,
            )
        };
        if let Some(options) = filter {
            unfiltered.push(summary_of(&frames_out));
            let mut filtered: Vec<Option<Pose>> =
                frames_out.iter().map(|f| Some(f.predicted)).collect();
            filter_with_gaps(options, &mut filtered)?;
            for (f, filtered) in frames_out.iter_mut().zip(filtered.into_iter().flatten()) {
                f.per_frame = Some(f.predicted);
                f.predicted = filtered;
                f.position_error = position_error(f.predicted.position, f.truth.position);
                f.rotation_error = rotation_error_deg(f.predicted.rotation, f.truth.rotation);
            }
        }
        let summary = summary_of(&frames_out);
        results.push(SequenceResult {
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
        filter: filter.cloned(),
        average: Summary::average(&sequences),
        unfiltered: filter.map(|_| Summary::average(&unfiltered)),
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
    let mut row = |label: &str, r: &Summary| {
        s.push_str(&format!(
            "{:<20} {:>7} {:>14.3} {:>14.3} {:>14.3} {:>14.3}\n",
            label,
            r.frames,
            r.median_position_m,
            r.median_rotation_deg,
            r.mean_position_m,
            r.mean_rotation_deg
        ));
    };
    for r in report.sequences.iter().chain([&report.average]) {
        row(&r.sequence, r);
    }
    // What the filter gained: the engine's own poses beside the filtered ones.
    if let Some(u) = &report.unfiltered {
        row("(unfiltered)", u);
    }
    let unmatched: usize = report.sequences.iter().map(|r| r.unmatched_frames).sum();
    if unmatched > 0 {
        s.push_str(&format!(
            "({unmatched} frames had no pose within the tolerance and were skipped)\n"
        ));
    }
    s
}

/// predictions.csv, errors.csv, summary.json and trajectory.png in `out` (and poses.mcap for a
/// bag), each written whole.
pub fn write_outputs(report: &Report, out: &Path) -> Result<()> {
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let write = |name: &str, bytes: &[u8]| write_atomically(&out.join(name), bytes);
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
    let per_frame: Vec<(&str, Pose)> = (all.clone())
        .filter_map(|f| Some((f.frame.as_str(), f.per_frame?)))
        .collect();
    if !per_frame.is_empty() {
        write("per_frame.csv", poses_csv(per_frame).as_bytes())?;
    }
    let json = serde_json::to_string_pretty(report).expect("serialisable");
    write("summary.json", json.as_bytes())?;
    // Bags: the poses as a bag beside them, for Foxglove or RViz.
    let bag_frames: Vec<&FrameResult> = all.clone().filter(|f| f.bag_stamp.is_some()).collect();
    if !bag_frames.is_empty() {
        let rows = |pose: fn(&FrameResult) -> Option<Pose>| -> Vec<(bag::Stamp, Pose)> {
            (bag_frames.iter())
                .filter_map(|f| Some((f.bag_stamp?, pose(f)?)))
                .collect()
        };
        let mut topics = vec![
            ("/thermalloc/ground_truth", rows(|f| Some(f.truth))),
            (
                "/thermalloc/pose",
                rows(|f| Some(f.per_frame.unwrap_or(f.predicted))),
            ),
        ];
        if report.filter.is_some() {
            topics.push((
                "/thermalloc/pose_filtered",
                rows(|f| f.per_frame.map(|_| f.predicted)),
            ));
        }
        write("poses.mcap", &bag::poses_mcap(&topics, "map")?)?;
    }
    plot_trajectories(report, &out.join("trajectory.png"), PLOT_PANEL)
}
