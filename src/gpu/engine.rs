//! The GPU engine: builds the ThermalLoc graph from a [`Model`] once (BN folded, weights in
//! kernel layouts, activations planned into reused slots), then runs batches of frames as one
//! submission each, reading back only the B×7 pose numbers.

use crate::arch::{axis_pad, HEAD_OUT, STEM_OUT};
use crate::config::{Config, RawRange, Rotation};
use crate::cpu::preprocess::gaussian_taps;
use crate::error::{Error, Result};
use crate::frame::Frame;
use crate::gpu::context::GpuContext;
use crate::gpu::graph::{Arg, Graph, IoBuffer, OpParams, Plan, Residual, TensorId};
use crate::gpu::kernel::Kernel;
use crate::kernels::attention::{Attention, AttentionParams};
use crate::kernels::depthwise::{Depthwise, DepthwiseParams};
use crate::kernels::gemm::{Act, GemmParams, GemmPolicy, GemmVariant};
use crate::kernels::layernorm::LayerNormParams;
use crate::kernels::pooling::PoolParams;
use crate::kernels::pose::PoseParams;
use crate::kernels::preprocess::{FrameInfo, PreParams};
use crate::kernels::squeeze_excite::SeParams;
use crate::kernels::stem::{Stem, StemParams};
use crate::kernels::Kernels;
use crate::model::{ConvBn, Linear, Model};
use crate::pose::Pose;
use std::collections::HashMap;
use std::ops::Range;

/// BN folded into the conv before it: (scaled weight, bias), weight still [out, …].
pub fn fold_bn(cb: &ConvBn, eps: f32) -> (Vec<f32>, Vec<f32>) {
    let per_out = cb.weight.len() / cb.out_ch;
    let mut w = cb.weight.clone();
    let mut bias = Vec::with_capacity(cb.out_ch);
    for o in 0..cb.out_ch {
        let scale = cb.bn.weight[o] as f64 / (cb.bn.running_var[o] as f64 + eps as f64).sqrt();
        for v in &mut w[o * per_out..][..per_out] {
            *v = (*v as f64 * scale) as f32;
        }
        bias.push((cb.bn.bias[o] as f64 - cb.bn.running_mean[o] as f64 * scale) as f32);
    }
    (w, bias)
}

/// PyTorch's [out, in] as the GEMM's [in, out].
pub fn transpose(w: &[f32], out: usize, inp: usize) -> Vec<f32> {
    let mut t = vec![0.0; w.len()];
    for o in 0..out {
        for i in 0..inp {
            t[i * out + o] = w[o * inp + i];
        }
    }
    t
}

/// The preprocessing params of a config.
pub fn pre_params(c: &Config) -> PreParams {
    let (minmax, lo, hi) = match c.raw_range {
        RawRange::MinMax => (1, 0.0, 0.0),
        RawRange::Fixed { lo, hi } => (0, lo, hi),
    };
    let m = c.pixel_mean;
    let s = c.pixel_std;
    PreParams {
        out_height: c.input_height as u32,
        out_width: c.input_width as u32,
        radius: c.blur_radius() as u32,
        minmax,
        fixed_lo: lo,
        fixed_hi: hi,
        contrast: c.contrast,
        brightness: c.brightness,
        sharpen: c.sharpen,
        _pad: [0; 3],
        pixel_mean: [m[0], m[1], m[2], 0.0],
        pixel_std: [s[0], s[1], s[2], 1.0],
    }
}

/// Builds the graph and its weight buffers' contents.
struct Builder<'m> {
    model: &'m Model,
    gemm: GemmPolicy,
    graph: Graph,
    weights: Vec<(String, Vec<f32>)>,
}

/// A planned activation with its NHWC extent per image.
#[derive(Clone, Copy)]
struct Act4 {
    id: TensorId,
    h: usize,
    w: usize,
    c: usize,
}

impl<'m> Builder<'m> {
    fn weight(&mut self, label: &str, data: Vec<f32>) -> Arg {
        self.weights.push((label.to_string(), data));
        Arg::Weight(self.weights.len() - 1)
    }

    fn act(&mut self, label: &str, h: usize, w: usize, c: usize) -> Act4 {
        Act4 {
            id: self.graph.tensor(label, h * w * c),
            h,
            w,
            c,
        }
    }

