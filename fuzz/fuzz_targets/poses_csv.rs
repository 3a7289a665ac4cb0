//! A dataset folder's poses.csv.
#![no_main]
use libfuzzer_sys::fuzz_target;
mod common;

fuzz_target!(|data: &[u8]| {
    let csv = common::as_file("poses.csv", data);
    let _ = thermalloc_data::dataset::read_poses_csv(csv.parent().unwrap());
});
