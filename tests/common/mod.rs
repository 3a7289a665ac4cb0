//! Helpers shared by the test files: a GPU context, random data, poisoned buffers, tolerances.
#![allow(dead_code)]

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
pub use thermalloc_fixtures::compare::*;
pub use thermalloc_fixtures::{committed_frames as fixture_frames, dir as fixtures_dir};
use thermalloc_gpu::GpuContext;

/// Mesa's lavapipe in CI; any adapter elsewhere: the context this test process shares, as the
/// engines it builds through the front door do, so that each pipeline is compiled once.
pub fn gpu() -> std::sync::Arc<GpuContext> {
    // Held for the whole process, so that the pipelines outlive each test.
    static SHARED: std::sync::OnceLock<std::sync::Arc<GpuContext>> = std::sync::OnceLock::new();
    SHARED
        .get_or_init(|| {
            GpuContext::shared(&Default::default())
                .expect("a GPU adapter (apt-get install mesa-vulkan-drivers)")
        })
        .clone()
}

/// A context of the test's own, for a test that loses its device, changes its features or
/// counts the objects made on it.
pub fn own_gpu() -> GpuContext {
    GpuContext::new(None, None).expect("a GPU adapter (apt-get install mesa-vulkan-drivers)")
}

pub fn rng(seed: u64) -> Pcg64 {
    Pcg64::seed_from_u64(seed)
}

pub fn random(rng: &mut Pcg64, n: usize, bound: f32) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-bound..bound)).collect()
}

pub fn positive(rng: &mut Pcg64, n: usize, lo: f32, hi: f32) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(lo..hi)).collect()
}

/// An output buffer full of NaN, so an element the kernel never writes fails the comparison.
pub fn poisoned(ctx: &GpuContext, floats: usize) -> wgpu::Buffer {
    ctx.storage("poisoned", &vec![f32::NAN; floats])
}

/// Largest error of `got` against `want`, relative to max(|want|, RMS of want).
#[track_caller]
pub fn max_rel_error(got: &[f32], want: &[f64]) -> f64 {
    let rms = (want.iter().map(|v| v * v).sum::<f64>() / want.len().max(1) as f64).sqrt();
    let floor = rms.max(1e-30);
    worst(pairs(got, want).map(|(&g, &w)| (g as f64 - w).abs() / w.abs().max(floor)))
}

/// Largest (position error / position_std, quaternion component error) of poses given as rows
/// of 7 numbers (x, y, z, qw, qx, qy, qz).
#[track_caller]
pub fn rows_error(got: &[[f64; 7]], want: &[[f64; 7]], position_std: [f32; 3]) -> (f64, f64) {
    let rows: Vec<_> = pairs(got, want).collect();
    let position = rows
        .iter()
        .flat_map(|(g, w)| (0..3).map(move |i| (g[i] - w[i]).abs() / position_std[i] as f64));
    let rotation = rows
        .iter()
        .flat_map(|(g, w)| (3..7).map(move |i| (g[i] - w[i]).abs()));
    (worst(position), worst(rotation))
}

#[track_caller]
pub fn assert_close(what: &str, got: &[f32], want: &[f64], tolerance: f64) {
    let e = max_rel_error(got, want);
    assert!(
        e <= tolerance,
        "{what}: max relative error {e:.3e} > {tolerance:.1e}"
    );
    eprintln!("{what}: max relative error {e:.3e}");
}