    /// out = act(x·Wᵀ + b) (+ residual), x rows per image `rows`, weight [n, k] as PyTorch has it.
    #[allow(clippy::too_many_arguments)]
    fn gemm(
        &mut self,
        label: &str,
        x: TensorId,
        rows: usize,
        weight_nk: &[f32],
        n: usize,
        k: usize,
        bias: Option<Vec<f32>>,
        act: Act,
        gate: Option<TensorId>,
        residual: (Residual, Arg),
        out: TensorId,
    ) {
        let w = self.weight(&format!("{label}.weight"), transpose(weight_nk, n, k));
        let has_bias = bias.is_some();
        let b = match bias {
            Some(b) => self.weight(&format!("{label}.bias"), b),
            None => Arg::Unused,
        };
        let p = GemmParams {
            m: rows as u32,
            n: n as u32,
            k: k as u32,
            act: act as u32,
            has_bias: has_bias as u32,
            residual_rows: 0,
            gate_rows: if gate.is_some() { rows as u32 } else { 0 },
            _pad: 0,
        };
        let gate_arg = gate.map_or(Arg::Unused, Arg::Tensor);
        self.graph.push(
            label,
            OpParams::Gemm {
                p,
                residual: residual.0,
                variant: GemmVariant::choose(n, k, self.gemm),
            },
            vec![Arg::Tensor(x), w, b, gate_arg, residual.1, Arg::Tensor(out)],
        );
    }

    #[allow(clippy::too_many_arguments)]
    fn linear(
        &mut self,
        label: &str,
        x: TensorId,
        rows: usize,
        l: &Linear,
        act: Act,
        residual: (Residual, Arg),
        out: TensorId,
    ) {
        self.gemm(
            label,
            x,
            rows,
            &l.weight,
            l.out_features,
            l.in_features,
            l.bias.clone(),
            act,
            None,
            residual,
            out,
        );
    }

    fn conv1x1(
        &mut self,
        label: &str,
        x: Act4,
        cb: &ConvBn,
        act: Act,
        gate: Option<TensorId>,
        residual: Option<Act4>,
    ) -> Act4 {
        let (w, b) = fold_bn(cb, self.model.config.bn_eps);
        let out = self.act(label, x.h, x.w, cb.out_ch);
        let res = match residual {
            Some(r) => (Residual::Same, Arg::Tensor(r.id)),
            None => (Residual::None, Arg::Unused),
        };
        self.gemm(
            label,
            x.id,
            x.h * x.w,
            &w,
            cb.out_ch,
            x.c,
            Some(b),
            act,
            gate,
            res,
            out.id,
        );
        out
    }

    fn preprocess(&mut self) -> Act4 {
        let c = &self.model.config;
        let p = pre_params(c);
        let input = self.act("input", c.input_height, c.input_width, 3);
        use IoBuffer::*;
        let io = Arg::Io;
        let g = &mut self.graph;
        g.push(
            "frame_range",
            OpParams::FrameRange(p),
            vec![io(Frames), io(Raw), io(Ranges)],
        );
        g.push(
            "scale_contrast",
            OpParams::ScaleContrast(p),
            vec![io(Frames), io(Raw), io(Ranges), io(Pre)],
        );
        if c.sharpen != 0.0 {
            g.push(
                "blur_rows",
                OpParams::BlurRows(p),
                vec![io(Frames), io(Pre), io(Taps), io(Tmp)],
            );
            g.push(
                "blur_cols_sharpen",
                OpParams::BlurColsSharpen(p),
                vec![io(Frames), io(Tmp), io(Taps), io(Pre)],
            );
        }
        g.push(
            "resize_normalize",
            OpParams::ResizeNormalize(p),
            vec![io(Frames), io(Pre), Arg::Tensor(input.id)],
        );
        input
    }

    fn stem(&mut self, x: Act4) -> Act4 {
        let c = &self.model.config;
        let (v, h) = (
            axis_pad(c.padding, x.h, 3, 2),
            axis_pad(c.padding, x.w, 3, 2),
        );
        let (w, b) = fold_bn(&self.model.stem, c.bn_eps);
        let out = self.act("stem", v.out, h.out, STEM_OUT);
        let p = StemParams {
            batch: 0,
            height: x.h as u32,
            width: x.w as u32,
            in_channels: 3,
            out_height: v.out as u32,
            out_width: h.out as u32,
            out_channels: STEM_OUT as u32,
            kernel: 3,
            stride: 2,
            pad_top: v.before as u32,
            pad_left: h.before as u32,
            act: Act::Silu as u32,
        };
        let w = self.weight("stem.weight", Stem::layout_weight(&w, STEM_OUT, 3, 3));
        let b = self.weight("stem.bias", b);
        self.graph.push(
            "stem",
            OpParams::Stem(p),
            vec![Arg::Tensor(x.id), w, b, Arg::Tensor(out.id)],
        );
        out
    }

