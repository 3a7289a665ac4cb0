//! FLIR recordings: `.fff` files (one radiometric frame), `.seq` sequences (FFF frames back to
//! back), `.csq` video (FFF frames whose raw record is JPEG-LS) and radiometric JPEGs (a `.jpg`
//! whose APP1 "FLIR" segments carry an FFF), as FLIR's drone and handheld cameras record them.
//! An FFF file is a 64-byte header ("FFF\0", creator, version, the record directory's offset
//! and count) and a directory of 32-byte records; the raw-data record (type 1) holds a 32-byte
//! header (width and height at bytes 2 and 4) and then the image: 16-bit counts (subtype 1
//! big-endian, 2 little-endian), a PNG (subtype 3) or a JPEG-LS stream (CSQ), told apart by
//! their signature. The header's byte order is the one under which its version (100–199)
//! reads; the raw record's header says its own (its first u16 is 2): cameras mix them. A frame
//! of a sequence ends at the end of its last record; a CSQ's next frame starts at the next
//! "FFF\0" after it.

use crate::frame::Frame;
use crate::source::{indexed_name, FrameRef, Origin};
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;
use thermalloc_core::error::{Error, Result};
use thermalloc_core::frame::check_budget;

const MAGIC: &[u8; 4] = b"FFF\0";
const HEADER_BYTES: usize = 64;
const RECORD_BYTES: usize = 32;
const RAW_HEADER_BYTES: usize = 32;
const RAW_DATA: u16 = 1;

const PNG_MAGIC: &[u8; 8] = b"\x89PNG\r\n\x1a\n";
const JPEG_SOI: &[u8; 2] = &[0xFF, 0xD8];

fn extension(path: &Path) -> Option<String> {
    Some(path.extension()?.to_str()?.to_lowercase())
}

/// Whether a path is a FLIR recording (FFF, SEQ or CSQ), by its extension.
pub fn is_flir_file(path: &Path) -> bool {
    matches!(extension(path).as_deref(), Some("fff" | "seq" | "csq"))
}

/// Whether a path is a JPEG, by its extension: a FLIR radiometric JPEG, or a JPEG that
/// [`load_jpeg`] refuses by name.
pub fn is_jpeg_file(path: &Path) -> bool {
    matches!(extension(path).as_deref(), Some("jpg" | "jpeg"))
}

/// Whether bytes begin as a JPEG does.
pub fn is_jpeg(bytes: &[u8]) -> bool {
    bytes.starts_with(JPEG_SOI)
}

