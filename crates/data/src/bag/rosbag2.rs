//! A ROS 2 bag folder as `ros2 bag` leaves it: `metadata.yaml` names the storage files (in
//! order, split bags included, paths relative to the folder) and the compression, zstd either
//! per file (`bag_0.mcap.zstd`) or per message. A compressed file is decompressed once into
//! the temporary folder and read there; a compressed message is decompressed where it is read.

use super::bag_error;
use serde::Deserialize;
use std::io::Read;
use std::path::{Path, PathBuf};
use thermalloc_core::error::{Error, Result};
use thermalloc_core::frame::MAX_FRAME_SIDE;

const ZSTD_MAGIC: &[u8; 4] = &[0x28, 0xB5, 0x2F, 0xFD];

/// The largest message decompressed: a frame of the largest size at 16 bits, and room for its
/// header. A stream that says more is refused rather than allocated.
const MAX_MESSAGE_BYTES: u64 = 2 * (MAX_FRAME_SIDE * MAX_FRAME_SIDE) as u64 + (1 << 20);

#[derive(Deserialize)]
struct Metadata {
    rosbag2_bagfile_information: Information,
}

#[derive(Deserialize, Default)]
struct Information {
    #[serde(default)]
    relative_file_paths: Vec<PathBuf>,
    #[serde(default)]
    compression_format: String,
    #[serde(default)]
    compression_mode: String,
}

/// A rosbag2 compression mode, as `metadata.yaml` names it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Compression {
    None,
    File,
    Message,
}

/// What a bag's `metadata.yaml` says: its storage files, in order, and how they are compressed.
pub(super) struct Layout {
    pub files: Vec<PathBuf>,
    pub compression: Compression,
}

/// Whether a storage file is compressed whole (`.zstd`), by its name.
pub(super) fn is_compressed_file(file: &Path) -> bool {
    file.extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("zstd") || e.eq_ignore_ascii_case("zst"))
}

/// A storage file's name without a whole-file compression's extension: what it holds.
pub(super) fn inner_name(file: &Path) -> PathBuf {
    match is_compressed_file(file) {
        true => file.with_extension(""),
        false => file.to_path_buf(),
    }
}

/// The storage files a bag folder's `metadata.yaml` lists, and its compression.
pub(super) fn layout(folder: &Path) -> Result<Layout> {
    let path = folder.join("metadata.yaml");
    let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
    let metadata: Metadata = serde_norway::from_str(&text).map_err(|e| {
        bag_error(
            &path,
            format!("not a rosbag2 metadata.yaml (rosbag2_bagfile_information): {e}"),
        )
    })?;
    let info = metadata.rosbag2_bagfile_information;
    let compression = match info.compression_mode.to_lowercase().as_str() {
        "" | "none" => Compression::None,
        "file" => Compression::File,
        "message" => Compression::Message,
        other => {
            return Err(bag_error(
                &path,
                format!("compression_mode {other:?}: none, file or message was expected"),
            ))
        }
    };
    let format = info.compression_format.to_lowercase();
    if compression != Compression::None && format != "zstd" {
        return Err(bag_error(
            &path,
            format!(
                "compressed with {:?} ({} mode): zstd, the format rosbag2 ships, is the one read",
                info.compression_format, info.compression_mode
            ),
        ));
    }
    let files: Vec<PathBuf> = (info.relative_file_paths.iter())
        .map(|p| folder.join(p))
        .collect();
    let whole = |f: &&PathBuf| is_compressed_file(f) == (compression == Compression::File);
    if let Some(odd) = files.iter().find(|f| !whole(f)) {
        return Err(bag_error(
            &path,
            format!(
                "says compression_mode {:?} but lists {}: a file compressed whole is named \
                 .zstd, and only in file mode",
                info.compression_mode,
                odd.display()
            ),
        ));
    }
    if let Some(missing) = files.iter().find(|f| !f.is_file()) {
        return Err(bag_error(
            &path,
            format!(
                "lists the storage file {}, which is not there",
                missing.display()
            ),
        ));
    }
    Ok(Layout { files, compression })
}

/// A CDR message's bytes, decompressed where they are a zstd frame (rosbag2's message mode;
/// plain CDR begins with a zero byte, a zstd frame never does). `compression` is what the
/// bag's metadata says, where it has any: message mode wants every message compressed.
pub(super) fn message_bytes(
    data: Vec<u8>,
    compression: Compression,
) -> std::result::Result<Vec<u8>, String> {
    if !data.starts_with(ZSTD_MAGIC) {
        return match compression {
            Compression::Message => Err(
                "not a zstd frame, though the bag's metadata.yaml says its messages are \
                 compressed (compression_mode message)"
                    .into(),
            ),
            _ => Ok(data),
        };
    }
    let mut out = Vec::new();
    let decoder = zstd::stream::read::Decoder::new(&data[..])
        .map_err(|e| format!("a zstd-compressed message: {e}"))?;
    decoder
        .take(MAX_MESSAGE_BYTES + 1)
        .read_to_end(&mut out)
        .map_err(|e| format!("a zstd-compressed message that cannot be decompressed: {e}"))?;
    if out.len() as u64 > MAX_MESSAGE_BYTES {
        return Err(format!(
            "a zstd-compressed message of over {MAX_MESSAGE_BYTES} bytes decompressed: more \
             than a frame of {MAX_FRAME_SIDE}×{MAX_FRAME_SIDE} at 16 bits"
        ));
    }
    Ok(out)
}

/// The decompressed copy of a whole-file compressed storage file (`bag_0.mcap.zstd`), made
/// once in the temporary folder, named by the file's path, size and change time so that a
/// changed file is decompressed again, and written whole before it is given a name.
pub(super) fn decompressed(file: &Path) -> Result<PathBuf> {
    let meta = std::fs::metadata(file).map_err(|e| Error::io(file, e))?;
    let changed = (meta.modified().ok())
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map_or(0, |d| d.as_nanos());
    let absolute = std::fs::canonicalize(file).map_err(|e| Error::io(file, e))?;
    let key = format!("{}\0{}\0{changed}", absolute.display(), meta.len());
    let hash = key.bytes().fold(0xcbf29ce484222325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x100000001b3)
    });
    let inner = inner_name(file);
    let name = inner.file_name().map(|n| n.to_string_lossy().into_owned());
    let dir = std::env::temp_dir().join("thermalloc-bags");
    let copy = dir.join(format!("{hash:016x}-{}", name.unwrap_or_default()));
    if copy.is_file() {
        return Ok(copy);
    }
    std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
    let input = std::fs::File::open(file).map_err(|e| Error::io(file, e))?;
    let partial = copy.with_extension(format!("partial-{}", std::process::id()));
    let failed = |e: std::io::Error| {
        let _ = std::fs::remove_file(&partial);
        bag_error(
            file,
            format!("a zstd-compressed storage file that cannot be decompressed: {e}"),
        )
    };
    let mut output = std::fs::File::create(&partial).map_err(|e| Error::io(&partial, e))?;
    zstd::stream::copy_decode(input, &mut output).map_err(failed)?;
    std::fs::rename(&partial, &copy).map_err(|e| Error::io(&copy, e))?;
    Ok(copy)
}