    fn mbconv(&mut self, i: usize, x: Act4) -> Act4 {
        let model = self.model;
        let blk = &model.blocks[i];
        let s = &blk.spec;
        let c = &model.config;
        let name = format!("block{i}");
        let e = match &blk.expand {
            Some(cb) => self.conv1x1(&format!("{name}.expand"), x, cb, Act::Silu, None, None),
            None => x,
        };
        let (v, h) = (
            axis_pad(c.padding, e.h, s.kernel, s.stride),
            axis_pad(c.padding, e.w, s.kernel, s.stride),
        );
        let d = self.act(&format!("{name}.depthwise"), v.out, h.out, s.expanded);
        let (w, b) = fold_bn(&blk.depthwise, c.bn_eps);
        let p = DepthwiseParams {
            batch: 0,
            height: e.h as u32,
            width: e.w as u32,
            channels: s.expanded as u32,
            out_height: v.out as u32,
            out_width: h.out as u32,
            kernel: s.kernel as u32,
            stride: s.stride as u32,
            pad_top: v.before as u32,
            pad_left: h.before as u32,
            act: Act::Silu as u32,
            _pad: 0,
        };
        let w = self.weight(
            &format!("{name}.depthwise.weight"),
            Depthwise::layout_weight(&w, s.expanded, s.kernel),
        );
        let b = self.weight(&format!("{name}.depthwise.bias"), b);
        self.graph.push(
            format!("{name}.depthwise"),
            OpParams::Depthwise(p),
            vec![Arg::Tensor(e.id), w, b, Arg::Tensor(d.id)],
        );

        let se = SeParams {
            batch: 0,
            pixels: (d.h * d.w) as u32,
            channels: s.expanded as u32,
            squeeze: s.squeeze as u32,
        };
        let pooled = self.graph.tensor(format!("{name}.se.pooled"), s.expanded);
        let hidden = self.graph.tensor(format!("{name}.se.hidden"), s.squeeze);
        let gate = self.graph.tensor(format!("{name}.se.gate"), s.expanded);
        let w1 = self.weight(
            &format!("{name}.se.reduce.weight"),
            blk.se_reduce.weight.clone(),
        );
        let b1 = self.weight(
            &format!("{name}.se.reduce.bias"),
            blk.se_reduce.bias.clone().unwrap_or_default(),
        );
        let w2 = self.weight(
            &format!("{name}.se.expand.weight"),
            blk.se_expand.weight.clone(),
        );
        let b2 = self.weight(
            &format!("{name}.se.expand.bias"),
            blk.se_expand.bias.clone().unwrap_or_default(),
        );
        let g = &mut self.graph;
        g.push(
            format!("{name}.se.mean"),
            OpParams::SeMean(se),
            vec![Arg::Tensor(d.id), Arg::Tensor(pooled)],
        );
        g.push(
            format!("{name}.se.reduce"),
            OpParams::SeReduce(se),
            vec![Arg::Tensor(pooled), w1, b1, Arg::Tensor(hidden)],
        );
        g.push(
            format!("{name}.se.expand"),
            OpParams::SeExpand(se),
            vec![Arg::Tensor(hidden), w2, b2, Arg::Tensor(gate)],
        );
        let residual = s.has_residual().then_some(x);
        self.conv1x1(
            &format!("{name}.project"),
            d,
            &blk.project,
            Act::None,
            Some(gate),
            residual,
        )
    }

    fn layer_norm(
        &mut self,
        label: &str,
        x: TensorId,
        rows: usize,
        ln: &crate::model::LayerNorm,
    ) -> TensorId {
        let dim = ln.weight.len();
        let out = self.graph.tensor(label, rows * dim);
        let g = self.weight(&format!("{label}.weight"), ln.weight.clone());
        let b = self.weight(&format!("{label}.bias"), ln.bias.clone());
        let p = LayerNormParams {
            rows: rows as u32,
            dim: dim as u32,
            ..Default::default()
        };
        self.graph.push(
            label,
            OpParams::LayerNorm(p),
            vec![Arg::Tensor(x), g, b, Arg::Tensor(out)],
        );
        out
    }

