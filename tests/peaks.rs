//! The adapter's peaks: each microbenchmark kernel against a CPU reference (odd sizes, outputs
//! poisoned past what it writes), the figures and their cache, and the command line's and
//! `bench`'s reports of them.

use crate::common;

use common::*;
use thermalloc_gpu::kernels::peaks::PeakOp;
use thermalloc_gpu::kernels::{texels, Batch, KernelOp};
use thermalloc_gpu::peaks::{cached_or_measured, kept, Peaks};
use thermalloc_gpu::pipeline::Pipelines;
use thermalloc_gpu::texels::Texels;

/// Elements past an op's output, left poisoned: a write beyond it shows.
const PAST: usize = 4;

#[track_caller]
fn assert_untouched(what: &str, tail: &[f32]) {
    assert!(
        tail.iter().all(|v| v.is_nan()),
        "{what}: wrote past its output: {tail:?}"
    );
}

/// x ← x·scale + step on eight vec4 chains started at (i mod 8) + k, summed: with the values
/// below every step is exact in f16 too, so the sum is exactly Σₖ (scaleⁿ·xₖ + step·Σ scaleʲ).
#[test]
fn fma_chains_give_their_closed_form() {
    let ctx = gpu();
    let pipelines = Pipelines::of(&ctx);
    for s in stores(&ctx) {
        for &(invocations, iterations, scale, step) in &[
            (1u32, 0u32, 1.0f32, 0.0625f32),
            (65, 1, 1.0, 0.0625),
            (1000, 31, 1.0, 0.0625),
            (77, 3, 2.0, 0.0),
            (130, 2, 0.5, 1.0),
        ] {
            let op = PeakOp::fma(invocations, iterations, scale, step);
            let n = invocations as usize;
            let out = s.poisoned(4 * (n + PAST));
            s.run(&pipelines, &op, Batch::of(1), &[&out]);
            let scale_n = (scale as f64).powi(iterations as i32);
            let steps: f64 = (0..iterations).map(|j| (scale as f64).powi(j as i32)).sum();
            let want: Vec<f64> = (0..n)
                .flat_map(|i| {
                    let chains: f64 = (0..8)
                        .map(|k| scale_n * ((i % 8) as f64 + k as f64) + step as f64 * steps)
                        .sum();
                    [chains; 4]
                })
                .collect();
            let got = s.read(&out, 4 * (n + PAST));
            let what = format!(
                "fma {invocations}×{iterations} ({scale}, {step}) {}",
                s.name()
            );
            assert_close(&what, &got[..4 * n], &want, 0.0);
            assert_untouched(&what, &got[4 * n..]);
        }
    }
}

#[test]
fn the_copy_copies_each_vec4_and_no_more() {
    let ctx = gpu();
    let pipelines = Pipelines::of(&ctx);
    for s in stores(&ctx) {
        let mut r = rng(7);
        for vec4s in [1usize, 37, 1000] {
            let data = random(&mut r, 4 * vec4s, 3.0);
            // The source is f32 whatever the precision; the copy stores it in the precision.
            let src = ctx.storage("src", &data);
            let out = s.poisoned(4 * (vec4s + PAST));
            s.run(
                &pipelines,
                &PeakOp::copy(vec4s as u32),
                Batch::of(1),
                &[&src, &out],
            );
            let want: Vec<f64> = s.round(data).into_iter().map(f64::from).collect();
            let got = s.read(&out, 4 * (vec4s + PAST));
            let what = format!("copy of {vec4s} vec4s {}", s.name());
            // f16's conversion may round either way: within its own rounding.
            assert_close(&what, &got[..4 * vec4s], &want, s.tol(0.0));
            assert_untouched(&what, &got[4 * vec4s..]);
        }
    }
}

