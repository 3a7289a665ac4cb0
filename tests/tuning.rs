//! Self-tuning on the adapter, through the runtime's own trials: picks come from measurements
//! and are kept in the timing cache; a variant that writes part of its output is dropped; the
//! cache round-trips and refuses stale or corrupt files; a forced variant runs; and the poses
//! are the reference's whatever the tuning. How the tuner chooses (the fastest that agrees, a
//! slowed or wrong variant, the budget, one trial per shape) is tested without a device in
//! `thermalloc-gpu`'s `tuning::tests`.

use crate::common;

use common::*;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};
use thermalloc::data::frame::synthetic_frame;
use thermalloc::{
    Engine, EngineOptions, Frame, PickSource, Pose, TuneMode, TuneReport, TuningOptions,
    FRAMES_WORTH_TUNING,
};
use thermalloc_fixtures::{random_model, tiny_config, TINY_SEED};
use thermalloc_gpu::build::BuildOptions;
use thermalloc_gpu::tuning::cache::{Entry, Identity, TimingCache, WGPU_VERSION};
use thermalloc_gpu::Runtime;

/// The frames each test runs, and the batch its engines are built for: tuning times each
/// candidate at the engine's batch, so an engine sized past its frames would time idle work.
const BATCH: usize = 3;

fn frames() -> Vec<Frame> {
    (0..BATCH as u64)
        .map(|i| synthetic_frame(96, 64, i % 2 == 0, 300 + i))
        .collect()
}

fn tuning(mode: TuneMode, dir: &Path) -> TuningOptions {
    TuningOptions {
        mode,
        budget: None,
        cache_dir: Some(dir.to_path_buf()),
        ..Default::default()
    }
}

/// The MBConv fronts left unfused: the tuner's structural choice (`fronts.rs` tests it) is not
/// what these tests time.
fn unfused_fronts() -> thermalloc::VariantOverrides {
    thermalloc::VariantOverrides {
        mbconv: Some("unfused".into()),
        ..Default::default()
    }
}

/// The tiny model's engine with these tuning options, its MBConv fronts unfused.
fn engine(tuning: TuningOptions) -> Engine {
    let options = EngineOptions {
        tuning,
        max_batch: BATCH,
        variants: unfused_fronts(),
        ..Default::default()
    };
    Engine::from_model(random_model(&tiny_config(), TINY_SEED), &options).unwrap()
}

/// An engine's poses of the frames, and its tuning report.
fn run(options: TuningOptions) -> (Vec<Pose>, TuneReport) {
    let mut engine = engine(options);
    let poses = engine.infer(&frames()).unwrap();
    (poses, engine.tuning_report().expect("tuned").clone())
}

fn reference() -> Vec<Pose> {
    thermalloc_cpu::infer(&random_model(&tiny_config(), TINY_SEED), &frames())
}

/// One full tuning of the tiny model (~10 s on llvmpipe), shared by the tests of what a tuning
/// does, with two faults injected: the fixed policy's GEMM timed as if 1000× slower (so the
/// picks differ from the fixed policy's and the whole models are compared) and a GEMM variant
/// that writes only the first row of its grid. Built as a runtime, as an engine builds it; the
/// MBConv fronts left unfused.
struct Tuned {
    dir: PathBuf,
    runtime: Mutex<Runtime>,
    report: TuneReport,
}

fn with_faults(mode: TuneMode, dir: &Path) -> TuningOptions {
    TuningOptions {
        slow_variant: Some("gemm/subgroup".into()),
        partial_variant: Some("gemm/vec4_narrow".into()),
        ..tuning(mode, dir)
    }
}

fn tuned() -> &'static Tuned {
    static TUNED: OnceLock<Tuned> = OnceLock::new();
    TUNED.get_or_init(|| {
        let dir = temp_dir("tune-shared");
        let (runtime, report) = Runtime::build(
            gpu(),
            &random_model(&tiny_config(), TINY_SEED),
            &BuildOptions {
                max_batch: BATCH,
                tuning: with_faults(TuneMode::Full, &dir),
                variants: unfused_fronts(),
                ..Default::default()
            },
        )
        .unwrap();
        Tuned {
            dir,
            runtime: Mutex::new(runtime),
            report: report.expect("tuned"),
        }
    })
}