    /// Bridge, transformer, pooling: tokens [N, 1280] → pooled [dim].
    fn transformer(&mut self, features: Act4) -> TensorId {
        let model = self.model;
        let c = &model.config;
        let n = features.h * features.w;
        let (dim, inner) = (c.dim, c.inner());
        // Shape-First: the NHWC feature map already is [N, 1280] token-major.
        let mut x = self.graph.tensor("embed", n * dim);
        let pos = self.weight("pos_embedding", model.pos_embedding.clone());
        self.linear(
            "embed",
            features.id,
            n,
            &model.embed,
            Act::None,
            (Residual::PerImage { rows: n as u32 }, pos),
            x,
        );
        for (i, layer) in model.layers.iter().enumerate() {
            let name = format!("layer{i}");
            let ln = self.layer_norm(&format!("{name}.attn.norm"), x, n, &layer.attn_norm);
            let qkv = self.graph.tensor(format!("{name}.qkv"), n * 3 * inner);
            self.linear(
                &format!("{name}.to_qkv"),
                ln,
                n,
                &layer.to_qkv,
                Act::None,
                (Residual::None, Arg::Unused),
                qkv,
            );
            let att = self.graph.tensor(format!("{name}.attention"), n * inner);
            let p = AttentionParams {
                batch: 0,
                tokens: n as u32,
                heads: c.heads as u32,
                dim_head: c.dim_head as u32,
                scale: (c.dim_head as f32).powf(-0.5),
                _pad: [0; 3],
            };
            self.graph.push(
                format!("{name}.attention"),
                OpParams::Attention {
                    variant: Attention::variant(&p, self.gemm.subgroups),
                    p,
                },
                vec![Arg::Tensor(qkv), Arg::Tensor(att)],
            );
            let x1 = self.graph.tensor(format!("{name}.attn.out"), n * dim);
            let residual = (Residual::Same, Arg::Tensor(x));
            match &layer.to_out {
                Some(l) => self.linear(
                    &format!("{name}.to_out"),
                    att,
                    n,
                    l,
                    Act::None,
                    residual,
                    x1,
                ),
                None => {
                    // to_out is the identity here; an identity GEMM keeps the residual add fused.
                    let mut eye = vec![0.0; dim * dim];
                    (0..dim).for_each(|j| eye[j * dim + j] = 1.0);
                    self.gemm(
                        &format!("{name}.identity"),
                        att,
                        n,
                        &eye,
                        dim,
                        dim,
                        None,
                        Act::None,
                        None,
                        residual,
                        x1,
                    );
                }
            }
            let ln2 = self.layer_norm(&format!("{name}.ff.norm"), x1, n, &layer.ff_norm);
            let hid = self
                .graph
                .tensor(format!("{name}.ff.hidden"), n * c.mlp_dim);
            self.linear(
                &format!("{name}.ff1"),
                ln2,
                n,
                &layer.ff1,
                Act::Gelu,
                (Residual::None, Arg::Unused),
                hid,
            );
            let x2 = self.graph.tensor(format!("{name}.out"), n * dim);
            self.linear(
                &format!("{name}.ff2"),
                hid,
                n,
                &layer.ff2,
                Act::None,
                (Residual::Same, Arg::Tensor(x1)),
                x2,
            );
            x = x2;
        }
        let xn = self.layer_norm("transformer.norm", x, n, &model.final_norm);
        let pooled = self.graph.tensor("pooled", dim);
        let p = PoolParams {
            batch: 0,
            tokens: n as u32,
            dim: dim as u32,
            _pad: 0,
        };
        self.graph.push(
            "token_mean",
            OpParams::Pool(p),
            vec![Arg::Tensor(xn), Arg::Tensor(pooled)],
        );
        pooled
    }

    fn pose_head(&mut self, label: &str, x: TensorId, layers: &[Linear]) -> TensorId {
        let none = (Residual::None, Arg::Unused);
        let first = &layers[0];
        let y = self.graph.tensor(format!("{label}.0"), first.out_features);
        match layers.get(1) {
            None => self.linear(label, x, 1, first, Act::None, none, y),
            Some(last) => {
                self.linear(&format!("{label}.0"), x, 1, first, Act::Gelu, none, y);
                let z = self.graph.tensor(format!("{label}.2"), last.out_features);
                self.linear(&format!("{label}.2"), y, 1, last, Act::None, none, z);
                return z;
            }
        }
        y
    }

