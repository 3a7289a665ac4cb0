//! MCAP read record by record, with every length checked against the bytes there before
//! anything is allocated: the `mcap` crate's parser reserves what a string's length prefix
//! says (4 GB from a 100-byte file, found by `fuzz/`), so the few records a bag's frames need
//! (schema, channel, message, chunk) are parsed here. A chunk is decompressed (zstd, lz4) into
//! at most its declared size, itself bounded.

use super::bag_error;
use super::messages::Wire;
use super::storage::{Contents, Locator, Message};
use std::collections::HashMap;
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;
use thermalloc_core::error::{Error, Result};
use thermalloc_core::frame::MAX_FRAME_SIDE;

const SCHEMA: u8 = 0x03;
const CHANNEL: u8 = 0x04;
const MESSAGE: u8 = 0x05;
const CHUNK: u8 = 0x06;
const DATA_END: u8 = 0x0F;
const FOOTER: u8 = 0x02;

/// The largest chunk decompressed: one message of the largest frame at 16 bits, and room.
const MAX_CHUNK_BYTES: u64 = 2 * (MAX_FRAME_SIDE * MAX_FRAME_SIDE) as u64 + (16 << 20);

/// The records a bag's frames need; the others are skipped.
enum Record<'a> {
    Schema { id: u16, name: String },
    Channel(Channel),
    Message { channel_id: u16, data: &'a [u8] },
    Other,
}

struct Channel {
    id: u16,
    schema_id: u16,
    topic: String,
    encoding: String,
}

/// A record's body, read field by field: each read checks that its bytes are there.
struct Fields<'a> {
    body: &'a [u8],
    at: usize,
}

impl<'a> Fields<'a> {
    fn take(&mut self, n: u64, what: &str) -> std::result::Result<&'a [u8], String> {
        let left = (self.body.len() - self.at) as u64;
        if n > left {
            return Err(format!(
                "its {what} is {n} bytes, but {left} of the record are left"
            ));
        }
        let bytes = &self.body[self.at..self.at + n as usize];
        self.at += n as usize;
        Ok(bytes)
    }

    fn u16(&mut self, what: &str) -> std::result::Result<u16, String> {
        Ok(u16::from_le_bytes(
            self.take(2, what)?.try_into().expect("2"),
        ))
    }

    fn u32(&mut self, what: &str) -> std::result::Result<u32, String> {
        Ok(u32::from_le_bytes(
            self.take(4, what)?.try_into().expect("4"),
        ))
    }

    fn u64(&mut self, what: &str) -> std::result::Result<u64, String> {
        Ok(u64::from_le_bytes(
            self.take(8, what)?.try_into().expect("8"),
        ))
    }

    fn string(&mut self, what: &str) -> std::result::Result<String, String> {
        let n = self.u32(what)?;
        let bytes = self.take(n as u64, what)?;
        String::from_utf8(bytes.to_vec()).map_err(|_| format!("its {what} is not UTF-8"))
    }

    fn rest(&mut self) -> &'a [u8] {
        let rest = &self.body[self.at..];
        self.at = self.body.len();
        rest
    }
}

fn parse(op: u8, body: &[u8]) -> std::result::Result<Record<'_>, String> {
    let mut f = Fields { body, at: 0 };
    Ok(match op {
        SCHEMA => Record::Schema {
            id: f.u16("schema id")?,
            name: f.string("schema name")?,
        },
        CHANNEL => Record::Channel(Channel {
            id: f.u16("channel id")?,
            schema_id: f.u16("schema id")?,
            topic: f.string("topic")?,
            encoding: f.string("message encoding")?,
        }),
        MESSAGE => {
            let channel_id = f.u16("channel id")?;
            f.take(4 + 8 + 8, "sequence and times")?;
            Record::Message {
                channel_id,
                data: f.rest(),
            }
        }
        _ => Record::Other,
    })
}

/// The records `(opcode, body)` one after another in `bytes`; the last one cut short ends
/// the list where `lenient`, else is an error.
fn records(bytes: &[u8], lenient: bool) -> std::result::Result<Vec<(u8, &[u8])>, String> {
    let mut out = Vec::new();
    let mut at = 0usize;
    while at < bytes.len() {
        let head = bytes.get(at..at + 9);
        let len = head.map(|h| u64::from_le_bytes(h[1..].try_into().expect("8")));
        match (head, len) {
            (Some(h), Some(len)) if len <= (bytes.len() - at - 9) as u64 => {
                out.push((h[0], &bytes[at + 9..at + 9 + len as usize]));
                at += 9 + len as usize;
            }
            _ if lenient => break,
            _ => {
                return Err(format!(
                    "a record at byte {at} of the chunk runs past its end"
                ))
            }
        }
    }
    Ok(out)
}

