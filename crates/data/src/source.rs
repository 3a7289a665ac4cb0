//! Frames as values: [`open`] finds the frames that the inputs a user names hold (frame files,
//! folders of them, FLIR recordings, bags), each a [`FrameRef`] with its origin, its display
//! name and its stamp; [`FrameRef::load`] decodes it. A reference holds no pixels and leans on
//! no state of the process: it serialises (serde) and loads the same in another process,
//! reading only its own frame's bytes.

#[cfg(not(target_arch = "wasm32"))]
use crate::bag::{self, BagMessage};
use crate::frame::{is_frame_file, Frame, FrameFile};
use crate::stamp::Stamp;
use crate::{flir, tum};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use thermalloc_core::error::{Error, Result};

/// Where one frame's bytes are.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Origin {
    /// A frame file: PNG, TIFF, or a FLIR `.fff` of one frame.
    File { path: PathBuf },
    /// Frame `index` of a FLIR recording: the bytes `start..end` of the file.
    Flir {
        path: PathBuf,
        index: usize,
        start: u64,
        end: u64,
    },
    /// One message of a bag's image topic.
    #[cfg(not(target_arch = "wasm32"))]
    Bag(BagMessage),
    /// What is left of a container that could not be read to its end (a recording or bag cut
    /// short): loading it gives the reason, after the frames before it.
    Unreadable { path: PathBuf, reason: String },
}

/// One frame, not yet decoded.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrameRef {
    pub origin: Origin,
    /// What outputs call it: the file's path, or a container's path and the frame's index in
    /// it (`rec.seq#3`, `run.mcap#0`).
    pub name: String,
    /// A bag frame's header stamp, else the time a file's name gives (`1234.5.png`), if any.
    pub stamp: Option<Stamp>,
}

/// How [`open`] reads what it is given.
#[derive(Clone, Debug, Default)]
pub struct OpenOptions {
    /// A bag's image topic; None: its only image topic.
    pub image_topic: Option<String>,
}

/// The name of frame `index` of a container: `rec.seq#3`.
pub(crate) fn indexed_name(container: &Path, index: usize) -> String {
    format!("{}#{index}", container.display())
}

impl FrameRef {
    /// A frame file (PNG, TIFF, a one-frame FLIR `.fff`), stamped by its name where it is a
    /// time in seconds.
    pub fn file(path: &Path) -> FrameRef {
        FrameRef {
            origin: Origin::File {
                path: path.to_path_buf(),
            },
            name: path.display().to_string(),
            stamp: tum::frame_timestamp(path).map(Stamp::from_seconds),
        }
    }

    /// Decodes the frame, reading only its bytes, within [`crate::frame::DEFAULT_MAX_PIXELS`].
    pub fn load(&self) -> Result<Frame> {
        self.load_within(crate::frame::DEFAULT_MAX_PIXELS)
    }

    /// [`FrameRef::load`] with a pixel budget, checked against the frame's header before its
    /// pixels are allocated.
    pub fn load_within(&self, max_pixels: usize) -> Result<Frame> {
        match &self.origin {
            Origin::File { path } => Frame::load_within(path, max_pixels),
            Origin::Flir {
                path, start, end, ..
            } => flir::load_range(path, *start..*end, max_pixels),
            #[cfg(not(target_arch = "wasm32"))]
            Origin::Bag(message) => bag::load(message, max_pixels),
            Origin::Unreadable { reason, .. } => Err(Error::Invalid(reason.clone())),
        }
    }

    /// The reference as one line of JSON, to send to another process.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a frame reference serialises")
    }

    /// A reference from [`FrameRef::to_json`].
    pub fn from_json(text: &str) -> Result<FrameRef> {
        serde_json::from_str(text)
            .map_err(|e| Error::Invalid(format!("not a frame reference ({e}): {text:.200}")))
    }
}

/// The frames that `inputs` name, in order: a frame file is itself, a folder its frame files
/// in name order, a FLIR recording and a bag their frames in order. Containers are read once,
/// here, for where each frame is; nothing is kept after.
#[cfg_attr(target_arch = "wasm32", allow(unused_variables))]
pub fn open(inputs: &[PathBuf], options: &OpenOptions) -> Result<Vec<FrameRef>> {
    let mut out = Vec::new();
    for path in files(inputs)? {
        #[cfg(not(target_arch = "wasm32"))]
        if bag::is_bag(&path) {
            out.extend(bag::refs(&path, options.image_topic.as_deref())?);
            continue;
        }
        if flir::is_flir_file(&path) && path.is_file() {
            out.extend(flir::refs(&path)?);
        } else {
            out.push(FrameRef::file(&path));
        }
    }
    Ok(out)
}

/// The inputs with each folder that is not a bag replaced by its frame files in name order.
fn files(inputs: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for input in inputs {
        if input.is_dir() && !is_bag(input) {
            let mut found: Vec<PathBuf> = std::fs::read_dir(input)
                .map_err(|e| Error::io(input, e))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| is_frame_file(p))
                .collect();
            found.sort();
            if found.is_empty() {
                return Err(Error::Frame {
                    path: input.clone(),
                    msg: empty_folder(input),
                });
            }
            out.extend(found);
        } else {
            out.push(input.clone());
        }
    }
    Ok(out)
}

/// Whether `path` is a bag; never on the web, which reads none.
fn is_bag(path: &Path) -> bool {
    #[cfg(not(target_arch = "wasm32"))]
    return bag::is_bag(path);
    #[cfg(target_arch = "wasm32")]
    return {
        let _ = path;
        false
    };
}

/// Why a folder gives no frames: a ROS 2 bag without its `metadata.yaml` names its storage
/// files, anything else what frames were looked for.
fn empty_folder(folder: &Path) -> String {
    #[cfg(not(target_arch = "wasm32"))]
    let storage = bag::storage_files_without_metadata(folder);
    #[cfg(target_arch = "wasm32")]
    let storage: Vec<PathBuf> = Vec::new();
    if storage.is_empty() {
        return "directory holds no .png, .tiff, .jpg (FLIR radiometric), .fff, .seq or .csq \
                frames, and no metadata.yaml of a ROS 2 bag"
            .into();
    }
    let names: Vec<String> = (storage.iter())
        .filter_map(|f| Some(f.file_name()?.to_string_lossy().into_owned()))
        .collect();
    format!(
        "a ROS 2 bag folder without its metadata.yaml: it holds {} but no metadata.yaml to say \
         what they are; `ros2 bag reindex {}` writes one (or give a storage file itself)",
        names.join(", "),
        folder.display()
    )
}