/// Panics with the program's stderr unless it exited 0.
pub fn assert_succeeded(out: &std::process::Output) {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A fresh, empty folder for one test.
pub fn temp_dir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("thermalloc-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A cache folder holding this adapter's peaks, measured once per test process (4 s on
/// llvmpipe), for the commands that report against them (`bench`, `peaks`).
pub fn peaks_cache() -> &'static std::path::Path {
    static DIR: std::sync::OnceLock<std::path::PathBuf> = std::sync::OnceLock::new();
    DIR.get_or_init(|| {
        let dir = temp_dir("peaks-shared");
        thermalloc_gpu::peaks::cached_or_measured(&gpu(), Some(&dir), false).unwrap();
        dir
    })
}

/// A fresh, empty timing cache for one test, with the process's peaks in it, so that `bench`
/// does not measure them again.
pub fn cache_dir_with_peaks(name: &str) -> std::path::PathBuf {
    let dir = temp_dir(name);
    for file in std::fs::read_dir(peaks_cache()).unwrap() {
        let file = file.unwrap().path();
        std::fs::copy(&file, dir.join(file.file_name().unwrap())).unwrap();
    }
    dir
}

/// The `thermalloc` binary of this build, with the fixed variant policy (`THERMALLOC_TUNE=off`)
/// unless a test sets the variable again: runs compared number for number must not depend on
/// what the timing cache holds when they start.
pub fn thermalloc() -> std::process::Command {
    let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_thermalloc"));
    cmd.env("THERMALLOC_TUNE", "off");
    cmd
}

/// Engine options with the fixed variant policy, as [`thermalloc`] runs the binary: poses must
/// not depend on the timing cache, and a fresh machine must not spend a tuning budget on each
/// engine a test builds (the tuning tests give their own options).
pub fn untuned() -> thermalloc::EngineOptions {
    thermalloc::EngineOptions {
        tuning: thermalloc::TuningOptions {
            mode: thermalloc::TuneMode::Off,
            ..Default::default()
        },
        ..Default::default()
    }
}

/// Poses as rows of 7 numbers (x, y, z, qw, qx, qy, qz), as `rows_error` compares them.
pub fn pose_rows(poses: &[thermalloc::Pose]) -> Vec<[f64; 7]> {
    (poses.iter())
        .map(|p| p.to_array().map(|v| v as f64))
        .collect()
}

/// The poses of `frames` from an untuned GPU engine of `model` with these variants forced and
/// this precision, as rows: engines of one test process share their pipelines.
pub fn gpu_rows(
    model: &thermalloc::Model,
    frames: &[thermalloc::Frame],
    variants: thermalloc::VariantOverrides,
    precision: thermalloc::Precision,
) -> Vec<[f64; 7]> {
    let options = thermalloc::EngineOptions {
        max_batch: frames.len(),
        variants,
        precision,
        ..untuned()
    };
    let mut engine = thermalloc::Engine::from_model(model.clone(), &options).unwrap();
    pose_rows(&engine.infer(frames).unwrap())
}

/// `thermalloc infer` of the bundled frames on the tiny fixture with `var=value` set: its exit
/// code and standard error (how a bad environment variable is refused).
pub fn infer_tiny_with_env(var: &str, value: &str) -> (Option<i32>, String) {
    let out = thermalloc()
        .env(var, value)
        .args(["infer", "--weights"])
        .arg(fixtures_dir().join("tiny.safetensors"))
        .arg(fixtures_dir().join("frames"))
        .output()
        .unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Kernel buffers in one precision: inputs stored as the engine stores them, outputs widened
/// back, and the tolerance a kernel meets in it.
pub struct Store<'a> {
    pub ctx: &'a GpuContext,
    pub precision: thermalloc_gpu::Precision,
}

/// Says that a check did not run on this adapter (a variant it lacks the feature for): under
/// `CI=true` a check not run is a failure, unless the run declared that gap beforehand in
/// `THERMALLOC_TEST_GAPS` (phrases separated by `;`, each matched against `what`: `.ci/run`'s
/// SwiftShader step declares its 4-wide subgroups and its lack of f16); elsewhere a line on
/// stderr.
pub fn not_run(what: &str) {
    eprintln!("not run on this adapter: {what}");
    let gaps = std::env::var("THERMALLOC_TEST_GAPS").unwrap_or_default();
    let declared = (gaps.split(';').map(str::trim)).any(|g| !g.is_empty() && what.contains(g));
    assert!(
        std::env::var("CI").as_deref() != Ok("true") || declared,
        "not run on this adapter under CI=true (a failure; THERMALLOC_TEST_GAPS={gaps:?}): {what}"
    );
}

/// Whether the suite's adapter stores numbers in f16 (`SHADER_F16`); where not, [`not_run`]
/// says that `what` did not run.
pub fn f16_runs(what: &str) -> bool {
    match gpu().supports(thermalloc_gpu::Precision::F16) {
        Ok(()) => true,
        Err(e) => {
            not_run(&format!("{what}: F16 storage: {e}"));
            false
        }
    }
}

/// Both precisions where the adapter has f16 (llvmpipe does), else f32 alone (and
/// [`not_run`] says so).
pub fn stores(ctx: &GpuContext) -> Vec<Store<'_>> {
    use thermalloc_gpu::Precision;
    [Precision::F32, Precision::F16]
        .into_iter()
        .filter(|&p| match ctx.supports(p) {
            Ok(()) => true,
            Err(e) => {
                not_run(&format!("{p:?} storage: {e}"));
                false
            }
        })
        .map(|precision| Store { ctx, precision })
        .collect()
}

