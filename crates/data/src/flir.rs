//! FLIR recordings: `.fff` files (one radiometric frame) and `.seq` sequences (FFF frames back
//! to back), as FLIR's drone and handheld cameras record them. An FFF file is a 64-byte header
//! ("FFF\0", creator, version, the record directory's offset and count) and a directory of
//! 32-byte records; the raw-data record (type 1) holds a 32-byte header (width and height at
//! bytes 2 and 4) and then the 16-bit counts. The header's byte order is the one under which
//! its version (100–199) reads; the raw record's header says its own (its first u16 is 2), and
//! the record's subtype the pixels' (1 big-endian, 2 little-endian, 3 PNG): cameras mix them.
//! A frame of a sequence ends at the end of its last record.

use crate::frame::Frame;
use crate::source::{indexed_name, FrameRef, Origin};
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;
use thermalloc_core::error::{Error, Result};

const MAGIC: &[u8; 4] = b"FFF\0";
const HEADER_BYTES: usize = 64;
const RECORD_BYTES: usize = 32;
const RAW_HEADER_BYTES: usize = 32;
const RAW_DATA: u16 = 1;

/// Whether a path is a FLIR recording, by its extension.
pub fn is_flir_file(path: &Path) -> bool {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_lowercase);
    matches!(ext.as_deref(), Some("fff" | "seq"))
}

fn frame_error(origin: &Path, msg: String) -> Error {
    Error::Frame {
        path: origin.to_path_buf(),
        msg,
    }
}

#[derive(Clone, Copy)]
enum Order {
    Little,
    Big,
}

fn u16_at(bytes: &[u8], at: usize, order: Order) -> u16 {
    let b = [bytes[at], bytes[at + 1]];
    match order {
        Order::Little => u16::from_le_bytes(b),
        Order::Big => u16::from_be_bytes(b),
    }
}

fn u32_at(bytes: &[u8], at: usize, order: Order) -> u32 {
    let b = [bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]];
    match order {
        Order::Little => u32::from_le_bytes(b),
        Order::Big => u32::from_be_bytes(b),
    }
}

struct Record {
    kind: u16,
    subtype: u16,
    offset: usize,
    length: usize,
}

/// A frame's records, and where its record directory ends.
struct Directory {
    records: Vec<Record>,
    end: usize,
}

