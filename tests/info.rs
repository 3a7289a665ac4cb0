//! `thermalloc info`: its figures against hand-computed values for the tiny config.

use crate::common;

use common::*;
use thermalloc::model::cost::{flops_per_frame, parameter_counts, ParameterCounts};
use thermalloc::{Config, Model};
use thermalloc_fixtures::{random_model, tiny_config};
use thermalloc_gpu::lowering::build_graph;

#[test]
fn parameter_counts_are_exact() {
    let m = Model::load(&fixtures_dir().join("tiny.safetensors")).unwrap();
    // torchvision's efficientnet_b0().features has 4,007,548 parameters (5,288,548 with the
    // 1280→1000 classifier). Bridge: 1280·32 + 32 + 6·32. Transformer, per layer: two
    // LayerNorms 2·64, to_qkv 32·96, to_out 32·32 + 32, ff 32·64 + 64 + 64·32 + 32; and the
    // final norm 64. Heads: 32·16 + 16 + 16·3 + 3 and 32·16 + 16 + 16·4 + 4.
    let want = ParameterCounts {
        backbone: 4_007_548,
        bridge: 1280 * 32 + 32 + 6 * 32,
        transformer: 2 * (2 * 64 + 32 * 96 + 32 * 32 + 32 + 32 * 64 + 64 + 64 * 32 + 32) + 64,
        heads: (32 * 16 + 16 + 16 * 3 + 3) + (32 * 16 + 16 + 16 * 4 + 4),
    };
    assert_eq!(parameter_counts(&m), want);
}

#[test]
fn flops_agree_with_hand_count_and_with_the_gpu_graph() {
    let c = tiny_config();
    let n = 6;
    // Bridge and transformer by hand: embed 2·6·1280·32; per layer qkv 2·6·32·96, QKᵀ and AV
    // 2·2·(2·6·6·16), to_out 2·6·32·32, ff 2·(2·6·32·64); heads 2·(32·16 + 16·3 + 32·16 + 16·4).
    let top = 2 * n * 1280 * 32
        + 2 * (2 * n * 32 * 96
            + 2 * 2 * (2 * n * n * 16)
            + 2 * n * 32 * 32
            + 2 * (2 * n * 32 * 64))
        + 2 * (32 * 16 + 16 * 3 + 32 * 16 + 16 * 4);
    let narrow = Config {
        dim: 1,
        heads: 1,
        dim_head: 1,
        mlp_dim: 1,
        head_hidden: 0,
        depth: 1,
        ..c.clone()
    };
    let backbone =
        flops_per_frame(&narrow) - (2 * n * 1280 + 2 * (3 * n + 2 * n * n + 2 * n) + 2 * 7) as u64;
    assert_eq!(flops_per_frame(&c), backbone + top as u64);
    // The GPU graph counts from its own op shapes: the same total, with the MBConv fronts
    // unfused and fused (whose count leaves out the halo it recomputes).
    let model = random_model(&c, 1);
    for forced_mbconv in [Some(false), Some(true)] {
        let policy = thermalloc_gpu::kernels::VariantPolicy {
            forced_mbconv,
            ..Default::default()
        };
        let graph = build_graph(&model, policy).graph;
        let fronts = graph.ops.iter().filter(|op| op.label.ends_with(".mbconv"));
        let expanding_blocks = 15;
        let want = if forced_mbconv == Some(true) {
            expanding_blocks
        } else {
            0
        };
        assert_eq!(fronts.count(), want, "{forced_mbconv:?}");
        assert_eq!(
            graph.flops_per_image(),
            flops_per_frame(&c),
            "{forced_mbconv:?}"
        );
    }
    // The contract's default at 270×480 is the 5.8 GFLOP frame.
    assert_eq!(flops_per_frame(&Config::default()) / 10_000_000, 583);
}

/// The backbone's count against a published figure, not against itself: torchvision lists
/// EfficientNet-B0 at 0.39 GFLOPS (multiply-adds) at 224×224, its 1280→1000 classifier included.
#[test]
fn efficientnet_b0_costs_what_torchvision_publishes() {
    use thermalloc::model::config::Bridge;
    let b0 = Config {
        input_height: 224,
        input_width: 224,
        bridge: Bridge::None,
        head_hidden: 0,
        ..Config::default()
    };
    // Bridge none without hidden layers: the backbone and heads of 1280·(3 + 4), which
    // torchvision's classifier, 1280·1000, replaces.
    let heads_to_classifier = (1280 * 1000 - 1280 * 7) as f64 * 1e-9;
    let gmac = flops_per_frame(&b0) as f64 / 2e9 + heads_to_classifier;
    assert!((gmac - 0.39).abs() < 0.005, "EfficientNet-B0: {gmac} GMAC");
}

/// The number of dispatches per batch at the contract's default config: every op unfused (the
/// policy llvmpipe takes) and fused (a GPU's: pre-norms into GEMMs, SE reduce and expand as one).
#[test]
fn the_default_config_runs_152_dispatches_unfused_and_124_fused() {
    use thermalloc_gpu::kernels::VariantPolicy;
    let model = random_model(&Config::default(), 1);
    let unfused = build_graph(&model, VariantPolicy::default()).graph;
    let fused = VariantPolicy {
        fuse: true,
        ..Default::default()
    };
    let fused = build_graph(&model, fused).graph;
    assert_eq!((unfused.ops.len(), fused.ops.len()), (152, 124));
}

