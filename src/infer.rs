//! `thermalloc infer`: the pose of each frame as CSV.

use crate::engine_args::EngineArgs;
use crate::filter_args::FilterArgs;
use std::io::Write;
use std::path::PathBuf;
use thermalloc::data::{open, OpenOptions, Posed};
use thermalloc::files::write_atomically;
use thermalloc::pose::filter::filter_with_gaps;
use thermalloc::Engine;

#[derive(Clone, Copy, clap::ValueEnum)]
enum Format {
    /// `frame,x,y,z,qw,qx,qy,qz` with a header.
    Csv,
    /// A TUM trajectory, `timestamp tx ty tz qx qy qz qw`: timestamps from the frame names
    /// where they are numbers, else the frame's index.
    Tum,
}

#[derive(clap::Args)]
pub struct Args {
    #[arg(long)]
    weights: PathBuf,
    #[command(flatten)]
    engine: EngineArgs,
    #[command(flatten)]
    filter: FilterArgs,
    /// Write the CSV here instead of standard output (atomically: a temporary file renamed); a
    /// path ending in .mcap gets a ROS 2 MCAP of geometry_msgs/PoseStamped instead.
    #[arg(long)]
    out: Option<PathBuf>,
    /// A bag's image topic (default: its only sensor_msgs/Image or CompressedImage topic).
    #[arg(long)]
    image_topic: Option<String>,
    /// With --out FILE.mcap: the poses' topic.
    #[arg(long, default_value = "/thermalloc/pose")]
    pose_out_topic: String,
    /// With --out FILE.mcap: the poses' frame_id.
    #[arg(long, default_value = "map")]
    frame_id: String,
    /// Report a frame that cannot be read and go on without it, instead of stopping.
    #[arg(long)]
    keep_going: bool,
    #[arg(long, value_enum, default_value = "csv")]
    format: Format,
    /// PNG or TIFF frames, FLIR .fff, .seq or .csq recordings (every frame, in order) and
    /// radiometric .jpg files, bags, or directories of frames (taken in name order).
    #[arg(required = true)]
    frames: Vec<PathBuf>,
}

pub fn run(a: Args) -> thermalloc::Result<()> {
    let options = OpenOptions {
        image_topic: a.image_topic.clone(),
    };
    let refs = open(&a.frames, &options)?;
    let mut engine = Engine::new(&a.weights, &a.engine.options()?.for_job(refs.len()))?;
    let filter = a.filter.options(&engine.model().config)?;
    eprintln!(
        "thermalloc: {} frames on {}",
        refs.len(),
        engine.device_name()
    );
    let start = std::time::Instant::now();
    let mut poses = vec![None; refs.len()];
    let mut skipped = 0;
    let mut skip = |_: usize, e: thermalloc::Error| {
        eprintln!("thermalloc: skipped: {e}");
        skipped += 1;
    };
    let skip: Option<&mut dyn FnMut(usize, thermalloc::Error)> = a.keep_going.then_some(&mut skip);
    engine.infer_refs(&refs, skip, |i, pose| poses[i] = Some(pose))?;
    let secs = start.elapsed().as_secs_f64();
    let done = refs.len() - skipped;
    eprintln!(
        "thermalloc: {:.1} ms per frame ({done} frames, {:.2} s, decoding included){}",
        1e3 * secs / done.max(1) as f64,
        secs,
        if skipped > 0 {
            format!("; {skipped} bad frames skipped")
        } else {
            String::new()
        }
    );
    if done == 0 && !refs.is_empty() {
        return Err(thermalloc::Error::Invalid(format!(
            "every frame ({skipped}) was skipped: none could be read (the reasons are above), \
             so no poses were written"
        )));
    }
    if let Some(options) = &filter {
        // Frames in order, a skipped one a gap.
        filter_with_gaps(options, &mut poses)?;
    }
    let posed = Posed::new(&refs, &poses)?;
    let to_mcap = (a.out.as_ref()).is_some_and(|p| p.extension().is_some_and(|e| e == "mcap"));
    if to_mcap {
        let bytes = posed.mcap(&a.pose_out_topic, &a.frame_id)?;
        return write_atomically(a.out.as_ref().expect("checked"), &bytes);
    }
    let text = match a.format {
        Format::Csv => posed.csv(),
        Format::Tum => posed.tum(),
    };
    match &a.out {
        Some(path) => write_atomically(path, text.as_bytes()),
        None => std::io::stdout()
            .write_all(text.as_bytes())
            .map_err(|e| thermalloc::Error::Invalid(format!("standard output: {e}"))),
    }
}