/// The header's byte order and its record directory, checked against the bytes there.
/// `start` is the frame's offset in its file, for errors.
fn directory(frame: &[u8], origin: &Path, start: u64) -> Result<Directory> {
    let truncated = |what: &str, end: usize| {
        frame_error(
            origin,
            format!(
                "a truncated FFF frame at byte offset {start}: its {what} ends at byte {} of the \
                 file, past its end ({} bytes)",
                start + end as u64,
                start + frame.len() as u64
            ),
        )
    };
    if frame.len() < HEADER_BYTES {
        return Err(truncated("64-byte header", HEADER_BYTES));
    }
    if &frame[..4] != MAGIC {
        return Err(frame_error(
            origin,
            format!(
                "no FFF frame at byte offset {start}: it begins {:?}, not \"FFF\\0\"",
                String::from_utf8_lossy(&frame[..4])
            ),
        ));
    }
    let version = |order| u32_at(frame, 0x14, order);
    let order = match (version(Order::Little), version(Order::Big)) {
        (100..=199, _) => Order::Little,
        (_, 100..=199) => Order::Big,
        (le, _) => {
            return Err(frame_error(
                origin,
                format!(
                    "the FFF header at byte offset {start} has version {le} (0x{le:08x}): a \
                     version from 100 to 199 in either byte order was expected"
                ),
            ))
        }
    };
    let directory = u32_at(frame, 0x18, order) as usize;
    let count = u32_at(frame, 0x1c, order) as usize;
    let end = count
        .checked_mul(RECORD_BYTES)
        .and_then(|b| b.checked_add(directory))
        .unwrap_or(usize::MAX);
    if end > frame.len() {
        return Err(truncated("record directory", end));
    }
    let records = (0..count)
        .map(|i| {
            let at = directory + i * RECORD_BYTES;
            let record = Record {
                kind: u16_at(frame, at, order),
                subtype: u16_at(frame, at + 2, order),
                offset: u32_at(frame, at + 0x0c, order) as usize,
                length: u32_at(frame, at + 0x10, order) as usize,
            };
            match record.offset.checked_add(record.length) {
                Some(end) if end <= frame.len() => Ok(record),
                _ => Err(truncated(
                    &format!("record {i} (type {})", record.kind),
                    record.offset.saturating_add(record.length),
                )),
            }
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(Directory { records, end })
}

/// Where a frame that starts at `start` of `bytes` ends: the end of its last record.
fn frame_end(bytes: &[u8], origin: &Path, start: u64) -> Result<usize> {
    let d = directory(bytes, origin, start)?;
    Ok((d.records.iter())
        .map(|r| r.offset + r.length)
        .fold(d.end.max(HEADER_BYTES), usize::max))
}

/// The raw 16-bit counts of one FFF frame.
pub fn decode_fff(frame: &[u8], origin: &Path, start: u64) -> Result<Frame> {
    let records = directory(frame, origin, start)?.records;
    let Some(raw) = records.iter().find(|r| r.kind == RAW_DATA) else {
        let kinds: Vec<String> = records.iter().map(|r| r.kind.to_string()).collect();
        return Err(frame_error(
            origin,
            format!(
                "the FFF frame at byte offset {start} has no raw-data record (type 1); its \
                 records are of types [{}]",
                kinds.join(", ")
            ),
        ));
    };
    let pixel_order = match raw.subtype {
        1 => Order::Big,
        2 => Order::Little,
        3 => {
            return Err(frame_error(
                origin,
                format!(
                    "the FFF frame at byte offset {start} stores its raw data as PNG (subtype \
                     3); raw 16-bit records (subtype 1 or 2) are supported"
                ),
            ))
        }
        other => {
            return Err(frame_error(
                origin,
                format!(
                    "the FFF frame at byte offset {start} has a raw-data record of subtype \
                     {other}: 1 (big-endian) or 2 (little-endian) was expected"
                ),
            ))
        }
    };
    let data = &frame[raw.offset..raw.offset + raw.length];
    if data.len() < RAW_HEADER_BYTES {
        return Err(frame_error(
            origin,
            format!(
                "the FFF frame at byte offset {start} has a raw-data record of {} bytes, \
                 shorter than its 32-byte header",
                data.len()
            ),
        ));
    }
    let raw_order = match u16_at(data, 0, Order::Little) {
        2 => Order::Little,
        _ => Order::Big,
    };
    let width = u16_at(data, 2, raw_order) as usize;
    let height = u16_at(data, 4, raw_order) as usize;
    let pixels = &data[RAW_HEADER_BYTES..];
    if pixels.len() < 2 * width * height {
        return Err(frame_error(
            origin,
            format!(
                "the FFF frame at byte offset {start} is {width}×{height} but its raw-data \
                 record holds {} bytes of pixels, not {}",
                pixels.len(),
                2 * width * height
            ),
        ));
    }
    let counts = (pixels.chunks_exact(2).take(width * height))
        .map(|b| u16_at(b, 0, pixel_order))
        .collect();
    Frame::from_u16(width, height, counts).map_err(|e| frame_error(origin, e.to_string()))
}

/// The byte range of each frame of a `.seq` (or the one of an `.fff`), in order, from one
/// read of the file. Where the bytes stop being a whole FFF frame (a recording cut short, or
/// something else appended), the rest is one last range, whose decoding names the problem and
/// its byte offset: the frames before it still load.
pub fn frame_ranges(path: &Path) -> Result<Vec<std::ops::Range<u64>>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let mut ranges = Vec::new();
    let mut start = 0usize;
    while start < bytes.len() {
        match frame_end(&bytes[start..], path, start as u64) {
            Ok(end) => {
                ranges.push(start as u64..(start + end) as u64);
                start += end;
            }
            Err(_) => {
                ranges.push(start as u64..bytes.len() as u64);
                break;
            }
        }
    }
    if ranges.is_empty() {
        return Err(frame_error(path, "an empty FLIR recording".into()));
    }
    Ok(ranges)
}

/// A FLIR recording's frames: `rec.seq#0`, `rec.seq#1`, … (an `.fff` is `#0` alone when it
/// holds one frame, else its frames as a sequence's), each with its byte range, so that
/// loading one reads only it. A recording cut short ends with its last range, whose load names
/// the problem and its byte offset.
pub fn refs(path: &Path) -> Result<Vec<FrameRef>> {
    let ranges = frame_ranges(path)?;
    Ok((ranges.into_iter().enumerate())
        .map(|(index, range)| FrameRef {
            origin: Origin::Flir {
                path: path.to_path_buf(),
                index,
                start: range.start,
                end: range.end,
            },
            name: indexed_name(path, index),
            stamp: None,
        })
        .collect())
}

/// The one frame of a FLIR file: an error for a recording of several.
pub fn load_single(file: &Path) -> Result<Frame> {
    match frame_ranges(file)?.as_slice() {
        [one] => load_range(file, one.clone()),
        ranges => Err(frame_error(
            file,
            format!(
                "a recording of {} frames: open it as a recording (`infer` takes every \
                 frame, `thermalloc.open` in Python) rather than as one frame",
                ranges.len()
            ),
        )),
    }
}

/// The frame in bytes `range` of a FLIR file, as [`refs`] found it.
pub fn load_range(file: &Path, range: std::ops::Range<u64>) -> Result<Frame> {
    let len = std::fs::metadata(file)
        .map_err(|e| Error::io(file, e))?
        .len();
    if range.start > range.end || range.end > len {
        return Err(frame_error(
            file,
            format!(
                "bytes {}..{} of a {len}-byte file: the recording changed since it was opened",
                range.start, range.end
            ),
        ));
    }
    let mut f = std::fs::File::open(file).map_err(|e| Error::io(file, e))?;
    let mut bytes = vec![0; (range.end - range.start) as usize];
    f.seek(SeekFrom::Start(range.start))
        .and_then(|_| f.read_exact(&mut bytes))
        .map_err(|e| Error::io(file, e))?;
    decode_fff(&bytes, file, range.start)
}
