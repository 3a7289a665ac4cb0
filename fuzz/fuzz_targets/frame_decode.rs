//! A frame's bytes as a request body brings them: PNG, TIFF, FFF or radiometric JPEG.
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;
use thermalloc_data::FrameFile;

fuzz_target!(|data: &[u8]| {
    let _ = thermalloc_core::frame::Frame::decode(data, Path::new("fuzz"));
});
