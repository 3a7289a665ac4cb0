//! FLIR recordings: FFF files written here from the format (ExifTool's FLIR.pm layout), in
//! every byte order cameras use, as `.fff` and as a `.seq`, whole and cut short. The real
//! recordings in flirpy's source distribution are checked against flirpy by `.ci/run`
//! (`python/tests/test_flir.py`).

use crate::common;

use common::*;
use std::path::{Path, PathBuf};
use thermalloc::data::frame::Pixels;
use thermalloc::data::{open, FrameRef, OpenOptions, Origin};
use thermalloc::Frame;
use thermalloc::FrameFile;

#[derive(Clone, Copy)]
enum Order {
    Little,
    Big,
}

fn put16(out: &mut Vec<u8>, v: u16, order: Order) {
    out.extend(match order {
        Order::Little => v.to_le_bytes(),
        Order::Big => v.to_be_bytes(),
    });
}

fn put32(out: &mut Vec<u8>, v: u32, order: Order) {
    out.extend(match order {
        Order::Little => v.to_le_bytes(),
        Order::Big => v.to_be_bytes(),
    });
}

/// One FFF frame: a header in `header` byte order, a directory of a camera-info record and the
/// raw-data record (its 32-byte header in `raw_header` order, pixels in `pixels` order), in the
/// directory after a palette-like record, as cameras lay them out.
fn fff(
    width: u16,
    height: u16,
    counts: &[u16],
    header: Order,
    raw_header: Order,
    pixels: Order,
) -> Vec<u8> {
    let records = 3u32;
    let directory = 64u32;
    let info_offset = directory + 32 * records;
    let info_len = 100u32;
    let raw_offset = info_offset + info_len;
    let raw_len = 32 + 2 * counts.len() as u32;
    let mut out = Vec::new();
    out.extend(b"FFF\0");
    out.extend(b"thermalloc-test\0");
    put32(&mut out, 100, header); // version
    put32(&mut out, directory, header);
    put32(&mut out, records, header);
    put32(&mut out, 2, header); // next free index
    put16(&mut out, 0, header); // swap pattern
    out.resize(64, 0);
    let record = |out: &mut Vec<u8>, kind: u16, subtype: u16, offset: u32, length: u32| {
        put16(out, kind, header);
        put16(out, subtype, header);
        put32(out, 100, header);
        put32(out, 1, header);
        put32(out, offset, header);
        put32(out, length, header);
        out.resize(out.len() + 12, 0);
    };
    record(&mut out, 0x20, 1, info_offset, info_len);
    let subtype = match pixels {
        Order::Big => 1,
        Order::Little => 2,
    };
    record(&mut out, 1, subtype, raw_offset, raw_len);
    record(&mut out, 0, 0, 0, 0); // a free entry
    out.resize(out.len() + info_len as usize, 0x5a);
    put16(&mut out, 2, raw_header);
    put16(&mut out, width, raw_header);
    put16(&mut out, height, raw_header);
    out.resize(out.len() + 26, 0);
    for &c in counts {
        put16(&mut out, c, pixels);
    }
    out
}

fn counts(width: u16, height: u16, seed: u64) -> Vec<u16> {
    let mut r = rng(seed);
    positive(&mut r, width as usize * height as usize, 2000.0, 16000.0)
        .iter()
        .map(|v| *v as u16)
        .collect()
}

fn sixteen(frame: &Frame) -> (usize, usize, Vec<u16>) {
    match &frame.pixels {
        Pixels::Sixteen(p) => (frame.width, frame.height, p.clone()),
        Pixels::Eight(_) => panic!("an FFF frame is 16-bit"),
    }
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, bytes).unwrap();
    path
}

#[test]
fn fff_frames_in_every_byte_order_give_their_counts() {
    let dir = temp_dir("flir-orders");
    let cases = [
        ("little", Order::Little, Order::Little, Order::Little),
        // The Duo Pro R: a big-endian header, the raw record's own header and pixels little.
        ("duo-pro-r", Order::Big, Order::Little, Order::Little),
        ("big", Order::Big, Order::Big, Order::Big),
        ("mixed", Order::Little, Order::Big, Order::Big),
    ];
    for (i, (name, header, raw, pixels)) in cases.into_iter().enumerate() {
        let (w, h) = (37 + i as u16, 29);
        let want = counts(w, h, i as u64);
        let path = write(
            &dir,
            &format!("{name}.fff"),
            &fff(w, h, &want, header, raw, pixels),
        );
        let got = sixteen(&Frame::load(&path).unwrap());
        assert_eq!(got, (w as usize, h as usize, want), "{name}");
    }
}

