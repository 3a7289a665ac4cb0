//! From a model to a running engine, in stages that flow one way, each handing the next a value
//! it does not change: `lower` (the device-free graph, [`lowering`](crate::lowering); again
//! where the one structural choice, [`choose_fronts`], fuses an MBConv front) →
//! `plan` (liveness, slots, the batch that fits) → `select` (each op's kernel: the fixed
//! policy's, then the timing cache's, [`Picks`]) → `allocate` (buffers and pipelines, the
//! runtime) → `measure` (what the cache lacked, timed on that runtime, returned as picks it then
//! runs if, as a whole model, they beat the fixed policy).

use crate::context::GpuContext;
use crate::graph::{Plan, TensorId};
use crate::kernels::{
    Batch, Capabilities, KernelOp, VariantOverrides, VariantPolicy, GEMM_VARIANT_ENV,
};
use crate::lowering::{self, build_graph, BuiltGraph};
use crate::memory::MemoryFigures;
use crate::picks::Picks;
use crate::precision::Precision;
use crate::runtime::{Planned, Runtime};
use crate::texels::Texels;
use crate::trials::{RuntimeTrials, WholeModelTrials};
use crate::tuning::cache::Identity;
use crate::tuning::fronts::{self, Front, FrontChoice};
use crate::tuning::whole::{self, WholeModel};
use crate::tuning::{self, AdapterFacts, TuneMode, TuneReport, TuningOptions, VariantTime};
use std::sync::Arc;
use std::time::{Duration, Instant};
use thermalloc_core::error::{Error, Result};
use thermalloc_core::frame::synthetic_frame;
use thermalloc_core::model::Model;

/// What an engine build is asked for, beside the device and the model.
#[derive(Clone, Debug, Default)]
pub struct BuildOptions {
    /// Frames per submission at most: fewer where the adapter's limits say so (at least 1).
    pub max_batch: usize,
    /// Tensors kept out of slot reuse, so that `read_tensor` can see them after a run.
    pub keep: Vec<String>,
    pub precision: Precision,
    pub tuning: TuningOptions,
    /// Variants the user forced over the adapter's policy and the tuner.
    pub variants: VariantOverrides,
}

impl Runtime {
    /// An engine with the fixed variant policy (no tuning): what tests compare bit for bit.
    pub fn new(
        ctx: impl Into<Arc<GpuContext>>,
        model: &Model,
        max_batch: usize,
    ) -> Result<Runtime> {
        Runtime::new_keeping(ctx, model, max_batch, &[])
    }

    /// As `new`, with the named tensors kept out of slot reuse so `read_tensor` can see them.
    pub fn new_keeping(
        ctx: impl Into<Arc<GpuContext>>,
        model: &Model,
        max_batch: usize,
        keep: &[&str],
    ) -> Result<Runtime> {
        let options = BuildOptions {
            max_batch,
            keep: keep.iter().map(|k| k.to_string()).collect(),
            tuning: TuningOptions {
                mode: TuneMode::Off,
                ..Default::default()
            },
            ..Default::default()
        };
        Ok(Runtime::build(ctx, model, &options)?.0)
    }

