//! A raw camera stream: the first two bytes choose the frame size and format, the rest is the
//! stream.
#![no_main]
use libfuzzer_sys::fuzz_target;
use thermalloc_data::raw::{PixelFormat, RawFrames};

fuzz_target!(|data: &[u8]| {
    let [w, h, rest @ ..] = data else { return };
    let format = match w & 1 {
        0 => PixelFormat::Gray16le,
        _ => PixelFormat::Gray8,
    };
    let (width, height) = (*w as usize % 64, *h as usize % 64);
    if let Ok(frames) = RawFrames::new(rest, "fuzz", width, height, format) {
        for frame in frames.take(1000) {
            let _ = frame;
        }
    }
});