    fn build(mut self) -> (Graph, Vec<(String, Vec<f32>)>, TensorId) {
        let model = self.model;
        let mut x = self.preprocess();
        x = self.stem(x);
        for i in 0..model.blocks.len() {
            x = self.mbconv(i, x);
        }
        let features = self.conv1x1("head", x, &model.head, Act::Silu, None, None);
        debug_assert_eq!(
            (features.h, features.w, features.c),
            (model.grid.0, model.grid.1, HEAD_OUT)
        );
        let pooled = self.transformer(features);
        let pos = self.pose_head("fc_position", pooled, &model.fc_position);
        let rot = self.pose_head("fc_rotation", pooled, &model.fc_rotation);
        let c = &model.config;
        let out = self.graph.tensor("pose", 7);
        let (m, s) = (c.position_mean, c.position_std);
        let p = PoseParams {
            batch: 0,
            log_quaternion: (c.rotation == Rotation::LogQuaternion) as u32,
            _pad: [0; 2],
            position_mean: [m[0], m[1], m[2], 0.0],
            position_std: [s[0], s[1], s[2], 0.0],
        };
        self.graph.push(
            "pose",
            OpParams::Pose(p),
            vec![Arg::Tensor(pos), Arg::Tensor(rot), Arg::Tensor(out)],
        );
        (self.graph, self.weights, out)
    }
}

/// GPU time of one op of a profiled batch.
#[derive(Clone, Debug)]
pub struct OpTiming {
    pub label: String,
    /// The kernel (entry point) it ran.
    pub family: &'static str,
    pub seconds: f64,
    pub flops: u64,
    pub bytes: u64,
}

/// The graph of a model with the contents of its weight buffers, made without a device.
pub struct BuiltGraph {
    pub graph: Graph,
    pub weights: Vec<(String, Vec<f32>)>,
    /// The [B, 7] output.
    pub pose: TensorId,
}

pub fn build_graph(model: &Model, gemm: GemmPolicy) -> BuiltGraph {
    let (graph, weights, pose) = Builder {
        model,
        gemm,
        graph: Graph::default(),
        weights: Vec::new(),
    }
    .build();
    BuiltGraph {
        graph,
        weights,
        pose,
    }
}

/// Bytes of GPU memory one frame needs: planned activation slots plus the preprocessing
/// buffers at the input size.
pub fn activation_bytes_per_frame(plan: &Plan, config: &Config) -> u64 {
    let slots: usize = plan.slot_floats.iter().sum();
    (slots + 3 * config.input_height * config.input_width) as u64 * 4
}

/// The largest single buffer one frame needs (an activation slot or a preprocessing plane): the
/// figure a storage-binding limit divides into the batch that fits.
pub fn largest_buffer_per_frame(plan: &Plan, config: &Config) -> u64 {
    let slot = plan.slot_floats.iter().max().copied().unwrap_or(1);
    slot.max(config.input_height * config.input_width) as u64 * 4
}

/// A submitted batch whose poses are still to be read.
struct InFlight {
    submission: wgpu::SubmissionIndex,
    staging: usize,
    frames: usize,
}

/// The bind groups and uniforms of every op for one batch size.
struct Prepared {
    bind_groups: Vec<wgpu::BindGroup>,
    // Kept alive for the bind groups.
    _uniforms: Vec<wgpu::Buffer>,
}

struct IoBuffers {
    frames: wgpu::Buffer,
    ranges: wgpu::Buffer,
    taps: wgpu::Buffer,
    raw: wgpu::Buffer,
    pre: wgpu::Buffer,
    tmp: wgpu::Buffer,
    pixel_capacity: usize,
}

pub struct GpuEngine {
    pub ctx: GpuContext,
    kernels: Kernels,
    config: Config,
    pub graph: Graph,
    pub plan: Plan,
    /// Frames per submission: the requested batch, or fewer where the adapter's limits say so.
    pub capacity: usize,
    weights: Vec<wgpu::Buffer>,
    slots: Vec<wgpu::Buffer>,
    unused: wgpu::Buffer,
    io: IoBuffers,
    pose_tensor: TensorId,
    kept: Vec<TensorId>,
    /// Two readback buffers, so a batch can be submitted while the last one's poses are
    /// still to be read.
    staging: [wgpu::Buffer; 2],
    next_staging: usize,
    prepared: HashMap<usize, Prepared>,
    /// Reused host-side staging of raw pixels.
    upload: Vec<f32>,
    infos: Vec<FrameInfo>,
}

impl GpuEngine {
    pub fn new(ctx: GpuContext, model: &Model, max_batch: usize) -> Result<GpuEngine> {
        GpuEngine::new_keeping(ctx, model, max_batch, &[])
    }