/// Whether bytes begin as an FFF frame does.
pub fn is_fff(bytes: &[u8]) -> bool {
    bytes.starts_with(MAGIC)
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
pub fn decode_fff(frame: &[u8], origin: &Path, start: u64, max_pixels: usize) -> Result<Frame> {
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
    let data = &frame[raw.offset..raw.offset + raw.length];
    let at = |msg: String| {
        frame_error(
            origin,
            format!("the FFF frame at byte offset {start} {msg}"),
        )
    };
    if data.len() < RAW_HEADER_BYTES {
        return Err(at(format!(
            "has a raw-data record of {} bytes, shorter than its 32-byte header",
            data.len()
        )));
    }
    let raw_order = match u16_at(data, 0, Order::Little) {
        2 => Order::Little,
        _ => Order::Big,
    };
    let width = u16_at(data, 2, raw_order) as usize;
    let height = u16_at(data, 4, raw_order) as usize;
    check_budget(origin, width, height, max_pixels)?;
    let image = &data[RAW_HEADER_BYTES..];
    let counts = if image.starts_with(PNG_MAGIC) {
        png_counts(image, width, height).map_err(|e| at(format!("holds a raw PNG that {e}")))?
    } else if image.starts_with(JPEG_SOI) {
        jpeg_ls_counts(image, width, height)
            .map_err(|e| at(format!("holds a raw JPEG-LS image that {e}")))?
    } else {
        let pixel_order = match raw.subtype {
            1 => Order::Big,
            2 => Order::Little,
            3 => {
                return Err(at(
                    "has a raw-data record of subtype 3 (PNG) that holds no PNG".into(),
                ))
            }
            other => {
                return Err(at(format!(
                    "has a raw-data record of subtype {other} that holds neither a PNG nor a \
                     JPEG-LS image: 1 (big-endian) or 2 (little-endian) 16-bit counts, 3 (PNG) \
                     or JPEG-LS were expected"
                )))
            }
        };
        if image.len() < 2 * width * height {
            return Err(at(format!(
                "is {width}×{height} but its raw-data record holds {} bytes of pixels, not {}",
                image.len(),
                2 * width * height
            )));
        }
        (image.chunks_exact(2).take(width * height))
            .map(|b| u16_at(b, 0, pixel_order))
            .collect()
    };
    Frame::from_u16(width, height, counts).map_err(|e| frame_error(origin, e.to_string()))
}

/// The counts of a raw record's PNG: a 16-bit grayscale PNG of the record's size whose samples
/// FLIR stores little-endian (the bytes of each are swapped against PNG's big-endian order, as
/// ExifTool's, flirimageextractor's and Thermimage's readers of these files swap them back).
fn png_counts(png: &[u8], width: usize, height: usize) -> std::result::Result<Vec<u16>, String> {
    let mut reader = image::ImageReader::new(std::io::Cursor::new(png));
    reader.set_format(image::ImageFormat::Png);
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(width as u32);
    limits.max_image_height = Some(height as u32);
    reader.limits(limits);
    match reader
        .decode()
        .map_err(|e| format!("cannot be decoded ({e})"))?
    {
        image::DynamicImage::ImageLuma16(b) if b.dimensions() == (width as u32, height as u32) => {
            Ok(b.into_raw().into_iter().map(u16::swap_bytes).collect())
        }
        other => Err(format!(
            "is {}×{} {:?}: a {width}×{height} 16-bit grayscale PNG was expected",
            other.width(),
            other.height(),
            other.color()
        )),
    }
}

/// The counts of a raw record's JPEG-LS stream (FLIR's CSQ video), decoded by `pure_jpegls`:
/// lossless, one 16-bit component, of the record's size.
fn jpeg_ls_counts(
    stream: &[u8],
    width: usize,
    height: usize,
) -> std::result::Result<Vec<u16>, String> {
    check_jpeg_ls_header(stream, width, height)?;
    // The decoder's arithmetic trusts some fields the check above cannot see: a panic there
    // is this stream's error, not the process's.
    let decoded = std::panic::catch_unwind(|| jpegls::decode(stream, width as u32, height as u32))
        .map_err(|_| "cannot be decoded (the JPEG-LS decoder failed on it)".to_string())?;
    let (counts, w, h) = decoded.map_err(|e| format!("cannot be decoded ({e})"))?;
    if (w as usize, h as usize) != (width, height) || counts.len() != width * height {
        return Err(format!(
            "decodes to {w}×{h} ({} samples): {width}×{height} was expected",
            counts.len()
        ));
    }
    Ok(counts)
}

/// The JPEG-LS frame header (SOF55) of a stream, checked against the record's size before
/// anything is decoded: one component of 2 to 16 bits.
fn check_jpeg_ls_header(
    stream: &[u8],
    width: usize,
    height: usize,
) -> std::result::Result<(), String> {
    let mut at = 2;
    while let Some(&[0xFF, marker, hi, lo]) = stream.get(at..at + 4) {
        let len = u16::from_be_bytes([hi, lo]) as usize;
        if marker == 0xF7 {
            let Some(sof) = stream.get(at + 4..at + 2 + len).filter(|s| s.len() >= 6) else {
                return Err("has a frame header (SOF55) cut short".into());
            };
            let bits = sof[0];
            let h = u16::from_be_bytes([sof[1], sof[2]]) as usize;
            let w = u16::from_be_bytes([sof[3], sof[4]]) as usize;
            let components = sof[5];
            return match (w == width && h == height, components, bits) {
                (true, 1, 2..=16) => Ok(()),
                _ => Err(format!(
                    "is {w}×{h} with {components} component(s) of {bits} bits: one component \
                     of at most 16 bits, {width}×{height}, was expected"
                )),
            };
        }
        at += 2 + len;
    }
    Err("has no JPEG-LS frame header (SOF55) before its scan".into())
}

/// The FFF that a FLIR radiometric JPEG carries in its APP1 "FLIR" segments, reassembled in
/// the segments' order. Each such segment is "FLIR\0", a format byte, its index and the last
/// index, then its part of the FFF; they precede the picture's scan.
pub fn jpeg_fff(bytes: &[u8], origin: &Path) -> Result<Vec<u8>> {
    let bad = |msg: String| frame_error(origin, msg);
    let mut parts: Vec<(u8, u8, &[u8])> = Vec::new();
    let mut at = 2;
    while let Some(&[0xFF, marker]) = bytes.get(at..at + 2) {
        // A scan (SOS) starts the picture's data; EOI ends it. Markers without a length
        // (RSTn, TEM) are skipped.
        if marker == 0xDA || marker == 0xD9 {
            break;
        }
        if (0xD0..=0xD7).contains(&marker) || marker == 0x01 || marker == 0xFF {
            at += if marker == 0xFF { 1 } else { 2 };
            continue;
        }
        let Some(&[hi, lo]) = bytes.get(at + 2..at + 4) else {
            return Err(bad(format!(
                "a JPEG cut short in its segment at byte offset {at}"
            )));
        };
        let len = u16::from_be_bytes([hi, lo]) as usize;
        let Some(body) = bytes.get(at + 4..at + 2 + len).filter(|_| len >= 2) else {
            return Err(bad(format!(
                "a JPEG cut short: its segment at byte offset {at} runs past the end"
            )));
        };
        if marker == 0xE1 && body.starts_with(b"FLIR\0") && body.len() >= 8 {
            parts.push((body[6], body[7], &body[8..]));
        }
        at += 2 + len;
    }
    if parts.is_empty() {
        return Err(bad(
            "a JPEG that holds no radiometric data (no FLIR APP1 segment): thermalloc reads the \
             raw thermal record of FLIR radiometric JPEGs, not a picture's 8-bit colours"
                .into(),
        ));
    }
    let last = parts[0].1;
    parts.sort_by_key(|p| p.0);
    let indices: Vec<u8> = parts.iter().map(|p| p.0).collect();
    if indices.iter().copied().ne(0..=last) || parts.iter().any(|p| p.1 != last) {
        return Err(bad(format!(
            "a radiometric JPEG whose FLIR segments are numbered {indices:?} (last {last}): \
             segments 0 to {last} were expected, once each"
        )));
    }
    Ok(parts.iter().flat_map(|p| p.2.iter().copied()).collect())
}

/// The raw counts of a FLIR radiometric JPEG.
pub fn decode_jpeg(bytes: &[u8], origin: &Path, max_pixels: usize) -> Result<Frame> {
    let fff = jpeg_fff(bytes, origin)?;
    decode_fff(&fff, origin, 0, max_pixels).map_err(|e| match e {
        Error::Frame { path, msg } => Error::Frame {
            path,
            msg: format!("in its FLIR segments: {msg}"),
        },
        other => other,
    })
}

/// The byte range of each frame of a `.seq` (or the one of an `.fff`), in order, from one
/// read of the file. Where the bytes stop being a whole FFF frame (a recording cut short, or
/// something else appended), the rest is one last range, whose decoding names the problem and
/// its byte offset: the frames before it still load.
pub fn frame_ranges(path: &Path) -> Result<Vec<std::ops::Range<u64>>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    frame_ranges_in(&bytes, path)
}

