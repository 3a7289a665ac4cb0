//! A bag's containers: MCAP, sqlite3 storage, ROS 1; each topic's type and its messages.

use super::{bag_error, messages::Wire};
use crate::error::{Error, Result};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

pub(super) struct Message {
    pub topic: String,
    pub data: Vec<u8>,
}

/// What a bag holds: each topic's type, and its messages in log order.
pub(super) struct Contents {
    pub types: BTreeMap<String, String>,
    pub messages: Vec<Message>,
    pub wire: Wire,
    /// Where reading stopped early (a truncated chunk or record), if it did.
    pub cut: Option<Error>,
}

impl Contents {
    /// Records that reading `file` stopped early (`what`, then the count of messages kept).
    fn stop(&mut self, file: &Path, what: &str, e: impl std::fmt::Display) {
        let msg = format!("{what} after {} messages: {e}", self.messages.len());
        self.cut = Some(bag_error(file, msg));
    }
}

/// ROS 2 spells types `pkg/msg/Name`, ROS 1 `pkg/Name`.
fn plain_type(t: &str) -> String {
    t.replace("/msg/", "/")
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

pub(super) fn read_contents(path: &Path) -> Result<Contents> {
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
                all.stop(file, "reading the MCAP stopped", e);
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
                all.stop(file, "reading the bag stopped", e);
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
                    all.stop(file, "a chunk of the bag is cut short", e);
                    return Ok(());
                }
            }
        }
    }
    Ok(())
}
