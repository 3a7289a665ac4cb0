//! The tuner as a service, on a fake runner: no device, each variant's seconds and output
//! given. What the runtime's own runner adds (real dispatches, a poisoned scratch output) is
//! tested on the GPU in the suite's `tuning` module.

use super::cache::{Identity, TimingCache};
use super::{select, AdapterFacts, PickSource, TrialRunner, TuneMode, TuneReport, TuningOptions};
use crate::graph::Graph;
use crate::kernels::{Batch, Capabilities, KernelOp, VariantPolicy};
use crate::lowering::build_graph;
use crate::precision::Precision;
use crate::spec::Grid;
use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Duration;
use thermalloc_core::error::Result;
use thermalloc_fixtures::{random_model, tiny_config, TINY_SEED};

const BATCH: Batch = Batch {
    images: 3,
    max_pixels: 0,
};

/// A runner whose variants take the seconds given ("family/variant"; 1 ms otherwise) and write
/// ones, or twos where they are wrong; a dispatch over less than its grid leaves NaN behind.
#[derive(Default)]
struct Fake {
    seconds: HashMap<String, f64>,
    wrong: Vec<String>,
    /// The candidates prepared: names and full grids.
    candidates: Vec<(String, Grid)>,
    last: Option<(usize, Grid)>,
    /// Every call: (op prepared) and (variant, runs) timed.
    prepared: Vec<usize>,
    timed: Vec<(String, usize)>,
}

fn name(k: &dyn KernelOp) -> String {
    format!("{}/{}", k.family(), k.variant())
}

impl TrialRunner for Fake {
    fn prepare(&mut self, op: usize, candidates: &[Box<dyn KernelOp>]) -> Result<()> {
        self.prepared.push(op);
        self.candidates = (candidates.iter())
            .map(|c| (name(c.as_ref()), c.grid(BATCH)))
            .collect();
        Ok(())
    }

    fn time(&mut self, candidate: usize, grid: Grid, runs: usize) -> Result<f64> {
        let variant = self.candidates[candidate].0.clone();
        self.last = Some((candidate, grid));
        self.timed.push((variant.clone(), runs));
        Ok(self.seconds.get(&variant).copied().unwrap_or(1e-3))
    }

    fn output(&mut self) -> Result<Vec<f32>> {
        let (c, grid) = self.last.expect("a dispatch before the output");
        let (variant, full) = &self.candidates[c];
        let value = if self.wrong.contains(variant) {
            2.0
        } else {
            1.0
        };
        let mut out = vec![value; 8];
        if grid != *full {
            out[4..].fill(f32::NAN);
        }
        Ok(out)
    }

    fn adapter(&self) -> String {
        "a fake adapter".into()
    }
}

fn graph(policy: VariantPolicy) -> Graph {
    build_graph(&random_model(&tiny_config(), TINY_SEED), policy).graph
}

fn cpu_policy() -> VariantPolicy {
    VariantPolicy::new(wgpu::DeviceType::Cpu, true, None)
}

fn facts() -> AdapterFacts {
    AdapterFacts {
        identity: Identity {
            adapter: "fake".into(),
            driver: "fake".into(),
            driver_info: "1".into(),
            vendor: 1,
            device: 2,
            backend: "Vulkan".into(),
            wgpu: super::cache::WGPU_VERSION.into(),
            thermalloc: thermalloc_core::VERSION.into(),
            shaders: "0".into(),
        },
        caps: Capabilities {
            subgroups: true,
            gpu: false,
        },
        max_texels: u64::MAX,
    }
}

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("thermalloc-tuner-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn options(mode: TuneMode, dir: Option<PathBuf>) -> TuningOptions {
    TuningOptions {
        mode,
        budget: None,
        cache_dir: dir,
        ..Default::default()
    }
}

