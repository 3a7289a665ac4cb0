//! Robot logs: ROS 2 bags (a folder with `metadata.yaml` and `.mcap` or `.db3` files, or a bare
//! `.mcap`) and ROS 1 `.bag` files. Frames come from `sensor_msgs/Image` (mono16, 16UC1,
//! mono8, 8UC1, either byte order, any row step) or `sensor_msgs/CompressedImage` (PNG) on one
//! topic; ground truth from `geometry_msgs/PoseStamped`, `PoseWithCovarianceStamped` or
//! `nav_msgs/Odometry`, by header stamp. Messages are decoded here: CDR (ROS 2, aligned,
//! either byte order) and the ROS 1 serialisation (packed, little-endian). Poses are written
//! back as an MCAP of `geometry_msgs/PoseStamped` that `ros2 bag` and Foxglove read.

use crate::data::frame::Frame;
use crate::error::{Error, Result};
use crate::pose::{unit_w_positive_f32, Pose};
use glam::{DQuat, Vec3};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

const IMAGE: &str = "sensor_msgs/Image";
const COMPRESSED: &str = "sensor_msgs/CompressedImage";
const POSE_TYPES: [&str; 3] = [
    "geometry_msgs/PoseStamped",
    "geometry_msgs/PoseWithCovarianceStamped",
    "nav_msgs/Odometry",
];
const ENCODINGS: &str = "mono16, 16UC1, mono8, 8UC1";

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

#[derive(Clone, Copy, PartialEq, Eq)]
enum Wire {
    Cdr,
    Ros1,
}

struct Message {
    topic: String,
    data: Vec<u8>,
}

/// What a bag holds: each topic's type, and its messages in log order.
struct Contents {
    types: BTreeMap<String, String>,
    messages: Vec<Message>,
    wire: Wire,
    /// Where reading stopped early (a truncated chunk or record), if it did.
    cut: Option<Error>,
}

fn bag_error(path: &Path, msg: String) -> Error {
    Error::Frame {
        path: path.to_path_buf(),
        msg,
    }
}

