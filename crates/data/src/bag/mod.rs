//! Robot logs: ROS 2 bags (a folder with `metadata.yaml` and `.mcap` or `.db3` files, split
//! or not, zstd-compressed per file or per message, or a bare `.mcap`), MCAP files of either
//! profile, and ROS 1 `.bag` files. Frames come from `sensor_msgs/Image` (mono16, 16UC1,
//! mono8, 8UC1, either byte order, any row step) or `sensor_msgs/CompressedImage` (PNG, and
//! image_transport's compressedDepth PNG) on one topic; ground truth from
//! `geometry_msgs/PoseStamped`, `PoseWithCovarianceStamped` or `nav_msgs/Odometry`, by header
//! stamp. Messages are decoded here: CDR (ROS 2, aligned, either byte order) and the ROS 1
//! serialisation (packed, little-endian), whichever each MCAP channel says. Poses are written
//! back as an MCAP of `geometry_msgs/PoseStamped` that `ros2 bag` and Foxglove read.

mod mcap_read;
mod messages;
mod rosbag2;
mod storage;
mod write;

pub use crate::stamp::Stamp;
pub use messages::{decode_pose_message, Wire};
pub use storage::Locator;
pub use write::poses_mcap;

use crate::frame::Frame;
use crate::source::{indexed_name, FrameRef, Origin};
use messages::{decode_compressed, decode_image, decode_stamp};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use storage::{read_contents, read_message, Contents};
use thermalloc_core::error::{Error, Result};

const IMAGE: &str = "sensor_msgs/Image";
const COMPRESSED: &str = "sensor_msgs/CompressedImage";
pub const POSE_TYPES: [&str; 3] = [
    "geometry_msgs/PoseStamped",
    "geometry_msgs/PoseWithCovarianceStamped",
    "nav_msgs/Odometry",
];

fn bag_error(path: &Path, msg: String) -> Error {
    Error::Frame {
        path: path.to_path_buf(),
        msg,
    }
}

/// Whether a path is a bag: a ROS 2 bag folder, an `.mcap`, a `.db3` (either compressed whole,
/// `.mcap.zstd`) or a ROS 1 `.bag`.
pub fn is_bag(path: &Path) -> bool {
    if path.is_dir() {
        return path.join("metadata.yaml").is_file();
    }
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_lowercase);
    ext.as_deref() == Some("bag") || storage::is_storage_file(path)
}

/// The storage files of a folder that is not a bag (it has no `metadata.yaml`), if it holds
/// any: a ROS 2 bag whose metadata was lost, which `ros2 bag reindex` writes again.
pub fn storage_files_without_metadata(folder: &Path) -> Vec<PathBuf> {
    storage::storage_files_in(folder).unwrap_or_default()
}

/// One message of a bag's image topic: the storage file that holds it and where, so that it
/// is read alone, in this process or another.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BagMessage {
    pub storage: PathBuf,
    pub topic: String,
    /// `sensor_msgs/CompressedImage` (else `sensor_msgs/Image`).
    pub compressed: bool,
    pub wire: Wire,
    /// Its place among the topic's messages in the bag, from 0.
    pub index: usize,
    pub at: Locator,
}

