//! Bad frames get a clear error naming what was expected, never a panic; `infer` stops at one
//! or, with --keep-going, skips it; a constant frame still has a defined pose.

use crate::common;

use common::*;
use thermalloc::data::frame::synthetic_frame;
use thermalloc::data::frame::MAX_FRAME_SIDE;
use thermalloc::Frame;
use thermalloc::FrameFile;
use thermalloc_fixtures::{random_model, tiny_config, TINY_SEED};
use thermalloc_gpu::Runtime;

fn frame_error(path: &std::path::Path) -> String {
    Frame::load(path).unwrap_err().to_string()
}

#[test]
fn bad_frames_say_what_was_expected() {
    let d = temp_dir("frames");
    let good = d.join("good.png");
    synthetic_frame(20, 10, true, 1).save(&good).unwrap();
    let bytes = std::fs::read(&good).unwrap();
    let cut = d.join("cut.png");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let msg = frame_error(&cut);
    assert!(
        msg.contains("cut.png") && msg.contains("cannot decode"),
        "{msg}"
    );
    let text = d.join("text.png");
    std::fs::write(&text, "not an image").unwrap();
    assert!(frame_error(&text).contains("text.png"));
    let rgb = d.join("rgb.png");
    image::RgbImage::new(4, 4).save(&rgb).unwrap();
    let msg = frame_error(&rgb);
    assert!(
        msg.contains("single-channel") && msg.contains("an RGB PNG"),
        "{msg}"
    );
    let rgba = d.join("rgba.png");
    image::RgbaImage::new(4, 4).save(&rgba).unwrap();
    assert!(frame_error(&rgba).contains("an RGBA PNG"));
    let huge = d.join("huge.png");
    image::GrayImage::new(MAX_FRAME_SIDE as u32 + 1, 1)
        .save(&huge)
        .unwrap();
    let msg = frame_error(&huge);
    assert!(msg.contains("huge.png") && msg.contains("limit"), "{msg}");
    let msg = Frame::from_u8(0, 5, vec![]).unwrap_err().to_string();
    assert!(msg.contains("0×5 has no pixels"), "{msg}");
    let msg = Frame::from_u16(3, 3, vec![0; 8]).unwrap_err().to_string();
    assert!(msg.contains("8 pixels given for a 3×3 frame"), "{msg}");
    // A buffer's frame names no made-up file.
    assert!(
        !msg.contains("<memory>") && !msg.starts_with("frame "),
        "{msg}"
    );
}

#[test]
fn a_constant_sixteen_bit_frame_has_a_defined_pose() {
    let model = random_model(&tiny_config(), TINY_SEED);
    let frames = vec![Frame::from_u16(96, 64, vec![9000; 96 * 64]).unwrap()];
    let got = Runtime::new(gpu(), &model, 1)
        .unwrap()
        .infer(&frames)
        .unwrap();
    let want = thermalloc_cpu::infer(&model, &frames);
    assert!(got[0].to_array().iter().all(|v| v.is_finite()));
    assert_poses_close("constant frame", &got, &want, 1e-4);
}

#[test]
fn a_bad_frame_stops_infer_or_is_skipped_with_keep_going() {
    let d = temp_dir("keep-going");
    synthetic_frame(96, 64, false, 1)
        .save(&d.join("a.png"))
        .unwrap();
    std::fs::write(d.join("b.png"), "broken").unwrap();
    synthetic_frame(96, 64, true, 2)
        .save(&d.join("c.png"))
        .unwrap();
    let weights = fixtures_dir().join("tiny.safetensors");
    let out_path = d.join("poses.csv");
    std::fs::write(&out_path, "previous output\n").unwrap();
    let run = |extra: &[&str]| {
        thermalloc()
            .args(["infer", "--weights"])
            .arg(&weights)
            .arg("--out")
            .arg(&out_path)
            .args(extra)
            .arg(&d)
            .output()
            .unwrap()
    };
    let out = run(&[]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("b.png"));
    // The failed run left the previous output as it was, and no temporary file.
    assert_eq!(
        std::fs::read_to_string(&out_path).unwrap(),
        "previous output\n"
    );
    assert!(std::fs::read_dir(&d).unwrap().all(|e| !e
        .unwrap()
        .file_name()
        .to_string_lossy()
        .contains("partial")));
    let out = run(&["--keep-going"]);
    assert_succeeded(&out);
    assert!(String::from_utf8_lossy(&out.stderr).contains("1 bad frames skipped"));
    let csv = std::fs::read_to_string(&out_path).unwrap();
    assert_eq!(csv.lines().count(), 3, "{csv}");
    assert!(csv.contains("a.png") && csv.contains("c.png") && !csv.contains("b.png"));
}

