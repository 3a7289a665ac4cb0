//! A bag's containers: MCAP, sqlite3 storage, ROS 1; each topic's type and its messages, each
//! message with where it is in its storage file, so that it can be read again alone.

use super::rosbag2::{self, decompressed, inner_name, is_compressed_file, Compression};
use super::{bag_error, messages::Wire};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use thermalloc_core::error::{Error, Result};

/// Where one message is in its storage file.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "in", rename_all = "snake_case")]
pub enum Locator {
    /// An MCAP message record outside any chunk, at this byte offset.
    McapRecord { offset: u64 },
    /// Record `record` (from 0) inside the MCAP chunk whose record starts at byte `chunk`:
    /// reading it decompresses that chunk alone.
    McapChunk { chunk: u64, record: u32 },
    /// The row of a sqlite3 storage's `messages` table.
    Sqlite { id: i64 },
    /// Record `record` of chunk `chunk` (both from 0) of a ROS 1 bag.
    Ros1 { chunk: u32, record: u32 },
}

pub(super) struct Message {
    pub topic: String,
    /// Decompressed, where rosbag2 compressed it.
    pub data: Vec<u8>,
    pub wire: Wire,
    /// Which of [`Contents::files`] holds it, and where.
    pub file: usize,
    pub at: Locator,
}

/// What a bag holds: each topic's type, and its messages in log order.
pub(super) struct Contents {
    /// The topics whose messages are read, and their types.
    pub types: BTreeMap<String, String>,
    /// The topics whose message encoding is not read (neither CDR nor ROS 1): type and
    /// encoding, so that a listing names them and asking for one says why.
    pub unread: BTreeMap<String, (String, String)>,
    pub messages: Vec<Message>,
    /// The storage files read, in order.
    pub files: Vec<PathBuf>,
    /// Where reading stopped early (a truncated chunk or record), if it did.
    pub cut: Option<Error>,
}

impl Contents {
    /// Records that reading `file` stopped early (`what`, then the count of messages kept).
    pub(super) fn stop(&mut self, file: &Path, what: &str, e: impl std::fmt::Display) {
        let msg = format!("{what} after {} messages: {e}", self.messages.len());
        self.cut = Some(bag_error(file, msg));
    }
}

/// ROS 2 spells types `pkg/msg/Name`, ROS 1 `pkg/Name`.
pub(super) fn plain_type(t: &str) -> String {
    t.replace("/msg/", "/")
}

/// Whether a file is a ROS 2 bag's storage file: `.mcap` or `.db3`, or either compressed.
pub(super) fn is_storage_file(file: &Path) -> bool {
    let ext = inner_name(file)
        .extension()
        .map(|e| e.to_string_lossy().to_lowercase());
    matches!(ext.as_deref(), Some("mcap" | "db3"))
}

/// The storage files in a folder, in name order.
pub(super) fn storage_files_in(folder: &Path) -> Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(folder)
        .map_err(|e| Error::io(folder, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| is_storage_file(p))
        .collect();
    files.sort();
    Ok(files)
}

/// The storage files of a bag: those its `metadata.yaml` lists, in its order (else the
/// folder's, in name order), or the one file given; and its compression.
fn storage_files(path: &Path) -> Result<(Vec<PathBuf>, Compression)> {
    if !path.is_dir() {
        return Ok((vec![path.to_path_buf()], Compression::None));
    }
    let layout = rosbag2::layout(path)?;
    let mut files = layout.files;
    if files.is_empty() {
        files = storage_files_in(path)?;
    }
    if files.is_empty() {
        return Err(bag_error(
            path,
            "a ROS 2 bag folder whose metadata.yaml lists no storage file and that holds no \
             .mcap or .db3 file (compressed or not)"
                .into(),
        ));
    }
    Ok((files, layout.compression))
}

/// The file to read a storage file's records from: itself, or its decompressed copy.
pub(super) fn readable(file: &Path) -> Result<PathBuf> {
    match is_compressed_file(file) {
        true => decompressed(file),
        false => Ok(file.to_path_buf()),
    }
}

