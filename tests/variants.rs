//! Every checkpoint variant of the contract loads from a file and runs on the GPU as on the CPU
//! reference: three backbone namings, both paddings, both rotation heads, a single-Linear head,
//! one full-width head without `to_out`, a 2-D `pos_embedding`, f16 and bf16 tensors, and
//! transformers of depth 1 and 3.

use crate::common;

use common::*;
use safetensors::Dtype;
use thermalloc::data::frame::synthetic_frame;
use thermalloc::model::arch::b0_feature_size;
use thermalloc::model::config::{Padding, Rotation};
use thermalloc::model::Naming;
use thermalloc::{Config, Model};
use thermalloc_cpu as cpu;
use thermalloc_fixtures::{random_model, save_with_metadata, state_dict, tiny_config};
use thermalloc_gpu::Runtime;

struct Variant {
    name: &'static str,
    naming: Naming,
    config: Config,
    pos_2d: bool,
    dtype: Dtype,
}

fn variants() -> Vec<Variant> {
    let t = tiny_config;
    let v = |name, naming, config, pos_2d, dtype| Variant {
        name,
        naming,
        config,
        pos_2d,
        dtype,
    };
    vec![
        v("torchvision", Naming::Torchvision, t(), false, Dtype::F32),
        v(
            "timm tf_same bn_eps 1e-3",
            Naming::Timm,
            Config {
                padding: Padding::TfSame,
                bn_eps: 1e-3,
                ..t()
            },
            false,
            Dtype::F32,
        ),
        v(
            "efficientnet_pytorch tf_same log_quaternion",
            Naming::EfficientNetPytorch,
            Config {
                padding: Padding::TfSame,
                bn_eps: 1e-3,
                rotation: Rotation::LogQuaternion,
                ..t()
            },
            false,
            Dtype::F32,
        ),
        v(
            "head_hidden 0, pos [N, dim]",
            Naming::Torchvision,
            Config {
                head_hidden: 0,
                ..t()
            },
            true,
            Dtype::F32,
        ),
        v(
            "one head of full width, no to_out",
            Naming::Timm,
            Config {
                heads: 1,
                dim_head: 32,
                ..t()
            },
            false,
            Dtype::F32,
        ),
        v(
            "f16",
            Naming::Torchvision,
            Config {
                input_height: 50,
                input_width: 70,
                ..t()
            },
            false,
            Dtype::F16,
        ),
        v("bf16", Naming::EfficientNetPytorch, t(), false, Dtype::BF16),
        // The paper's Table III varies the depth from 1 to 6.
        v(
            "depth 1",
            Naming::Torchvision,
            Config { depth: 1, ..t() },
            false,
            Dtype::F32,
        ),
        v(
            "depth 3",
            Naming::Timm,
            Config { depth: 3, ..t() },
            false,
            Dtype::F32,
        ),
    ]
}

#[test]
fn every_variant_runs_on_gpu_as_on_cpu() {
    let dir = std::env::temp_dir().join(format!("thermalloc-variants-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let frames = vec![
        synthetic_frame(96, 64, true, 21),
        synthetic_frame(81, 59, false, 22),
    ];
    for (i, v) in variants().into_iter().enumerate() {
        let model = random_model(&v.config, 100 + i as u64);
        let mut dict = state_dict(&model, v.naming);
        if v.pos_2d {
            let e = dict.iter_mut().find(|e| e.0 == "pos_embedding").unwrap();
            e.1.remove(0);
        }
        let path = dir.join(format!("variant{i}.safetensors"));
        save_with_metadata(&path, &dict, Some(&v.config.to_json()), v.dtype).unwrap();
        let loaded = Model::load(&path).unwrap();
        assert_eq!(loaded.naming(), Some(v.naming), "{}", v.name);
        assert_eq!(
            loaded.neck.transformer().unwrap().layers[0]
                .to_out
                .is_some(),
            v.config.has_to_out(),
            "{}",
            v.name
        );
        let want = cpu::infer(&loaded, &frames);
        let got = Runtime::new(gpu(), &loaded, 2)
            .unwrap()
            .infer(&frames)
            .unwrap();
        assert_poses_close(v.name, &got, &want, 1e-4);
    }
}

/// With odd kernels, TF SAME gives the same sizes as symmetric padding (ceil(in/s) both) but
/// places the padding differently, so the numbers differ.
#[test]
fn tf_same_pads_differently_at_the_same_sizes() {
    assert_eq!(b0_feature_size(Padding::Symmetric, 270, 480), (9, 15));
    assert_eq!(b0_feature_size(Padding::TfSame, 270, 480), (9, 15));
    let sym = random_model(&tiny_config(), 7);
    let tf = Model {
        config: Config {
            padding: Padding::TfSame,
            ..tiny_config()
        },
        ..sym.clone()
    };
    let frames = vec![synthetic_frame(96, 64, true, 1)];
    let (a, b) = (cpu::infer(&sym, &frames), cpu::infer(&tf, &frames));
    assert!(
        (a[0].position - b[0].position).length() > 1e-3,
        "padding placement must matter"
    );
    let got = Runtime::new(gpu(), &tf, 1).unwrap().infer(&frames).unwrap();
    assert_poses_close("tf_same", &got, &b, 1e-4);
}
