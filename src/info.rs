//! `thermalloc info`: what a weights file holds and costs before you run it.

use crate::input_size::InputSize;
use std::path::PathBuf;
use thermalloc::model::config::{FIELDS, SYSTEM_FIELDS};
use thermalloc::model::cost::{flops_per_frame, parameter_counts};
use thermalloc::model::weights::TensorStore;
use thermalloc::{
    list_adapters, memory_figures, probe_adapter, AdapterReport, Engine, EngineOptions, Model,
    PickSource, Precision,
};

#[derive(clap::Args)]
pub struct Args {
    #[arg(long)]
    weights: PathBuf,
    #[command(flatten)]
    size: InputSize,
    /// List the file's keys that the model does not use.
    #[arg(long)]
    verbose: bool,
}

pub fn run(a: Args) -> thermalloc::Result<()> {
    let size = a.size.get();
    let options = EngineOptions::from_env()?;
    let adapter = probe_adapter(&options).map_err(|e| e.to_string());
    let has_adapter = adapter.is_ok();
    print!("{}", report(&a.weights, size, adapter, a.verbose)?);
    let listed = list_adapters();
    if !listed.is_empty() {
        println!("adapters, by the index `adapter_index` takes:");
        for l in listed {
            println!(
                "  {}: {} ({}, {})",
                l.index, l.name, l.backend, l.device_type
            );
        }
    }
    if has_adapter {
        print!("{}", variants(a.size.load(&a.weights)?, options)?);
    }
    Ok(())
}

/// The kernel variant of each family an engine would run at batch 8, and where the picks come
/// from; nothing is timed (a budget of 0).
fn variants(model: Model, mut options: EngineOptions) -> thermalloc::Result<String> {
    options.tuning.budget = Some(std::time::Duration::ZERO);
    // What the build would say of the untuned choices, this command says below.
    let level = log::max_level();
    log::set_max_level(log::LevelFilter::Warn);
    let engine = Engine::from_model(model, &options);
    log::set_max_level(level);
    let engine = engine?;
    let source = match engine.tuning_report() {
        None => "the fixed policy (THERMALLOC_TUNE=off)".to_string(),
        Some(t) if t.from_cache => format!(
            "the timing cache {}",
            t.cache_file
                .as_ref()
                .map_or(String::new(), |f| f.display().to_string())
        ),
        Some(t) => {
            let cached = t
                .records
                .iter()
                .filter(|r| r.source == PickSource::Cache)
                .count();
            format!(
                "the timing cache for {cached} of {} choices, the fixed policy for the rest (`thermalloc tune` measures them)",
                t.records.len()
            )
        }
    };
    let mut families: Vec<(&str, Vec<&str>)> = Vec::new();
    for (_, family, variant) in engine.variants() {
        match families.iter_mut().find(|(f, _)| *f == family) {
            Some((_, v)) if !v.contains(&variant) => v.push(variant),
            Some(_) => {}
            None => families.push((family, vec![variant])),
        }
    }
    let mut s = format!(
        "kernel variants at batch {}, from {source}:\n",
        engine.capacity()
    );
    for (family, v) in families {
        s.push_str(&format!("  {family:<15} {}\n", v.join(", ")));
    }
    Ok(s)
}

