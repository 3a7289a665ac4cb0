//! The kernel families, one per file, each the Rust side of `shaders/X.wgsl`: its params
//! struct, its ops ([`KernelOp`]: pipeline, uniform bytes, grid, FLOPs, bytes moved), the weight
//! layout it wants and its variants. A new variant is a new entry point in the family's WGSL
//! file and a new case in its Rust file, listed in that file's `catalogue` (GEMM: a row of
//! `gemm::GEMM_KERNELS` and nothing else, since everything else iterates the table: the
//! `test-variant-row` feature adds one so that tests show it).

pub mod atloc;
pub mod attention;
pub mod conv;
pub mod depthwise;
pub mod gemm;
pub mod layernorm;
pub mod maxpool;
pub mod mbconv;
pub mod patches;
pub mod peaks;
pub mod pooling;
pub mod pose;
pub mod preprocess;
pub mod squeeze_excite;
pub mod stem;
pub mod texels;

use crate::context::{GpuContext, SUBGROUP_KERNEL_LANES};
use crate::pipeline::{Pipeline, Pipelines};
pub use crate::spec::Batch;
use crate::spec::{Access, Grid, PipelineSpec, Shader};
use crate::Precision;

/// One op of the graph as its kernel family describes it. Params hold per-image shapes; the
/// batch size comes in when the uniform and grid are made.
pub trait KernelOp: std::fmt::Debug + Send + Sync {
    /// The family: the stem of its shader file.
    fn family(&self) -> &'static str;
    /// The variant of the family this op runs, by the name `info` and profiles show.
    fn variant(&self) -> &'static str;
    /// The pipeline that runs it.
    fn pipeline(&self) -> PipelineSpec;
    /// The params uniform's bytes.
    fn uniform(&self, batch: Batch) -> Vec<u8>;
    fn grid(&self, batch: Batch) -> Grid;
    /// Multiply-adds ×2 per image.
    fn flops_per_image(&self) -> u64 {
        0
    }
    /// Bytes read and written for the batch, each buffer element once (its traffic at best),
    /// counted as if every buffer held f32.
    fn bytes_as_f32(&self, batch: Batch) -> u64;
    /// Whether its buffers stay f32 whatever the precision: preprocessing's planes and the
    /// poses. Every other family's buffers hold the stored precision (the stem's uniform
    /// weights, 3.5 KB, are the exception left in).
    fn always_f32(&self) -> bool {
        false
    }
    /// Bytes read and written for the batch as `precision` stores them: what profiles, `bench`
    /// and `tune` divide by their times.
    fn bytes(&self, batch: Batch, precision: Precision) -> u64 {
        match self.always_f32() {
            true => self.bytes_as_f32(batch),
            false => self.bytes_as_f32(batch) / 4 * precision.bytes() as u64,
        }
    }
    /// The same op in each variant that can run it, the family's portable reference first, for
    /// the tuner; empty where there is nothing to choose.
    fn candidates(&self, _caps: Capabilities) -> Vec<Box<dyn KernelOp>> {
        Vec::new()
    }
}

/// What a variant table's row says of its variant, whatever the family: a family's row is
/// this and what only that family needs (its shapes, its dispatch).
pub struct VariantRow {
    /// Its one name: the environment, profiles, the timing cache, the README.
    pub name: &'static str,
    pub summary: &'static str,
    pub shader: &'static Shader,
    pub entry: &'static str,
    pub bindings: &'static [(u32, Access)],
    /// Needs subgroups ([`GpuContext::runs_subgroup_kernels`]).
    pub subgroups: bool,
    /// Worth timing on a CPU adapter: the workgroup-memory kernels are an order of magnitude
    /// slower on llvmpipe and would only cost tuning time there (they still run correctly).
    pub tuned_on_cpu: bool,
}

impl VariantRow {
    /// Whether an adapter that runs (or does not run) the subgroup kernels can run it.
    pub fn runs_with(&self, subgroup_kernels: bool) -> bool {
        subgroup_kernels || !self.subgroups
    }

    /// Whether the tuner times it on an adapter of these capabilities.
    pub fn tuned_on(&self, caps: Capabilities) -> bool {
        self.runs_with(caps.subgroups) && (caps.gpu || self.tuned_on_cpu)
    }
}

/// An adapter's capabilities, as far as the tuner needs them to list an op's candidates.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Capabilities {
    /// Runs the subgroup kernels ([`GpuContext::runs_subgroup_kernels`]).
    pub subgroups: bool,
    /// A GPU rather than a CPU rasteriser: the workgroup-memory variants are candidates only
    /// there (on llvmpipe they are an order of magnitude slower, and only cost tuning time).
    pub gpu: bool,
}

