//! §6: every system of the paper runs from a file on the GPU as on the CPU reference — ThermalLoc
//! on ResNet-18/34, the Patch-First, pooled (ViNT-like) and no-transformer (EfficientNet-only)
//! bridges, PoseNet (with and without MapNet's `mapnet.` prefix) and AtLoc — and the errors
//! §6 asks for name their field.

use crate::common;

use common::*;
use thermalloc::data::frame::synthetic_frame;
use thermalloc::model::config::{Architecture, BackboneKind, Bridge, Rotation};
use thermalloc::model::{Naming, Neck};
use thermalloc::{Config, Model};
use thermalloc_cpu as cpu;
use thermalloc_fixtures::{random_model, save, state_dict, tiny_config};
use thermalloc_gpu::Runtime;

/// Each system at a small size, by name.
pub fn systems() -> Vec<(&'static str, Config)> {
    let t = tiny_config;
    let wide = || Config {
        input_height: 128,
        input_width: 192,
        ..t()
    };
    vec![
        (
            "resnet18",
            Config {
                backbone: BackboneKind::ResNet18,
                ..t()
            },
        ),
        (
            "resnet34",
            Config {
                backbone: BackboneKind::ResNet34,
                ..t()
            },
        ),
        (
            "patch_first",
            Config {
                bridge: Bridge::PatchFirst,
                patch_size: [2, 3],
                ..wide()
            },
        ),
        (
            "patch_first resnet18",
            Config {
                bridge: Bridge::PatchFirst,
                backbone: BackboneKind::ResNet18,
                patch_size: [2, 1],
                ..wide()
            },
        ),
        (
            "pooled",
            Config {
                bridge: Bridge::Pooled,
                ..t()
            },
        ),
        (
            "none",
            Config {
                bridge: Bridge::None,
                ..t()
            },
        ),
        (
            "posenet",
            Config {
                architecture: Architecture::PoseNet,
                backbone: BackboneKind::ResNet34,
                feat_dim: 64,
                ..t()
            },
        ),
        (
            "atloc",
            Config {
                architecture: Architecture::AtLoc,
                backbone: BackboneKind::ResNet18,
                feat_dim: 64,
                ..t()
            },
        ),
    ]
}

fn frames(c: &Config) -> Vec<thermalloc::Frame> {
    vec![
        synthetic_frame(c.input_width, c.input_height, true, 1),
        synthetic_frame(c.input_width + 9, c.input_height - 7, false, 2),
        synthetic_frame(c.input_width, c.input_height, true, 3),
    ]
}

#[test]
fn every_system_runs_on_gpu_as_on_cpu() {
    let dir = temp_dir("systems");
    for (i, (name, config)) in systems().into_iter().enumerate() {
        let model = random_model(&config, 300 + i as u64);
        let path = dir.join(format!("{i}.safetensors"));
        save(
            &path,
            &state_dict(&model, Naming::Torchvision),
            Some(&config),
        )
        .unwrap();
        let loaded = Model::load(&path).unwrap();
        assert!(
            loaded.unused_keys.is_empty(),
            "{name}: {:?}",
            loaded.unused_keys
        );
        let frames = frames(&config);
        let want = cpu::infer(&loaded, &frames);
        assert!(
            (want[0].position - want[1].position).length() > 1e-3,
            "{name}: the frames must give different poses"
        );
        let got = Runtime::new(gpu(), &loaded, 2)
            .unwrap()
            .infer(&frames)
            .unwrap();
        assert_poses_close(name, &got, &want, 1e-4);
    }
}

