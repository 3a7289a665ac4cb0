//! A TUM trajectory file (`timestamp tx ty tz qx qy qz qw` lines).
#![no_main]
use libfuzzer_sys::fuzz_target;
mod common;

fuzz_target!(|data: &[u8]| {
    let _ = thermalloc_data::tum::read_trajectory(&common::as_file("groundtruth.txt", data));
});
