//! A FLIR recording: the first byte chooses how it is named (`.seq`, `.csq`, `.fff`, `.jpg`),
//! the rest is the file; every frame found is loaded.
#![no_main]
use libfuzzer_sys::fuzz_target;
mod common;

fuzz_target!(|data: &[u8]| {
    let [choice, file @ ..] = data else { return };
    let name = ["rec.seq", "rec.csq", "frame.fff", "IR.jpg"][*choice as usize % 4];
    common::open_and_load(&common::as_file(name, file));
});