    /// As `new`, with the named tensors kept out of slot reuse so `read_tensor` can see them.
    pub fn new_keeping(
        ctx: GpuContext,
        model: &Model,
        max_batch: usize,
        keep: &[&str],
    ) -> Result<GpuEngine> {
        let BuiltGraph {
            graph,
            weights: weight_data,
            pose: pose_tensor,
        } = build_graph(model, GemmPolicy::for_adapter(&ctx)?);
        let mut kept = vec![pose_tensor];
        for label in keep {
            kept.push(graph.tensor_id(label)?);
        }
        let plan = graph.plan(&kept);
        let limit = ctx.max_binding_bytes();
        let c = &model.config;
        let per_frame = largest_buffer_per_frame(&plan, c);
        let fits = (limit / per_frame) as usize;
        if fits == 0 {
            return Err(Error::Gpu(format!(
                "input {}×{} needs a {per_frame}-byte buffer per frame, above this adapter's \
                 max_storage_buffer_binding_size / max_buffer_size of {limit} bytes",
                c.input_height, c.input_width
            )));
        }
        let capacity = max_batch.max(1).min(fits);
        let weights = weight_data
            .iter()
            .map(|(label, d)| ctx.storage(label, d))
            .collect();
        let slots = plan
            .slot_floats
            .iter()
            .enumerate()
            .map(|(i, &f)| ctx.empty_storage(&format!("slot{i}"), f * capacity))
            .collect();
        let taps: Vec<f32> = gaussian_taps(c.sigma).iter().map(|&t| t as f32).collect();
        let pixels = c.input_height * c.input_width * capacity;
        let io = IoBuffers {
            frames: ctx.empty_storage("frames", 4 * capacity),
            ranges: ctx.empty_storage("ranges", 2 * capacity),
            taps: ctx.storage("taps", &taps),
            raw: ctx.empty_storage("raw", pixels),
            pre: ctx.empty_storage("pre", pixels),
            tmp: ctx.empty_storage("tmp", pixels),
            pixel_capacity: pixels,
        };
        let kernels = Kernels::new(&ctx);
        // The pipelines compiled on first use: all of this graph's now, none on a first frame.
        for op in &graph.ops {
            op.params.kernel(&kernels, &ctx);
        }
        let engine = GpuEngine {
            // Four floats: a vec4 binding needs 16 bytes.
            unused: ctx.empty_storage("unused", 4),
            staging: [0, 1].map(|_| ctx.readback_buffer("poses", 7 * capacity)),
            next_staging: 0,
            kernels,
            config: model.config.clone(),
            graph,
            plan,
            capacity,
            weights,
            slots,
            io,
            pose_tensor,
            kept,
            prepared: HashMap::new(),
            upload: Vec::new(),
            infos: Vec::new(),
            ctx,
        };
        engine.ctx.check()?;
        Ok(engine)
    }

    pub fn config(&self) -> &Config {
        &self.config
    }

    fn buffer(&self, arg: Arg) -> &wgpu::Buffer {
        match arg {
            Arg::Tensor(t) => &self.slots[self.plan.slot_of[t]],
            Arg::Weight(w) => &self.weights[w],
            Arg::Unused => &self.unused,
            Arg::Io(io) => match io {
                IoBuffer::Frames => &self.io.frames,
                IoBuffer::Raw => &self.io.raw,
                IoBuffer::Ranges => &self.io.ranges,
                IoBuffer::Pre => &self.io.pre,
                IoBuffer::Tmp => &self.io.tmp,
                IoBuffer::Taps => &self.io.taps,
            },
        }
    }

    fn prepare(&self, batch: usize) -> Prepared {
        let mut uniforms = Vec::new();
        let mut bind_groups = Vec::new();
        for op in &self.graph.ops {
            let kernel: &Kernel = op.params.kernel(&self.kernels, &self.ctx);
            let uniform = self.ctx.uniform(&op.label, &op.params.bytes(batch as u32));
            let buffers: Vec<&wgpu::Buffer> = op.args.iter().map(|&a| self.buffer(a)).collect();
            bind_groups.push(kernel.bind(&self.ctx, &uniform, &buffers));
            uniforms.push(uniform);
        }
        Prepared {
            bind_groups,
            _uniforms: uniforms,
        }
    }

    /// Makes room for this many raw pixels; a rare reallocation that drops the bind groups.
    fn reserve_pixels(&mut self, pixels: usize) {
        if pixels <= self.io.pixel_capacity {
            return;
        }
        let cap = pixels.next_power_of_two();
        self.io.raw = self.ctx.empty_storage("raw", cap);
        self.io.pre = self.ctx.empty_storage("pre", cap);
        self.io.tmp = self.ctx.empty_storage("tmp", cap);
        self.io.pixel_capacity = cap;
        self.prepared.clear();
    }

