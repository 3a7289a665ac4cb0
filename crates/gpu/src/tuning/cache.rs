//! The timing cache: one JSON file per adapter under the cache folder, holding the picks of
//! every tuned op. Its identity (adapter, driver, vendor and device ids, wgpu, the crate and a
//! hash of every shader) is checked on load: a stale, corrupt or truncated file is ignored with
//! one warning and rewritten, never trusted. Written atomically.

use crate::kernels::shaders;
use crate::precision::Precision;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use thermalloc_core::files::write_atomically;

/// The wgpu the crate is built with (Cargo.toml pins it; `tests/tuning.rs` checks the lock).
pub const WGPU_VERSION: &str = "30.0.2";

/// FNV-1a, 64 bits: stable across builds and platforms, unlike the std hasher.
pub fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

/// What a cache file is valid for.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Identity {
    pub adapter: String,
    pub driver: String,
    pub driver_info: String,
    pub vendor: u32,
    pub device: u32,
    pub backend: String,
    pub wgpu: String,
    pub thermalloc: String,
    /// FNV-1a of every shader module's text, in hex.
    pub shaders: String,
}

impl Identity {
    pub fn of(i: &wgpu::AdapterInfo) -> Identity {
        let mut all = String::new();
        for s in shaders() {
            all.push_str(&s.text(Precision::F32));
        }
        Identity {
            adapter: i.name.clone(),
            driver: i.driver.clone(),
            driver_info: i.driver_info.clone(),
            vendor: i.vendor,
            device: i.device,
            backend: format!("{:?}", i.backend),
            wgpu: WGPU_VERSION.to_string(),
            thermalloc: thermalloc_core::VERSION.to_string(),
            shaders: format!("{:016x}", fnv1a(all.as_bytes())),
        }
    }

    /// The file of this adapter in `dir`: named by the adapter alone, so that a file of an older
    /// driver, wgpu, crate or shader set is found, seen to be stale and replaced.
    pub fn file(&self, dir: &Path) -> PathBuf {
        self.file_of("tuning", dir)
    }

    /// The file named `kind-<adapter hash>.json` in `dir` ("tuning", "peaks").
    pub fn file_of(&self, kind: &str, dir: &Path) -> PathBuf {
        let adapter = format!(
            "{}|{}|{}|{}",
            self.adapter, self.vendor, self.device, self.backend
        );
        dir.join(format!("{kind}-{:016x}.json", fnv1a(adapter.as_bytes())))
    }
}

/// One op's pick, with the times that chose it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Entry {
    pub variant: String,
    /// Median seconds per dispatch of each variant that agreed.
    pub seconds: BTreeMap<String, f64>,
}

#[derive(Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TimingCache {
    pub identity: Option<Identity>,
    pub entries: BTreeMap<String, Entry>,
}

impl TimingCache {
    /// The cache in `file` when it is there and valid for `identity`; else an empty one, with
    /// one warning for a file that is there but corrupt or stale.
    pub fn load(file: &Path, identity: &Identity) -> TimingCache {
        let empty = || TimingCache {
            identity: Some(identity.clone()),
            entries: BTreeMap::new(),
        };
        let unreadable = |why: String| {
            log::warn!(
                "the timing cache {} is unreadable ({why}): ignored, and rewritten after tuning",
                file.display()
            );
            empty()
        };
        let bytes = match std::fs::read(file) {
            Ok(bytes) => bytes,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return empty(),
            Err(e) => return unreadable(e.to_string()),
        };
        let text = match String::from_utf8(bytes) {
            Ok(text) => text,
            Err(e) => return unreadable(format!("not UTF-8: {e}")),
        };
        match serde_json::from_str::<TimingCache>(&text) {
            Ok(c) if c.identity.as_ref() == Some(identity) => c,
            Ok(_) => {
                log::warn!(
                    "the timing cache {} is for another driver, wgpu, thermalloc or shader \
                     version: ignored, and rewritten after tuning",
                    file.display()
                );
                empty()
            }
            Err(e) => unreadable(e.to_string()),
        }
    }

    pub fn save(&self, file: &Path) -> thermalloc_core::Result<()> {
        if let Some(dir) = file.parent() {
            std::fs::create_dir_all(dir).map_err(|e| thermalloc_core::Error::io(dir, e))?;
        }
        let text = serde_json::to_string_pretty(self).expect("serialisable");
        write_atomically(file, text.as_bytes())
    }
}
