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

/// An FFF of [`fff`]'s layout (little-endian throughout) whose raw record holds `image` after
/// its 32-byte header, with `subtype`.
fn fff_with_image(width: u16, height: u16, subtype: u16, image: &[u8]) -> Vec<u8> {
    let mut bytes = fff(
        width,
        height,
        &[],
        Order::Little,
        Order::Little,
        Order::Little,
    );
    bytes.extend(image);
    // The raw record is the directory's second entry: its subtype at +2, its length at +0x10.
    let entry = 64 + 32;
    bytes[entry + 2..entry + 4].copy_from_slice(&subtype.to_le_bytes());
    let length = 32 + image.len() as u32;
    bytes[entry + 0x10..entry + 0x14].copy_from_slice(&length.to_le_bytes());
    bytes
}

/// A JPEG-LS stream of the counts (lossless, 16-bit).
fn jpeg_ls(counts: &[u16], width: u16, height: u16) -> Vec<u8> {
    let mut out = Vec::new();
    jpegls::encode(counts, width as u32, height as u32, &mut out).unwrap();
    out
}

/// A 16-bit grayscale PNG of `samples` as they are.
fn png16(width: u16, height: u16, samples: &[u16]) -> Vec<u8> {
    let img = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(
        width as u32,
        height as u32,
        samples.to_vec(),
    )
    .unwrap();
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

/// A JPEG: SOI, a JFIF APP0, the given APP1 bodies, a stand-in scan, EOI.
fn jpeg_with_app1(bodies: &[Vec<u8>]) -> Vec<u8> {
    let mut out = vec![0xFF, 0xD8];
    let segment = |out: &mut Vec<u8>, marker: u8, body: &[u8]| {
        out.extend([0xFF, marker]);
        out.extend((2 + body.len() as u16).to_be_bytes());
        out.extend(body);
    };
    segment(&mut out, 0xE0, b"JFIF\0\x01\x01\0\0\x01\0\x01\0\0");
    for body in bodies {
        segment(&mut out, 0xE1, body);
    }
    segment(&mut out, 0xDA, &[1, 1, 0, 0, 63, 0]);
    out.extend([0x12, 0x34, 0xFF, 0xD9]);
    out
}

/// The FLIR APP1 bodies of an FFF split in parts of `size` bytes, in the order `order` gives.
fn flir_segments(fff: &[u8], size: usize, order: &[usize]) -> Vec<Vec<u8>> {
    let parts: Vec<&[u8]> = fff.chunks(size).collect();
    let last = parts.len() as u8 - 1;
    (order.iter())
        .map(|&i| [b"FLIR\0\x01".as_slice(), &[i as u8, last], parts[i]].concat())
        .collect()
}

#[test]
fn a_png_raw_record_gives_its_samples_byte_swapped_as_flir_stores_them() {
    let (w, h) = (23, 17);
    let want = counts(w, h, 31);
    let swapped: Vec<u16> = want.iter().map(|c| c.swap_bytes()).collect();
    let dir = temp_dir("flir-png");
    let path = write(
        &dir,
        "png.fff",
        &fff_with_image(w, h, 3, &png16(w, h, &swapped)),
    );
    assert_eq!(
        sixteen(&Frame::load(&path).unwrap()),
        (w as usize, h as usize, want)
    );
    // An 8-bit PNG, or one of another size, is named as such.
    let eight = image::GrayImage::new(w as u32, h as u32);
    let mut png8 = std::io::Cursor::new(Vec::new());
    eight.write_to(&mut png8, image::ImageFormat::Png).unwrap();
    let path = write(&dir, "png8.fff", &fff_with_image(w, h, 3, png8.get_ref()));
    let msg = Frame::load(&path).unwrap_err().to_string();
    assert!(
        msg.contains("a 23×17 16-bit grayscale PNG was expected"),
        "{msg}"
    );
    let path = write(&dir, "none.fff", &fff_with_image(w, h, 3, &[0; 40]));
    let msg = Frame::load(&path).unwrap_err().to_string();
    assert!(msg.contains("subtype 3 (PNG) that holds no PNG"), "{msg}");
}

#[test]
fn a_jpeg_ls_raw_record_is_checked_against_the_record_s_size() {
    let (w, h) = (19u16, 11u16);
    let want = counts(w, h, 32);
    let stream = jpeg_ls(&want, w, h);
    let dir = temp_dir("flir-jpeg-ls");
    let path = write(&dir, "ok.fff", &fff_with_image(w, h, 4, &stream));
    assert_eq!(
        sixteen(&Frame::load(&path).unwrap()),
        (w as usize, h as usize, want)
    );
    // The raw header says one size, the stream another: refused before decoding.
    let mut wrong = fff_with_image(w, h, 4, &stream);
    let raw = wrong.len() - stream.len() - 32;
    wrong[raw + 2..raw + 4].copy_from_slice(&(w + 1).to_le_bytes());
    let path = write(&dir, "wrong.fff", &wrong);
    let msg = Frame::load(&path).unwrap_err().to_string();
    assert!(
        msg.contains("raw JPEG-LS image that is 19×11 with 1 component(s)")
            && msg.contains("20×11, was expected"),
        "{msg}"
    );
    // Cut anywhere, the stream is an error, never a panic.
    for cut in [4, 20, stream.len() / 2, stream.len() - 2] {
        let path = write(&dir, "cut.fff", &fff_with_image(w, h, 4, &stream[..cut]));
        let msg = Frame::load(&path).unwrap_err().to_string();
        assert!(
            msg.contains("raw JPEG-LS image that"),
            "cut at {cut}: {msg}"
        );
    }
}

#[test]
fn a_radiometric_jpeg_reassembles_its_flir_segments_in_index_order() {
    let (w, h) = (31, 21);
    let want = counts(w, h, 33);
    let fff = fff(w, h, &want, Order::Big, Order::Little, Order::Little);
    let dir = temp_dir("flir-jpeg");
    // Three segments, stored out of order: their indices say where each part goes.
    let size = fff.len().div_ceil(3);
    let path = write(
        &dir,
        "IR_0001.jpg",
        &jpeg_with_app1(&flir_segments(&fff, size, &[1, 0, 2])),
    );
    assert_eq!(
        sixteen(&Frame::load(&path).unwrap()),
        (w as usize, h as usize, want.clone())
    );
    // The same bytes uploaded (no file name to go by) decode the same.
    let bytes = std::fs::read(&path).unwrap();
    let decoded = Frame::decode(&bytes, Path::new("upload")).unwrap();
    assert_eq!(sixteen(&decoded), (w as usize, h as usize, want));
    // A segment missing is named, not read as a shorter FFF.
    let path = write(
        &dir,
        "gap.jpg",
        &jpeg_with_app1(&flir_segments(&fff, size, &[0, 2])),
    );
    let msg = Frame::load(&path).unwrap_err().to_string();
    assert!(msg.contains("numbered [0, 2] (last 2)"), "{msg}");
    // A plain JPEG: no radiometric data, said so.
    let path = write(&dir, "visible.jpg", &jpeg_with_app1(&[]));
    let msg = Frame::load(&path).unwrap_err().to_string();
    assert!(
        msg.contains("visible.jpg") && msg.contains("holds no radiometric data"),
        "{msg}"
    );
    // In a folder, a radiometric JPEG is a frame file.
    let refs = open(std::slice::from_ref(&dir), &OpenOptions::default()).unwrap();
    let names: Vec<&str> = refs.iter().map(|r| r.name.as_str()).collect();
    assert!(
        names.iter().any(|n| n.ends_with("IR_0001.jpg")),
        "{names:?}"
    );
}

#[test]
fn a_csq_finds_each_frame_past_the_bytes_between_them() {
    let dir = temp_dir("flir-csq");
    let frames: Vec<Vec<u16>> = (0..3).map(|i| counts(26, 14, 40 + i)).collect();
    let mut csq = b"other record".to_vec();
    for f in &frames {
        let stream = jpeg_ls(f, 26, 14);
        csq.extend(fff_with_image(26, 14, 4, &stream));
        csq.extend([0u8; 11]);
    }
    let path = write(&dir, "rec.csq", &csq);
    let refs = open(std::slice::from_ref(&path), &OpenOptions::default()).unwrap();
    assert_eq!(refs.len(), 3);
    for (i, (r, want)) in refs.iter().zip(&frames).enumerate() {
        assert_eq!(r.name, format!("{}#{i}", path.display()));
        assert_eq!(sixteen(&r.load().unwrap()).2, *want, "frame {i}");
    }
}

#[test]
fn a_flir_frame_over_the_pixel_budget_is_refused_by_its_raw_header() {
    let (w, h) = (40u16, 30u16);
    let dir = temp_dir("flir-budget");
    let plain = fff(
        w,
        h,
        &counts(w, h, 50),
        Order::Little,
        Order::Little,
        Order::Little,
    );
    let swapped: Vec<u16> = counts(w, h, 51).iter().map(|c| c.swap_bytes()).collect();
    let png = fff_with_image(w, h, 3, &png16(w, h, &swapped));
    let jls = fff_with_image(w, h, 4, &jpeg_ls(&counts(w, h, 52), w, h));
    let jpeg = jpeg_with_app1(&flir_segments(&plain, 400, &[0, 1, 2, 3, 4, 5, 6]));
    for (name, bytes) in [
        ("plain.fff", plain),
        ("png.fff", png),
        ("jls.fff", jls),
        ("r.jpg", jpeg),
    ] {
        let path = write(&dir, name, &bytes);
        let msg = Frame::load_within(&path, 1199).unwrap_err().to_string();
        assert!(
            msg.contains("40×30 is 1200 pixels, over the budget of 1199"),
            "{name}: {msg}"
        );
        assert_eq!(Frame::load_within(&path, 1200).unwrap().width, 40, "{name}");
    }
}