    /// Poses of any number of frames: at most `capacity` per submission, and fewer where
    /// their raw pixels would pass the adapter's binding limit. Each batch is uploaded and
    /// submitted before the previous one's poses are read, so the host's share of a batch
    /// (pixel conversion, upload) overlaps the GPU's work on the one before.
    pub fn infer(&mut self, frames: &[Frame]) -> Result<Vec<Pose>> {
        let mut out = Vec::with_capacity(frames.len());
        let mut in_flight: Option<InFlight> = None;
        for range in self.batches(frames)? {
            self.upload(&frames[range])?;
            let submitted = self.submit(None);
            if let Some(previous) = in_flight.replace(submitted) {
                out.extend(self.read_poses(previous)?);
            }
        }
        if let Some(last) = in_flight {
            out.extend(self.read_poses(last)?);
        }
        Ok(out)
    }

    /// The frames of each submission, in order.
    fn batches(&self, frames: &[Frame]) -> Result<Vec<Range<usize>>> {
        let limit = self.ctx.max_binding_bytes() as usize / 4;
        let mut batches = Vec::new();
        let mut start = 0;
        while start < frames.len() {
            let mut end = start;
            let mut pixels = 0;
            while end < frames.len()
                && end - start < self.capacity
                && pixels + frames[end].pixel_count() <= limit
            {
                pixels += frames[end].pixel_count();
                end += 1;
            }
            if end == start {
                let f = &frames[start];
                return Err(Error::Invalid(format!(
                    "a {}×{} frame needs {} bytes, above this adapter's max_storage_buffer_binding_size of {} bytes",
                    f.width,
                    f.height,
                    f.pixel_count() * 4,
                    limit * 4
                )));
            }
            batches.push(start..end);
            start = end;
        }
        Ok(batches)
    }

    /// Stages a batch's pixels and frame table on the queue.
    fn upload(&mut self, frames: &[Frame]) -> Result<()> {
        self.ctx.check_alive()?;
        let limit = self.ctx.max_binding_bytes() as usize / 4;
        self.upload.clear();
        self.infos.clear();
        for f in frames {
            self.infos.push(FrameInfo {
                width: f.width as u32,
                height: f.height as u32,
                offset: self.upload.len() as u32,
                sixteen_bit: f.is_sixteen_bit() as u32,
            });
            self.upload.extend(f.values_f32());
        }
        // `infer` splits batches by this limit; `profile` checks it here.
        if self.upload.len() > limit {
            return Err(Error::Invalid(format!(
                "{} raw pixels in one batch exceed the adapter's binding limit of {limit} floats",
                self.upload.len()
            )));
        }
        self.reserve_pixels(self.upload.len());
        self.ctx
            .queue
            .write_buffer(&self.io.frames, 0, bytemuck::cast_slice(&self.infos));
        self.ctx
            .queue
            .write_buffer(&self.io.raw, 0, bytemuck::cast_slice(&self.upload));
        let b = frames.len();
        if !self.prepared.contains_key(&b) {
            let p = self.prepare(b);
            self.prepared.insert(b, p);
        }
        Ok(())
    }