/// `bench`'s dispatches per batch are one per op of its profile and one more per op that reads
/// its A through a texture (the copy into it), and what the encoder recorded for the last batch:
/// a count kept where the dispatches are made, not the graph's again.
#[test]
fn bench_counts_a_dispatch_per_op_and_per_copy_into_a_texture() {
    let bench = |gemm: &str| {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_thermalloc"))
            .env("THERMALLOC_TUNE", "off")
            .env("THERMALLOC_GEMM", gemm)
            .args([
                "bench",
                "--frames",
                "1",
                "--batch",
                "1",
                "--profile",
                "--json",
            ])
            .arg("--weights")
            .arg(fixtures_dir().join("tiny.safetensors"))
            .output()
            .unwrap();
        assert_succeeded(&out);
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let ops = v["profile"]["ops"].as_array().unwrap().clone();
        let textured = (ops.iter())
            .filter(|o| o["variant"].as_str().unwrap().ends_with("texture"))
            .count();
        let dispatches = v["dispatches"].as_u64().unwrap() as usize;
        assert_eq!(
            v["dispatches_recorded"].as_u64(),
            Some(dispatches as u64),
            "{v}"
        );
        (dispatches, ops.len(), textured)
    };
    let (dispatches, ops, textured) = bench("vec4_wide");
    assert_eq!((dispatches, textured), (ops, 0));
    let (dispatches, ops, textured) = bench("texture");
    assert!(textured > 10, "{textured} GEMMs through a texture");
    assert_eq!(dispatches, ops + textured);
}

#[test]
fn info_prints_the_figures() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_thermalloc"))
        .args(["info", "--verbose", "--weights"])
        .arg(fixtures_dir().join("tiny.safetensors"))
        .output()
        .unwrap();
    assert_succeeded(&out);
    let text = String::from_utf8(out.stdout).unwrap();
    for line in [
        "backbone naming: torchvision",
        "tokens: N = 6 (2×3 grid at 64×96 input)",
        "parameters: backbone 4007548, bridge 41184, transformer 16960, heads 1175, total 4066867",
        "FLOPs per frame: 95972192",
        "largest batch the limits allow:",
        "unused keys (0):",
        "adapters, by the index `adapter_index` takes:\n  0: llvmpipe",
    ] {
        assert!(text.contains(line), "missing {line:?} in\n{text}");
    }
    assert!(
        text.contains("contrast       1.2 ") && text.contains("(file)"),
        "{text}"
    );
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_thermalloc"))
        .args(["info", "--height", "96", "--width", "128", "--weights"])
        .arg(fixtures_dir().join("tiny.safetensors"))
        .output()
        .unwrap();
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(
        text.contains("tokens: N = 12 (3×4 grid at 96×128 input)")
            && text.contains("refuses 96×128"),
        "{text}"
    );
}

/// `info`'s memory is the plan an engine on the adapter makes: the fused graph of the GPU
/// policy plans less than the portable one, and info says what the engine (`bench --json`)
/// planned under each policy.
#[test]
fn info_reports_the_memory_the_engine_plans_under_each_policy() {
    let weights = fixtures_dir().join("tiny.safetensors");
    let mut planned = Vec::new();
    for policy in ["cpu", "gpu"] {
        let info = thermalloc()
            .env("THERMALLOC_POLICY", policy)
            .args(["info", "--weights"])
            .arg(&weights)
            .output()
            .unwrap();
        assert_succeeded(&info);
        let text = String::from_utf8(info.stdout).unwrap();
        let said: String = (text.lines())
            .find_map(|l| l.strip_prefix("GPU memory: activations "))
            .and_then(|rest| rest.split_whitespace().next())
            .unwrap_or_else(|| panic!("no memory line in\n{text}"))
            .to_string();
        let bench = thermalloc()
            .env("THERMALLOC_POLICY", policy)
            .args([
                "bench",
                "--json",
                "--batch",
                "1",
                "--frames",
                "1",
                "--weights",
            ])
            .arg(&weights)
            .output()
            .unwrap();
        assert_succeeded(&bench);
        let v: serde_json::Value = serde_json::from_slice(&bench.stdout).unwrap();
        let bytes = v["memory"]["activations_per_frame"]
            .as_u64()
            .unwrap_or_else(|| panic!("no memory in {v}"));
        assert_eq!(
            said,
            format!("{:.2}", bytes as f64 / (1 << 20) as f64),
            "{policy}"
        );
        planned.push(bytes);
    }
    assert!(planned[1] < planned[0], "fusing plans less: {planned:?}");
}

/// `.ci/run` runs the kernel, whole-model and systems tests a second time on another driver
/// (SwiftShader) and names it in `THERMALLOC_TEST_DRIVER`: the suite's adapter is that one, so
/// that the second run cannot quietly test lavapipe again.
#[test]
fn the_suite_runs_on_the_driver_it_names() {
    let adapter = gpu().adapter_name();
    eprintln!("the suite's adapter: {adapter}");
    if let Ok(driver) = std::env::var("THERMALLOC_TEST_DRIVER") {
        assert!(adapter.contains(&driver), "{adapter}, not {driver}");
    }
}