/// Selects and measures the tiny model's graph with `runner`: the report, and the variant each
/// op then runs.
fn tune(runner: &mut Fake, options: &TuningOptions) -> (TuneReport, Vec<String>) {
    let graph = graph(cpu_policy());
    let (picks, tuner) = select(
        &graph,
        &facts(),
        BATCH,
        Precision::F32,
        &cpu_policy(),
        options,
    );
    let tuner = tuner.expect("tuning on");
    let (picks, report) = tuner.measure(runner, picks, options).unwrap();
    let ran = picks.kernels(&graph).map(name).collect();
    (report, ran)
}

fn records<'a>(report: &'a TuneReport, family: &str) -> Vec<&'a super::TuneRecord> {
    let found: Vec<_> = (report.records.iter())
        .filter(|r| r.family == family)
        .collect();
    assert!(!found.is_empty(), "the tiny model tunes no {family} op");
    found
}

#[test]
fn the_fastest_variant_that_agrees_is_picked_kept_and_taken_from_the_cache_next_time() {
    let dir = temp_dir("cache");
    let mut fake = Fake::default();
    fake.seconds.insert("depthwise/scalar".into(), 3e-3);
    fake.seconds.insert("depthwise/vec4".into(), 1e-3);
    fake.seconds.insert("gemm/subgroup".into(), 0.5e-3);
    fake.wrong.push("gemm/subgroup".into());
    // A corrupt cache is ignored, and rewritten whole after tuning.
    std::fs::create_dir_all(&dir).unwrap();
    let file = facts().identity.file(&dir);
    std::fs::write(&file, "{\"identity\": nul").unwrap();
    let (report, ran) = tune(&mut fake, &options(TuneMode::Cached, Some(dir.clone())));
    assert!(!report.from_cache);
    assert!(report
        .records
        .iter()
        .all(|r| r.source == PickSource::Measured));
    for r in records(&report, "depthwise") {
        assert_eq!(r.pick, "vec4", "{}", r.op);
    }
    for r in records(&report, "gemm") {
        assert_ne!(r.pick, "subgroup", "{}: the fastest, but wrong", r.op);
    }
    assert!(ran.iter().any(|v| v == "depthwise/vec4"));
    // Each shape is measured once; the ops of a shape measured before take its pick.
    let keys: std::collections::BTreeSet<&str> =
        report.records.iter().map(|r| r.key.as_str()).collect();
    assert_eq!(fake.prepared.len(), keys.len());
    assert!(
        keys.len() < report.records.len(),
        "the tiny model repeats no shape"
    );
    let cache = TimingCache::load(&file, &facts().identity);
    assert_eq!(cache.entries.len(), keys.len());
    // A later build times nothing and runs the same kernels.
    let mut later = Fake::default();
    let (again, ran_again) = tune(&mut later, &options(TuneMode::Cached, Some(dir.clone())));
    assert!(again.from_cache);
    assert!(again.records.iter().all(|r| r.source == PickSource::Cache));
    assert!(later.prepared.is_empty() && later.timed.is_empty());
    assert_eq!(ran_again, ran);
    // Full retunes everything, cache or not.
    let (full, _) = tune(&mut Fake::default(), &options(TuneMode::Full, Some(dir)));
    assert!(full
        .records
        .iter()
        .all(|r| r.source == PickSource::Measured));
}