#[test]
fn a_seq_is_its_frames_in_order_and_a_cut_one_names_its_offset() {
    let dir = temp_dir("flir-seq");
    let frames: Vec<Vec<u16>> = (0..3).map(|i| counts(40, 30, 10 + i)).collect();
    let bytes: Vec<Vec<u8>> = (frames.iter())
        .map(|c| fff(40, 30, c, Order::Big, Order::Little, Order::Little))
        .collect();
    let whole = write(&dir, "rec.seq", &bytes.concat());
    let refs = open(std::slice::from_ref(&whole), &OpenOptions::default()).unwrap();
    let names: Vec<&str> = refs.iter().map(|r| r.name.as_str()).collect();
    let want_names: Vec<String> = (0..3).map(|i| format!("{}#{i}", whole.display())).collect();
    assert_eq!(names, want_names);
    for (r, want) in common::pairs(&refs, &frames) {
        assert_eq!(sixteen(&r.load().unwrap()).2, *want, "{}", r.name);
        // A reference sent elsewhere (as JSON) loads the same frame, reading only its bytes.
        let sent = FrameRef::from_json(&r.to_json()).unwrap();
        assert_eq!(sent, *r);
        assert_eq!(sixteen(&sent.load().unwrap()).2, *want, "{}", r.name);
    }
    let Origin::Flir { start, end, .. } = refs[1].origin else {
        panic!("{:?}", refs[1].origin)
    };
    assert_eq!(
        (start, end),
        (
            bytes[0].len() as u64,
            (bytes[0].len() + bytes[1].len()) as u64
        )
    );
    // The file alone is refused as one frame: it holds three.
    let e = Frame::load(&whole).unwrap_err().to_string();
    assert!(e.contains("a recording of 3 frames"), "{e}");
    // A reference past the end of a file that shrank says so.
    let mut past = refs[2].clone();
    if let Origin::Flir { start, end, .. } = &mut past.origin {
        (*start, *end) = (*end, *end + 10);
    }
    let e = past.load().unwrap_err().to_string();
    assert!(
        e.contains("the recording changed since it was opened"),
        "{e}"
    );
    // Cut inside the third frame's pixels: two whole frames, then the error at its offset.
    let mut cut = bytes.concat();
    let third = bytes[0].len() + bytes[1].len();
    cut.truncate(third + bytes[2].len() - 100);
    let cut = write(&dir, "cut.seq", &cut);
    let refs = open(std::slice::from_ref(&cut), &OpenOptions::default()).unwrap();
    assert_eq!(refs.len(), 3);
    assert_eq!(sixteen(&refs[1].load().unwrap()).2, frames[1]);
    let e = refs[2].load().unwrap_err().to_string();
    assert!(
        e.contains(&format!("a truncated FFF frame at byte offset {third}")),
        "{e}"
    );
    assert!(e.contains("cut.seq"), "{e}");
}

#[test]
fn infer_takes_every_frame_of_a_recording_and_keeps_going_past_a_cut() {
    let dir = temp_dir("flir-infer");
    let frames: Vec<Vec<u16>> = (0..3).map(|i| counts(96, 64, 20 + i)).collect();
    let bytes: Vec<Vec<u8>> = (frames.iter())
        .map(|c| fff(96, 64, c, Order::Little, Order::Little, Order::Little))
        .collect();
    let mut cut = bytes.concat();
    cut.truncate(cut.len() - 7);
    let seq = write(&dir, "rec.seq", &cut);
    // The same counts as 16-bit PNGs.
    let pngs: Vec<PathBuf> = (frames.iter().enumerate())
        .map(|(i, c)| {
            let path = dir.join(format!("frame{i}.png"));
            Frame::from_u16(96, 64, c.clone())
                .unwrap()
                .save(&path)
                .unwrap();
            path
        })
        .collect();
    let infer = |args: &[&Path], extra: &[&str]| {
        thermalloc()
            .args(["infer", "--weights"])
            .arg(fixtures_dir().join("tiny.safetensors"))
            .args(extra)
            .args(args)
            .output()
            .unwrap()
    };
    let stopped = infer(&[&seq], &[]);
    assert_eq!(stopped.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&stopped.stderr);
    let offset = bytes[0].len() + bytes[1].len();
    assert!(
        stderr.contains(&format!("byte offset {offset}")),
        "{stderr}"
    );
    let kept = infer(&[&seq], &["--keep-going"]);
    assert_succeeded(&kept);
    let png_out = infer(&[&pngs[0], &pngs[1]], &[]);
    assert_succeeded(&png_out);
    let got = parse_poses(&String::from_utf8(kept.stdout).unwrap());
    let want = parse_poses(&String::from_utf8(png_out.stdout).unwrap());
    assert_eq!(got.len(), 2, "the two whole frames");
    assert_eq!(
        got, want,
        "a recording's frames pose as PNGs of their counts"
    );
}