/// ROS 2 spells types `pkg/msg/Name`, ROS 1 `pkg/Name`.
fn plain_type(t: &str) -> String {
    t.replace("/msg/", "/")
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

/// The storage files of a bag, in name order.
fn storage_files(path: &Path) -> Result<Vec<PathBuf>> {
    if !path.is_dir() {
        return Ok(vec![path.to_path_buf()]);
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(path)
        .map_err(|e| Error::io(path, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let ext = p.extension().and_then(|e| e.to_str());
            matches!(ext, Some("mcap" | "db3"))
        })
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(bag_error(
            path,
            "a ROS 2 bag folder with no .mcap or .db3 file".into(),
        ));
    }
    Ok(files)
}

fn read_contents(path: &Path) -> Result<Contents> {
    let mut all = Contents {
        types: BTreeMap::new(),
        messages: Vec::new(),
        wire: Wire::Cdr,
        cut: None,
    };
    for file in storage_files(path)? {
        let ext = file.extension().and_then(|e| e.to_str()).unwrap_or("");
        match ext.to_lowercase().as_str() {
            "mcap" => read_mcap(&file, &mut all)?,
            "db3" => read_sqlite(&file, &mut all)?,
            _ => {
                all.wire = Wire::Ros1;
                read_ros1(&file, &mut all)?;
            }
        }
    }
    Ok(all)
}

fn read_mcap(file: &Path, all: &mut Contents) -> Result<()> {
    let bytes = std::fs::read(file).map_err(|e| Error::io(file, e))?;
    let stream = mcap::MessageStream::new(&bytes)
        .map_err(|e| bag_error(file, format!("not an MCAP file: {e}")))?;
    for message in stream {
        let message = match message {
            Ok(m) => m,
            Err(e) => {
                // A truncated or unreadable chunk: the messages before it are kept.
                let msg = format!(
                    "reading the MCAP stopped after {} messages: {e}",
                    all.messages.len()
                );
                all.cut = Some(bag_error(file, msg));
                return Ok(());
            }
        };
        let channel = &message.channel;
        if channel.message_encoding != "cdr" {
            continue;
        }
        let schema = channel
            .schema
            .as_ref()
            .map(|s| s.name.as_str())
            .unwrap_or("");
        all.types
            .entry(channel.topic.clone())
            .or_insert_with(|| plain_type(schema));
        all.messages.push(Message {
            topic: channel.topic.clone(),
            data: message.data.into_owned(),
        });
    }
    Ok(())
}

fn read_sqlite(file: &Path, all: &mut Contents) -> Result<()> {
    let sql = |e: rusqlite::Error| bag_error(file, format!("sqlite3 storage: {e}"));
    let db =
        rusqlite::Connection::open_with_flags(file, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY)
            .map_err(sql)?;
    let mut topics = HashMap::new();
    let mut query = db
        .prepare("SELECT id, name, type FROM topics")
        .map_err(sql)?;
    let rows = query
        .query_map([], |r| {
            Ok((
                r.get::<_, i64>(0)?,
                r.get::<_, String>(1)?,
                r.get::<_, String>(2)?,
            ))
        })
        .map_err(sql)?;
    for row in rows {
        let (id, name, kind) = row.map_err(sql)?;
        all.types.insert(name.clone(), plain_type(&kind));
        topics.insert(id, name);
    }
    let mut query = db
        .prepare("SELECT topic_id, data FROM messages ORDER BY timestamp, id")
        .map_err(sql)?;
    let rows = query
        .query_map([], |r| Ok((r.get::<_, i64>(0)?, r.get::<_, Vec<u8>>(1)?)))
        .map_err(sql)?;
    for row in rows {
        let (topic_id, data) = row.map_err(sql)?;
        if let Some(topic) = topics.get(&topic_id) {
            all.messages.push(Message {
                topic: topic.clone(),
                data,
            });
        }
    }
    Ok(())
}

/// The `index_pos` field of a ROS 1 bag's header record: where its index begins.
fn ros1_index_pos(head: &[u8]) -> Option<u64> {
    let rest = head.strip_prefix(b"#ROSBAG V2.0\n")?;
    let header_len = u32::from_le_bytes(rest.get(..4)?.try_into().ok()?) as usize;
    let mut fields = rest.get(4..4 + header_len)?;
    while fields.len() >= 4 {
        let n = u32::from_le_bytes(fields[..4].try_into().ok()?) as usize;
        let field = fields.get(4..4 + n)?;
        if let Some(value) = field.strip_prefix(b"index_pos=") {
            return Some(u64::from_le_bytes(value.get(..8)?.try_into().ok()?));
        }
        fields = &fields[4 + n..];
    }
    None
}

fn read_ros1(file: &Path, all: &mut Contents) -> Result<()> {
    use rosbag::{ChunkRecord, MessageRecord, RosBag};
    // The rosbag crate slices up to the index without checking it is there: a bag cut short
    // (or never closed) is refused first, by name.
    let mut head = Vec::new();
    let len = std::fs::metadata(file)
        .map_err(|e| Error::io(file, e))?
        .len();
    std::io::Read::read_to_end(
        &mut std::io::Read::take(
            std::fs::File::open(file).map_err(|e| Error::io(file, e))?,
            4096,
        ),
        &mut head,
    )
    .map_err(|e| Error::io(file, e))?;
    match ros1_index_pos(&head) {
        Some(at) if at > 0 && at <= len => {}
        Some(at) => {
            return Err(bag_error(
                file,
                format!(
                    "a ROS 1 bag cut short or never closed: its index is at byte offset {at}, \
                     {len} bytes are there (`rosbag reindex` rebuilds it)"
                ),
            ))
        }
        None => {
            return Err(bag_error(
                file,
                "not a ROS 1 bag (no #ROSBAG V2.0 header)".into(),
            ))
        }
    }
    let bag = RosBag::new(file).map_err(|e| bag_error(file, format!("not a ROS 1 bag: {e}")))?;
    let mut connections: HashMap<u32, String> = HashMap::new();
    for record in bag.chunk_records() {
        let chunk = match record {
            Ok(ChunkRecord::Chunk(chunk)) => chunk,
            Ok(ChunkRecord::IndexData(_)) => continue,
            Err(e) => {
                let msg = format!(
                    "reading the bag stopped after {} messages: {e}",
                    all.messages.len()
                );
                all.cut = Some(bag_error(file, msg));
                return Ok(());
            }
        };
        for message in chunk.messages() {
            match message {
                Ok(MessageRecord::Connection(c)) => {
                    all.types.insert(c.topic.to_string(), plain_type(c.tp));
                    connections.insert(c.id, c.topic.to_string());
                }
                Ok(MessageRecord::MessageData(m)) => {
                    if let Some(topic) = connections.get(&m.conn_id) {
                        all.messages.push(Message {
                            topic: topic.clone(),
                            data: m.data.to_vec(),
                        });
                    }
                }
                Err(e) => {
                    let msg = format!(
                        "a chunk of the bag is cut short after {} messages: {e}",
                        all.messages.len()
                    );
                    all.cut = Some(bag_error(file, msg));
                    return Ok(());
                }
            }
        }
    }
    Ok(())
}

/// Reads a serialised message: CDR (aligned to each field's size from the end of the 4-byte
/// encapsulation header, in its byte order) or ROS 1 (packed, little-endian).
struct Fields<'a> {
    data: &'a [u8],
    at: usize,
    wire: Wire,
    little: bool,
}