/// The records of one MCAP chunk, from its record's body. A chunk cut short (a recording that
/// stopped mid-chunk) gives the whole records before the cut where it is uncompressed, and
/// none where it is compressed.
fn chunk_records(body: &[u8], whole: bool) -> std::result::Result<Vec<(u8, Vec<u8>)>, String> {
    let mut f = Fields { body, at: 0 };
    f.take(16, "start and end times")?;
    let size = f.u64("uncompressed size")?;
    f.u32("CRC")?;
    let compression = f.string("compression")?;
    if !whole && !compression.is_empty() {
        return Ok(Vec::new());
    }
    let declared = f.u64("records' length")?;
    let data = match whole {
        true => f.take(declared, "records")?,
        false => f.rest(),
    };
    if size > MAX_CHUNK_BYTES {
        return Err(format!(
            "a chunk of {size} bytes uncompressed: more than a frame of \
             {MAX_FRAME_SIDE}×{MAX_FRAME_SIDE} at 16 bits needs ({MAX_CHUNK_BYTES})"
        ));
    }
    let mut decompressed = Vec::new();
    let read = match compression.as_str() {
        "" => {
            let records = records(data, !whole)?;
            return Ok((records.into_iter())
                .map(|(op, b)| (op, b.to_vec()))
                .collect());
        }
        "zstd" => zstd::stream::read::Decoder::new(data)
            .and_then(|d| d.take(size).read_to_end(&mut decompressed)),
        "lz4" => lz4::Decoder::new(data).and_then(|d| d.take(size).read_to_end(&mut decompressed)),
        other => {
            return Err(format!(
                "Unsupported compression format `{other}`: zstd, lz4 or none is read"
            ))
        }
    };
    read.map_err(|e| format!("a {compression} chunk that cannot be decompressed: {e}"))?;
    if decompressed.len() as u64 != size {
        return Err(format!(
            "a {compression} chunk that decompresses to {} bytes, not the {size} it declares",
            decompressed.len()
        ));
    }
    let records = records(&decompressed, false)?;
    Ok((records.into_iter())
        .map(|(op, b)| (op, b.to_vec()))
        .collect())
}

/// The opcode and body of the MCAP record at `offset`, and whether it is whole: a record
/// that runs past the end of the file gives the bytes that are there.
fn read_record(file: &Path, offset: u64) -> Result<(u8, Vec<u8>, bool)> {
    let mut f = std::fs::File::open(file).map_err(|e| Error::io(file, e))?;
    let len = f.metadata().map_err(|e| Error::io(file, e))?.len();
    let mut head = [0u8; 9];
    f.seek(SeekFrom::Start(offset))
        .and_then(|_| f.read_exact(&mut head))
        .map_err(|e| Error::io(file, e))?;
    let body_len = u64::from_le_bytes(head[1..].try_into().expect("8 bytes"));
    let there = len.saturating_sub(offset + 9);
    let mut body = vec![0; body_len.min(there) as usize];
    f.read_exact(&mut body).map_err(|e| Error::io(file, e))?;
    Ok((head[0], body, body_len <= there))
}

/// The bytes of the message at an MCAP locator of `file`.
pub(super) fn read_message(file: &Path, at: &Locator) -> Result<Vec<u8>> {
    let gone = |what: &str| bag_error(file, format!("{what}: the bag changed since it was opened"));
    match *at {
        Locator::McapRecord { offset } => match read_record(file, offset)? {
            (MESSAGE, body, true) => match parse(MESSAGE, &body) {
                Ok(Record::Message { data, .. }) => Ok(data.to_vec()),
                _ => Err(gone(&format!("no message record at byte offset {offset}"))),
            },
            _ => Err(gone(&format!("no message record at byte offset {offset}"))),
        },
        Locator::McapChunk { chunk, record } => {
            let (op, body, whole) = read_record(file, chunk)?;
            if op != CHUNK {
                return Err(gone(&format!("no chunk at byte offset {chunk}")));
            }
            let records = chunk_records(&body, whole)
                .map_err(|e| bag_error(file, format!("the chunk at byte offset {chunk}: {e}")))?;
            match records.get(record as usize).map(|(op, b)| parse(*op, b)) {
                Some(Ok(Record::Message { data, .. })) => Ok(data.to_vec()),
                _ => Err(gone(&format!(
                    "no message as record {record} of the chunk at byte offset {chunk}"
                ))),
            }
        }
        _ => unreachable!("an MCAP locator"),
    }
}