#[test]
fn a_slowed_wrong_or_partial_variant_loses_and_the_reference_is_always_kept() {
    let mut slow = options(TuneMode::Full, None);
    slow.slow_variant = Some("depthwise/vec4".into());
    let mut fake = Fake::default();
    fake.seconds.insert("depthwise/scalar".into(), 3e-3);
    fake.seconds.insert("depthwise/vec4".into(), 1e-3);
    let (report, _) = tune(&mut fake, &slow);
    for r in records(&report, "depthwise") {
        assert_eq!(r.pick, "scalar", "{} kept the slowed variant", r.op);
    }
    for (knob, family) in [
        ("wrong", "gemm/vec4_narrow"),
        ("partial", "gemm/vec4_narrow"),
    ] {
        let mut o = options(TuneMode::Full, None);
        let mut fake = Fake::default();
        fake.seconds.insert(family.into(), 1e-6);
        match knob {
            "wrong" => o.wrong_variant = Some(family.into()),
            _ => o.partial_variant = Some(family.into()),
        }
        let (report, _) = tune(&mut fake, &o);
        let mut dropped = 0;
        for r in records(&report, "gemm") {
            let Some(v) = r.times.iter().find(|v| v.variant == "vec4_narrow") else {
                continue;
            };
            // A GEMM of one row of tiles is whole in its first row: only the wrong one is
            // dropped everywhere.
            if knob == "wrong" || !v.agrees {
                assert!(!v.agrees && v.seconds.is_none(), "{knob}: {v:?}");
                assert_ne!(r.pick, "vec4_narrow", "{knob}: {}", r.op);
                dropped += 1;
            }
        }
        assert!(dropped > 0, "{knob}: vec4_narrow was never tried");
    }
    // Every variant but the reference wrong: the reference runs.
    let mut fake = Fake {
        wrong: ["vec4", "tiled"].map(|v| format!("depthwise/{v}")).to_vec(),
        ..Default::default()
    };
    let (report, _) = tune(&mut fake, &options(TuneMode::Full, None));
    for r in records(&report, "depthwise") {
        assert_eq!(r.pick, "scalar", "{}", r.op);
    }
}

#[test]
fn a_hopeless_variant_is_timed_once_and_the_others_in_full() {
    let mut fake = Fake::default();
    fake.seconds.insert("depthwise/scalar".into(), 1e-3);
    fake.seconds.insert("depthwise/vec4".into(), 1e-1);
    let (report, _) = tune(&mut fake, &options(TuneMode::Full, None));
    let runs = |variant: &str| -> Vec<usize> {
        (fake.timed.iter())
            .filter(|(v, _)| v == variant)
            .map(|&(_, r)| r)
            .collect()
    };
    let ops = fake.prepared.len();
    // Per trial: an untimed run, a first timing, then 3 runs where it is still in the running.
    // The reference goes first and is timed in full at the end; vec4 is 100× too slow.
    let shapes = records(&report, "depthwise")
        .iter()
        .map(|r| r.key.clone())
        .collect::<std::collections::BTreeSet<_>>()
        .len();
    assert!(shapes > 0 && ops >= shapes);
    assert_eq!(runs("depthwise/vec4"), [1, 1].repeat(shapes));
    assert_eq!(runs("depthwise/scalar"), [1, 1, 3].repeat(shapes));
}

#[test]
fn a_zero_budget_keeps_the_policy_and_a_forced_family_is_not_tuned() {
    let mut none = options(TuneMode::Full, None);
    none.budget = Some(Duration::ZERO);
    let mut fake = Fake::default();
    let (report, ran) = tune(&mut fake, &none);
    assert!(fake.prepared.is_empty());
    assert!(report
        .records
        .iter()
        .all(|r| r.source == PickSource::Policy));
    let fixed: Vec<String> = graph(cpu_policy())
        .ops
        .iter()
        .map(|o| name(o.kernel.as_ref()))
        .collect();
    assert_eq!(ran, fixed);
    // THERMALLOC_GEMM's variant runs: the tuner offers no other.
    let forced = VariantPolicy::new(
        wgpu::DeviceType::Cpu,
        true,
        crate::kernels::gemm::GemmVariant::all().find(|v| v.name() == "vec4_narrow"),
    );
    let g = graph(forced);
    let o = options(TuneMode::Full, None);
    let (picks, tuner) = select(&g, &facts(), BATCH, Precision::F32, &forced, &o);
    let (_, report) = tuner
        .unwrap()
        .measure(&mut Fake::default(), picks, &o)
        .unwrap();
    assert!(report.records.iter().all(|r| r.family != "gemm"));
    assert!(report.records.iter().any(|r| r.family == "depthwise"));
}