pub(super) fn read_contents(path: &Path) -> Result<Contents> {
    let (files, compression) = storage_files(path)?;
    let mut all = Contents {
        types: BTreeMap::new(),
        unread: BTreeMap::new(),
        messages: Vec::new(),
        files: Vec::new(),
        cut: None,
    };
    for file in files {
        all.files.push(file.clone());
        let at = readable(&file)?;
        match storage_kind(&file) {
            Storage::Mcap => super::mcap_read::read_mcap(&at, &mut all)?,
            Storage::Sqlite => read_sqlite(&at, &mut all)?,
            Storage::Ros1 => guarded(&at, || read_ros1(&at, &mut all))?,
        }
    }
    for m in all.messages.iter_mut().filter(|m| m.wire == Wire::Cdr) {
        m.data = rosbag2::message_bytes(std::mem::take(&mut m.data), compression).map_err(|e| {
            let file = &all.files[m.file];
            bag_error(file, format!("a message on {}: {e}", m.topic))
        })?;
    }
    Ok(all)
}

enum Storage {
    Mcap,
    Sqlite,
    Ros1,
}

fn storage_kind(file: &Path) -> Storage {
    let inner = inner_name(file);
    let ext = inner.extension().and_then(|e| e.to_str()).unwrap_or("");
    match ext.to_lowercase().as_str() {
        "mcap" => Storage::Mcap,
        "db3" => Storage::Sqlite,
        _ => Storage::Ros1,
    }
}

/// The bytes of the one message at `at` in `file` (decompressed where the file is compressed
/// whole, not where the message is), read without reading the rest.
pub(super) fn read_message(file: &Path, at: &Locator) -> Result<Vec<u8>> {
    let file = &readable(file)?;
    let gone = |what: &str| bag_error(file, format!("{what}: the bag changed since it was opened"));
    match at {
        Locator::McapRecord { .. } | Locator::McapChunk { .. } => {
            super::mcap_read::read_message(file, at)
        }
        Locator::Sqlite { id } => {
            let sql = |e: rusqlite::Error| bag_error(file, format!("sqlite3 storage: {e}"));
            let db = rusqlite::Connection::open_with_flags(
                file,
                rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY,
            )
            .map_err(sql)?;
            db.query_row("SELECT data FROM messages WHERE id = ?1", [id], |r| {
                r.get::<_, Vec<u8>>(0)
            })
            .map_err(sql)
        }
        Locator::Ros1 { chunk, record } => guarded(file, || {
            use rosbag::MessageRecord;
            let bag = open_ros1(file)?;
            let chunk_data = match ros1_chunks(&bag).nth(*chunk as usize) {
                Some(Ok(c)) => c,
                Some(Err(e)) => return Err(bag_error(file, format!("chunk {chunk}: {e}"))),
                None => return Err(gone(&format!("no chunk {chunk}"))),
            };
            match chunk_data.messages().nth(*record as usize) {
                Some(Ok(MessageRecord::MessageData(m))) => Ok(m.data.to_vec()),
                Some(Err(e)) => Err(bag_error(file, format!("chunk {chunk}: {e}"))),
                _ => Err(gone(&format!(
                    "no message as record {record} of chunk {chunk}"
                ))),
            }
        }),
    }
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
        .prepare("SELECT topic_id, data, id FROM messages ORDER BY timestamp, id")
        .map_err(sql)?;
    let rows = query
        .query_map([], |r| {
            Ok((
                r.get::<_, i64>(0)?,
                r.get::<_, Vec<u8>>(1)?,
                r.get::<_, i64>(2)?,
            ))
        })
        .map_err(sql)?;
    let file_index = all.files.len() - 1;
    for row in rows {
        let (topic_id, data, id) = row.map_err(sql)?;
        if let Some(topic) = topics.get(&topic_id) {
            all.messages.push(Message {
                topic: topic.clone(),
                data,
                wire: Wire::Cdr,
                file: file_index,
                at: Locator::Sqlite { id },
            });
        }
    }
    Ok(())
}