/// The text of `thermalloc info`. `size` overrides the input size for the figures; `limits`
/// are the adapter's (name, limits) when one was found, else why not.
fn report(
    path: &std::path::Path,
    size: Option<(usize, usize)>,
    adapter: std::result::Result<AdapterReport, String>,
    verbose: bool,
) -> thermalloc::Result<String> {
    use std::fmt::Write;
    let mut store = TensorStore::open(path)?;
    let from_file: Vec<String> = store
        .config_json
        .as_deref()
        .and_then(|j| serde_json::from_str::<serde_json::Value>(j).ok())
        .and_then(|v| v.as_object().map(|o| o.keys().cloned().collect()))
        .unwrap_or_default();
    let config = store.config()?;
    let file_model = Model::from_store(&mut store, config)?;
    let mut m = file_model.clone();
    let mut s = String::new();
    let mib = |b: u64| b as f64 / (1024.0 * 1024.0);
    writeln!(s, "file: {}", path.display()).unwrap();
    let c = &m.config;
    let bridge = match (c.architecture.is_baseline(), c.runs_transformer()) {
        (true, _) => format!("feature Linear to {}", c.feat_dim),
        (false, true) => format!("{} bridge, transformer depth {}", c.bridge.name(), c.depth),
        (false, false) => "no transformer (bridge none)".to_string(),
    };
    writeln!(
        s,
        "system: {} on {}, {bridge}",
        c.architecture.name(),
        c.backbone.name()
    )
    .unwrap();
    writeln!(s, "backbone naming: {}", m.naming_name()).unwrap();
    writeln!(s, "config:").unwrap();
    let values: serde_json::Value = serde_json::from_str(&m.config.to_json()).expect("valid JSON");
    for field in FIELDS.iter().chain(SYSTEM_FIELDS) {
        let source = if from_file.iter().any(|f| f == field) {
            "file"
        } else {
            "default"
        };
        writeln!(
            s,
            "  {field:<14} {:<28} ({source})",
            values[field].to_string()
        )
        .unwrap();
    }
    if let Some((h, w)) = size {
        m = m.resized_for_figures(h, w)?;
    }
    let c = &m.config;
    let tokens = match m.tokens() {
        0 => "none (no transformer)".to_string(),
        n => format!("N = {n}"),
    };
    writeln!(
        s,
        "tokens: {tokens} ({}×{} grid at {}×{} input)",
        m.feature_size.0, m.feature_size.1, c.input_height, c.input_width
    )
    .unwrap();
    if m.tokens() != file_model.tokens() {
        writeln!(
            s,
            "  note: this file's pos_embedding holds N = {} (input {}×{}); it refuses {}×{}",
            file_model.tokens(),
            file_model.config.input_height,
            file_model.config.input_width,
            c.input_height,
            c.input_width
        )
        .unwrap();
    }
    let p = parameter_counts(&file_model);
    writeln!(
        s,
        "parameters: backbone {}, bridge {}, transformer {}, heads {}, total {}",
        p.backbone,
        p.bridge,
        p.transformer,
        p.heads,
        p.total()
    )
    .unwrap();
    let flops = flops_per_frame(c);
    writeln!(
        s,
        "FLOPs per frame: {flops} ({:.3} GFLOP, a multiply-add counted as 2)",
        flops as f64 * 1e-9
    )
    .unwrap();
    // The graph an engine on this adapter plans (fused on GPUs), else the portable one.
    let planned_for = adapter.as_ref().ok();
    let mem = memory_figures(&m, Precision::F32, planned_for);
    writeln!(
        s,
        "GPU memory: activations {:.2} MiB per frame (largest buffer {:.2} MiB), weights {:.2} MiB",
        mib(mem.activations_per_frame),
        mib(mem.largest_buffer_per_frame),
        mib(mem.weights)
    )
    .unwrap();
    let half = memory_figures(&m, Precision::F16, planned_for);
    writeln!(
        s,
        "  with --precision f16: activations {:.2} MiB per frame, weights {:.2} MiB",
        mib(half.activations_per_frame),
        mib(half.weights)
    )
    .unwrap();
    match adapter {
        Ok(AdapterReport { name, limits, .. }) => {
            let binding = limits
                .max_storage_buffer_binding_size
                .min(limits.max_buffer_size);
            writeln!(
                s,
                "adapter: {name}\n  max_storage_buffer_binding_size {}, max_buffer_size {}, \
                 max_compute_workgroups_per_dimension {}",
                limits.max_storage_buffer_binding_size,
                limits.max_buffer_size,
                limits.max_compute_workgroups_per_dimension
            )
            .unwrap();
            writeln!(
                s,
                "largest batch the limits allow: {}",
                binding / mem.largest_buffer_per_frame.max(1)
            )
            .unwrap();
        }
        Err(why) => writeln!(s, "adapter: none ({why})").unwrap(),
    }
    let unused = &file_model.unused_keys;
    if verbose {
        writeln!(s, "unused keys ({}):", unused.len()).unwrap();
        for k in unused {
            writeln!(s, "  {k}").unwrap();
        }
    } else {
        writeln!(s, "unused keys: {} (--verbose lists them)", unused.len()).unwrap();
    }
    Ok(s)
}