#[test]
fn posenet_and_atloc_give_log_quaternions_whatever_rotation_says() {
    let c = Config::from_json(r#"{"architecture": "posenet", "rotation": "quaternion"}"#).unwrap();
    assert_eq!(c.rotation, Rotation::LogQuaternion);
    assert_eq!(
        c.backbone,
        BackboneKind::ResNet34,
        "posenet's default backbone"
    );
    let c = Config::from_json(r#"{"architecture": "atloc", "backbone": "resnet18"}"#).unwrap();
    assert_eq!(
        (c.backbone, c.rotation),
        (BackboneKind::ResNet18, Rotation::LogQuaternion)
    );
    // Fields of other systems are checked for type, and ignored.
    let c = Config::from_json(r#"{"architecture": "posenet", "bridge": "pooled", "dim": 8}"#);
    assert!(c.is_ok());
    let err = Config::from_json(r#"{"feat_dim": "wide"}"#)
        .unwrap_err()
        .to_string();
    assert!(err.contains("feat_dim"), "{err}");
}

#[test]
fn a_mapnet_checkpoint_loads_with_and_without_its_prefix() {
    let dir = temp_dir("mapnet");
    let (_, config) = systems().into_iter().find(|s| s.0 == "posenet").unwrap();
    let model = random_model(&config, 5);
    let dict = state_dict(&model, Naming::Torchvision);
    assert!(dict
        .iter()
        .any(|e| e.0 == "feature_extractor.layer4.2.bn2.running_var"));
    assert!(dict.iter().any(|e| e.0 == "fc_wpqr.weight"));
    let prefixed: Vec<_> = dict
        .iter()
        .map(|(k, s, d)| (format!("mapnet.{k}"), s.clone(), d.clone()))
        .collect();
    // One frame: the two loads must give the same model, which one pose shows.
    let frames = &frames(&config)[..1];
    let mut poses = Vec::new();
    for (name, d) in [("plain", &dict), ("mapnet", &prefixed)] {
        let path = dir.join(format!("{name}.safetensors"));
        save(&path, d, Some(&config)).unwrap();
        let m = Model::load(&path).unwrap();
        assert!(m.unused_keys.is_empty(), "{name}: {:?}", m.unused_keys);
        assert!(matches!(m.neck, Neck::Baseline(_)));
        poses.push(cpu::infer(&m, frames));
    }
    assert_eq!(poses[0], poses[1]);
    // A missing tensor names the key as the file has it.
    let short: Vec<_> = prefixed
        .into_iter()
        .filter(|e| e.0 != "mapnet.fc_xyz.bias")
        .collect();
    let path = dir.join("short.safetensors");
    save(&path, &short, Some(&config)).unwrap();
    let err = Model::load(&path).unwrap_err().to_string();
    assert!(err.contains("mapnet.fc_xyz.bias"), "{err}");
}

#[test]
fn system_errors_name_their_field() {
    let cases = [
        (
            r#"{"backbone": "resnet18", "padding": "tf_same"}"#,
            "padding",
        ),
        (r#"{"architecture": "atloc", "feat_dim": 100}"#, "feat_dim"),
        (
            r#"{"bridge": "patch_first", "patch_size": [2, 4]}"#,
            "patch_size",
        ),
        (
            r#"{"architecture": "posenet", "backbone": "efficientnet_b0"}"#,
            "backbone",
        ),
        (r#"{"architecture": "mapnet"}"#, "architecture"),
        (r#"{"bridge": "vint"}"#, "bridge"),
        (r#"{"patch_size": [3]}"#, "patch_size"),
    ];
    for (json, field) in cases {
        let err = Config::from_json(json).unwrap_err().to_string();
        assert!(err.contains(field), "{json}: {err}");
    }
    // 270×480 gives a 9×15 map: [2, 4] divides neither side, and the error says both sizes.
    let err = Config::from_json(r#"{"bridge": "patch_first", "patch_size": [2, 4]}"#)
        .unwrap_err()
        .to_string();
    assert!(err.contains("9×15") && err.contains("[2, 4]"), "{err}");
}

/// Every GPU choice at once (tiled GEMMs, fusion), the implicit-GEMM conv kernels, and f16, on
/// the systems with new kernels, against the CPU reference (in process: the engines share the
/// process's pipelines; the command line's options are tested in `cli`).
#[test]
fn every_kernel_choice_runs_each_system() {
    use thermalloc::{Precision, VariantOverrides};
    let with_new_kernels = ["resnet18", "patch_first", "pooled", "atloc"];
    let chosen: Vec<_> = (systems().into_iter().enumerate())
        .filter(|(_, (name, _))| with_new_kernels.contains(name))
        .collect();
    let names: Vec<&str> = chosen.iter().map(|(_, (name, _))| *name).collect();
    assert_eq!(names, with_new_kernels, "systems() lost one of them");
    for (i, (name, config)) in chosen {
        let model = random_model(&config, 400 + i as u64);
        // Two frames of two sizes: a batch, and the resize (the third adds nothing here).
        let frames = &frames(&config)[..2];
        let want = pose_rows(&cpu::infer(&model, frames));
        let overrides = |policy: Option<&str>, conv: Option<&str>| VariantOverrides {
            policy: policy.map(str::to_string),
            conv: conv.map(str::to_string),
            ..Default::default()
        };
        for (what, variants, precision, bound) in [
            (
                "GPU policy",
                overrides(Some("gpu"), None),
                Precision::F32,
                1e-4,
            ),
            (
                "implicit conv",
                overrides(None, Some("implicit")),
                Precision::F32,
                1e-4,
            ),
            ("f16", overrides(None, None), Precision::F16, 5e-3),
        ] {
            if precision == Precision::F16 && !f16_runs(&format!("{name} in f16")) {
                continue;
            }
            let got = gpu_rows(&model, frames, variants, precision);
            let (position, rotation) = rows_error(&got, &want, config.position_std);
            let worst = position.max(rotation);
            eprintln!("{name} {what}: {worst:.2e}");
            assert!(worst <= bound, "{name} {what}: {worst:.2e} > {bound:.0e}");
        }
    }
}

/// The cost model's FLOPs per frame against the GPU graph's own op shapes, for every system and
/// both ways of running a conv: the implicit kernels count the same multiply-adds; im2col's GEMMs
/// also multiply the ResNet stem's zero column (K = 7·7·3 = 147 padded to 148).
#[test]
fn every_system_costs_what_its_graph_computes() {
    use thermalloc::model::cost::flops_per_frame;
    use thermalloc::model::resnet;
    use thermalloc_gpu::kernels::VariantPolicy;
    use thermalloc_gpu::lowering::build_graph;
    for (name, config) in systems() {
        let model = random_model(&config, 9);
        let cost = flops_per_frame(&model.config);
        let implicit = VariantPolicy {
            implicit_conv: true,
            ..Default::default()
        };
        let graph = build_graph(&model, implicit).graph;
        assert_eq!(graph.flops_per_image(), cost, "{name}, implicit convs");
        let padding = match config.backbone.is_resnet() {
            true => {
                let (h, w) = (
                    resnet::stem_sizes(config.input_height).0,
                    resnet::stem_sizes(config.input_width).0,
                );
                2 * (h * w * resnet::STEM_OUT) as u64
            }
            false => 0,
        };
        let graph = build_graph(&model, Default::default()).graph;
        assert_eq!(graph.flops_per_image(), cost + padding, "{name}, im2col");
    }
    // ResNet-34 at 224×224: torchvision lists 3.66 GMAC (its fc, 0.0005, included).
    let r34 = Config {
        input_height: 224,
        input_width: 224,
        bridge: Bridge::None,
        backbone: BackboneKind::ResNet34,
        ..Config::default()
    };
    let backbone_gmac = flops_per_frame(&r34) as f64 / 2e9;
    assert!((backbone_gmac - 3.66).abs() < 0.005, "{backbone_gmac}");
}
