//! Robot logs: ROS 2 bags (a folder with `metadata.yaml` and `.mcap` or `.db3` files, or a bare
//! `.mcap`) and ROS 1 `.bag` files. Frames come from `sensor_msgs/Image` (mono16, 16UC1,
//! mono8, 8UC1, either byte order, any row step) or `sensor_msgs/CompressedImage` (PNG) on one
//! topic; ground truth from `geometry_msgs/PoseStamped`, `PoseWithCovarianceStamped` or
//! `nav_msgs/Odometry`, by header stamp. Messages are decoded here: CDR (ROS 2, aligned,
//! either byte order) and the ROS 1 serialisation (packed, little-endian). Poses are written
//! back as an MCAP of `geometry_msgs/PoseStamped` that `ros2 bag` and Foxglove read.

mod messages;
mod storage;
mod write;

pub use write::poses_mcap;

use crate::data::frame::{indexed_path, split_indexed_path, Frame};
use crate::error::{Error, Result};
use messages::{decode_compressed, decode_image, decode_pose};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use storage::{read_contents, Contents};

const IMAGE: &str = "sensor_msgs/Image";
const COMPRESSED: &str = "sensor_msgs/CompressedImage";
const POSE_TYPES: [&str; 3] = [
    "geometry_msgs/PoseStamped",
    "geometry_msgs/PoseWithCovarianceStamped",
    "nav_msgs/Odometry",
];

/// A message's header stamp.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub struct Stamp {
    pub sec: i32,
    pub nanosec: u32,
}

impl Stamp {
    pub fn seconds(self) -> f64 {
        self.sec as f64 + self.nanosec as f64 * 1e-9
    }

    pub fn nanoseconds(self) -> i64 {
        self.sec as i64 * 1_000_000_000 + self.nanosec as i64
    }
}

fn bag_error(path: &Path, msg: String) -> Error {
    Error::Frame {
        path: path.to_path_buf(),
        msg,
    }
}

/// Whether a path is a bag: a ROS 2 bag folder, an `.mcap`, a `.db3` or a ROS 1 `.bag`.
pub fn is_bag(path: &Path) -> bool {
    if path.is_dir() {
        return path.join("metadata.yaml").is_file();
    }
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_lowercase);
    matches!(ext.as_deref(), Some("mcap" | "db3" | "bag"))
}

/// One bag's frames on its image topic: each frame or why it cannot be one, with its stamp.
pub struct BagFrames {
    pub topic: String,
    pub frames: Vec<std::result::Result<(Stamp, Frame), String>>,
}

/// Bags read so far, by (path, image topic asked for).
type Cache = HashMap<(PathBuf, Option<String>), Arc<BagFrames>>;
static BAGS: Mutex<Option<Cache>> = Mutex::new(None);