/// The tuner's choices are tested on a fake runner (`thermalloc-gpu`'s `tuning::tests`); here
/// the runtime's own runner, end to end: a full tuning on the adapter fills the cache, a later
/// build takes every pick from it, and the poses are those of tuning off and the reference.
#[test]
fn tuning_fills_the_cache_a_later_build_times_nothing_and_the_poses_stay() {
    let t = tuned();
    let mut fixed = engine(tuning(TuneMode::Off, &t.dir));
    assert!(fixed.tuning_report().is_none());
    let off = fixed.infer(&frames()).unwrap();
    let report = &t.report;
    assert!(!report.from_cache);
    assert!(report
        .records
        .iter()
        .all(|r| r.source == PickSource::Measured));
    assert!(
        report.records.len() > 30,
        "{} ops tuned",
        report.records.len()
    );
    let file = report.cache_file.clone().unwrap();
    assert!(file.starts_with(&t.dir) && file.is_file());
    let first = t.runtime.lock().unwrap().infer(&frames()).unwrap();
    let (second, again) = run(tuning(TuneMode::Cached, &t.dir));
    assert!(again.from_cache, "the second build timed something");
    assert!(again.records.iter().all(|r| r.source == PickSource::Cache));
    let picks = |r: &TuneReport| r.records.iter().map(|x| x.pick).collect::<Vec<_>>();
    assert_eq!(picks(report), picks(&again));
    assert_eq!(first, second, "the same picks give the same poses");
    assert_poses_close("tuned against off", &first, &off, 1e-5);
    assert_poses_close("tuned against the reference", &first, &reference(), 1e-4);
}

/// A variant that writes only the first row of its grid must not pass on the values the
/// candidate before it left in the shared scratch output.
#[test]
fn a_variant_that_writes_part_of_its_output_is_dropped() {
    let report = &tuned().report;
    let dropped: Vec<&str> = (report.records.iter())
        .filter(|r| r.family == "gemm")
        .filter(|r| {
            (r.times.iter()).any(|v| v.variant == "vec4_narrow" && !v.agrees && v.seconds.is_none())
        })
        .map(|r| r.op.as_str())
        .collect();
    // Ops of a shape measured before show that op's agreeing times, and a GEMM of one row of
    // tiles is whole in its first row: the rest show the partial variant dropped.
    assert!(dropped.len() >= 5, "dropped on {dropped:?} only");
    for r in report
        .records
        .iter()
        .filter(|r| dropped.contains(&r.op.as_str()))
    {
        assert_ne!(r.pick, "vec4_narrow", "{}", r.op);
    }
}

fn identity() -> Identity {
    Identity::of(&gpu().info)
}