impl<'a> Fields<'a> {
    fn new(data: &'a [u8], wire: Wire) -> std::result::Result<Fields<'a>, String> {
        match wire {
            Wire::Ros1 => Ok(Fields {
                data,
                at: 0,
                wire,
                little: true,
            }),
            Wire::Cdr => {
                if data.len() < 4 {
                    return Err("a CDR message shorter than its 4-byte header".into());
                }
                let little = match data[1] {
                    0 => false,
                    1 => true,
                    other => {
                        return Err(format!(
                            "CDR encapsulation {other}: plain CDR (0 or 1) was expected"
                        ))
                    }
                };
                Ok(Fields {
                    data,
                    at: 4,
                    wire,
                    little,
                })
            }
        }
    }

    fn take(&mut self, n: usize, align: usize) -> std::result::Result<&'a [u8], String> {
        if self.wire == Wire::Cdr {
            let offset = self.at - 4;
            self.at = 4 + offset.div_ceil(align) * align;
        }
        let end = self
            .at
            .checked_add(n)
            .filter(|&e| e <= self.data.len())
            .ok_or_else(|| {
                format!(
                    "the message is cut short: {n} bytes wanted at byte {} of {}",
                    self.at,
                    self.data.len()
                )
            })?;
        let bytes = &self.data[self.at..end];
        self.at = end;
        Ok(bytes)
    }

    fn u8(&mut self) -> std::result::Result<u8, String> {
        Ok(self.take(1, 1)?[0])
    }

    fn u32(&mut self) -> std::result::Result<u32, String> {
        let b: [u8; 4] = self.take(4, 4)?.try_into().expect("4 bytes");
        Ok(if self.little {
            u32::from_le_bytes(b)
        } else {
            u32::from_be_bytes(b)
        })
    }

    fn f64(&mut self) -> std::result::Result<f64, String> {
        let b: [u8; 8] = self.take(8, 8)?.try_into().expect("8 bytes");
        Ok(if self.little {
            f64::from_le_bytes(b)
        } else {
            f64::from_be_bytes(b)
        })
    }

    fn bytes(&mut self) -> std::result::Result<&'a [u8], String> {
        let n = self.u32()? as usize;
        self.take(n, 1)
    }

    fn string(&mut self) -> std::result::Result<String, String> {
        let mut b = self.bytes()?;
        if self.wire == Wire::Cdr {
            // CDR strings count and carry their NUL.
            b = b.strip_suffix(&[0]).unwrap_or(b);
        }
        Ok(String::from_utf8_lossy(b).into_owned())
    }

    /// `std_msgs/Header`: its stamp and frame_id (ROS 1's has a `seq` first).
    fn header(&mut self) -> std::result::Result<(Stamp, String), String> {
        if self.wire == Wire::Ros1 {
            self.u32()?;
        }
        let sec = self.u32()? as i32;
        let nanosec = self.u32()?;
        Ok((Stamp { sec, nanosec }, self.string()?))
    }

    /// `geometry_msgs/Pose`: position, then orientation x, y, z, w.
    fn pose(&mut self) -> std::result::Result<Pose, String> {
        let v: Vec<f64> = (0..7)
            .map(|_| self.f64())
            .collect::<std::result::Result<_, _>>()?;
        let q = DQuat::from_xyzw(v[3], v[4], v[5], v[6]);
        Ok(Pose {
            position: Vec3::new(v[0] as f32, v[1] as f32, v[2] as f32),
            rotation: unit_w_positive_f32(q),
        })
    }
}