#[test]
fn a_tiff_frame_gives_the_pose_of_the_same_pixels_in_a_png() {
    let d = temp_dir("tiff");
    let model = random_model(&tiny_config(), TINY_SEED);
    let mut engine = Runtime::new(gpu(), &model, 4).unwrap();
    for sixteen in [true, false] {
        let frame = synthetic_frame(90, 61, sixteen, 5);
        let (png, tiff) = (
            d.join(format!("f{sixteen}.png")),
            d.join(format!("f{sixteen}.tiff")),
        );
        frame.save(&png).unwrap();
        frame.save(&tiff).unwrap();
        assert_eq!(
            &std::fs::read(&tiff).unwrap()[..2],
            b"II",
            "a little-endian TIFF"
        );
        let (a, b) = (Frame::load(&png).unwrap(), Frame::load(&tiff).unwrap());
        assert_eq!(a, frame);
        assert_eq!(b, frame);
        let poses = engine.infer(&[a, b]).unwrap();
        assert_eq!(poses[0], poses[1]);
    }
    // `infer` takes .tif and .tiff files in a directory alongside PNGs.
    let out = thermalloc()
        .args(["infer", "--weights"])
        .arg(fixtures_dir().join("tiny.safetensors"))
        .arg(&d)
        .output()
        .unwrap();
    assert_succeeded(&out);
    let csv = String::from_utf8(out.stdout).unwrap();
    assert_eq!(csv.lines().count(), 5, "{csv}");
    assert!(csv.contains("ftrue.tiff,"), "{csv}");
}

#[test]
fn frames_from_strided_buffers_copy_their_rows() {
    let frame = synthetic_frame(96, 64, true, 8);
    let thermalloc::data::frame::Pixels::Sixteen(pixels) = &frame.pixels else {
        panic!("a 16-bit frame")
    };
    // A camera buffer with 4 pixels of padding after each row.
    let stride = 100;
    let mut padded = vec![0xffffu16; stride * 64];
    for y in 0..64 {
        padded[y * stride..][..96].copy_from_slice(&pixels[y * 96..][..96]);
    }
    assert_eq!(
        Frame::from_u16_rows(&padded, 96, 64, stride).unwrap(),
        frame
    );
    assert_eq!(Frame::from_u16_rows(pixels, 96, 64, 96).unwrap(), frame);
    let short = Frame::from_u16_rows(&padded[..stride * 63], 96, 64, stride).unwrap_err();
    assert!(short.to_string().contains("need 6396"), "{short}");
    let narrow = Frame::from_u8_rows(&[0u8; 100], 10, 5, 9).unwrap_err();
    assert!(
        narrow
            .to_string()
            .contains("stride 9 is below the width 10"),
        "{narrow}"
    );
}