#[test]
fn the_cache_round_trips_and_refuses_stale_and_corrupt_files() {
    let dir = temp_dir("tune-file");
    let id = identity();
    assert_eq!(id.wgpu, WGPU_VERSION);
    let lock = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("Cargo.lock"));
    assert!(
        lock.unwrap()
            .contains(&format!("name = \"wgpu\"\nversion = \"{WGPU_VERSION}\"")),
        "WGPU_VERSION is not the wgpu of Cargo.lock"
    );
    let file = id.file(&dir);
    let mut cache = TimingCache {
        identity: Some(id.clone()),
        ..Default::default()
    };
    cache.entries.insert(
        "gemm|00|[]".into(),
        Entry {
            variant: "subgroup".into(),
            seconds: [("subgroup".to_string(), 1e-3)].into(),
        },
    );
    cache.save(&file).unwrap();
    assert_eq!(TimingCache::load(&file, &id), cache);
    // Another driver (or wgpu, crate, shaders): stale, so empty.
    let newer = Identity {
        driver_info: format!("{} (updated)", id.driver_info),
        ..id.clone()
    };
    assert!(TimingCache::load(&file, &newer).entries.is_empty());
    let shaders = Identity {
        shaders: "0000000000000000".into(),
        ..id.clone()
    };
    assert!(TimingCache::load(&file, &shaders).entries.is_empty());
    // Truncated: empty (the tuner rewrites it whole after measuring: `tuning::tests`).
    let text = std::fs::read_to_string(&file).unwrap();
    std::fs::write(&file, &text[..text.len() / 2]).unwrap();
    assert!(TimingCache::load(&file, &id).entries.is_empty());
    // Bytes that are not UTF-8 are as unreadable as bad JSON: ignored, with a warning.
    std::fs::write(&file, [0xff, 0xfe, b'{', 0x80]).unwrap();
    let out = thermalloc()
        .env("THERMALLOC_CACHE_DIR", &dir)
        .env("THERMALLOC_TUNE", "cached")
        .env("THERMALLOC_TUNE_BUDGET", "0")
        .args(["infer", "--weights"])
        .arg(fixtures_dir().join("tiny.safetensors"))
        .arg(fixtures_dir().join("frames/frame_000_8bit.png"))
        .output()
        .unwrap();
    assert_succeeded(&out);
    let said = String::from_utf8_lossy(&out.stderr);
    assert!(
        said.contains("unreadable (not UTF-8") && said.contains(&file.display().to_string()),
        "{said}"
    );
}

#[test]
fn the_tune_command_fills_the_cache_and_a_second_run_times_nothing() {
    let dir: PathBuf = cache_dir_with_peaks("tune-cli");
    let tune = || {
        let out = thermalloc()
            .env("THERMALLOC_CACHE_DIR", &dir)
            .args(["tune", "--batch", "1", "--weights"])
            .arg(fixtures_dir().join("tiny.safetensors"))
            .output()
            .unwrap();
        assert_succeeded(&out);
        (
            String::from_utf8(out.stdout).unwrap(),
            String::from_utf8(out.stderr).unwrap(),
        )
    };
    let (first, said) = tune();
    assert!(said.contains("thermalloc: tuning"), "{said}");
    assert!(
        first.contains("block0.project") && first.contains("GFLOP/s"),
        "{first}"
    );
    assert!(
        first.contains(&format!("timing cache: {}", dir.display())),
        "{first}"
    );
    // Every MBConv front timed both ways (block 1 is the first that expands), then cached.
    assert!(
        first.contains("block1") && first.contains("MBConv front: fused"),
        "{first}"
    );
    let (second, said) = tune();
    assert!(!said.contains("tuning"), "{said}");
    assert!(second.contains("nothing was timed"), "{second}");
    assert!(
        second.contains("MBConv front: unfused (cache)")
            || second.contains("MBConv front: fused (cache)"),
        "{second}"
    );
    // bench --json says where its picks came from; an unknown mode is an error naming it.
    let out = thermalloc()
        .env("THERMALLOC_CACHE_DIR", &dir)
        .env("THERMALLOC_TUNE", "cached")
        .args([
            "bench",
            "--json",
            "--batch",
            "1",
            "--frames",
            "1",
            "--weights",
        ])
        .arg(fixtures_dir().join("tiny.safetensors"))
        .output()
        .unwrap();
    assert_succeeded(&out);
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(json["tuning"], "cached");
    assert_eq!(json["tuned_from_cache"], true);
    assert!(json["variants"]["gemm"].is_array(), "{json}");
    let (code, err) = infer_tiny_with_env("THERMALLOC_TUNE", "sometimes");
    assert_ne!(code, Some(0));
    assert!(err.contains("THERMALLOC_TUNE=\"sometimes\""), "{err}");
}

