//! One serialised message: the first byte chooses the wire (CDR or ROS 1) and the type, the
//! rest is the message.
#![no_main]
use libfuzzer_sys::fuzz_target;
use thermalloc_data::bag::{decode_image_message, decode_pose_message, Wire, POSE_TYPES};

fuzz_target!(|data: &[u8]| {
    let [choice, message @ ..] = data else { return };
    let wire = match choice & 1 {
        0 => Wire::Cdr,
        _ => Wire::Ros1,
    };
    match (choice >> 1) % 5 {
        0 => drop(decode_image_message(message, wire, false, 1 << 20)),
        1 => drop(decode_image_message(message, wire, true, 1 << 20)),
        k => drop(decode_pose_message(
            message,
            wire,
            POSE_TYPES[k as usize - 2],
        )),
    }
});
