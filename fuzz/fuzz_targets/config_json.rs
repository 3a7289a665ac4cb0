//! The `thermalloc.config` JSON of a weights file's metadata.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = thermalloc_core::model::config::Config::from_json(text);
    }
});
