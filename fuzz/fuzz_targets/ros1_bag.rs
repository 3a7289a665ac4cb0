//! A bag (run.bag): its topics, each image message's frame, and the poses matched to them.
#![no_main]
use libfuzzer_sys::fuzz_target;
mod common;

fuzz_target!(|data: &[u8]| {
    let path = common::as_file("run.bag", data);
    common::open_and_load(&path);
    let _ = thermalloc_data::bag::sequence(&path, None, None, 0.05);
});