/// [`frame_ranges`] of a recording's bytes (a browser reads no files), `path` its name: the
/// extension tells a CSQ.
pub fn frame_ranges_in(bytes: &[u8], path: &Path) -> Result<Vec<std::ops::Range<u64>>> {
    // A CSQ keeps other records between its frames: the next frame is the next "FFF\0".
    let between_frames = extension(path).as_deref() == Some("csq");
    let next_frame = |from: usize| {
        let found = bytes[from..].windows(MAGIC.len()).position(|w| w == MAGIC);
        found.map_or(bytes.len(), |n| from + n)
    };
    let mut ranges = Vec::new();
    let mut start = if between_frames { next_frame(0) } else { 0 };
    while start < bytes.len() {
        match frame_end(&bytes[start..], path, start as u64) {
            Ok(end) => {
                ranges.push(start as u64..(start + end) as u64);
                start += end;
                if between_frames {
                    start = next_frame(start);
                }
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

/// A FLIR recording's frames (a `.seq`, `.csq` or `.fff`): `rec.seq#0`, `rec.seq#1`, … (an `.fff` is `#0` alone when it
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
pub fn load_single(file: &Path, max_pixels: usize) -> Result<Frame> {
    match frame_ranges(file)?.as_slice() {
        [one] => load_range(file, one.clone(), max_pixels),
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
pub fn load_range(file: &Path, range: std::ops::Range<u64>, max_pixels: usize) -> Result<Frame> {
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
    decode_fff(&bytes, file, range.start, max_pixels)
}