    /// Every stage: the model lowered for the adapter's policy, planned for up to `max_batch`
    /// frames, its kernels selected and tuned as `tuning` asks, and allocated; with what
    /// tuning measured (None with tuning off), which the runtime does not keep.
    pub fn build(
        ctx: impl Into<Arc<GpuContext>>,
        model: &Model,
        options: &BuildOptions,
    ) -> Result<(Runtime, Option<TuneReport>)> {
        let ctx: Arc<GpuContext> = ctx.into();
        let (precision, tuning) = (options.precision, &options.tuning);
        ctx.supports(precision)?;
        if cfg!(target_arch = "wasm32") && tuning.mode != TuneMode::Off {
            return Err(Error::Unsupported(
                "tuning in a browser: its trials block on the GPU and read a clock, which \
                 wasm32 has not; build with tuning off (the fixed policy)"
                    .into(),
            ));
        }
        let policy = VariantPolicy::for_adapter(&ctx, &options.variants, options.max_batch)?;
        let lowered = build_graph(model, policy);
        let fronts = choose_fronts(&ctx, model, policy, &lowered.fronts, options)?;
        // Lowered again only where the choice fused a front.
        let lowered = match fronts::mask(&fronts) {
            0 => lowered,
            fused_blocks => build_graph(
                model,
                VariantPolicy {
                    fused_blocks,
                    ..policy
                },
            ),
        };
        let keep: Vec<&str> = options.keep.iter().map(String::as_str).collect();
        let planned = plan(&ctx, lowered, model, options.max_batch, &keep, precision)?;
        let batch = Batch::of(planned.capacity as u32);
        if let (Some(dir), true) = (&tuning.cache_dir, tuning.mode != TuneMode::Off) {
            ctx.open_driver_cache(dir);
        }
        let adapter = AdapterFacts {
            identity: Identity::of(&ctx.info),
            caps: Capabilities::of(&ctx),
            max_texels: Texels::max_vec4s(&ctx.limits),
        };
        let (picks, tuner) =
            tuning::select(&planned.graph, &adapter, batch, precision, &policy, tuning);
        let mut engine = Runtime::allocate(ctx, planned, picks)?;
        let mut report = None;
        if let Some(tuner) = tuner {
            let count = tuner.to_measure(tuning);
            let untuned = tuner.ops_to_measure().count();
            if count == 0 && untuned > 0 {
                log::info!(
                    "{untuned} kernel choices not in the timing cache run the fixed policy \
                     (tuning budget 0 s; `thermalloc tune` tunes them all)"
                );
            }
            if count > 0 {
                let budget = tuning.budget.map_or("no limit".to_string(), |b| {
                    format!("{:.0} s", b.as_secs_f64())
                });
                log::info!(
                    "tuning {count} kernel choices on {} (budget {budget}; \
                     `thermalloc tune` tunes them all)",
                    engine.ctx.adapter_name()
                );
                // Real activations in every slot: run the graph once on synthetic frames.
                run_synthetic_batch(&mut engine)?;
            }
            let current = engine.take_picks();
            let measured = {
                let mut trials = RuntimeTrials::new(&engine, tuner.ops_to_measure());
                tuner.measure(&mut trials, current, tuning)?
            };
            let (picks, mut measured) = measured;
            let differ = picks.differ_from_fixed(&engine.graph);
            engine.adopt(picks)?;
            if differ {
                measured.whole_model = whole_model(&mut engine, &adapter, &measured, tuning)?;
            }
            fronts::keep(tuning, &adapter.identity, &fronts)?;
            measured.fronts = fronts;
            report = Some(measured);
        }
        engine.ctx.save_driver_cache()?;
        engine.ctx.check()?;
        Ok((engine, report))
    }
}

