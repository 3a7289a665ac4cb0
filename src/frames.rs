//! `thermalloc frames`: the frames the inputs hold, as the engine reads them: one line each
//! (index, name, size, bit depth, stamp), and with `--out` each frame's pixels as a PNG of its
//! own bit depth, so that what a recording or a bag gives can be seen and checked against
//! another decoder.

use std::path::PathBuf;
use thermalloc::data::frame::Pixels;
use thermalloc::data::{open, OpenOptions};
use thermalloc::FrameFile;

#[derive(clap::Args)]
pub struct Args {
    /// A folder to write each frame to, as `000000.png`, `000001.png`, … (raw counts).
    #[arg(long)]
    out: Option<PathBuf>,
    /// A bag's image topic (default: its only image topic).
    #[arg(long)]
    image_topic: Option<String>,
    /// The most pixels a frame may have (its header is checked before its pixels are read).
    #[arg(long, default_value_t = thermalloc::data::frame::DEFAULT_MAX_PIXELS)]
    max_pixels: usize,
    /// Frame files, FLIR recordings, radiometric JPEGs, bags, or folders of frames.
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
}

pub fn run(a: Args) -> thermalloc::Result<()> {
    let options = OpenOptions {
        image_topic: a.image_topic.clone(),
    };
    let refs = open(&a.inputs, &options)?;
    if let Some(out) = &a.out {
        std::fs::create_dir_all(out).map_err(|e| thermalloc::Error::io(out, e))?;
    }
    println!("index,frame,width,height,bits,stamp");
    for (index, r) in refs.iter().enumerate() {
        let frame = r.load_within(a.max_pixels)?;
        let bits = match frame.pixels {
            Pixels::Eight(_) => 8,
            Pixels::Sixteen(_) => 16,
        };
        let stamp = r.stamp.map(|s| format!("{:.9}", s.seconds()));
        println!(
            "{index},{},{},{},{bits},{}",
            r.name,
            frame.width,
            frame.height,
            stamp.unwrap_or_default()
        );
        if let Some(out) = &a.out {
            frame.save(&out.join(format!("{index:06}.png")))?;
        }
    }
    Ok(())
}
