//! Property-based fuzzing of what reads untrusted bytes: the safetensors loader with its
//! metadata, the config parser and the frame decoder. Whatever the bytes, the answer is a
//! value or an error, never a panic. The loader's mutations start from the committed tiny
//! fixture, so they reach the model's deeper checks, not only the header parser. Bounded case
//! counts (the `cases` below, which PROPTEST_CASES does not override) keep it to seconds in CI;
//! raise them for a longer hunt.

use proptest::prelude::*;
use std::path::Path;
use thermalloc::data::frame::synthetic_frame;
use thermalloc::model::weights::TensorStore;
use thermalloc::FrameFile;
use thermalloc::{Config, Frame, Model};
use thermalloc_fixtures::{save_with_metadata, Entry};

fn small_safetensors() -> Vec<u8> {
    let path = std::env::temp_dir().join(format!(
        "thermalloc-fuzz-{}.safetensors",
        std::process::id()
    ));
    let tensors: Vec<Entry> = vec![
        (
            "backbone.features.0.0.weight".into(),
            vec![2, 3],
            vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
        ),
        ("embed.bias".into(), vec![4], vec![0.5; 4]),
    ];
    save_with_metadata(
        &path,
        &tensors,
        Some(r#"{"dim": 4, "depth": 1}"#),
        safetensors::Dtype::F32,
    )
    .unwrap();
    std::fs::read(&path).unwrap()
}

fn png_bytes(sixteen: bool) -> Vec<u8> {
    let path = std::env::temp_dir().join(format!(
        "thermalloc-fuzz-{}-{sixteen}.png",
        std::process::id()
    ));
    synthetic_frame(13, 7, sixteen, 5).save(&path).unwrap();
    std::fs::read(&path).unwrap()
}

/// `weights-fixtures/tiny.safetensors`, read once.
fn tiny_fixture() -> &'static [u8] {
    static BYTES: std::sync::OnceLock<Vec<u8>> = std::sync::OnceLock::new();
    BYTES.get_or_init(|| {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("weights-fixtures/tiny.safetensors");
        std::fs::read(path).unwrap()
    })
}

/// The length of a safetensors file's JSON header, with its 8-byte length prefix.
fn header_end(bytes: &[u8]) -> usize {
    8 + u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize
}

#[test]
fn the_unmutated_seed_loads() {
    let mut store = TensorStore::from_bytes(Path::new("tiny"), tiny_fixture().to_vec()).unwrap();
    let config = store.config().unwrap();
    let model = Model::from_store(&mut store, config).unwrap();
    assert_eq!(model.efficientnet().unwrap().blocks.len(), 16);
}

/// Everything the loader does with a file, errors allowed, panics not.
fn load_all(bytes: Vec<u8>) {
    if let Ok(mut store) = TensorStore::from_bytes(Path::new("fuzz.safetensors"), bytes) {
        if let Ok(config) = store.config() {
            let _ = Model::from_store(&mut store, config);
        }
    }
}

fn mutate(mut bytes: Vec<u8>, edits: &[(usize, u8)], cut: Option<usize>) -> Vec<u8> {
    for &(at, value) in edits {
        let i = at % bytes.len();
        bytes[i] = value;
    }
    if let Some(c) = cut {
        bytes.truncate(c % (bytes.len() + 1));
    }
    bytes
}

proptest! {
    // Each case parses the whole 16 MB fixture: fewer cases, each one deeper.
    #![proptest_config(ProptestConfig { cases: 200, ..ProptestConfig::default() })]

    /// Edits land in the header (shapes, dtypes, offsets, the config) or anywhere in the file.
    #[test]
    fn mutated_fixture_never_panics_the_loader(
        // Digits keep the JSON valid, so shapes, offsets and config values change instead.
        header_edits in proptest::collection::vec(
            (any::<usize>(), prop_oneof![any::<u8>(), b'0'..=b'9']),
            1..6,
        ),
        anywhere in proptest::option::of((any::<usize>(), any::<u8>())),
        cut in proptest::option::of(any::<usize>()),
    ) {
        let seed = tiny_fixture();
        let end = header_end(seed);
        let mut edits: Vec<(usize, u8)> = header_edits.iter().map(|&(at, v)| (at % end, v)).collect();
        edits.extend(anywhere);
        load_all(mutate(seed.to_vec(), &edits, cut));
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]

    #[test]
    fn random_bytes_never_panic_the_loader(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        load_all(bytes);
    }

    #[test]
    fn mutated_safetensors_never_panic_the_loader(
        edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..8),
        cut in proptest::option::of(any::<usize>()),
    ) {
        load_all(mutate(small_safetensors(), &edits, cut));
    }

    #[test]
    fn any_config_json_is_a_value_or_an_error(text in "\\PC{0,80}") {
        let _ = Config::from_json(&text);
    }

    #[test]
    fn config_fields_with_any_values_never_panic(
        field in proptest::sample::select(thermalloc::model::config::FIELDS.to_vec()),
        value in prop_oneof![
            any::<i64>().prop_map(|v| v.to_string()),
            any::<f64>().prop_map(|v| format!("{v:e}")),
            "\"[a-z_]{0,12}\"",
            Just("[1, 2]".to_string()),
            Just("[1e39, -1e39]".to_string()),
            Just("[0.0, 0.0, 0.0]".to_string()),
            Just("null".to_string()),
        ],
    ) {
        let _ = Config::from_json(&format!("{{\"{field}\": {value}}}"));
    }

    #[test]
    fn mutated_pngs_never_panic_the_decoder(
        sixteen in any::<bool>(),
        edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..6),
        cut in proptest::option::of(any::<usize>()),
    ) {
        let _ = Frame::decode(&mutate(png_bytes(sixteen), &edits, cut), Path::new("fuzz.png"));
    }

    #[test]
    fn mutated_radiometric_jpegs_and_jpeg_ls_records_never_panic_the_decoder(
        edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..6),
        cut in proptest::option::of(any::<usize>()),
    ) {
        for seed in radiometric_seeds() {
            let _ = Frame::decode(&mutate(seed.clone(), &edits, cut), Path::new("fuzz.jpg"));
        }
    }
}