/// The tuner's one structural choice, made on the lowering's record of the fronts the fused
/// kernel fits (the model is lowered again where one is fused, since it changes the graph):
/// each expanding MBConv block's front fused or not ([`fronts`]), from the timing cache or,
/// where tuning has no budget (`thermalloc tune`), from GPU profiles of both graphs on a
/// synthetic batch (the faster of two runs per op; kept in the cache once the per-op tuner,
/// which rewrites it in full mode, is done). None fused with tuning off, where
/// `THERMALLOC_MBCONV` forced the choice, or where it was not timed (a budget, or an adapter
/// without timestamps).
fn choose_fronts(
    ctx: &Arc<GpuContext>,
    model: &Model,
    policy: VariantPolicy,
    lowered: &[lowering::FusableFront],
    options: &BuildOptions,
) -> Result<Vec<FrontChoice>> {
    let tuning = &options.tuning;
    if tuning.mode == TuneMode::Off || policy.forced_mbconv.is_some() {
        return Ok(Vec::new());
    }
    let batch = Batch::of(options.max_batch.max(1) as u32);
    let precision = match options.precision {
        Precision::F32 => "",
        Precision::F16 => "|f16",
    };
    let fronts: Vec<Front> = (lowered.iter())
        .map(|f| {
            let params: String = (f.op.uniform(batch).iter())
                .map(|b| format!("{b:02x}"))
                .collect();
            Front {
                block: f.block.clone(),
                index: f.index,
                key: format!("mbconv-front|{params}{precision}"),
            }
        })
        .collect();
    if fronts.is_empty() {
        return Ok(Vec::new());
    }
    let identity = Identity::of(&ctx.info);
    if let Some(choices) = fronts::cached(tuning, &identity, &fronts) {
        return Ok(choices);
    }
    if tuning.budget.is_some() || !ctx.has_timestamps() {
        log::debug!(
            "the fused MBConv fronts were not timed on {}: unfused (`thermalloc tune` times them)",
            ctx.adapter_name()
        );
        return Ok(Vec::new());
    }
    let profile = |mbconv: &str| -> Result<Vec<(String, f64)>> {
        let untuned = BuildOptions {
            keep: Vec::new(),
            tuning: TuningOptions {
                mode: TuneMode::Off,
                ..Default::default()
            },
            variants: VariantOverrides {
                mbconv: Some(mbconv.to_string()),
                ..options.variants.clone()
            },
            ..options.clone()
        };
        let (mut engine, _) = Runtime::build(ctx.clone(), model, &untuned)?;
        let c = engine.config().clone();
        let frames: Vec<_> = (0..engine.capacity)
            .map(|i| synthetic_frame(c.input_width, c.input_height, true, 7000 + i as u64))
            .collect();
        // The faster of two runs per op: a driver may compile a pipeline on its first use.
        let first = engine.profile(&frames)?;
        let second = engine.profile(&frames)?;
        Ok((first.into_iter().zip(second))
            .map(|(a, b)| (a.label, a.seconds.min(b.seconds)))
            .collect())
    };
    Ok(fronts::compare(
        &fronts,
        &profile("unfused")?,
        &profile("fused")?,
        tuning,
    ))
}

/// Stage `measure`'s last step: the runtime, on its tuned picks, compared as a whole model
/// with the fixed policy (or the timing cache's verdict on those picks taken), and left on the
/// faster. None where the fixed policy is no baseline: a variant of it disagreed with its
/// family's reference on this adapter, and the tuned picks replace it.
fn whole_model(
    engine: &mut Runtime,
    adapter: &AdapterFacts,
    report: &TuneReport,
    tuning: &TuningOptions,
) -> Result<Option<WholeModel>> {
    let graph = &engine.graph;
    let policy_disagreed = report.records.iter().any(|r| {
        let policy = (graph.ops.iter().find(|o| o.label == r.op)).map(|o| o.kernel.variant());
        let agreed = |v: &&VariantTime| Some(v.variant.as_str()) == policy && v.seconds.is_some();
        !r.times.is_empty() && !r.times.iter().any(|v| agreed(&v))
    });
    if policy_disagreed {
        log::warn!(
            "a kernel of the fixed policy disagreed with its family's reference on {}, or was \
             no candidate: the tuned picks run, not compared with the fixed policy",
            engine.ctx.adapter_name()
        );
        return Ok(None);
    }
    let key = whole::key(report);
    let spent = Duration::from_secs_f64(report.seconds);
    let started = Instant::now()
        .checked_sub(spent)
        .unwrap_or_else(Instant::now);
    let deadline = whole::deadline(started, tuning.budget);
    if let Some(verdict) = whole::cached(tuning, &adapter.identity, &key, deadline) {
        if !verdict.tuned_kept {
            engine.adopt(Picks::fixed(&engine.graph))?;
        }
        return Ok(Some(verdict));
    }
    let verdict = compare_whole_models(engine, deadline)?;
    whole::keep(tuning, &adapter.identity, &key, &verdict)?;
    Ok(Some(verdict))
}

/// A full batch of synthetic frames run once: real activations in every slot, and a batch
/// uploaded to rerun.
fn run_synthetic_batch(engine: &mut Runtime) -> Result<()> {
    let c = engine.config().clone();
    let frames: Vec<_> = (0..engine.capacity)
        .map(|i| synthetic_frame(c.input_width, c.input_height, true, 7000 + i as u64))
        .collect();
    engine.infer(&frames).map(drop)
}