impl Capabilities {
    pub fn of(ctx: &GpuContext) -> Capabilities {
        Capabilities {
            subgroups: ctx.runs_subgroup_kernels(),
            gpu: ctx.info.device_type != wgpu::DeviceType::Cpu,
        }
    }
}

/// A uniform params struct shared with WGSL, for the layout check of `tests/shaders.rs`.
pub trait Params: bytemuck::Pod {
    /// The name of the WGSL struct it mirrors.
    const WGSL_NAME: &'static str;
    /// (field, byte offset), in declaration order.
    fn fields() -> Vec<(&'static str, usize)>;
}

/// Declares a params struct (`#[repr(C)]`, Pod) and its [`Params`] field list; the WGSL struct
/// of the same name must have the same fields at the same offsets.
macro_rules! params {
    ($(#[doc = $doc:literal])* $name:ident { $($(#[doc = $fdoc:literal])* $field:ident : $ty:ty),* $(,)? }) => {
        $(#[doc = $doc])*
        #[repr(C)]
        #[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable, PartialEq)]
        pub struct $name {
            $($(#[doc = $fdoc])* pub $field: $ty),*
        }

        impl $crate::kernels::Params for $name {
            const WGSL_NAME: &'static str = stringify!($name);
            fn fields() -> Vec<(&'static str, usize)> {
                vec![$((stringify!($field), std::mem::offset_of!($name, $field))),*]
            }
        }
    };
}
pub(crate) use params;

/// A params struct's layout as the Rust side has it.
#[derive(Clone, Debug, PartialEq)]
pub struct ParamsLayout {
    pub wgsl_name: &'static str,
    pub size: usize,
    pub fields: Vec<(&'static str, usize)>,
}

impl ParamsLayout {
    pub fn of<P: Params>() -> ParamsLayout {
        ParamsLayout {
            wgsl_name: P::WGSL_NAME,
            size: std::mem::size_of::<P>(),
            fields: P::fields(),
        }
    }
}

/// One entry point a family can run, with the params it binds at 0.
pub struct Interface {
    pub spec: PipelineSpec,
    pub params: ParamsLayout,
}

/// Every entry point of every family (each variant once, whatever its constants).
pub fn catalogue() -> Vec<Interface> {
    [
        atloc::catalogue(),
        attention::catalogue(),
        conv::catalogue(),
        depthwise::catalogue(),
        gemm::catalogue(),
        layernorm::catalogue(),
        maxpool::catalogue(),
        mbconv::catalogue(),
        patches::catalogue(),
        peaks::catalogue(),
        pooling::catalogue(),
        pose::catalogue(),
        preprocess::catalogue(),
        squeeze_excite::catalogue(),
        stem::catalogue(),
        texels::catalogue(),
    ]
    .into_iter()
    .flatten()
    .collect()
}

/// Every entry point of the catalogue compiled on `ctx` in `precision`, and what the device
/// rejected: "module entry: message" for each. Modules that need subgroups are left out where
/// the device has none, as the engine never compiles them there.
pub async fn rejected_by_compiler(ctx: &GpuContext, precision: Precision) -> Vec<String> {
    let subgroups = ctx.features.contains(wgpu::Features::SUBGROUP);
    let mut rejected = Vec::new();
    for Interface { spec, .. } in catalogue() {
        if !subgroups && spec.shader.text(precision).contains("subgroupBroadcast") {
            continue;
        }
        if let Some(message) = Pipeline::compile_error(ctx, &spec, precision).await {
            rejected.push(format!("{} {}: {message}", spec.shader.name, spec.entry));
        }
    }
    rejected
}

/// Every shader module, once.
pub fn shaders() -> Vec<&'static Shader> {
    let mut all: Vec<&'static Shader> = Vec::new();
    for i in catalogue() {
        if !all.contains(&i.spec.shader) {
            all.push(i.spec.shader);
        }
    }
    all
}

/// Activation codes of the kernels that end in one (`ACT_*` in `shaders/common.wgsl`), given
/// to the pipeline as its `ACT` constant.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum Act {
    None = 0,
    Silu = 1,
    Gelu = 2,
    Relu = 3,
}

impl Act {
    fn constant(self) -> (&'static str, u32) {
        ("ACT", self as u32)
    }
}

/// The variants a user forces, by name, each where the shape allows it; None: the adapter's
/// policy (and the tuner) choose. The front door fills them from the environment variables
/// that name them in error messages.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct VariantOverrides {
    /// A name of [`gemm::GEMM_KERNELS`] (`vec4_wide` falls back to `vec4_narrow` where n/4 is
    /// not a multiple of 4): `THERMALLOC_GEMM`.
    pub gemm: Option<String>,
    /// A name of [`depthwise::DEPTHWISE_KERNELS`]: `THERMALLOC_DEPTHWISE`.
    pub depthwise: Option<String>,
    /// A name of [`attention::ATTENTION_KERNELS`]: `THERMALLOC_ATTENTION`.
    pub attention: Option<String>,
    /// `implicit` or `im2col`: how dense convs run (see [`VariantPolicy::implicit_conv`]):
    /// `THERMALLOC_CONV`.
    pub conv: Option<String>,
    /// `fused` or `unfused`: whether expanding MBConv blocks run the fused kernel (see
    /// [`VariantPolicy::fuses_mbconv`]): `THERMALLOC_MBCONV`.
    pub mbconv: Option<String>,
    /// `gpu` or `cpu`: the fixed policy of that kind of adapter whatever this one is (so a CPU
    /// rasteriser can run, and test, every GPU choice at once): `THERMALLOC_POLICY`.
    pub policy: Option<String>,
}

/// The names the environment gives [`VariantOverrides`]' fields, in the order they are listed.
pub const GEMM_VARIANT_ENV: &str = "THERMALLOC_GEMM";
pub const DEPTHWISE_VARIANT_ENV: &str = "THERMALLOC_DEPTHWISE";
pub const ATTENTION_VARIANT_ENV: &str = "THERMALLOC_ATTENTION";
pub const CONV_ENV: &str = "THERMALLOC_CONV";
pub const MBCONV_ENV: &str = "THERMALLOC_MBCONV";
pub const POLICY_ENV: &str = "THERMALLOC_POLICY";

/// How kernel variants are picked for an adapter: from its properties, unless forced.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct VariantPolicy {
    /// Take the subgroup kernels (GEMM and attention): a CPU adapter that runs them (subgroups
    /// of 4 lanes or more: llvmpipe's 8, SwiftShader's 4), or forced.
    pub subgroups: bool,
    /// Take the workgroup-memory GEMM, depthwise, attention and SE mean: a GPU, where registers
    /// and coalesced loads are what count (unmeasured here: no GPU was at hand; the tuner
    /// measures them where one is).
    pub workgroup_tiles: bool,
    /// Fuse passes (each transformer pre-norm into the GEMM after it, SE reduce and expand into
    /// one dispatch): a GPU, where a dispatch costs more than the work it saves. On llvmpipe
    /// the fused GEMMs recompute their rows' norms per column tile and were 1.5× slower
    /// (qkv and ff1: 0.70 → 1.06–1.12 s per batch of 8 at 270×480, against 0.06 s of norms).
    pub fuse: bool,
    pub forced_gemm: Option<gemm::GemmVariant>,
    pub forced_depthwise: Option<depthwise::DepthwiseVariant>,
    pub forced_attention: Option<attention::AttentionVariant>,
    /// Dense k×k convs (ResNet) as the conv kernels' implicit GEMM rather than im2col and the
    /// GEMM kernels. Off by default: on llvmpipe im2col and the subgroup GEMM were ~3× faster;
    /// forced by `THERMALLOC_CONV=implicit`.
    pub implicit_conv: bool,
    /// Expanding MBConv blocks' front half as the fused kernel (true) or as expand GEMM,
    /// depthwise and SE mean (false), forced by `THERMALLOC_MBCONV`; None: unfused (see
    /// [`VariantPolicy::fuses_mbconv`]).
    pub forced_mbconv: Option<bool>,
    /// The backbone's blocks (bit i: block i) whose fused front the tuner timed faster than the
    /// unfused ops ([`crate::tuning::fronts`]); 0 with tuning off.
    pub fused_blocks: u64,
    /// Frames per submission the engine is built for (its `max_batch`): where a small batch
    /// leaves a GEMM a row tile or a depthwise conv a few pixel strips, CPU adapters take the
    /// kernels whose lanes lie along the channels instead.
    pub batch: u32,
}

/// A CPU adapter's without subgroups (the portable kernels), nothing forced, batch 1.
impl Default for VariantPolicy {
    fn default() -> VariantPolicy {
        VariantPolicy::new(wgpu::DeviceType::Cpu, false, None)
    }
}

impl VariantPolicy {
    /// Whether the environment forced this family's variant: then the tuner leaves its ops
    /// as the policy chose them, so that a forced variant is what runs, tuning on or off.
    pub fn forces(&self, family: &str) -> bool {
        match family {
            "gemm" => self.forced_gemm.is_some(),
            "depthwise" => self.forced_depthwise.is_some(),
            "attention" => self.forced_attention.is_some(),
            _ => false,
        }
    }
}

/// The variant `name` (the override `var`) names among `(name, variant)`, None when unset; an
/// unknown name, or one the adapter cannot run, is an error listing the valid names.
fn forced<V: Copy>(
    var: &str,
    name: &Option<String>,
    choices: &[(&str, V)],
    unsupported: &[&str],
    adapter: &str,
) -> thermalloc_core::Result<Option<V>> {
    let Some(name) = name.as_deref() else {
        return Ok(None);
    };
    match choices.iter().find(|(n, _)| *n == name) {
        Some((n, v)) if !unsupported.contains(n) => Ok(Some(*v)),
        found => {
            let names: Vec<&str> = choices.iter().map(|(n, _)| *n).collect();
            let why = match found {
                Some(_) => {
                    format!(
                        "; {name} needs subgroups of at least {SUBGROUP_KERNEL_LANES} lanes, \
                         which {adapter} lacks"
                    )
                }
                None => String::new(),
            };
            Err(thermalloc_core::Error::Invalid(format!(
                "{var}={name:?}: expected one of {}{why}",
                names.join(", ")
            )))
        }
    }
}

/// A variant table's (name, variant) choices for [`forced`], and the names of those an adapter
/// that runs (or does not run) the subgroup kernels cannot run.
fn table_choices<V>(
    rows: impl Iterator<Item = (&'static VariantRow, V)>,
    subgroup_kernels: bool,
) -> (Vec<(&'static str, V)>, Vec<&'static str>) {
    let mut choices = Vec::new();
    let mut unsupported = Vec::new();
    for (row, variant) in rows {
        if !row.runs_with(subgroup_kernels) {
            unsupported.push(row.name);
        }
        choices.push((row.name, variant));
    }
    (choices, unsupported)
}

impl VariantPolicy {
    /// The policy for this adapter and an engine of up to `max_batch` frames a submission, with
    /// the variants `overrides` force.
    pub fn for_adapter(
        ctx: &GpuContext,
        overrides: &VariantOverrides,
        max_batch: usize,
    ) -> thermalloc_core::Result<VariantPolicy> {
        let o = overrides;
        // The subgroup kernels run on subgroups of 4 or more; the fixed policy takes them on
        // CPU adapters with 8 or more, as measured on llvmpipe.
        let runs = ctx.runs_subgroup_kernels();
        let adapter = ctx.adapter_name();
        let (gemm_names, gemm_unsupported) =
            table_choices(gemm::GemmVariant::all().map(|v| (&v.kernel().row, v)), runs);
        let forced_gemm = forced(
            GEMM_VARIANT_ENV,
            &o.gemm,
            &gemm_names,
            &gemm_unsupported,
            &adapter,
        )?;
        let (depthwise_names, depthwise_unsupported) = table_choices(
            (depthwise::DEPTHWISE_KERNELS.iter()).map(|k| (&k.row, k.variant)),
            runs,
        );
        let (attention_names, attention_unsupported) = table_choices(
            (attention::ATTENTION_KERNELS.iter()).map(|k| (&k.row, k.variant)),
            runs,
        );
        let kinds = [
            ("gpu", wgpu::DeviceType::DiscreteGpu),
            ("cpu", wgpu::DeviceType::Cpu),
        ];
        let device =
            forced(POLICY_ENV, &o.policy, &kinds, &[], &adapter)?.unwrap_or(ctx.info.device_type);
        Ok(VariantPolicy {
            forced_depthwise: forced(
                DEPTHWISE_VARIANT_ENV,
                &o.depthwise,
                &depthwise_names,
                &depthwise_unsupported,
                &adapter,
            )?,
            implicit_conv: forced(
                CONV_ENV,
                &o.conv,
                &[("implicit", true), ("im2col", false)],
                &[],
                &adapter,
            )?
            .unwrap_or(false),
            forced_mbconv: forced(
                MBCONV_ENV,
                &o.mbconv,
                &[("fused", true), ("unfused", false)],
                &[],
                &adapter,
            )?,
            forced_attention: forced(
                ATTENTION_VARIANT_ENV,
                &o.attention,
                &attention_names,
                &attention_unsupported,
                &adapter,
            )?,
            batch: max_batch.max(1) as u32,
            ..VariantPolicy::new(device, runs, forced_gemm)
        })
    }

    /// The subgroup kernels trade per-lane storage loads for broadcasts, which pays where
    /// every non-uniform load is a loop over the lanes (llvmpipe, SwiftShader); on a GPU their
    /// 8-invocation workgroups would leave most of each warp idle. Built for batch 1 (see
    /// [`VariantPolicy::batch`]).
    pub fn new(
        device: wgpu::DeviceType,
        subgroup_kernels: bool,
        forced_gemm: Option<gemm::GemmVariant>,
    ) -> VariantPolicy {
        let cpu = device == wgpu::DeviceType::Cpu;
        VariantPolicy {
            subgroups: forced_gemm.is_some_and(|v| v.kernel().row.subgroups)
                || (cpu && subgroup_kernels),
            workgroup_tiles: !cpu,
            fuse: !cpu,
            forced_gemm,
            forced_depthwise: None,
            forced_attention: None,
            implicit_conv: false,
            forced_mbconv: None,
            fused_blocks: 0,
            batch: 1,
        }
    }

    /// Whether expanding MBConv block `block`, of this shape, runs the fused kernel: only where
    /// it fits, and where `THERMALLOC_MBCONV=fused` asks or the tuner timed it faster. Unfused
    /// by default: on llvmpipe the fused front was 4–10× slower per block (its lane-varying
    /// loads are scalar loops there, and the GEMMs' register blocking does not fit beside the
    /// tile), and no GPU has timed it.
    pub fn fuses_mbconv(&self, shape: &mbconv::MbConvShape, block: usize) -> bool {
        let tuned = block < 64 && self.fused_blocks >> block & 1 == 1;
        shape.fits() && self.forced_mbconv.unwrap_or(tuned)
    }
}

/// Runs one op on its own for `batch`, buffers in its binding order and stored in `precision`:
/// the plain path that kernel tests and benchmarks use (a uniform, a bind group and any texture
/// made per call).
pub fn run_alone(
    pipelines: &Pipelines,
    ctx: &GpuContext,
    precision: Precision,
    op: &dyn KernelOp,
    batch: Batch,
    buffers: &[&wgpu::Buffer],
) -> thermalloc_core::Result<()> {
    let pipeline = pipelines.get(ctx, &op.pipeline(), precision);
    let uniform = ctx.uniform(pipeline.label, &op.uniform(batch));
    let texels = texels::texels_for(ctx, &pipeline, buffers, precision)?;
    let input = (texels.as_ref())
        .map(|(t, vec4s)| texels::texel_input(ctx, pipelines, t, *vec4s, precision));
    let bound = pipeline.bind(ctx, &uniform, buffers, input);
    let mut enc = ctx.device.create_command_encoder(&Default::default());
    {
        let mut pass = enc.begin_compute_pass(&Default::default());
        pipeline.encode(&mut pass, &bound, op.grid(batch));
    }
    ctx.queue.submit([enc.finish()]);
    ctx.check()
}

/// A params struct's uniform bytes.
fn bytes<P: bytemuck::Pod>(p: &P) -> Vec<u8> {
    bytemuck::bytes_of(p).to_vec()
}

/// Bytes of `floats` f32 values.
fn f32_bytes(floats: u64) -> u64 {
    4 * floats
}

#[cfg(test)]
mod tests {
    /// Each row of a variant table sits at its variant's index, with a name of its own.
    fn check_table(rows: &[(usize, &str)]) {
        for (i, &(variant, name)) in rows.iter().enumerate() {
            assert_eq!(variant, i, "{name}");
            assert_eq!(rows.iter().filter(|r| r.1 == name).count(), 1, "{name}");
        }
    }

    #[test]
    fn each_row_of_a_table_is_its_variant_s_with_a_name_of_its_own() {
        // GEMM's variants are their rows' indices: only the names can clash.
        let gemm: Vec<_> = (super::gemm::GemmVariant::all().enumerate())
            .map(|(i, v)| (i, v.name()))
            .collect();
        check_table(&gemm);
        let attention: Vec<_> = (super::attention::ATTENTION_KERNELS.iter())
            .map(|k| (k.variant as usize, k.row.name))
            .collect();
        check_table(&attention);
        let depthwise: Vec<_> = (super::depthwise::DEPTHWISE_KERNELS.iter())
            .map(|k| (k.variant as usize, k.row.name))
            .collect();
        check_table(&depthwise);
    }
}
