//! Frames as values: `data::open` gives references that name their frame's place (a bag's
//! message, a recording's byte range) and load it alone, with no state kept in the process.
//! Bags here are MCAPs written with the `mcap` crate, of `sensor_msgs/msg/Image` in CDR.

use crate::common;

use common::*;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use thermalloc::data::frame::Pixels;
use thermalloc::data::{open, FrameRef, OpenOptions, Origin};
use thermalloc::Frame;

/// A mono16 `sensor_msgs/msg/Image` in little-endian CDR.
fn image_cdr(sec: i32, frame: &Frame) -> Vec<u8> {
    let Pixels::Sixteen(pixels) = &frame.pixels else {
        panic!("a 16-bit frame")
    };
    let mut out = vec![0, 1, 0, 0];
    let align = |out: &mut Vec<u8>, n: usize| {
        while !(out.len() - 4).is_multiple_of(n) {
            out.push(0);
        }
    };
    let string = |out: &mut Vec<u8>, s: &str| {
        out.extend((s.len() as u32 + 1).to_le_bytes());
        out.extend(s.as_bytes());
        out.push(0);
    };
    out.extend(sec.to_le_bytes());
    out.extend(7u32.to_le_bytes());
    string(&mut out, "thermal");
    align(&mut out, 4);
    out.extend((frame.height as u32).to_le_bytes());
    out.extend((frame.width as u32).to_le_bytes());
    string(&mut out, "mono16");
    out.push(0); // is_bigendian
    align(&mut out, 4);
    out.extend((frame.width as u32 * 2).to_le_bytes());
    out.extend((pixels.len() as u32 * 2).to_le_bytes());
    for p in pixels {
        out.extend(p.to_le_bytes());
    }
    out
}

/// An MCAP (profile ros2) with one Image topic per entry, its frames stamped 1, 2, 3, … s.
fn write_bag(path: &Path, topics: &[(&str, &[Frame])]) {
    let file = std::fs::File::create(path).unwrap();
    let mut w = mcap::WriteOptions::new()
        .profile("ros2")
        .create(std::io::BufWriter::new(file))
        .unwrap();
    let schema = w
        .add_schema("sensor_msgs/msg/Image", "ros2msg", b"")
        .unwrap();
    for (topic, frames) in topics {
        let channel = w
            .add_channel(schema, topic, "cdr", &BTreeMap::new())
            .unwrap();
        for (i, frame) in frames.iter().enumerate() {
            let time = (i as u64 + 1) * 1_000_000_000;
            let header = mcap::records::MessageHeader {
                channel_id: channel,
                sequence: i as u32,
                log_time: time,
                publish_time: time,
            };
            w.write_to_known_channel(&header, &image_cdr(i as i32 + 1, frame))
                .unwrap();
        }
    }
    w.finish().unwrap();
}

fn frames(n: usize, seed: u64) -> Vec<Frame> {
    (0..n as u64)
        .map(|i| thermalloc::data::frame::synthetic_frame(40, 30, true, seed + i))
        .collect()
}

fn on(topic: &str) -> OpenOptions {
    OpenOptions {
        image_topic: Some(topic.into()),
    }
}

#[test]
fn a_bag_read_on_each_of_two_image_topics_gives_each_topic_s_frames() {
    let dir = temp_dir("sources-two-topics");
    let bag = dir.join("two.mcap");
    let (left, right) = (frames(3, 10), frames(4, 20));
    write_bag(&bag, &[("/left", &left), ("/right", &right)]);
    // Both opened before either is loaded: each reference says which topic it is.
    let inputs = [bag.clone()];
    let left_refs = open(&inputs, &on("/left")).unwrap();
    let right_refs = open(&inputs, &on("/right")).unwrap();
    for (refs, want) in [(&left_refs, &left), (&right_refs, &right)] {
        for (i, (r, frame)) in pairs(refs, want).enumerate() {
            assert_eq!(r.name, format!("{}#{i}", bag.display()));
            assert_eq!(r.stamp.map(|s| s.sec), Some(i as i32 + 1));
            assert_eq!(r.load().unwrap(), *frame, "{}", r.name);
        }
    }
    let e = open(&inputs, &OpenOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("2 image topics") && e.contains("/left, /right"),
        "{e}"
    );
}