/// A `sensor_msgs/Image` as a frame.
fn decode_image(data: &[u8], wire: Wire) -> std::result::Result<(Stamp, Frame), String> {
    let mut f = Fields::new(data, wire)?;
    let (stamp, _) = f.header()?;
    let height = f.u32()? as usize;
    let width = f.u32()? as usize;
    let encoding = f.string()?;
    let big_endian = f.u8()? != 0;
    let step = f.u32()? as usize;
    let pixels = f.bytes()?;
    let bytes_per_pixel = match encoding.as_str() {
        "mono16" | "16UC1" => 2,
        "mono8" | "8UC1" => 1,
        other => {
            return Err(format!(
                "an image of encoding {other:?}: a single-channel thermal image ({ENCODINGS}) \
                 was expected"
            ))
        }
    };
    if step < width * bytes_per_pixel || pixels.len() < step * height {
        return Err(format!(
            "a {width}×{height} {encoding} image with step {step} holds {} bytes of pixels: \
             the step must be at least width × {bytes_per_pixel} and the data step × height",
            pixels.len()
        ));
    }
    let rows = (0..height).map(|y| &pixels[y * step..][..width * bytes_per_pixel]);
    let frame = match bytes_per_pixel {
        2 => {
            let values = rows
                .flat_map(|r| r.chunks_exact(2))
                .map(|b| match big_endian {
                    true => u16::from_be_bytes([b[0], b[1]]),
                    false => u16::from_le_bytes([b[0], b[1]]),
                })
                .collect();
            Frame::from_u16(width, height, values)
        }
        _ => Frame::from_u8(width, height, rows.flatten().copied().collect()),
    };
    Ok((stamp, frame.map_err(|e| e.to_string())?))
}

/// A `sensor_msgs/CompressedImage` (PNG) as a frame.
fn decode_compressed(
    data: &[u8],
    wire: Wire,
    origin: &Path,
) -> std::result::Result<(Stamp, Frame), String> {
    let mut f = Fields::new(data, wire)?;
    let (stamp, _) = f.header()?;
    let format = f.string()?;
    let bytes = f.bytes()?;
    if !format.to_lowercase().contains("png") {
        return Err(format!(
            "a CompressedImage of format {format:?}: PNG (8- or 16-bit) is the one accepted"
        ));
    }
    let frame = Frame::decode(bytes, origin).map_err(|e| e.to_string())?;
    Ok((stamp, frame))
}

