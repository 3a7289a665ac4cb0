//! What the targets share: the input written to a file of the process's own, for the parsers
//! that read files (bags, recordings, datasets).
// Each target uses part of it.
#![allow(dead_code)]

use std::path::PathBuf;

/// `data` as the file `name` in a folder of this process's own, rewritten for each input.
pub fn as_file(name: &str, data: &[u8]) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("thermalloc-fuzz-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    std::fs::write(&path, data).unwrap();
    path
}

/// Every frame a container holds, opened and loaded, errors allowed.
pub fn open_and_load(path: &std::path::Path) {
    let options = thermalloc_data::OpenOptions::default();
    if let Ok(refs) = thermalloc_data::open(&[path.to_path_buf()], &options) {
        for r in refs {
            let _ = r.load();
        }
    }
}