/// The whole-model comparison run on the runtime, which it leaves on the winner.
fn compare_whole_models(engine: &mut Runtime, deadline: Option<Instant>) -> Result<WholeModel> {
    // A batch to rerun: the trials ran one only where they measured something.
    run_synthetic_batch(engine)?;
    let mut runs = WholeModelTrials::new(engine);
    let verdict = whole::compare(&mut runs, deadline)?;
    runs.finish(verdict.tuned_kept)?;
    let ((t0, t1), (f0, f1)) = verdict.spread();
    let outcome = match (verdict.out_of_budget, verdict.tuned_kept) {
        (true, _) => "past the budget: the fixed policy runs (`thermalloc tune` compares them)",
        (false, true) => "the tuned picks run",
        (false, false) => "the fixed policy runs",
    };
    log::info!(
        "the tuned kernels against the fixed policy, whole model: {:.1}–{:.1} ms against \
         {:.1}–{:.1} ms a batch ({} runs each): {outcome}",
        t0 * 1e3,
        t1 * 1e3,
        f0 * 1e3,
        f1 * 1e3,
        verdict.tuned_seconds.len(),
    );
    Ok(verdict)
}

/// The memory of the graph `policy` lowers the model to, planned as an engine plans it: the
/// stages `lower` and `plan`'s slots, with no device (what `info` reports).
pub fn memory_figures(model: &Model, policy: VariantPolicy, precision: Precision) -> MemoryFigures {
    let built = build_graph(model, policy);
    let (kept, plan) = slots(&built, &[], precision).expect("no kept tensor to look up");
    debug_assert_eq!(kept, [built.pose]);
    let picks = Picks::fixed(&built.graph);
    let stored = built
        .graph
        .weight_precisions(&picks, built.weights.len(), precision);
    let texels = built.graph.texel_vec4s(&picks);
    MemoryFigures::of(&plan, texels, &built.weights, &stored, &model.config)
}

/// The tensors kept out of slot reuse (the poses and those named) and the slots of the rest.
fn slots(
    lowered: &BuiltGraph,
    keep: &[&str],
    precision: Precision,
) -> Result<(Vec<TensorId>, Plan)> {
    let mut kept = vec![lowered.pose];
    for label in keep {
        kept.push(lowered.graph.tensor_id(label)?);
    }
    let plan = lowered.graph.plan(&kept, precision);
    Ok((kept, plan))
}

/// Stage `plan`: which slot holds each tensor (the kept ones and the poses never reused), the
/// memory that takes, and the frames per submission the adapter's binding and texture limits
/// allow.
fn plan(
    ctx: &GpuContext,
    lowered: BuiltGraph,
    model: &Model,
    max_batch: usize,
    keep: &[&str],
    precision: Precision,
) -> Result<Planned> {
    let (kept, plan) = slots(&lowered, keep, precision)?;
    let BuiltGraph {
        graph,
        weights,
        pose,
        ..
    } = lowered;
    let limit = ctx.max_binding_bytes();
    let c = &model.config;
    let per_frame = plan.largest_buffer_per_frame(c.input_height * c.input_width);
    let fits = (limit / per_frame) as usize;
    if fits == 0 {
        return Err(Error::Gpu(format!(
            "input {}×{} needs a {per_frame}-byte buffer per frame, above this adapter's \
             max_storage_buffer_binding_size / max_buffer_size of {limit} bytes",
            c.input_height, c.input_width
        )));
    }
    // The fixed policy's texture (the tuner only offers kernels whose texture fits).
    let texels = graph.texel_vec4s(&Picks::fixed(&graph));
    let max_texels = Texels::max_vec4s(&ctx.limits);
    let texels_fit = match texels {
        0 => usize::MAX,
        t => (max_texels / t) as usize,
    };
    if texels_fit == 0 {
        return Err(Error::Gpu(format!(
            "input {}×{} needs {texels} texels per frame for the kernels that read a texture, \
             above this adapter's {max_texels}; choose another {GEMM_VARIANT_ENV}",
            c.input_height, c.input_width
        )));
    }
    Ok(Planned {
        graph,
        weights,
        pose,
        kept,
        plan,
        capacity: max_batch.max(1).min(fits).min(texels_fit),
        config: c.clone(),
        precision,
    })
}