#[test]
fn a_job_too_short_to_tune_runs_the_cache_and_the_fixed_policy_and_times_nothing() {
    // The options (this process has no THERMALLOC_TUNE_BUDGET: `thermalloc()` sets none).
    let options = EngineOptions::default();
    let zero = Some(std::time::Duration::ZERO);
    assert_eq!(
        options
            .clone()
            .for_job(FRAMES_WORTH_TUNING - 1)
            .tuning
            .budget,
        zero
    );
    assert_eq!(
        options.clone().for_job(FRAMES_WORTH_TUNING).tuning,
        options.tuning
    );
    let full = EngineOptions {
        tuning: TuningOptions {
            mode: TuneMode::Full,
            ..TuningOptions::default()
        },
        ..EngineOptions::default()
    };
    assert_eq!(full.clone().for_job(1).tuning, full.tuning);
    // `infer` on one frame with tuning on: the untuned poses, nothing timed, nothing cached.
    let dir = temp_dir("short-job");
    let infer = |tune: &str| {
        let out = thermalloc()
            .env("THERMALLOC_CACHE_DIR", &dir)
            .env("THERMALLOC_TUNE", tune)
            .args(["infer", "--weights"])
            .arg(fixtures_dir().join("tiny.safetensors"))
            .arg(fixtures_dir().join("frames/frame_000_8bit.png"))
            .output()
            .unwrap();
        assert_succeeded(&out);
        (
            out.stdout,
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let (tuned, said) = infer("cached");
    assert!(
        said.contains("run the fixed policy (tuning budget 0 s")
            && !said.contains("thermalloc: tuning"),
        "{said}"
    );
    let cached = std::fs::read_dir(&dir).unwrap().flatten();
    let timing = cached.filter(|e| e.file_name().to_string_lossy().starts_with("tuning-"));
    assert_eq!(timing.count(), 0, "a timing cache was written");
    assert_eq!(tuned, infer("off").0);
}

/// The tiny model's frame is 0.096 GFLOP: a job of 10 frames is under `QUICK_JOB_GFLOP` (1),
/// one of 11 is not. A quick job on a CPU adapter runs `vec4_narrow` GEMMs (scalar where a
/// shape needs it) and `vec4` attention, the poses within f32 rounding of the fixed policy's;
/// a family the environment forces, or a forced policy, is left as forced.
#[test]
fn a_job_of_little_work_on_a_cpu_adapter_runs_the_kernels_quickest_to_compile() {
    use thermalloc::VariantOverrides;
    let c = tiny_config();
    assert_eq!(thermalloc::model::cost::flops_per_frame(&c), 95_972_192);
    let model = random_model(&c, TINY_SEED);
    let frames = [synthetic_frame(96, 64, true, 3)];
    let run = |options: EngineOptions| {
        let mut engine = Engine::from_model(model.clone(), &options).unwrap();
        let poses = pose_rows(&engine.infer(&frames).unwrap());
        let families = |family: &str| -> Vec<&'static str> {
            let mut v: Vec<_> = (engine.variants().into_iter())
                .filter(|(_, f, _)| *f == family)
                .map(|(_, _, variant)| variant)
                .collect();
            v.sort();
            v.dedup();
            v
        };
        (families("gemm"), families("attention"), poses)
    };
    let fixed = run(untuned());
    let quick = run(untuned().for_job(10));
    assert!(
        quick
            .0
            .iter()
            .all(|v| ["vec4_narrow", "scalar"].contains(v)),
        "{:?}",
        quick.0
    );
    assert_eq!(quick.1, ["vec4"]);
    assert_ne!(
        (&quick.0, &quick.1),
        (&fixed.0, &fixed.1),
        "the fixed policy is the quick one"
    );
    let worst = rows_error(&quick.2, &fixed.2, c.position_std);
    assert!(worst.0 <= 1e-5 && worst.1 <= 1e-5, "{worst:?}");
    let long = run(untuned().for_job(11));
    assert_eq!((&long.0, &long.1), (&fixed.0, &fixed.1));
    let forced = |variants: VariantOverrides| {
        run(EngineOptions {
            variants,
            ..untuned()
        }
        .for_job(1))
    };
    let gemm = forced(VariantOverrides {
        gemm: Some("scalar".into()),
        ..Default::default()
    });
    assert_eq!((&gemm.0[..], &gemm.1[..]), (&["scalar"][..], &["vec4"][..]));
    let policy = forced(VariantOverrides {
        policy: Some("cpu".into()),
        ..Default::default()
    });
    assert_eq!((&policy.0, &policy.1), (&fixed.0, &fixed.1));
}

/// `thermalloc tune` divides these bytes by its times: in f16 every tuned op (GEMM, depthwise,
/// attention) moves half the bytes it moves in f32, but a GEMM reading A through a texture, whose
/// texels are f32 in both.
#[test]
fn tuning_records_count_the_bytes_of_the_stored_precision() {
    let dir = temp_dir("tune-bytes");
    let report = |precision| {
        let mut spent = tuning(TuneMode::Cached, &dir);
        spent.budget = Some(std::time::Duration::ZERO);
        let engine = Engine::from_model(
            random_model(&tiny_config(), TINY_SEED),
            &EngineOptions {
                tuning: spent,
                precision,
                max_batch: BATCH,
                ..Default::default()
            },
        )
        .unwrap();
        engine.tuning_report().expect("tuned").records.clone()
    };
    let (full, half) = (
        report(thermalloc::Precision::F32),
        report(thermalloc::Precision::F16),
    );
    assert_eq!(full.len(), half.len());
    assert!(!full.is_empty());
    for (f, h) in full.iter().zip(&half) {
        assert_eq!(f.op, h.op);
        assert!(f.bytes > 0, "{}", f.op);
        assert_eq!(f.pick, h.pick, "{}", f.op);
        match f.pick.ends_with("texture") {
            true => assert!(h.bytes * 2 > f.bytes && h.bytes < f.bytes, "{}", f.op),
            false => assert_eq!(h.bytes * 2, f.bytes, "{}", f.op),
        }
    }
}

/// The stages flow one way: tuning chooses the kernels the runtime runs and leaves the graph as
/// lowering made it (before, the tuner swapped kernels inside the planned graph).
#[test]
fn tuning_picks_kernels_without_changing_the_lowered_graph() {
    use thermalloc_gpu::kernels::VariantPolicy;
    use thermalloc_gpu::lowering::build_graph;
    let dir = temp_dir("tune-stages");
    let model = random_model(&tiny_config(), TINY_SEED);
    // A tuning of its own: the fixed policy's depthwise variant computing wrong values leaves
    // no whole-model baseline. Wrong rather than slowed: timings on a busy machine decide
    // nothing here.
    let options = TuningOptions {
        wrong_variant: Some("depthwise/vec4".into()),
        ..tuning(TuneMode::Full, &dir)
    };
    let build = BuildOptions {
        max_batch: BATCH,
        tuning: options,
        variants: unfused_fronts(),
        ..Default::default()
    };
    let (mut engine, _) = Runtime::build(gpu(), &model, &build).unwrap();
    let policy = VariantPolicy::for_adapter(&gpu(), &unfused_fronts(), BATCH).unwrap();
    let lowered = build_graph(&model, policy).graph;
    let ran: Vec<(String, &str, &str)> = (engine.variants().into_iter())
        .map(|(label, family, variant)| (label.to_string(), family, variant))
        .collect();
    assert_eq!(engine.graph.ops.len(), lowered.ops.len());
    assert_eq!(ran.len(), lowered.ops.len());
    let mut dropped = 0;
    for ((op, fresh), (label, family, variant)) in
        engine.graph.ops.iter().zip(&lowered.ops).zip(&ran)
    {
        let lowered_as = (fresh.label.as_str(), fresh.kernel.variant());
        assert_eq!((op.label.as_str(), op.kernel.variant()), lowered_as);
        assert_eq!(label, &op.label);
        if *family == "depthwise" && op.kernel.variant() == "vec4" {
            assert_eq!(*variant, "scalar", "{label} runs the dropped vec4");
            dropped += 1;
        }
    }
    assert!(dropped > 0, "the tiny model lowers no vec4 depthwise");
    let poses = engine.infer(&frames()).unwrap();
    assert_poses_close("tuned runtime", &poses, &reference(), 1e-4);
}

/// The tuned picks run only where, as a whole model, every run of theirs beat every run of the
/// fixed policy's (`tuning::whole`'s unit tests hold the rule against a noisy fake timer): the
/// report says which and with what spread, the runtime runs that, and a later build takes the
/// verdict from the cache without running either.
#[test]
fn tuned_picks_run_only_where_they_beat_the_fixed_policy_as_a_whole_model() {
    use thermalloc_gpu::tuning::whole::MIN_ROUNDS;
    let t = tuned();
    let cached = || engine(with_faults(TuneMode::Cached, &t.dir));
    let lines = |v: Vec<(String, &str, &str)>| -> Vec<String> {
        (v.into_iter())
            .map(|(op, family, variant)| format!("{op} {family}/{variant}"))
            .collect()
    };
    let fixed = lines(engine(tuning(TuneMode::Off, &t.dir)).variants());
    let report = &t.report;
    let tuned: Vec<String> = fixed
        .iter()
        .map(|line| {
            let op = line.split(' ').next().unwrap();
            match report.records.iter().find(|r| r.op == op) {
                Some(r) => format!("{op} {}/{}", r.family, r.pick),
                None => line.clone(),
            }
        })
        .collect();
    assert_ne!(tuned, fixed, "the slowed GEMM was picked anyway");
    let whole = report
        .whole_model
        .clone()
        .expect("the whole models compared");
    assert!(!whole.from_cache);
    let runs = whole.tuned_seconds.len();
    assert!(
        runs >= MIN_ROUNDS && whole.fixed_seconds.len() == runs,
        "{whole:?}"
    );
    let ((_, slowest_tuned), (fastest_fixed, _)) = whole.spread();
    assert_eq!(whole.tuned_kept, slowest_tuned < fastest_fixed, "{whole:?}");
    let want = if whole.tuned_kept { &tuned } else { &fixed };
    let ran = (t.runtime.lock().unwrap().variants().into_iter())
        .map(|(op, family, variant)| (op.to_string(), family, variant))
        .collect();
    assert_eq!(&lines(ran), want);
    let poses = cached().infer(&frames()).unwrap();
    assert_poses_close("the verdict's engine", &poses, &reference(), 1e-4);
    let again = cached();
    let verdict = again.tuning_report().unwrap().whole_model.clone().unwrap();
    assert!(
        verdict.from_cache && verdict.tuned_seconds.is_empty(),
        "{verdict:?}"
    );
    assert_eq!(verdict.tuned_kept, whole.tuned_kept);
    assert_eq!(&lines(again.variants()), want);
    eprintln!(
        "whole model: {:?} against {:?}: {}",
        whole.tuned_seconds,
        whole.fixed_seconds,
        if whole.tuned_kept { "tuned" } else { "fixed" }
    );
}

/// A variant forced by the environment is what runs with tuning on too: the tuner leaves that
/// family alone (before, it timed every GEMM and ran its picks over `THERMALLOC_GEMM`).
#[test]
fn a_forced_variant_runs_whether_tuning_is_on_or_off() {
    let dir = cache_dir_with_peaks("tune-forced");
    for mode in ["full", "off"] {
        let out = thermalloc()
            .env("THERMALLOC_TUNE", mode)
            .env("THERMALLOC_CACHE_DIR", &dir)
            .env("THERMALLOC_GEMM", "vec4_narrow")
            // Tuning on, briefly: the other families are timed, the GEMM left as forced.
            .env("THERMALLOC_TUNE_BUDGET", "1")
            .args(["bench", "--weights"])
            .arg(fixtures_dir().join("tiny.safetensors"))
            .args(["--batch", "2", "--frames", "2", "--json"])
            .output()
            .unwrap();
        assert_succeeded(&out);
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(v["tuning"], mode);
        let gemm: Vec<&str> = (v["variants"]["gemm"].as_array().unwrap().iter())
            .map(|n| n.as_str().unwrap())
            .collect();
        // vec4_narrow where the shape is a multiple of 4, the scalar tile elsewhere.
        assert_eq!(gemm, ["vec4_narrow", "scalar"], "tuning {mode}");
    }
}
