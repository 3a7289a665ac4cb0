//! Loading per §1: strict keys and shapes, config validation, dtypes, unused keys; each bad
//! input gives its own clear error naming what is wrong.

use crate::common;

use safetensors::Dtype;
use std::path::PathBuf;
use thermalloc::model::{Naming, Tokenizer};
use thermalloc::{Config, Error, Model};
use thermalloc_fixtures::{
    random_model, save_raw, save_with_metadata, state_dict, tiny_config, Entry,
};

fn dir() -> PathBuf {
    let d = std::env::temp_dir().join(format!("thermalloc-loader-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn tiny_dict() -> Vec<Entry> {
    state_dict(&random_model(&tiny_config(), 3), Naming::Torchvision)
}

fn load(name: &str, tensors: &[Entry], json: Option<&str>) -> Result<Model, Error> {
    let path = dir().join(name);
    save_with_metadata(&path, tensors, json, Dtype::F32).unwrap();
    Model::load(&path)
}

fn tiny_json() -> String {
    tiny_config().to_json()
}

fn error_text(r: Result<Model, Error>) -> String {
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn a_good_file_loads_with_its_config() {
    let m = load("good.safetensors", &tiny_dict(), Some(&tiny_json())).unwrap();
    assert_eq!(m.config, tiny_config());
    assert_eq!(m.feature_size, (2, 3));
    assert_eq!(m.naming(), Some(Naming::Torchvision));
    assert!(m.unused_keys.is_empty());
}

#[test]
fn missing_tensor_names_key_and_shape() {
    let t: Vec<Entry> = tiny_dict()
        .into_iter()
        .filter(|e| e.0 != "transformer.layers.1.0.to_qkv.weight")
        .collect();
    let msg = error_text(load("missing.safetensors", &t, Some(&tiny_json())));
    assert!(
        msg.contains("missing tensor `transformer.layers.1.0.to_qkv.weight`"),
        "{msg}"
    );
    assert!(msg.contains("[96, 32]"), "{msg}");
}

#[test]
fn wrong_shape_names_key_and_both_shapes() {
    let mut t = tiny_dict();
    let e = t.iter_mut().find(|e| e.0 == "embed.weight").unwrap();
    e.1 = vec![31, 1280];
    e.2.truncate(31 * 1280);
    let msg = error_text(load("shape.safetensors", &t, Some(&tiny_json())));
    assert!(
        msg.contains("`embed.weight` has shape [31, 1280], expected [32, 1280]"),
        "{msg}"
    );
}

#[test]
fn bad_metadata_json_is_its_own_error() {
    let msg = error_text(load(
        "json.safetensors",
        &tiny_dict(),
        Some("{\"dim\": 32,"),
    ));
    assert!(
        msg.contains("thermalloc.config` is not valid JSON"),
        "{msg}"
    );
    let msg = error_text(load("json2.safetensors", &tiny_dict(), Some("[1, 2]")));
    assert!(msg.contains("expected a JSON object"), "{msg}");
}

#[test]
fn config_fields_are_validated_by_name() {
    for (json, field, says) in [
        (r#"{"dimm": 32}"#, "dimm", "unknown field"),
        (r#"{"depth": "six"}"#, "depth", "expected a whole number"),
        (r#"{"depth": 0}"#, "depth", "out of range"),
        (r#"{"sigma": 0}"#, "sigma", "must be > 0"),
        (r#"{"sigma": -1.5}"#, "sigma", "must be > 0"),
        (r#"{"padding": "same"}"#, "padding", "expected one of"),
        (
            r#"{"raw_range": [9, 3]}"#,
            "raw_range",
            "lo must not exceed hi",
        ),
        (r#"{"raw_range": "auto"}"#, "raw_range", "minmax"),
        (r#"{"pixel_std": [1, 0, 1]}"#, "pixel_std", "must be > 0"),
        (
            r#"{"position_mean": [1, 2]}"#,
            "position_mean",
            "array of 3",
        ),
        (r#"{"bn_eps": 0}"#, "bn_eps", "must be > 0"),
        // §6's fields and the relations between them (more in tests/systems.rs).
        (
            r#"{"architecture": "mapnet"}"#,
            "architecture",
            "expected one of",
        ),
        (r#"{"backbone": "resnet50"}"#, "backbone", "expected one of"),
        (
            r#"{"backbone": "resnet34", "padding": "tf_same"}"#,
            "padding",
            "symmetric",
        ),
        (
            r#"{"architecture": "atloc", "feat_dim": 20}"#,
            "feat_dim",
            "multiple of 8",
        ),
        (r#"{"bridge": "tokens"}"#, "bridge", "expected one of"),
        (r#"{"patch_size": [3, 0]}"#, "patch_size", "out of range"),
        (r#"{"patch_size": 3}"#, "patch_size", "[height, width]"),
        (
            r#"{"feat_dim": "wide"}"#,
            "feat_dim",
            "expected a whole number",
        ),
    ] {
        let msg = Config::from_json(json).unwrap_err().to_string();
        assert!(
            msg.contains(&format!("config field `{field}`")) && msg.contains(says),
            "{json}: {msg}"
        );
    }
}

/// A file that spells out §6's defaults is ThermalLoc as §3 has it.
#[test]
fn section_6_defaults_are_accepted() {
    let json = r#"{"dim": 64, "architecture": "thermalloc", "backbone": "efficientnet_b0",
                   "bridge": "shape_first", "patch_size": [3, 3], "feat_dim": 2048}"#;
    let c = Config::from_json(json).unwrap();
    assert_eq!(
        c,
        Config {
            dim: 64,
            ..Config::default()
        }
    );
}

#[test]
fn missing_fields_take_defaults() {
    let c = Config::from_json(r#"{"dim": 64}"#).unwrap();
    assert_eq!(
        c,
        Config {
            dim: 64,
            ..Config::default()
        }
    );
}

#[test]
fn token_count_must_fit_the_input_size() {
    // Weights for 64×96 (N = 6) under a config that asks for 96×128 (N = 12).
    let json = Config {
        input_height: 96,
        input_width: 128,
        ..tiny_config()
    }
    .to_json();
    let msg = error_text(load("pos.safetensors", &tiny_dict(), Some(&json)));
    assert!(
        msg.contains("pos_embedding") && msg.contains("N = 12") && msg.contains("[1, 6, 32]"),
        "{msg}"
    );
}

#[test]
fn unused_keys_of_any_dtype_are_ignored_and_listed() {
    let tensors = tiny_dict();
    let bytes: Vec<(String, Vec<u8>)> = tensors
        .iter()
        .map(|(k, _, d)| (k.clone(), bytemuck::cast_slice(d).to_vec()))
        .collect();
    let counter = 7i64.to_le_bytes();
    let classifier = vec![0u8; 4 * 10];
    let mut all: Vec<(&str, Dtype, Vec<usize>, &[u8])> = tensors
        .iter()
        .zip(&bytes)
        .map(|((k, s, _), (_, b))| (k.as_str(), Dtype::F32, s.clone(), b.as_slice()))
        .collect();
    all.push((
        "backbone.features.0.1.num_batches_tracked",
        Dtype::I64,
        vec![],
        &counter,
    ));
    all.push(("classifier.1.weight", Dtype::F32, vec![10], &classifier));
    let path = dir().join("extra.safetensors");
    save_raw(&path, all, Some(&tiny_json())).unwrap();
    let m = Model::load(&path).unwrap();
    assert_eq!(
        m.unused_keys,
        [
            "backbone.features.0.1.num_batches_tracked",
            "classifier.1.weight"
        ]
    );
}

#[test]
fn a_used_tensor_of_another_dtype_is_refused_by_name() {
    let tensors = tiny_dict();
    let bytes: Vec<Vec<u8>> = tensors
        .iter()
        .map(|(_, _, d)| bytemuck::cast_slice(d).to_vec())
        .collect();
    let all = tensors.iter().zip(&bytes).map(|((k, s, _), b)| {
        let dtype = if k == "embed.bias" {
            Dtype::I32
        } else {
            Dtype::F32
        };
        (k.as_str(), dtype, s.clone(), b.as_slice())
    });
    let path = dir().join("dtype.safetensors");
    save_raw(&path, all, Some(&tiny_json())).unwrap();
    let msg = error_text(Model::load(&path));
    assert!(msg.contains("`embed.bias`") && msg.contains("I32"), "{msg}");
}

#[test]
fn nan_in_a_tensor_is_refused_by_name() {
    let mut t = tiny_dict();
    t.iter_mut()
        .find(|e| e.0 == "transformer.norm.bias")
        .unwrap()
        .2[3] = f32::NAN;
    let msg = error_text(load("nan.safetensors", &t, Some(&tiny_json())));
    assert!(
        msg.contains("`transformer.norm.bias`") && msg.contains("element 3"),
        "{msg}"
    );
}

#[test]
fn half_precision_files_widen_to_the_same_model() {
    let t = tiny_dict();
    for dtype in [Dtype::F16, Dtype::BF16] {
        let path = dir().join(format!("{dtype:?}.safetensors"));
        save_with_metadata(&path, &t, Some(&tiny_json()), dtype).unwrap();
        let m = Model::load(&path).unwrap();
        let want: Vec<f32> = t.iter().find(|e| e.0 == "embed.weight").unwrap().2.clone();
        let tol = if dtype == Dtype::F16 { 1e-3 } else { 8e-3 };
        let Some(Tokenizer::ShapeFirst(embed)) = m.neck.transformer().map(|t| &t.tokenizer) else {
            panic!("a Shape-First model has embed");
        };
        for (g, w) in common::pairs(&embed.weight, &want) {
            assert!(
                (g - w).abs() <= tol * w.abs().max(1e-2),
                "{dtype:?}: {g} vs {w}"
            );
        }
    }
}

#[test]
fn not_a_safetensors_file_names_the_file() {
    let path = dir().join("garbage.safetensors");
    std::fs::write(&path, b"this is not a weights file at all").unwrap();
    let msg = error_text(Model::load(&path));
    assert!(
        msg.contains("garbage.safetensors") && msg.contains("not a valid safetensors"),
        "{msg}"
    );
    let msg = error_text(Model::load(&dir().join("absent.safetensors")));
    assert!(msg.contains("absent.safetensors"), "{msg}");
}

#[test]
fn truncated_file_is_refused() {
    let path = dir().join("whole.safetensors");
    save_with_metadata(&path, &tiny_dict(), Some(&tiny_json()), Dtype::F32).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let cut = dir().join("cut.safetensors");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let msg = error_text(Model::load(&cut));
    assert!(
        msg.contains("cut.safetensors") && msg.contains("not a valid safetensors"),
        "{msg}"
    );
}

#[test]
fn namings_are_told_apart_and_never_mixed() {
    let m = random_model(&tiny_config(), 4);
    for naming in [
        Naming::Torchvision,
        Naming::Timm,
        Naming::EfficientNetPytorch,
    ] {
        let loaded = load(
            &format!("{naming:?}.safetensors"),
            &state_dict(&m, naming),
            Some(&tiny_json()),
        )
        .unwrap();
        assert_eq!(loaded.naming(), Some(naming));
        let (got, want) = (loaded.efficientnet().unwrap(), m.efficientnet().unwrap());
        assert_eq!(got.blocks[5].project.weight, want.blocks[5].project.weight);
        assert_eq!(got.stem.bn.running_var, want.stem.bn.running_var);
    }
    let mut mixed = state_dict(&m, Naming::Torchvision);
    mixed.extend(
        state_dict(&m, Naming::Timm)
            .into_iter()
            .filter(|e| e.0.starts_with("backbone.conv_stem")),
    );
    let msg = error_text(load("mixed.safetensors", &mixed, Some(&tiny_json())));
    assert!(
        msg.contains("mixes namings") && msg.contains("timm") && msg.contains("torchvision"),
        "{msg}"
    );
    let none: Vec<Entry> = state_dict(&m, Naming::Timm)
        .into_iter()
        .filter(|e| !e.0.starts_with("backbone."))
        .collect();
    let msg = error_text(load("none.safetensors", &none, Some(&tiny_json())));
    assert!(
        msg.contains("backbone.features.0.0.weight") && msg.contains("backbone._conv_stem.weight"),
        "{msg}"
    );
}

#[test]
fn a_header_that_lies_about_offsets_is_refused() {
    // The header promises 16 bytes of data; the file holds 8.
    let header = br#"{"embed.bias":{"dtype":"F32","shape":[4],"data_offsets":[0,16]}}"#;
    let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
    bytes.extend_from_slice(header);
    bytes.extend_from_slice(&[0u8; 8]);
    let path = dir().join("lies.safetensors");
    std::fs::write(&path, &bytes).unwrap();
    let msg = error_text(Model::load(&path));
    assert!(
        msg.contains("lies.safetensors") && msg.contains("not a valid safetensors"),
        "{msg}"
    );
    // And a header length past the end of the file.
    let mut bytes = 1_000_000u64.to_le_bytes().to_vec();
    bytes.extend_from_slice(b"{}");
    std::fs::write(&path, &bytes).unwrap();
    assert!(error_text(Model::load(&path)).contains("not a valid safetensors"));
}