/// The `index_pos` field of a ROS 1 bag's header record (where its index begins), and where
/// that record ends (where its chunks begin).
fn ros1_index_pos(head: &[u8]) -> Option<(u64, u64)> {
    let magic = b"#ROSBAG V2.0\n";
    let rest = head.strip_prefix(magic)?;
    let header_len = u32::from_le_bytes(rest.get(..4)?.try_into().ok()?) as usize;
    let mut fields = rest.get(4..4 + header_len)?;
    // The record's data (padding) may not be written yet in a bag never closed.
    let data_len = (rest.get(4 + header_len..8 + header_len))
        .map_or(0, |b| u32::from_le_bytes(b.try_into().expect("4 bytes")));
    let end = (magic.len() + 8 + header_len) as u64 + data_len as u64;
    while fields.len() >= 4 {
        let n = u32::from_le_bytes(fields[..4].try_into().ok()?) as usize;
        let field = fields.get(4..4 + n)?;
        if let Some(value) = field.strip_prefix(b"index_pos=") {
            return Some((u64::from_le_bytes(value.get(..8)?.try_into().ok()?), end));
        }
        fields = &fields[4 + n..];
    }
    None
}

/// A ROS 1 bag's chunks in file order (its index records left out), as [`Locator::Ros1`]
/// counts them.
fn ros1_chunks(
    bag: &rosbag::RosBag,
) -> impl Iterator<Item = std::result::Result<rosbag::record_types::Chunk<'_>, rosbag::Error>> {
    bag.chunk_records().filter_map(|r| match r {
        Ok(rosbag::ChunkRecord::Chunk(c)) => Some(Ok(c)),
        Ok(rosbag::ChunkRecord::IndexData(_)) => None,
        Err(e) => Some(Err(e)),
    })
}

/// Runs a reading of a ROS 1 bag through the `rosbag` crate, whose parser indexes slices by
/// the file's offsets and lengths: where it panics on a malformed bag that the checks here
/// did not catch, the bag's error, not the process's.
fn guarded<T>(file: &Path, read: impl FnOnce() -> Result<T>) -> Result<T> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(read)).unwrap_or_else(|_| {
        Err(bag_error(
            file,
            "a malformed ROS 1 bag: the rosbag crate's parser failed on it".into(),
        ))
    })
}

/// A ROS 1 bag, opened once its header says its index is there.
fn open_ros1(file: &Path) -> Result<rosbag::RosBag> {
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
        Some((at, start)) if at >= start && at <= len => {}
        Some((0, _)) => {
            return Err(bag_error(
                file,
                format!(
                    "a ROS 1 bag without an index: it was never closed (recording stopped before \
                     the index was written; {len} bytes are there), and `rosbag reindex` \
                     writes one"
                ),
            ))
        }
        Some((at, start)) if at < start => {
            return Err(bag_error(
                file,
                format!(
                    "not a whole ROS 1 bag: its header says its index is at byte offset {at}, \
                     inside the header itself (which ends at {start})"
                ),
            ))
        }
        Some((at, _)) => {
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
    rosbag::RosBag::new(file).map_err(|e| bag_error(file, format!("not a ROS 1 bag: {e}")))
}

fn read_ros1(file: &Path, all: &mut Contents) -> Result<()> {
    use rosbag::MessageRecord;
    let bag = open_ros1(file)?;
    let mut connections: HashMap<u32, String> = HashMap::new();
    let file_index = all.files.len() - 1;
    for (chunk_index, chunk) in ros1_chunks(&bag).enumerate() {
        let chunk = match chunk {
            Ok(chunk) => chunk,
            Err(e) => {
                all.stop(file, "reading the bag stopped", e);
                return Ok(());
            }
        };
        for (record, message) in chunk.messages().enumerate() {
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
                            wire: Wire::Ros1,
                            file: file_index,
                            at: Locator::Ros1 {
                                chunk: chunk_index as u32,
                                record: record as u32,
                            },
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