impl Store<'_> {
    pub fn input(&self, label: &str, data: &[f32]) -> wgpu::Buffer {
        self.ctx.storage_as(label, data, self.precision)
    }

    /// An output of NaN (a NaN in f16 too).
    pub fn poisoned(&self, count: usize) -> wgpu::Buffer {
        self.input("poisoned", &vec![f32::NAN; count])
    }

    /// Runs one op on its own in this precision (see `kernels::run_alone`).
    pub fn run(
        &self,
        cache: &thermalloc_gpu::pipeline::Pipelines,
        op: &dyn thermalloc_gpu::kernels::KernelOp,
        batch: thermalloc_gpu::kernels::Batch,
        buffers: &[&wgpu::Buffer],
    ) {
        thermalloc_gpu::kernels::run_alone(cache, self.ctx, self.precision, op, batch, buffers)
            .unwrap()
    }

    pub fn read(&self, buffer: &wgpu::Buffer, count: usize) -> Vec<f32> {
        self.ctx.read_as(buffer, count, self.precision).unwrap()
    }

    /// Data as the kernel sees it once stored.
    pub fn round(&self, data: Vec<f32>) -> Vec<f32> {
        data.into_iter().map(|v| self.precision.round(v)).collect()
    }

    /// An f32 tolerance, or f16's: the output's own rounding (2⁻¹¹ of it) plus that of the
    /// folded weights, which the f64 reference does not share (up to 1.9e-3 seen at the test
    /// shapes); a kernel that misreads f16 is off by orders of magnitude.
    pub fn tol(&self, f32_tolerance: f64) -> f64 {
        match self.precision {
            thermalloc_gpu::Precision::F32 => f32_tolerance,
            thermalloc_gpu::Precision::F16 => 4e-3,
        }
    }

    pub fn name(&self) -> &'static str {
        self.precision.name()
    }
}

/// The poses of `thermalloc infer`'s CSV, 7 numbers a row (the frame column dropped).
pub fn parse_poses(csv: &str) -> Vec<[f64; 7]> {
    csv.lines()
        .skip(1)
        .map(|l| {
            let v: Vec<f64> = l.split(',').skip(1).map(|x| x.parse().unwrap()).collect();
            v.try_into().unwrap()
        })
        .collect()
}

/// This process's resident memory, in KiB.
pub fn resident_kib() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").expect("Linux /proc");
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .expect("VmRSS in /proc/self/status")
}

/// Set to a test's name in the process [`run_alone`] starts for it.
const ALONE_ENV: &str = "THERMALLOC_TEST_ALONE";

/// Whether this process is the one [`run_alone`] started for `test`: the test then does its
/// work, where in the suite it starts that process. No test is ignored to run this way.
pub fn alone(test: &str) -> bool {
    std::env::var(ALONE_ENV).is_ok_and(|t| t == test)
}

/// Runs `test` of this binary in a process of its own (where the suite's other tests cannot
/// move what it measures, and which has read nothing before), with `env` set: what it printed,
/// once it passed. The test, seeing [`alone`], does its work there.
#[track_caller]
pub fn run_alone(test: &str, env: &[(&str, &str)]) -> String {
    let out = std::process::Command::new(std::env::current_exe().unwrap())
        .args(["--exact", test, "--nocapture"])
        .env(ALONE_ENV, test)
        .envs(env.iter().copied())
        .output()
        .unwrap();
    let said = String::from_utf8_lossy(&out.stdout) + String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{said}");
    assert!(said.contains("1 passed"), "{test} did not run: {said}");
    said.into_owned()
}

/// The poses of an untuned runtime on `ctx` for `frames` (with the fixed policy `policy` forced
/// where given), the device checked for errors after, and the frames it takes per submission.
pub fn runtime_poses(
    ctx: std::sync::Arc<GpuContext>,
    model: &thermalloc::Model,
    policy: Option<&str>,
    frames: &[thermalloc::Frame],
) -> (Vec<thermalloc::Pose>, usize) {
    let options = thermalloc_gpu::build::BuildOptions {
        max_batch: frames.len(),
        tuning: thermalloc_gpu::tuning::TuningOptions {
            mode: thermalloc_gpu::tuning::TuneMode::Off,
            ..Default::default()
        },
        variants: thermalloc_gpu::kernels::VariantOverrides {
            policy: policy.map(str::to_string),
            ..Default::default()
        },
        ..Default::default()
    };
    let (mut engine, _) = thermalloc_gpu::Runtime::build(ctx, model, &options).unwrap();
    let got = engine.infer(frames).unwrap();
    engine.ctx.check().unwrap();
    (got, engine.capacity)
}