/// A radiometric JPEG (its FFF in two FLIR segments) and an FFF whose raw record is JPEG-LS,
/// small enough that a mutation lands in their headers as often as in their data.
fn radiometric_seeds() -> &'static [Vec<u8>] {
    static SEEDS: std::sync::OnceLock<Vec<Vec<u8>>> = std::sync::OnceLock::new();
    SEEDS.get_or_init(|| {
        let (w, h) = (9u16, 5u16);
        let counts: Vec<u16> = (0..w * h).map(|i| 3000 + 37 * i).collect();
        let mut stream = Vec::new();
        jpegls::encode(&counts, w as u32, h as u32, &mut stream).unwrap();
        let fff = |image: &[u8], subtype: u16| {
            let mut out = b"FFF\0".to_vec();
            out.resize(0x14, 0);
            for v in [100u32, 64, 1] {
                out.extend(v.to_le_bytes());
            }
            out.resize(64, 0);
            out.extend(1u16.to_le_bytes());
            out.extend(subtype.to_le_bytes());
            out.extend([0; 8]);
            out.extend(96u32.to_le_bytes());
            out.extend((32 + image.len() as u32).to_le_bytes());
            out.resize(96, 0);
            out.extend(2u16.to_le_bytes());
            out.extend(w.to_le_bytes());
            out.extend(h.to_le_bytes());
            out.resize(128, 0);
            out.extend(image);
            out
        };
        let raw: Vec<u8> = counts.iter().flat_map(|c| c.to_le_bytes()).collect();
        let plain = fff(&raw, 2);
        let half = plain.len() / 2;
        let mut jpeg = vec![0xFF, 0xD8];
        for (i, part) in [&plain[..half], &plain[half..]].iter().enumerate() {
            let body = [b"FLIR\0\x01".as_slice(), &[i as u8, 1], part].concat();
            jpeg.extend([0xFF, 0xE1]);
            jpeg.extend((2 + body.len() as u16).to_be_bytes());
            jpeg.extend(body);
        }
        jpeg.extend([0xFF, 0xD9]);
        let seeds = vec![jpeg, fff(&stream, 4)];
        for seed in &seeds {
            Frame::decode(seed, Path::new("seed")).expect("the unmutated seed decodes");
        }
        seeds
    })
}

/// What `fuzz/` found, each input in tests/fuzz-regressions read again: an error naming the
/// problem, where the parser crashed, hung or allocated gigabytes.
#[test]
fn an_mcap_chunk_whose_compression_name_says_gigabytes_is_an_error() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fuzz-regressions");
    // A chunk whose compression's name says it is 3.8 GB long: the mcap crate reserved that
    // much before reading it.
    let path = dir.join("mcap-chunk-string-length.mcap");
    let err = thermalloc::data::open(&[path], &thermalloc::OpenOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("its compression is 3844266533 bytes, but 4319 of the record are left"),
        "{err}"
    );
}

/// A ROS 1 bag whose header puts its index inside the header: the rosbag crate sliced its
/// data backwards and panicked.
#[test]
fn a_ros1_bag_whose_index_is_inside_its_header_is_an_error() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fuzz-regressions");
    let path = dir.join("ros1-index-inside-header.bag");
    let err = thermalloc::data::open(&[path], &thermalloc::OpenOptions::default())
        .unwrap_err()
        .to_string();
    assert!(err.contains("inside the header itself"), "{err}");
}

/// An Image message of width 0 and height 2³²−1 (its first byte is the fuzz target's choice
/// of wire and type): it walked four billion empty rows.
#[test]
fn an_image_message_of_no_width_is_refused_at_once() {
    use thermalloc::data::bag::{decode_image_message, Wire};
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fuzz-regressions");
    let bytes = std::fs::read(dir.join("image-of-zero-width.msg")).unwrap();
    let err = decode_image_message(&bytes[1..], Wire::Cdr, false, 1 << 20).unwrap_err();
    assert!(err.contains("each side from 1 to 16384 pixels"), "{err}");
}