/// Invocation i sums texels i, i + n, i + 2n, … of a texture filled from random vec4s.
#[test]
fn texture_loads_sum_their_texels() {
    let ctx = gpu();
    let pipelines = Pipelines::of(&ctx);
    let mut r = rng(8);
    // More than one row of the texture (4096 texels), and rows left partly unread.
    for &(invocations, per) in &[(1u32, 1u32), (63, 5), (700, 9)] {
        let n = invocations as usize;
        let texels = n * per as usize;
        let data = random(&mut r, 4 * texels, 1.0);
        let src = ctx.storage("texels", &data);
        let out = poisoned(&ctx, 4 * (n + PAST));
        let op = PeakOp::texture_loads(invocations, per);
        let pipeline = pipelines.get(&ctx, &op.pipeline(), thermalloc_gpu::Precision::F32);
        let texture = Texels::new(&ctx, texels as u64).unwrap();
        assert!(texture.vec4s >= texels as u64);
        let input = texels::texel_input(
            &ctx,
            &pipelines,
            &texture,
            texels as u32,
            Default::default(),
        );
        let uniform = ctx.uniform("peaks", &op.uniform(Batch::of(1)));
        let bound = pipeline.bind(&ctx, &uniform, &[&src, &out], Some(input));
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        pipeline.encode(
            &mut enc.begin_compute_pass(&Default::default()),
            &bound,
            op.grid(Batch::of(1)),
        );
        ctx.queue.submit([enc.finish()]);
        let mut want = vec![0.0f64; 4 * n];
        for (i, sum) in want.chunks_exact_mut(4).enumerate() {
            for j in 0..per as usize {
                for (c, v) in sum.iter_mut().enumerate() {
                    *v += data[4 * (j * n + i) + c] as f64;
                }
            }
        }
        let got = ctx.read(&out, 4 * (n + PAST)).unwrap();
        let what = format!("texture loads {invocations}×{per}");
        assert_close(&what, &got[..4 * n], &want, 1e-6);
        assert_untouched(&what, &got[4 * n..]);
    }
}

#[test]
fn the_empty_dispatch_writes_nothing() {
    let ctx = gpu();
    let out = poisoned(&ctx, 4 * PAST);
    thermalloc_gpu::kernels::run_alone(
        &Pipelines::of(&ctx),
        &ctx,
        Default::default(),
        &PeakOp::empty(),
        Batch::of(1),
        &[&out],
    )
    .unwrap();
    assert_untouched("empty dispatch", &ctx.read(&out, 4 * PAST).unwrap());
}

/// What the figures must be, whatever the adapter: positive and finite, f16's where the adapter
/// has it, a CPU adapter's host bound beside it.
fn assert_plausible(p: &Peaks, ctx: &thermalloc_gpu::GpuContext) {
    for (name, v) in [
        ("fma_f32_gflops", p.fma_f32_gflops),
        ("copy_gbps", p.copy_gbps),
        ("texture_gbps", p.texture_gbps),
        ("dispatch_us", p.dispatch_us),
    ] {
        assert!(v.is_finite() && v > 0.0, "{name} = {v}: {p:?}");
    }
    let f16 = ctx.supports(thermalloc_gpu::Precision::F16).is_ok();
    assert_eq!(p.fma_f16_gflops.is_some(), f16, "{p:?}");
    let cpu = ctx.info.device_type == wgpu::DeviceType::Cpu;
    assert_eq!(p.cpu_fma_bound_gflops.is_some(), cpu, "{p:?}");
    // The host's cores bound a CPU adapter from above: FLOPs miscounted, or a chain the
    // compiler dropped, would pass it.
    if let Some(bound) = p.cpu_fma_bound_gflops {
        assert!(p.fma_f32_gflops <= bound, "{p:?}");
    }
    assert_eq!(p.adapter, ctx.adapter_name());
}

/// Measured once into the cache folder, then read from it (the same numbers, no second
/// measurement); a corrupt or stale file is measured over and rewritten.
#[test]
fn peaks_are_measured_once_and_kept_per_adapter() {
    let ctx = gpu();
    let dir = temp_dir("peaks-cache");
    let first = cached_or_measured(&ctx, Some(&dir), false).unwrap();
    assert_plausible(&first, &ctx);
    let files: Vec<_> = std::fs::read_dir(&dir).unwrap().flatten().collect();
    assert_eq!(files.len(), 1, "{files:?}");
    let file = files[0].path();
    assert!(file
        .file_name()
        .unwrap()
        .to_str()
        .unwrap()
        .starts_with("peaks-"));
    assert_eq!(cached_or_measured(&ctx, Some(&dir), false).unwrap(), first);
    // A file whose figures were edited is read as it is: the cache is trusted for its identity.
    let text = std::fs::read_to_string(&file).unwrap();
    let edited = text.replacen("\"dispatch_us\": ", "\"dispatch_us\": 1e6, \"was\": ", 1);
    std::fs::write(&file, &edited).unwrap();
    assert_eq!(
        cached_or_measured(&ctx, Some(&dir), false)
            .unwrap()
            .dispatch_us,
        1e6
    );
    // Another identity, or a file cut short, is not read; it is measured over.
    let stale = text.replacen("\"wgpu\": \"", "\"wgpu\": \"0.", 1);
    for bad in [&text[..text.len() / 2], stale.as_str()] {
        std::fs::write(&file, bad).unwrap();
        assert_eq!(kept(&ctx, &dir), None, "{bad}");
    }
    let again = cached_or_measured(&ctx, Some(&dir), false).unwrap();
    assert_plausible(&again, &ctx);
    assert_ne!(again.dispatch_us, 1e6);
    assert_eq!(kept(&ctx, &dir), Some(again));
}