fn pick_topic(
    path: &Path,
    contents: &Contents,
    asked: Option<&str>,
    accepted: &[&str],
    what: &str,
    flag: &str,
) -> Result<String> {
    let types = &contents.types;
    // Where the bag could not be read to its end, what is missing may be past that point.
    let bag_error = |path: &Path, msg: String| match &contents.cut {
        Some(Error::Frame { msg: cut, .. }) => bag_error(path, format!("{msg} ({cut})")),
        _ => bag_error(path, msg),
    };
    let listed = || {
        let mut all: Vec<String> = types.iter().map(|(t, k)| format!("{t} ({k})")).collect();
        all.extend(
            (contents.unread.iter())
                .map(|(t, (k, encoding))| format!("{t} ({k}, encoded as {encoding}: not read)")),
        );
        match all.is_empty() {
            true => "none".to_string(),
            false => all.join(", "),
        }
    };
    if let Some((topic, (kind, encoding))) = asked.and_then(|t| contents.unread.get_key_value(t)) {
        return Err(bag_error(
            path,
            format!(
                "topic {topic} ({kind}) is encoded as {encoding:?}: thermalloc reads messages \
                 encoded as cdr (ROS 2) or ros1"
            ),
        ));
    }
    let candidates: Vec<&String> = (types.iter())
        .filter(|(_, k)| accepted.contains(&k.as_str()))
        .map(|(t, _)| t)
        .collect();
    match asked {
        Some(topic) => match types.get(topic) {
            Some(k) if accepted.contains(&k.as_str()) => Ok(topic.to_string()),
            Some(k) => Err(bag_error(
                path,
                format!("topic {topic} is {k}, not {}", accepted.join(" or ")),
            )),
            None => Err(bag_error(
                path,
                format!("no topic {topic}; the bag's topics: {}", listed()),
            )),
        },
        None => match candidates[..] {
            [one] => Ok(one.clone()),
            [] => Err(bag_error(
                path,
                format!(
                    "no {what} topic ({}); the bag's topics: {}",
                    accepted.join(", "),
                    listed()
                ),
            )),
            _ => Err(bag_error(
                path,
                format!(
                    "{} {what} topics ({}): pick one with {flag}",
                    candidates.len(),
                    candidates
                        .iter()
                        .map(|t| t.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            )),
        },
    }
}

/// The frames of a bag's image topic (the only one, unless `topic` names it), in log order:
/// `run.mcap#0`, `run.mcap#1`, … each with its header stamp. A bag cut short ends with an
/// [`Origin::Unreadable`] reference naming where reading stopped.
pub fn refs(path: &Path, topic: Option<&str>) -> Result<Vec<FrameRef>> {
    image_refs(path, &read_contents(path)?, topic)
}

fn image_refs(path: &Path, contents: &Contents, topic: Option<&str>) -> Result<Vec<FrameRef>> {
    let topic = pick_topic(
        path,
        contents,
        topic,
        &[IMAGE, COMPRESSED],
        "image",
        "--image-topic",
    )?;
    let compressed = contents.types[&topic] == COMPRESSED;
    let on_topic = contents.messages.iter().filter(|m| m.topic == topic);
    let mut refs: Vec<FrameRef> = (on_topic.enumerate())
        .map(|(index, m)| FrameRef {
            origin: Origin::Bag(BagMessage {
                storage: contents.files[m.file].clone(),
                topic: topic.clone(),
                compressed,
                wire: m.wire,
                index,
                at: m.at.clone(),
            }),
            name: indexed_name(path, index),
            stamp: decode_stamp(&m.data, m.wire).ok(),
        })
        .collect();
    if let Some(cut) = &contents.cut {
        refs.push(FrameRef {
            origin: Origin::Unreadable {
                path: path.to_path_buf(),
                reason: cut.to_string(),
            },
            name: indexed_name(path, refs.len()),
            stamp: None,
        });
    }
    if refs.is_empty() {
        return Err(bag_error(path, format!("no message on {topic}")));
    }
    Ok(refs)
}

/// A serialised `sensor_msgs/Image` (or `CompressedImage`, where `compressed`) as a frame,
/// within `max_pixels`; what is wrong with it, else.
pub fn decode_image_message(
    data: &[u8],
    wire: Wire,
    compressed: bool,
    max_pixels: usize,
) -> std::result::Result<Frame, String> {
    let decoded = match compressed {
        true => decode_compressed(data, wire, max_pixels),
        false => decode_image(data, wire, max_pixels),
    };
    decoded.map(|(_, frame)| frame)
}

/// Decodes one message of an image topic, reading only it.
pub fn load(message: &BagMessage, max_pixels: usize) -> Result<Frame> {
    let mut data = read_message(&message.storage, &message.at)?;
    if message.wire == Wire::Cdr {
        // Sniffed: a reference carries no metadata, and plain CDR never looks like zstd.
        data = rosbag2::message_bytes(data, rosbag2::Compression::None).map_err(|msg| {
            let at = format!("{} message {}", message.topic, message.index);
            bag_error(&message.storage, format!("{at}: {msg}"))
        })?;
    }
    decode_image_message(&data, message.wire, message.compressed, max_pixels).map_err(|msg| {
        bag_error(
            &message.storage,
            format!("{} message {}: {msg}", message.topic, message.index),
        )
    })
}

/// A bag as an `eval` sequence: its frames, each with the pose on `pose_topic` (the only pose
/// topic unless named) nearest its stamp within `tolerance_s`.
pub fn sequence(
    path: &Path,
    image_topic: Option<&str>,
    pose_topic: Option<&str>,
    tolerance_s: f64,
) -> Result<crate::dataset::Sequence> {
    let contents = read_contents(path)?;
    let topic = pick_topic(
        path,
        &contents,
        pose_topic,
        &POSE_TYPES,
        "pose",
        "--pose-topic",
    )?;
    let kind = contents.types[&topic].clone();
    let mut poses = Vec::new();
    for (i, m) in contents
        .messages
        .iter()
        .filter(|m| m.topic == topic)
        .enumerate()
    {
        let (stamp, pose) = decode_pose_message(&m.data, m.wire, &kind)
            .map_err(|msg| bag_error(path, format!("{topic} message {i}: {msg}")))?;
        poses.push((stamp.seconds(), pose));
    }
    if poses.is_empty() {
        return Err(bag_error(path, format!("no message on {topic}")));
    }
    poses.sort_by(|a, b| a.0.total_cmp(&b.0));
    // The bag is read once for its poses and its frames.
    let frames = image_refs(path, &contents, image_topic)?;
    let timed = (frames.into_iter()).filter_map(|f| Some((f.stamp?.seconds(), f)));
    let (samples, unmatched) = crate::dataset::match_nearest(&poses, timed, tolerance_s);
    if samples.is_empty() {
        return Err(bag_error(
            path,
            format!("no frame has a pose on {topic} within {tolerance_s} s"),
        ));
    }
    let name = path
        .file_stem()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    Ok(crate::dataset::Sequence {
        name,
        root: path.to_path_buf(),
        samples,
        unmatched,
    })
}