fn pick_topic(
    path: &Path,
    types: &BTreeMap<String, String>,
    asked: Option<&str>,
    accepted: &[&str],
    what: &str,
    flag: &str,
) -> Result<String> {
    let listed = || {
        let all: Vec<String> = types.iter().map(|(t, k)| format!("{t} ({k})")).collect();
        all.join(", ")
    };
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

/// A bag's frames on `topic`, if read before.
fn cached(path: &Path, topic: Option<&str>) -> Option<Arc<BagFrames>> {
    let key = (path.to_path_buf(), topic.map(str::to_string));
    let bags = BAGS.lock().unwrap_or_else(|p| p.into_inner());
    bags.as_ref()?.get(&key).cloned()
}

/// Decodes the frames of a bag's image topic from what was read of it, and keeps them.
fn decode_frames(path: &Path, contents: &Contents, topic: Option<&str>) -> Result<Arc<BagFrames>> {
    let key = (path.to_path_buf(), topic.map(str::to_string));
    let topic = pick_topic(
        path,
        &contents.types,
        topic,
        &[IMAGE, COMPRESSED],
        "image",
        "--image-topic",
    )?;
    let kind = contents.types[&topic].clone();
    let mut frames: Vec<_> = (contents.messages.iter())
        .filter(|m| m.topic == topic)
        .map(|m| match kind.as_str() {
            IMAGE => decode_image(&m.data, contents.wire),
            _ => decode_compressed(&m.data, contents.wire, path),
        })
        .collect();
    if let Some(cut) = &contents.cut {
        frames.push(Err(cut.to_string()));
    }
    if frames.is_empty() {
        return Err(bag_error(path, format!("no message on {topic}")));
    }
    let frames = Arc::new(BagFrames { topic, frames });
    (BAGS.lock().unwrap_or_else(|p| p.into_inner()))
        .get_or_insert_with(HashMap::new)
        .insert(key, frames.clone());
    Ok(frames)
}

/// The frames of a bag's image topic (the only one, unless `topic` names it), read once.
pub fn frames(path: &Path, topic: Option<&str>) -> Result<Arc<BagFrames>> {
    match cached(path, topic) {
        Some(frames) => Ok(frames),
        None => decode_frames(path, &read_contents(path)?, topic),
    }
}

/// A bag's frames as paths, `bag.mcap#0`, `bag.mcap#1`, … in log order.
pub fn frame_paths(path: &Path, topic: Option<&str>) -> Result<Vec<PathBuf>> {
    let frames = frames(path, topic)?;
    Ok((0..frames.frames.len())
        .map(|i| indexed_path(path, i))
        .collect())
}

/// `bag.mcap#3` as (bag.mcap, 3), where the path names a bag's frame.
pub fn split_frame_path(path: &Path) -> Option<(PathBuf, usize)> {
    split_indexed_path(path, is_bag)
}

/// The cached entry of a frame path from [`frame_paths`].
fn entry(path: &Path) -> Option<(Arc<BagFrames>, usize)> {
    let (file, index) = split_frame_path(path)?;
    let bags = BAGS.lock().unwrap_or_else(|p| p.into_inner());
    let (_, frames) = bags.as_ref()?.iter().find(|((p, _), _)| *p == file)?;
    Some((frames.clone(), index))
}

/// Frame `index` of a bag read by [`frame_paths`].
pub fn load_frame(path: &Path) -> Result<Frame> {
    let Some((frames, index)) = entry(path) else {
        return Err(bag_error(
            path,
            "a bag's frame path from an unread bag: give the bag itself".into(),
        ));
    };
    match frames.frames.get(index) {
        Some(Ok((_, frame))) => Ok(frame.clone()),
        Some(Err(msg)) => Err(bag_error(
            path,
            format!("{} message {index}: {msg}", frames.topic),
        )),
        None => Err(bag_error(
            path,
            format!("no frame {index} on {}", frames.topic),
        )),
    }
}

/// The header stamp of a bag frame path.
pub fn stamp(path: &Path) -> Option<Stamp> {
    let (frames, index) = entry(path)?;
    match frames.frames.get(index)? {
        Ok((stamp, _)) => Some(*stamp),
        Err(_) => None,
    }
}

/// A bag as an `eval` sequence: its frames, each with the pose on `pose_topic` (the only pose
/// topic unless named) nearest its stamp within `tolerance_s`.
pub fn sequence(
    path: &Path,
    image_topic: Option<&str>,
    pose_topic: Option<&str>,
    tolerance_s: f64,
) -> Result<crate::data::dataset::Sequence> {
    let contents = read_contents(path)?;
    let topic = pick_topic(
        path,
        &contents.types,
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
        let (stamp, pose) = decode_pose(&m.data, contents.wire, &kind)
            .map_err(|msg| bag_error(path, format!("{topic} message {i}: {msg}")))?;
        poses.push((stamp.seconds(), pose));
    }
    if poses.is_empty() {
        return Err(bag_error(path, format!("no message on {topic}")));
    }
    poses.sort_by(|a, b| a.0.total_cmp(&b.0));
    // The bag is read once for its poses and its frames.
    let frames = match cached(path, image_topic) {
        Some(frames) => frames,
        None => decode_frames(path, &contents, image_topic)?,
    };
    let timed = (frames.frames.iter().enumerate())
        .filter_map(|(i, f)| Some((f.as_ref().ok()?.0.seconds(), indexed_path(path, i))));
    let (samples, unmatched) = crate::data::dataset::match_nearest(&poses, timed, tolerance_s);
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
    Ok(crate::data::dataset::Sequence {
        name,
        root: path.to_path_buf(),
        samples,
        unmatched,
    })
}
