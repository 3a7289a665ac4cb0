//! `thermalloc tune`: times every kernel variant of a model's graph on this adapter, with no
//! budget, and fills the timing cache; prints what each op ran in and what was picked.

use crate::input_size::InputSize;
use std::path::PathBuf;
use thermalloc::{Engine, EngineOptions, PickSource, Precision, TuneMode};

#[derive(clap::Args)]
pub struct Args {
    #[arg(long)]
    weights: PathBuf,
    /// The batch to tune for (picks are per batch size).
    #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u32).range(1..=4096))]
    batch: u32,
    #[command(flatten)]
    size: InputSize,
    /// The precision to tune for (picks are per precision): f32 or f16.
    #[arg(long, default_value = "f32")]
    precision: Precision,
    /// Retune what the cache already holds (as THERMALLOC_TUNE=full).
    #[arg(long)]
    full: bool,
}

pub fn run(a: Args) -> thermalloc::Result<()> {
    let model = a.size.load(&a.weights)?;
    let mut options = EngineOptions {
        max_batch: a.batch as usize,
        precision: a.precision,
        ..EngineOptions::from_env()?
    };
    let tuning = &mut options.tuning;
    if a.full {
        tuning.mode = TuneMode::Full;
    }
    if tuning.mode == TuneMode::Off {
        tuning.mode = TuneMode::Cached;
    }
    tuning.budget = None;
    let engine = Engine::from_model(model, &options)?;
    let report = engine.tuning_report().expect("a GPU engine that tuned");
    println!(
        "adapter: {}, batch {}, tuning {} ({:.1} s)",
        engine.device_name(),
        engine.capacity(),
        report.mode.name(),
        report.seconds
    );
    println!(
        "{:<26} {:<10} {:<44} {:<12} {:>10}",
        "op", "family", "variants (ms per dispatch)", "pick", "rate"
    );
    for r in &report.records {
        let times: Vec<String> = r
            .times
            .iter()
            .map(|v| match v.seconds {
                Some(s) => format!("{} {:.3}", v.variant, s * 1e3),
                None => format!("{} dropped", v.variant),
            })
            .collect();
        let pick_seconds = r
            .times
            .iter()
            .find(|v| v.variant == r.pick)
            .and_then(|v| v.seconds);
        let rate = match pick_seconds {
            Some(s) if r.flops > 0 => format!("{:.2} GFLOP/s", r.flops as f64 / s * 1e-9),
            Some(s) => format!("{:.2} GB/s", r.bytes as f64 / s * 1e-9),
            None => String::new(),
        };
        let source = match r.source {
            PickSource::Cache => "cache",
            PickSource::Measured => "measured",
            PickSource::Policy => "policy",
        };
        println!(
            "{:<26} {:<10} {:<44} {:<12} {:>10}",
            r.op,
            r.family,
            if times.is_empty() {
                format!("({source})")
            } else {
                times.join(", ")
            },
            r.pick,
            rate
        );
    }
    for f in &report.fronts {
        let front = if f.fused { "fused" } else { "unfused" };
        match (f.fused_seconds, f.unfused_seconds) {
            (Some(fused), Some(unfused)) => println!(
                "{:<26} MBConv front: fused {:.3} ms, unfused {:.3} ms a batch: {front}",
                f.front.block,
                fused * 1e3,
                unfused * 1e3
            ),
            _ => println!("{:<26} MBConv front: {front} (cache)", f.front.block),
        }
    }
    if report.from_cache {
        println!("every pick came from the cache: nothing was timed");
    }
    match &report.whole_model {
        Some(w) if w.out_of_budget => {
            println!("whole model: not compared within the budget; the fixed policy runs")
        }
        Some(w) if w.from_cache => println!(
            "whole model: {} (the timing cache's verdict; {:.2}× the fixed policy's speed)",
            if w.tuned_kept {
                "the tuned picks run"
            } else {
                "the fixed policy runs"
            },
            w.gain
        ),
        Some(w) => {
            let ((t0, t1), (f0, f1)) = w.spread();
            println!(
                "whole model, {} runs each, alternating: tuned {:.1}–{:.1} ms, fixed policy \
                 {:.1}–{:.1} ms a batch: {:.2}× end to end; {}",
                w.tuned_seconds.len(),
                t0 * 1e3,
                t1 * 1e3,
                f0 * 1e3,
                f1 * 1e3,
                w.gain,
                match w.tuned_kept {
                    true => "the tuned picks run (every run faster)",
                    false => "the fixed policy runs (the tuned picks did not beat it every run)",
                }
            );
        }
        None => println!("whole model: every pick is the fixed policy's"),
    }
    match &report.cache_file {
        Some(f) => println!("timing cache: {}", f.display()),
        None => println!("timing cache: none (set THERMALLOC_CACHE_DIR or HOME)"),
    }
    Ok(())
}