#[test]
fn a_bag_frame_s_reference_loads_in_a_fresh_process_from_its_json() {
    const NAME: &str = "sources::a_bag_frame_s_reference_loads_in_a_fresh_process_from_its_json";
    if alone(NAME) {
        return load_the_reference_given();
    }
    let dir = temp_dir("sources-json");
    let bag = dir.join("run.mcap");
    let want = frames(5, 40);
    write_bag(&bag, &[("/thermal", &want)]);
    let refs = open(std::slice::from_ref(&bag), &OpenOptions::default()).unwrap();
    let Origin::Bag(message) = &refs[3].origin else {
        panic!("{:?}", refs[3].origin)
    };
    assert_eq!((message.topic.as_str(), message.index), ("/thermal", 3));
    // What another process gets: the JSON alone, loaded by a new binary's run.
    let json = refs[3].to_json();
    assert_eq!(FrameRef::from_json(&json).unwrap(), refs[3]);
    let said = run_alone(NAME, &[("THERMALLOC_TEST_REF", &json)]);
    let Pixels::Sixteen(pixels) = &want[3].pixels else {
        unreachable!()
    };
    let sum: u64 = pixels.iter().map(|&p| p as u64).sum();
    assert!(said.contains(&format!("loaded 40x30, sum {sum}")), "{said}");
    let e = FrameRef::from_json("{\"origin\": 3}")
        .unwrap_err()
        .to_string();
    assert!(e.contains("not a frame reference"), "{e}");
}

/// What the fresh process does: the reference its JSON gives, loaded and summed.
fn load_the_reference_given() {
    let json = std::env::var("THERMALLOC_TEST_REF").expect("THERMALLOC_TEST_REF");
    let frame = FrameRef::from_json(&json).unwrap().load().unwrap();
    let Pixels::Sixteen(pixels) = &frame.pixels else {
        panic!("16-bit")
    };
    let sum: u64 = pixels.iter().map(|&p| p as u64).sum();
    println!("loaded {}x{}, sum {sum}", frame.width, frame.height);
}

/// Memory in a process of its own: the suite's other tests would move it.
#[test]
fn memory_after_reading_twenty_bags_stays_flat() {
    const NAME: &str = "sources::memory_after_reading_twenty_bags_stays_flat";
    if !alone(NAME) {
        let said = run_alone(NAME, &[]);
        for line in said.lines().filter(|l| l.starts_with("bags:")) {
            eprintln!("{line}");
        }
        return;
    }
    let dir = temp_dir("sources-twenty-bags");
    // 20 bags of 12 frames of 320×240 16-bit: 1.8 MiB of pixels each, 37 MiB in all.
    let bags: Vec<PathBuf> = (0..20)
        .map(|b| {
            let frames: Vec<Frame> = (0..12)
                .map(|i| thermalloc::data::frame::synthetic_frame(320, 240, true, b * 100 + i))
                .collect();
            let path = dir.join(format!("bag{b:02}.mcap"));
            write_bag(&path, &[("/thermal", &frames)]);
            path
        })
        .collect();
    let read = |bag: &PathBuf| {
        let refs = open(std::slice::from_ref(bag), &OpenOptions::default()).unwrap();
        let frames: Vec<Frame> = refs.iter().map(|r| r.load().unwrap()).collect();
        assert_eq!(frames.len(), 12);
    };
    read(&bags[0]);
    read(&bags[0]);
    let after_one = resident_kib();
    bags.iter().for_each(read);
    let after_all = resident_kib();
    println!("bags: {after_one} KiB after one bag, {after_all} KiB after twenty");
    // A process that kept each bag's frames would hold 35 MiB more.
    assert!(
        after_all < after_one + 8 * 1024,
        "resident memory grew from {after_one} to {after_all} KiB over 20 bags"
    );
}

fn file_ref(name: &str, stamp: Option<f64>) -> FrameRef {
    use thermalloc::data::bag::Stamp;
    FrameRef {
        origin: Origin::File {
            path: PathBuf::from(format!("/seq/{name}.png")),
        },
        name: format!("{name}.png"),
        stamp: stamp.map(Stamp::from_seconds),
    }
}

/// What `infer` writes: frames named and timed by their references, a skipped frame left out.
#[test]
fn a_skipped_frame_is_left_out_and_the_others_keep_their_names_and_times() {
    use thermalloc::data::Posed;
    use thermalloc::Pose;
    let frames = [
        file_ref("1000.5", Some(1000.5)),
        file_ref("a", None),
        file_ref("b", None),
    ];
    let pose = |x: f32| Some(Pose::from_array([x, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]));
    let poses = [pose(1.0), None, pose(3.0)];
    let posed = Posed::new(&frames, &poses).unwrap();
    let csv = posed.csv();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), 3, "{csv}");
    assert!(lines[1].starts_with("1000.5.png,1,"), "{csv}");
    assert!(lines[2].starts_with("b.png,3,"), "{csv}");
    // TUM: the name where it is a time, else the index (2, not 1: the skipped frame counts).
    let tum = posed.tum();
    let times: Vec<&str> = (tum.lines().skip(1))
        .map(|l| l.split(' ').next().unwrap())
        .collect();
    assert_eq!(times, ["1000.5", "2"], "{tum}");
    assert!(posed
        .mcap("/pose", "map")
        .unwrap()
        .starts_with(b"\x89MCAP0\r\n"));
    let err = Posed::new(&frames, &poses[..2]).err().unwrap().to_string();
    assert!(err.contains("2 poses for 3 frames"), "{err}");
}
