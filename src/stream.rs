//! `thermalloc stream`: poses of a live raw camera stream (stdin, a file or a FIFO), one line
//! per frame, flushed as each is computed.

use crate::engine_args::EngineArgs;
use crate::filter_args::FilterArgs;
use std::io::{Read, Write};
use std::path::PathBuf;
use std::time::Instant;
use thermalloc::data::bag;
use thermalloc::data::frame::{is_frame_file, synthetic_frame};
use thermalloc::data::raw::{PixelFormat, RawFrames};
use thermalloc::data::{open, OpenOptions};
use thermalloc::files::write_atomically;
use thermalloc::{Engine, Error, Frame, Result, Stream, StreamOptions, StreamPose, StreamStats};

#[derive(Clone, Copy, clap::ValueEnum)]
enum Format {
    /// `frame,x,y,z,qw,qx,qy,qz` with a header; frame is the frame's index.
    Csv,
    /// A TUM trajectory, `timestamp tx ty tz qx qy qz qw`, the frame's index as its timestamp.
    Tum,
    /// One JSON object a line, with `latency_ms` (capture to pose), `queued_ms` (capture to its
    /// batch's start), `dropped_before` and `batch`.
    Jsonl,
}

#[derive(clap::Args)]
pub struct Args {
    #[arg(long)]
    weights: PathBuf,
    /// A raw stream's frame width (a bag or recording gives its own).
    #[arg(long)]
    width: Option<usize>,
    /// A raw stream's frame height.
    #[arg(long)]
    height: Option<usize>,
    /// gray16le (16-bit counts, little-endian) or gray8.
    #[arg(long, default_value = "gray16le")]
    pix_fmt: PixelFormat,
    /// A raw stream from a file or FIFO (`-`: standard input), or a ROS bag or FLIR recording
    /// replayed frame by frame.
    #[arg(long, default_value = "-")]
    input: PathBuf,
    /// A bag's image topic (default: its only image topic).
    #[arg(long)]
    image_topic: Option<String>,
    #[arg(long, value_enum, default_value = "csv")]
    format: Format,
    #[command(flatten)]
    engine: EngineArgs,
    /// Frames per micro-batch at most (default: the engine's batch, as the adapter allows).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
    max_batch: Option<u32>,
    /// Behind the camera, skip the oldest waiting frames (counted) instead of posing them all.
    #[arg(long)]
    drop_when_behind: bool,
    #[command(flatten)]
    filter: FilterArgs,
    /// At the end, print frames, drops, frames/s, latency p50/p90/p99 and the batch sizes.
    #[arg(long)]
    stats: bool,
    /// Also write the poses, at the end, as a ROS 2 MCAP of geometry_msgs/PoseStamped (each
    /// stamped with a bag frame's header stamp, else its capture time).
    #[arg(long, value_name = "FILE.mcap")]
    out: Option<PathBuf>,
    /// With --out: the poses' topic.
    #[arg(long, default_value = "/thermalloc/pose")]
    pose_out_topic: String,
    /// With --out: the poses' frame_id.
    #[arg(long, default_value = "map")]
    frame_id: String,
}

fn line(format: Format, p: &StreamPose) -> String {
    let [x, y, z, qw, qx, qy, qz] = p.pose.to_array();
    match format {
        Format::Csv => format!("{},{x},{y},{z},{qw},{qx},{qy},{qz}\n", p.frame),
        Format::Tum => format!("{} {x} {y} {z} {qx} {qy} {qz} {qw}\n", p.frame),
        Format::Jsonl => {
            let o = serde_json::json!({
                "frame": p.frame, "x": x, "y": y, "z": z,
                "qw": qw, "qx": qx, "qy": qy, "qz": qz,
                "latency_ms": p.latency.as_secs_f64() * 1e3,
                "queued_ms": p.queued.as_secs_f64() * 1e3,
                "dropped_before": p.dropped_before,
                "batch": p.batch,
            });
            format!("{o}\n")
        }
    }
}

/// The end-of-stream report `--stats` prints (and `bench --stream`).
pub fn render_stats(stats: &StreamStats, device: &str) -> String {
    let batches: Vec<String> = (stats.batches.iter())
        .map(|(size, n)| format!("{n}×{size}"))
        .collect();
    format!(
        "{} frames posed, {} dropped, {:.2} frames/s on {device}; latency p50 {:.1} ms, p90 \
         {:.1} ms, p99 {:.1} ms; batches (count×size): {}",
        stats.frames,
        stats.dropped,
        stats.frames_per_second(),
        stats.latency_percentile_ms(50.0),
        stats.latency_percentile_ms(90.0),
        stats.latency_percentile_ms(99.0),
        batches.join(" ")
    )
}

/// The frames to stream, a description of them, one frame of their size to warm up on, and a
/// bag's header stamps.
type Source = (
    Box<dyn Iterator<Item = Result<Frame>> + Send>,
    String,
    Frame,
    Vec<Option<bag::Stamp>>,
);