/// A device whose binding limit is lowered (`THERMALLOC_MAX_BINDING_BYTES`) measures its peaks
/// within it, without a device error (bench's profile failed on one, before), and keeps nothing:
/// short streams are not the adapter's bandwidth. The adapter's kept peaks are read there.
#[test]
fn peaks_fit_a_lowered_binding_limit_and_are_not_kept_from_it() {
    use thermalloc_gpu::context::DeviceRequest;
    let lowered = std::sync::Arc::new(
        thermalloc_gpu::GpuContext::open(&DeviceRequest {
            max_binding_bytes: Some(2 << 20),
            ..Default::default()
        })
        .unwrap(),
    );
    assert!(lowered.limits_lowered && !gpu().limits_lowered);
    let dir = temp_dir("peaks-lowered");
    let measured = cached_or_measured(&lowered, Some(&dir), false).unwrap();
    lowered.check().unwrap();
    assert!(
        measured.fma_f32_gflops > 0.0 && measured.copy_gbps > 0.0,
        "{measured:?}"
    );
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 0, "kept");
    let adapter = cached_or_measured(&gpu(), Some(peaks_cache()), false).unwrap();
    assert_eq!(kept(&lowered, peaks_cache()), Some(adapter));
}

#[test]
fn peaks_json_has_the_keys_the_readme_names() {
    let dir = peaks_cache();
    let out = thermalloc()
        .env("THERMALLOC_CACHE_DIR", dir)
        .args(["peaks", "--json"])
        .output()
        .unwrap();
    assert_succeeded(&out);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for key in ["fma_f32_gflops", "copy_gbps", "texture_gbps", "dispatch_us"] {
        assert!(v[key].as_f64().is_some_and(|x| x > 0.0), "{key}: {v}");
    }
    let f16 = gpu().supports(thermalloc_gpu::Precision::F16).is_ok();
    assert_eq!(v["fma_f16_gflops"].as_f64().is_some(), f16, "{v}");
    // The text form is the same figures, from the file the JSON run kept.
    let text = thermalloc()
        .env("THERMALLOC_CACHE_DIR", dir)
        .arg("peaks")
        .output()
        .unwrap();
    assert_succeeded(&text);
    let text = String::from_utf8(text.stdout).unwrap();
    let fma = format!("{:.1} GFLOP/s", v["fma_f32_gflops"].as_f64().unwrap());
    assert!(text.contains(&fma), "{fma} not in\n{text}");
}

