//! Reading a safetensors file into f32 tensors, strictly (§1): every tensor the model takes is
//! checked for shape and finiteness, and what it does not take is listed.

use crate::error::{Error, Result};
use crate::model::config::Config;
use safetensors::{Dtype, SafeTensors};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The metadata key that holds the config JSON.
pub const CONFIG_KEY: &str = "thermalloc.config";

#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

impl Tensor {
    pub fn new(shape: Vec<usize>, data: Vec<f32>) -> Self {
        debug_assert_eq!(shape.iter().product::<usize>(), data.len());
        Tensor { shape, data }
    }
}

/// One tensor of the file, still in its stored dtype.
struct Stored {
    dtype: Dtype,
    shape: Vec<usize>,
    bytes: std::ops::Range<usize>,
}

/// Every tensor of one file, widened to f32 when the model takes it (so unused tensors of any
/// dtype, such as int64 `num_batches_tracked`, are no obstacle), and which were taken.
pub struct TensorStore {
    pub path: PathBuf,
    bytes: Vec<u8>,
    tensors: BTreeMap<String, Stored>,
    taken: BTreeSet<String>,
    /// Put before every key taken (MapNet's `mapnet.`).
    prefix: String,
    /// The config from the metadata, or None when the file carries none.
    pub config_json: Option<String>,
}

fn widen(key: &str, dtype: Dtype, bytes: &[u8]) -> Result<Vec<f32>> {
    let words = |n: usize| bytes.chunks_exact(n);
    Ok(match dtype {
        Dtype::F32 => words(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect(),
        Dtype::F16 => words(2)
            .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
            .collect(),
        Dtype::BF16 => words(2)
            .map(|b| half::bf16::from_le_bytes([b[0], b[1]]).to_f32())
            .collect(),
        other => {
            return Err(Error::BadTensor {
                key: key.to_string(),
                msg: format!("dtype {other:?} is not supported (F32, F16 and BF16 are)"),
            })
        }
    })
}

impl TensorStore {
    pub fn open(path: &Path) -> Result<TensorStore> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        TensorStore::from_bytes(path, bytes)
    }

    pub fn from_bytes(path: &Path, bytes: Vec<u8>) -> Result<TensorStore> {
        let bad = |msg: String| Error::WeightsFile {
            path: path.to_path_buf(),
            msg,
        };
        let (header_len, metadata) = SafeTensors::read_metadata(&bytes)
            .map_err(|e| bad(format!("not a valid safetensors file: {e}")))?;
        // Validates every offset and size against the file.
        SafeTensors::deserialize(&bytes)
            .map_err(|e| bad(format!("not a valid safetensors file: {e}")))?;
        let config_json = metadata
            .metadata()
            .as_ref()
            .and_then(|m| m.get(CONFIG_KEY).cloned());
        let start = 8 + header_len;
        let tensors = metadata
            .tensors()
            .into_iter()
            .map(|(key, info)| {
                let (a, b) = info.data_offsets;
                let stored = Stored {
                    dtype: info.dtype,
                    shape: info.shape.clone(),
                    bytes: start + a..start + b,
                };
                (key, stored)
            })
            .collect();
        Ok(TensorStore {
            path: path.to_path_buf(),
            bytes,
            tensors,
            taken: BTreeSet::new(),
            prefix: String::new(),
            config_json,
        })
    }

    /// The config of §2: the metadata's, or the defaults when there is none.
    pub fn config(&self) -> Result<Config> {
        match &self.config_json {
            Some(text) => Config::from_json(text),
            None => Ok(Config::default()),
        }
    }

    /// From now on every key taken or looked up is read as `prefix` + key.
    pub fn set_prefix(&mut self, prefix: &str) {
        self.prefix = prefix.to_string();
    }

    pub fn contains(&self, key: &str) -> bool {
        let key = format!("{}{key}", self.prefix);
        self.tensors.contains_key(&key)
    }

    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.tensors.keys().map(String::as_str)
    }

    /// Takes a tensor of exactly this shape, as `load_state_dict(strict=True)` would.
    pub fn take(&mut self, key: &str, expected: &[usize]) -> Result<Vec<f32>> {
        let t = self.take_any(key, expected)?;
        if t.shape != expected {
            return Err(Error::ShapeMismatch {
                key: format!("{}{key}", self.prefix),
                expected: expected.to_vec(),
                found: t.shape,
            });
        }
        Ok(t.data)
    }

    /// Takes a tensor whatever its shape; `expected` only words the error when it is missing.
    pub fn take_any(&mut self, key: &str, expected: &[usize]) -> Result<Tensor> {
        let key = &format!("{}{key}", self.prefix);
        let stored = self.tensors.get(key).ok_or_else(|| Error::MissingTensor {
            key: key.to_string(),
            expected: expected.to_vec(),
        })?;
        let data = widen(key, stored.dtype, &self.bytes[stored.bytes.clone()])?;
        if let Some(i) = data.iter().position(|x| !x.is_finite()) {
            return Err(Error::BadTensor {
                key: key.to_string(),
                msg: format!("element {i} is {} (NaN or Inf is refused)", data[i]),
            });
        }
        let shape = stored.shape.clone();
        self.taken.insert(key.to_string());
        Ok(Tensor::new(shape, data))
    }

    /// Keys present in the file that the model did not take (a classifier, `num_batches_tracked`).
    pub fn unused(&self) -> Vec<&str> {
        self.keys().filter(|k| !self.taken.contains(*k)).collect()
    }
}