/// Reads an MCAP file's topics and messages into `all`, each message with where it is. A
/// record that cannot be read stops the reading there, recorded in `all.cut`.
pub(super) fn read_mcap(file: &Path, all: &mut Contents) -> Result<()> {
    let bytes = std::fs::read(file).map_err(|e| Error::io(file, e))?;
    if !bytes.starts_with(mcap::MAGIC) {
        return Err(bag_error(
            file,
            "not an MCAP file: no MCAP magic at its start".into(),
        ));
    }
    let mut mcap = McapReader {
        file_index: all.files.len() - 1,
        schemas: HashMap::new(),
        channels: HashMap::new(),
    };
    // Records one after another, each an opcode, a length and a body, so that each message
    // is found again by its record's offset (or its chunk's and its place in it).
    let mut at = mcap::MAGIC.len();
    while at < bytes.len() {
        let Some(head) = bytes.get(at..at + 9) else {
            let why = format!("a record header cut short at byte offset {at}");
            all.stop(file, "reading the MCAP stopped", why);
            return Ok(());
        };
        let len = u64::from_le_bytes(head[1..].try_into().expect("8 bytes"));
        let end = (at as u64 + 9).saturating_add(len);
        let whole = end <= bytes.len() as u64;
        let body = &bytes[at + 9..(end.min(bytes.len() as u64)) as usize];
        let kept = match head[0] {
            FOOTER | DATA_END => return Ok(()),
            CHUNK => chunk_records(body, whole).and_then(|records| {
                for (i, (op, body)) in records.iter().enumerate() {
                    let record = i as u32;
                    let at = Locator::McapChunk {
                        chunk: at as u64,
                        record,
                    };
                    mcap.add(parse(*op, body)?, at, all);
                }
                Ok(())
            }),
            MESSAGE | SCHEMA | CHANNEL if whole => parse(head[0], body)
                .map(|record| mcap.add(record, Locator::McapRecord { offset: at as u64 }, all)),
            _ => Ok(()),
        };
        if let Err(e) = kept {
            let why = format!("the record at byte offset {at}: {e}");
            all.stop(file, "reading the MCAP stopped", why);
            return Ok(());
        }
        if !whole {
            let why = format!("the record at byte offset {at} is cut short");
            all.stop(file, "reading the MCAP stopped", why);
            return Ok(());
        }
        at = end as usize;
    }
    Ok(())
}

/// The schemas and channels of one MCAP file seen so far.
struct McapReader {
    file_index: usize,
    schemas: HashMap<u16, String>,
    /// Channel id: topic, and how its messages are serialised where they are read.
    channels: HashMap<u16, (String, Option<Wire>)>,
}

impl McapReader {
    fn add(&mut self, record: Record<'_>, at: Locator, all: &mut Contents) {
        match record {
            Record::Schema { id, name } => {
                self.schemas.insert(id, name);
            }
            Record::Channel(c) => {
                let wire = match c.encoding.as_str() {
                    "cdr" => Some(Wire::Cdr),
                    "ros1" => Some(Wire::Ros1),
                    _ => None,
                };
                let schema = self.schemas.get(&c.schema_id).map(String::as_str);
                let kind = super::storage::plain_type(schema.unwrap_or(""));
                match wire {
                    Some(_) => {
                        all.types.entry(c.topic.clone()).or_insert(kind);
                    }
                    None => {
                        let entry = all.unread.entry(c.topic.clone());
                        entry.or_insert((kind, c.encoding.clone()));
                    }
                }
                self.channels.insert(c.id, (c.topic, wire));
            }
            Record::Message { channel_id, data } => {
                if let Some((topic, Some(wire))) = self.channels.get(&channel_id) {
                    all.messages.push(Message {
                        topic: topic.clone(),
                        data: data.to_vec(),
                        wire: *wire,
                        file: self.file_index,
                        at,
                    });
                }
            }
            Record::Other => {}
        }
    }
}