/// `bench --profile --json`: each op's and kernel's rates are its FLOPs and bytes over its
/// time, its intensity their ratio, and its roofline fraction that against the peaks the report
/// carries (independently recomputed here from the report's own numbers), and the batch's time
/// were every op at its roofline their sum; `--plot` draws it.
#[test]
fn bench_profiles_hold_each_kernel_against_the_roofline() {
    let plot = temp_dir("peaks-bench").join("roofline.png");
    let out = thermalloc()
        .env("THERMALLOC_CACHE_DIR", peaks_cache())
        .args(["bench", "--json", "--weights"])
        .arg(fixtures_dir().join("tiny.safetensors"))
        .args(["--batch", "2", "--frames", "2", "--profile", "--plot"])
        .arg(&plot)
        .output()
        .unwrap();
    assert_succeeded(&out);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let f = |v: &serde_json::Value, k: &str| {
        v[k].as_f64().unwrap_or_else(|| panic!("{k} missing: {v}"))
    };
    let peaks = &v["peaks"];
    let (peak, bandwidth) = (f(peaks, "fma_f32_gflops"), f(peaks, "copy_gbps"));
    let fraction = f(&v, "gflops_per_second") / peak;
    assert!((f(&v, "peak_fraction") - fraction).abs() <= 1e-12 * fraction);
    let profile = &v["profile"];
    let entries = (profile["ops"].as_array().unwrap().iter())
        .chain(profile["families"].as_array().unwrap())
        .chain([profile]);
    let mut with_flops = 0;
    for e in entries {
        let ms = if e.get("ms").is_some() {
            f(e, "ms")
        } else {
            f(e, "gpu_ms_total")
        };
        let (flops, bytes) = (f(e, "flops"), f(e, "bytes"));
        let seconds = ms * 1e-3;
        assert!(seconds > 0.0, "{e}");
        let close = |got: f64, want: f64| (got - want).abs() <= 1e-9 * want.abs().max(1e-12);
        assert!(close(f(e, "gflops"), flops / seconds * 1e-9), "{e}");
        assert!(close(f(e, "gbps"), bytes / seconds * 1e-9), "{e}");
        let intensity = if bytes > 0.0 { flops / bytes } else { 0.0 };
        assert!(close(f(e, "intensity"), intensity), "{e}");
        let roof = if flops > 0.0 {
            with_flops += 1;
            f(e, "gflops") / peak.min(intensity * bandwidth)
        } else {
            f(e, "gbps") / bandwidth
        };
        assert!(close(f(e, "roofline_fraction"), roof), "{e}");
    }
    assert!(with_flops > 3, "{profile}");
    // Every op at its roofline: each op's time times its fraction, summed; no less than the
    // whole batch's FLOPs at the peak or its bytes at the bandwidth, no more than both.
    let ops = profile["ops"].as_array().unwrap();
    let at_roofline: f64 = ops
        .iter()
        .map(|o| f(o, "ms") * f(o, "roofline_fraction"))
        .sum();
    let bound = f(profile, "roofline_ms");
    assert!(
        (bound - at_roofline).abs() <= 1e-9 * bound,
        "{bound} against {at_roofline}"
    );
    let compute = f(profile, "flops") / peak * 1e-6;
    let memory = f(profile, "bytes") / bandwidth * 1e-6;
    assert!(
        compute.max(memory) <= bound * (1.0 + 1e-12) && bound <= (compute + memory) * (1.0 + 1e-12),
        "{bound} ms against {compute} (FLOPs) and {memory} (bytes)"
    );
    // The kernels' FLOPs are the cost model's, which counts the config's layers on its own.
    let model = thermalloc::Model::load(&fixtures_dir().join("tiny.safetensors")).unwrap();
    let per_frame = thermalloc::model::cost::flops_per_frame(&model.config);
    assert_eq!(profile["flops"].as_u64(), Some(per_frame * 2), "{profile}");
    let png = std::fs::read(&plot).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    let decoded = image::load_from_memory(&png).unwrap();
    assert_eq!((decoded.width(), decoded.height()), (900, 600));
}

/// A kept file says how old its figures are, in `peaks` and in `bench`'s line on the peak; one
/// kept before the time was recorded still reads, without it.
#[test]
fn kept_peaks_say_how_old_they_are() {
    cached_or_measured(&gpu(), Some(peaks_cache()), false).unwrap();
    let kept_file = (std::fs::read_dir(peaks_cache()).unwrap().flatten())
        .map(|e| e.path())
        .find(|p| {
            p.file_name()
                .unwrap()
                .to_str()
                .unwrap()
                .starts_with("peaks-")
        })
        .unwrap();
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&kept_file).unwrap()).unwrap();
    let now = (std::time::SystemTime::now())
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs();
    v["peaks"]["measured_unix"] = (now - 2 * 3600).into();
    let dir = temp_dir("peaks-age");
    let copy = dir.join(kept_file.file_name().unwrap());
    std::fs::write(&copy, v.to_string()).unwrap();
    let run = |args: &[&str]| {
        let out = thermalloc()
            .env("THERMALLOC_CACHE_DIR", &dir)
            .env("THERMALLOC_TUNE", "off")
            .args(args)
            .output()
            .unwrap();
        assert_succeeded(&out);
        String::from_utf8(out.stdout).unwrap()
    };
    let peaks = run(&["peaks"]);
    assert!(peaks.contains("measured 2.0 h ago"), "{peaks}");
    let tiny = fixtures_dir().join("tiny.safetensors");
    let bench = [
        "bench",
        "--weights",
        tiny.to_str().unwrap(),
        "--batch",
        "1",
        "--frames",
        "1",
    ];
    let text = run(&bench);
    let line = (text.lines())
        .find(|l| l.contains("multiply-add peak"))
        .unwrap_or_else(|| panic!("no peak line in\n{text}"));
    assert!(
        line.contains("`thermalloc peaks`, measured 2.0 h ago)"),
        "{line}"
    );
    v["peaks"].as_object_mut().unwrap().remove("measured_unix");
    std::fs::write(&copy, v.to_string()).unwrap();
    let peaks = run(&["peaks"]);
    assert!(
        peaks.contains("dispatch") && !peaks.contains("measured"),
        "{peaks}"
    );
}