/// A pose message of one of [`POSE_TYPES`], by its header stamp.
fn decode_pose(data: &[u8], wire: Wire, kind: &str) -> std::result::Result<(Stamp, Pose), String> {
    let mut f = Fields::new(data, wire)?;
    let (stamp, _) = f.header()?;
    if kind == "nav_msgs/Odometry" {
        f.string()?; // child_frame_id
    }
    Ok((stamp, f.pose()?))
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

/// The frames of a bag's image topic (the only one, unless `topic` names it), read once.
pub fn frames(path: &Path, topic: Option<&str>) -> Result<Arc<BagFrames>> {
    let key = (path.to_path_buf(), topic.map(str::to_string));
    if let Some(known) = (BAGS.lock().unwrap_or_else(|p| p.into_inner()))
        .get_or_insert_with(HashMap::new)
        .get(&key)
    {
        return Ok(known.clone());
    }
    let contents = read_contents(path)?;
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
    if let Some(cut) = contents.cut {
        frames.push(Err(cut.to_string()));
    }
    let frames = Arc::new(BagFrames { topic, frames });
    (BAGS.lock().unwrap_or_else(|p| p.into_inner()))
        .get_or_insert_with(HashMap::new)
        .insert(key, frames.clone());
    Ok(frames)
}

/// A bag's frames as paths, `bag.mcap#0`, `bag.mcap#1`, … in log order.
pub fn frame_paths(path: &Path, topic: Option<&str>) -> Result<Vec<PathBuf>> {
    let frames = frames(path, topic)?;
    if frames.frames.is_empty() {
        return Err(bag_error(path, format!("no message on {}", frames.topic)));
    }
    Ok((0..frames.frames.len()).map(|i| indexed(path, i)).collect())
}

fn indexed(path: &Path, i: usize) -> PathBuf {
    let mut name = path.as_os_str().to_os_string();
    name.push(format!("#{i}"));
    PathBuf::from(name)
}

/// `bag.mcap#3` as (bag.mcap, 3), where the path names a bag's frame.
pub fn split_frame_path(path: &Path) -> Option<(PathBuf, usize)> {
    let (file, index) = path.to_str()?.rsplit_once('#')?;
    let file = Path::new(file);
    (is_bag(file) && !path.exists()).then_some(())?;
    Some((file.to_path_buf(), index.parse().ok()?))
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
    let frames = frame_paths(path, image_topic)?;
    let timed = frames
        .into_iter()
        .filter_map(|f| Some((stamp(&f)?.seconds(), f)));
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

/// The ROS 2 definition of `geometry_msgs/msg/PoseStamped` with its dependencies, as MCAP's
/// `ros2msg` schema encoding carries it.
const POSE_STAMPED_SCHEMA: &str = "std_msgs/Header header
geometry_msgs/Pose pose
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
================================================================================
MSG: geometry_msgs/Pose
Point position
Quaternion orientation
================================================================================
MSG: geometry_msgs/Point
float64 x
float64 y
float64 z
================================================================================
MSG: geometry_msgs/Quaternion
float64 x 0
float64 y 0
float64 z 0
float64 w 1
";

/// A `geometry_msgs/PoseStamped` in little-endian CDR.
fn pose_stamped_cdr(stamp: Stamp, frame_id: &str, pose: &Pose) -> Vec<u8> {
    let mut out = vec![0, 1, 0, 0];
    out.extend(stamp.sec.to_le_bytes());
    out.extend(stamp.nanosec.to_le_bytes());
    out.extend((frame_id.len() as u32 + 1).to_le_bytes());
    out.extend(frame_id.as_bytes());
    out.push(0);
    while (out.len() - 4) % 8 != 0 {
        out.push(0);
    }
    let (p, q) = (pose.position, pose.rotation);
    for v in [p.x, p.y, p.z, q.x, q.y, q.z, q.w] {
        out.extend((v as f64).to_le_bytes());
    }
    out
}

/// Poses as an MCAP (profile `ros2`) of `geometry_msgs/msg/PoseStamped`, a topic each, each
/// pose with its stamp (also its log time) and `frame_id`.
pub fn poses_mcap(topics: &[(&str, Vec<(Stamp, Pose)>)], frame_id: &str) -> Result<Vec<u8>> {
    let failed = |e: mcap::McapError| Error::Invalid(format!("writing the MCAP: {e}"));
    let mut bytes = std::io::Cursor::new(Vec::new());
    {
        let mut w = mcap::WriteOptions::new()
            .profile("ros2")
            .create(&mut bytes)
            .map_err(failed)?;
        let schema = w
            .add_schema(
                "geometry_msgs/msg/PoseStamped",
                "ros2msg",
                POSE_STAMPED_SCHEMA.as_bytes(),
            )
            .map_err(failed)?;
        for (topic, rows) in topics {
            let channel = w
                .add_channel(schema, topic, "cdr", &BTreeMap::new())
                .map_err(failed)?;
            for (i, (stamp, pose)) in rows.iter().enumerate() {
                let time = stamp.nanoseconds().max(0) as u64;
                let header = mcap::records::MessageHeader {
                    channel_id: channel,
                    sequence: i as u32,
                    log_time: time,
                    publish_time: time,
                };
                w.write_to_known_channel(&header, &pose_stamped_cdr(*stamp, frame_id, pose))
                    .map_err(failed)?;
            }
        }
        w.finish().map_err(failed)?;
    }
    Ok(bytes.into_inner())
}