#[test]
fn writers_of_one_file_in_one_process_never_take_each_other_s_temporary() {
    // Two engines in one process save one timing cache: each write must land whole.
    let dir = temp_dir("concurrent-writes");
    let path = dir.join("shared.json");
    let writers: Vec<_> = (0..8u8)
        .map(|w| {
            let path = path.clone();
            std::thread::spawn(move || {
                (0..40)
                    .map(|_| thermalloc::files::write_atomically(&path, &[w; 4096]))
                    .collect::<Result<Vec<_>, _>>()
            })
        })
        .collect();
    for writer in writers {
        writer.join().unwrap().unwrap();
    }
    let last = std::fs::read(&path).unwrap();
    assert_eq!(last.len(), 4096);
    assert!(last.iter().all(|&b| b == last[0]), "a torn file");
    let left: Vec<_> = std::fs::read_dir(&dir).unwrap().collect();
    assert_eq!(left.len(), 1, "temporary files left behind: {left:?}");
}

/// A PNG whose header says `width × height` 16-bit pixels, with a little of their data.
fn crafted_png(width: u32, height: u32) -> Vec<u8> {
    let chunk = |out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]| {
        out.extend((data.len() as u32).to_be_bytes());
        out.extend(kind);
        out.extend(data);
        let mut crc = crc32fast::Hasher::new();
        crc.update(kind);
        crc.update(data);
        out.extend(crc.finalize().to_be_bytes());
    };
    let mut header = Vec::new();
    header.extend(width.to_be_bytes());
    header.extend(height.to_be_bytes());
    header.extend([16, 0, 0, 0, 0]);
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    chunk(&mut out, b"IHDR", &header);
    // A stored (uncompressed) zlib block of zeros: the first row's start.
    let mut idat = vec![0x78, 0x01, 0x01, 0x00, 0x04, 0xFF, 0xFB];
    idat.extend([0u8; 1024]);
    chunk(&mut out, b"IDAT", &idat);
    chunk(&mut out, b"IEND", &[]);
    out
}

#[test]
fn a_frame_over_the_pixel_budget_is_refused_by_its_header() {
    use thermalloc::data::frame::DEFAULT_MAX_PIXELS;
    use thermalloc::Error;
    let too_large = |e: Error| match e {
        Error::FrameTooLarge {
            width,
            height,
            max_pixels,
            ..
        } => (width, height, max_pixels),
        other => panic!("not FrameTooLarge: {other}"),
    };
    // A 1 KiB file whose header says 512 MiB of pixels: refused, nothing allocated.
    let bomb = crafted_png(16384, 16384);
    assert!(bomb.len() < 2048);
    let e = Frame::decode(&bomb, std::path::Path::new("bomb.png")).unwrap_err();
    let msg = e.to_string();
    assert_eq!(too_large(e), (16384, 16384, DEFAULT_MAX_PIXELS));
    assert!(
        msg.contains("bomb.png: 16384×16384 is 268435456 pixels, over the budget of 16777216"),
        "{msg}"
    );
    // A smaller budget refuses a real frame of more pixels, and takes one of as many.
    let d = temp_dir("budget");
    let path = d.join("frame.png");
    synthetic_frame(31, 17, true, 4).save(&path).unwrap();
    let e = Frame::load_within(&path, 31 * 17 - 1).unwrap_err();
    assert_eq!(too_large(e), (31, 17, 31 * 17 - 1));
    assert_eq!(Frame::load_within(&path, 31 * 17).unwrap().width, 31);
    // The engine refuses a buffer over its budget, and the CLI a file, naming the flag.
    let options = thermalloc::EngineOptions {
        backend: thermalloc::Backend::Cpu,
        max_pixels: 100,
        ..thermalloc::EngineOptions::default()
    };
    let weights = fixtures_dir().join("tiny.safetensors");
    let mut engine = thermalloc::Engine::new(&weights, &options).unwrap();
    let e = engine
        .infer(&[synthetic_frame(11, 10, true, 1)])
        .unwrap_err();
    assert_eq!(too_large(e), (11, 10, 100));
    let out = thermalloc()
        .args(["infer", "--max-pixels", "500", "--weights"])
        .arg(&weights)
        .arg(&path)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success()
            && err.contains("31×17 is 527 pixels, over the budget of 500 (max_pixels)"),
        "{err}"
    );
}
