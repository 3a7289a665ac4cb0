//! A weights file: the safetensors header, its metadata's config, and the model built from it.
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;
use thermalloc_core::model::weights::TensorStore;
use thermalloc_core::model::Model;

fuzz_target!(|data: &[u8]| {
    if let Ok(mut store) = TensorStore::from_bytes(Path::new("fuzz.safetensors"), data.to_vec()) {
        if let Ok(config) = store.config() {
            let _ = Model::from_store(&mut store, config);
        }
    }
});
