//! The one error type of the crate: every message names what is wrong (file, key, shape, field).

use std::path::PathBuf;

pub type Result<T, E = Error> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("weights file {}: {msg}", path.display())]
    WeightsFile { path: PathBuf, msg: String },
    #[error("weights: missing tensor `{key}` (expected shape {expected:?})")]
    MissingTensor { key: String, expected: Vec<usize> },
    #[error("weights: tensor `{key}` has shape {found:?}, expected {expected:?}")]
    ShapeMismatch {
        key: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    #[error("weights: tensor `{key}`: {msg}")]
    BadTensor { key: String, msg: String },
    #[error("metadata `thermalloc.config` is not valid JSON: {0}")]
    ConfigJson(String),
    #[error("config field `{field}`: {msg}")]
    ConfigField { field: String, msg: String },
    #[error("frame {}: {msg}", path.display())]
    Frame { path: PathBuf, msg: String },
    /// A frame whose header says more pixels than the decoding budget allows, refused before
    /// any pixel is allocated.
    #[error(
        "frame {}: {width}×{height} is {} pixels, over the budget of {max_pixels} \
         (max_pixels)",
        path.display(),
        width.saturating_mul(*height)
    )]
    FrameTooLarge {
        path: PathBuf,
        width: usize,
        height: usize,
        max_pixels: usize,
    },
    #[error("{0}")]
    NoAdapter(String),
    #[error("GPU: {0}")]
    Gpu(String),
    #[error("{0}")]
    Invalid(String),
    /// A valid request this build or adapter cannot carry out.
    #[error("{0}")]
    Unsupported(String),
}

impl Error {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn field(field: &str, msg: impl Into<String>) -> Self {
        Error::ConfigField {
            field: field.to_string(),
            msg: msg.into(),
        }
    }
}