    /// Encodes the whole graph for the uploaded batch as one compute pass and submits it, with
    /// a timestamp around every dispatch when `timestamps` is given; the poses go to the next
    /// of the two readback buffers.
    fn submit(&mut self, timestamps: Option<&wgpu::QuerySet>) -> InFlight {
        let b = self.infos.len();
        let max_pixels = self
            .infos
            .iter()
            .map(|f| f.width * f.height)
            .max()
            .unwrap_or(0);
        let prepared = &self.prepared[&b];
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("thermalloc batch"),
                timestamp_writes: None,
            });
            for (i, (op, bg)) in self.graph.ops.iter().zip(&prepared.bind_groups).enumerate() {
                if let Some(q) = timestamps {
                    pass.write_timestamp(q, i as u32);
                }
                let grid = op.params.grid(b as u32, max_pixels);
                op.params
                    .kernel(&self.kernels, &self.ctx)
                    .encode(&mut pass, bg, grid);
            }
            if let Some(q) = timestamps {
                pass.write_timestamp(q, self.graph.ops.len() as u32);
            }
        }
        let staging = self.next_staging;
        self.next_staging = 1 - staging;
        let pose = self.buffer(Arg::Tensor(self.pose_tensor));
        enc.copy_buffer_to_buffer(pose, 0, &self.staging[staging], 0, (b * 7 * 4) as u64);
        InFlight {
            submission: self.ctx.queue.submit([enc.finish()]),
            staging,
            frames: b,
        }
    }

    /// Waits for a submitted batch and reads its poses.
    fn read_poses(&self, batch: InFlight) -> Result<Vec<Pose>> {
        let values = self.ctx.read_mapped_after(
            &self.staging[batch.staging],
            batch.frames * 7,
            Some(batch.submission),
        )?;
        Ok(values
            .chunks_exact(7)
            .map(|c| Pose::from_array([c[0], c[1], c[2], c[3], c[4], c[5], c[6]]))
            .collect())
    }

    /// Runs the last batch again on the inputs already on the GPU (benchmarks).
    pub fn rerun(&mut self) -> Result<Vec<Pose>> {
        if self.infos.is_empty() {
            return Err(Error::Invalid("rerun before any batch was run".into()));
        }
        let submitted = self.submit(None);
        self.read_poses(submitted)
    }

    /// Runs one batch (at most `capacity` frames) with a GPU timestamp around every op.
    pub fn profile(&mut self, frames: &[Frame]) -> Result<Vec<OpTiming>> {
        if !self.ctx.has_timestamps() {
            return Err(Error::Gpu(format!(
                "{} has no timestamp queries inside passes: no per-op profile",
                self.ctx.adapter_name()
            )));
        }
        let frames = &frames[..frames.len().min(self.capacity)];
        self.upload(frames)?;
        let ops = self.graph.ops.len();
        let queries = self.ctx.device.create_query_set(&wgpu::QuerySetDescriptor {
            label: Some("profile"),
            ty: wgpu::QueryType::Timestamp,
            count: ops as u32 + 1,
        });
        let submitted = self.submit(Some(&queries));
        self.read_poses(submitted)?;
        // Profiling only: these two are made per profiled batch, on purpose.
        let resolved = self.ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("timestamps"),
            size: 8 * (ops as u64 + 1),
            usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let readback = self.ctx.readback_buffer("timestamps", 2 * (ops + 1));
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        enc.resolve_query_set(&queries, 0..ops as u32 + 1, &resolved, 0);
        enc.copy_buffer_to_buffer(&resolved, 0, &readback, 0, 8 * (ops as u64 + 1));
        self.ctx.queue.submit([enc.finish()]);
        let words = self.ctx.read_mapped(&readback, 2 * (ops + 1))?;
        let ticks: Vec<u64> = words
            .chunks_exact(2)
            .map(|w| w[0].to_bits() as u64 | ((w[1].to_bits() as u64) << 32))
            .collect();
        let period = self.ctx.queue.get_timestamp_period() as f64;
        let b = frames.len() as u64;
        Ok(self
            .graph
            .ops
            .iter()
            .enumerate()
            .map(|(i, op)| OpTiming {
                label: op.label.clone(),
                family: op.params.kernel(&self.kernels, &self.ctx).label,
                seconds: ticks[i + 1].saturating_sub(ticks[i]) as f64 * period * 1e-9,
                flops: op.params.flops_per_image() * b,
                bytes: op.args.iter().map(|&a| self.arg_bytes(a, b)).sum(),
            })
            .collect())
    }

    /// Bytes an op's binding covers for a batch of `b`: what it reads or writes at most.
    fn arg_bytes(&self, arg: Arg, b: u64) -> u64 {
        match arg {
            Arg::Tensor(t) => self.graph.tensors[t].floats_per_image as u64 * 4 * b,
            Arg::Weight(w) => self.weights[w].size(),
            Arg::Io(IoBuffer::Raw | IoBuffer::Pre | IoBuffer::Tmp) => self.upload.len() as u64 * 4,
            Arg::Io(_) | Arg::Unused => 0,
        }
    }

    /// Reads back a tensor named in `new_keeping` after a run, for `batch` images.
    pub fn read_tensor(&self, label: &str, batch: usize) -> Result<Vec<f32>> {
        let t = self.graph.tensor_id(label)?;
        if !self.kept.contains(&t) {
            return Err(Error::Invalid(format!(
                "tensor {label} was not kept; its slot is reused"
            )));
        }
        self.ctx.read(
            self.buffer(Arg::Tensor(t)),
            self.graph.tensors[t].floats_per_image * batch,
        )
    }
}