/// A bag, a FLIR recording, frame files or a folder of them, replayed frame by frame; else a
/// raw stream.
fn source(a: &Args) -> Result<Source> {
    if bag::is_bag(&a.input) || is_frame_file(&a.input) || a.input.is_dir() {
        let options = OpenOptions {
            image_topic: a.image_topic.clone(),
        };
        let refs = open(std::slice::from_ref(&a.input), &options)?;
        let max_pixels = a.engine.max_pixels;
        let first = refs.iter().find_map(|r| r.load_within(max_pixels).ok());
        let first = first
            .ok_or_else(|| Error::Invalid(format!("{}: no readable frame", a.input.display())))?;
        let what = format!("the frames of {}", a.input.display());
        let stamps = refs.iter().map(|r| r.stamp).collect();
        let frames = refs.into_iter().map(move |r| r.load_within(max_pixels));
        return Ok((Box::new(frames), what, first, stamps));
    }
    let (Some(width), Some(height)) = (a.width, a.height) else {
        return Err(Error::Invalid(
            "a raw stream needs --width and --height (its frames' size)".into(),
        ));
    };
    thermalloc::data::frame::check_budget(&a.input, width, height, a.engine.max_pixels)?;
    let (input, origin): (Box<dyn Read + Send>, String) = match a.input.to_str() {
        Some("-") => (Box::new(std::io::stdin()), "standard input".into()),
        _ => {
            let f = std::fs::File::open(&a.input).map_err(|e| Error::io(&a.input, e))?;
            (Box::new(f), a.input.display().to_string())
        }
    };
    let frames = RawFrames::new(input, &origin, width, height, a.pix_fmt)?;
    let what = format!("{width}×{height} {} frames from {origin}", a.pix_fmt.name());
    let sixteen_bit = a.pix_fmt == PixelFormat::Gray16le;
    let warm_up = synthetic_frame(width, height, sixteen_bit, 0);
    Ok((Box::new(frames), what, warm_up, Vec::new()))
}

/// The wall-clock time a frame was captured, from its latency now.
fn captured_at(latency: std::time::Duration) -> bag::Stamp {
    let now = std::time::SystemTime::now();
    let t = (now.checked_sub(latency).unwrap_or(now))
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default();
    bag::Stamp {
        sec: t.as_secs() as i32,
        nanosec: t.subsec_nanos(),
    }
}

pub fn run(a: Args) -> Result<()> {
    let (frames, what, warm_up, stamps) = source(&a)?;
    let mut engine = Engine::new(&a.weights, &a.engine.options()?)?;
    // One frame of the stream's size first, so the camera's first frame does not pay for the
    // first submission (llvmpipe: 0.46 s against 0.17 s after, the tiny model).
    engine.infer(&[warm_up])?;
    let device = engine.device_name();
    let options = StreamOptions {
        max_batch: a.max_batch.map(|b| b as usize),
        drop_when_behind: a.drop_when_behind,
        filter: a.filter.options(&engine.model().config)?,
    };
    eprintln!("thermalloc: streaming {what} on {device}");
    let mut stream = Stream::new(engine, options)?;
    let feeder = stream.feeder()?;
    stream.close();
    // The reader stamps each frame as its last byte arrives: latency is capture to pose.
    let reader = std::thread::spawn(move || -> Result<()> {
        for frame in frames {
            let frame = frame?;
            feeder.push_captured(frame, Instant::now())?;
        }
        Ok(())
    });
    let out_error = |e: std::io::Error| Error::Invalid(format!("standard output: {e}"));
    let mut out = std::io::stdout().lock();
    match a.format {
        Format::Csv => writeln!(out, "frame,x,y,z,qw,qx,qy,qz").map_err(out_error)?,
        Format::Tum => writeln!(out, "# timestamp tx ty tz qx qy qz qw").map_err(out_error)?,
        Format::Jsonl => {}
    }
    out.flush().map_err(out_error)?;
    let mut posed = Vec::new();
    while let Some(pose) = stream.pull() {
        let pose = pose?;
        out.write_all(line(a.format, &pose).as_bytes())
            .and_then(|()| out.flush())
            .map_err(out_error)?;
        if a.out.is_some() {
            let stamp = match stamps.get(pose.frame as usize) {
                Some(Some(stamp)) => *stamp,
                _ => captured_at(pose.latency),
            };
            posed.push((stamp, pose.pose));
        }
    }
    if let Some(path) = &a.out {
        let bytes = bag::poses_mcap(&[(a.pose_out_topic.as_str(), posed)], &a.frame_id)?;
        write_atomically(path, &bytes)?;
    }
    let read = reader
        .join()
        .map_err(|_| Error::Invalid("the stream's reader thread panicked".into()))?;
    let (_, stats) = stream.finish()?;
    if a.stats {
        eprintln!("thermalloc: {}", render_stats(&stats, &device));
    }
    read
}
