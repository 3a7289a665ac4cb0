//! Lowering: the graph of a [`Model`] (ThermalLoc and §6's systems), made once and without a
//! device — BN folded, weights in the layouts their kernels want, NHWC activations (so 1×1 convs
//! are GEMMs and the Shape-First bridge is a view), each op's variant picked by the adapter's
//! policy. Here the builder and its shared pieces (GEMMs, 1×1 convs, preprocessing, the
//! heads); each backbone and the transformer in a file of its own.

mod efficientnet;
mod resnet;
mod transformer;

use crate::graph::{Arg, Graph, IoBuffer, TensorId};
use crate::kernels::gemm::{GemmOp, GemmParams, GemmVariant, Residual};
use crate::kernels::mbconv::MbConvOp;
use crate::kernels::pose::{PoseOp, PoseParams};
use crate::kernels::preprocess::{PreOp, PreParams, PreStage};
use crate::kernels::{Act, VariantPolicy};
use thermalloc_core::model::config::Rotation;
use thermalloc_core::model::{Backbone, ConvBn, Linear, Model, Neck};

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

/// Builds the graph and its weight buffers' contents.
struct Builder<'m> {
    model: &'m Model,
    policy: VariantPolicy,
    graph: Graph,
    weights: Vec<(String, Vec<f32>)>,
    fronts: Vec<FusableFront>,
}

/// What a GEMM does to its rows of x as it loads them.
#[derive(Clone, Copy)]
enum Prologue {
    Plain,
    /// Scaled per channel by the image's SE gate.
    Gate(TensorId),
    /// LayerNorm-ed with this [gamma, beta] weight.
    Norm(Arg),
}

/// A planned activation with its NHWC extent per image.
#[derive(Clone, Copy)]
struct FeatureMap {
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

    fn act(&mut self, label: &str, h: usize, w: usize, c: usize) -> FeatureMap {
        FeatureMap {
            id: self.graph.tensor(label, h * w * c),
            h,
            w,
            c,
        }
    }

    /// out = act(A·Wᵀ + b) (+ residual), A = x as the prologue says, x rows per image `rows`,
    /// weight [n, k] as PyTorch has it.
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
        prologue: Prologue,
        residual: (Residual, Arg),
        out: TensorId,
    ) {
        let w = self.weight(&format!("{label}.weight"), transpose(weight_nk, n, k));
        let b = match bias {
            Some(b) => self.weight(&format!("{label}.bias"), b),
            None => Arg::Unused,
        };
        let shape = (rows, k, n);
        self.gemm_of(label, x, shape, (w, b), act, prologue, residual, out);
    }

    /// As `gemm`, the weight already a [k, n] buffer and the bias a buffer or `Arg::Unused`;
    /// `shape` is (rows per image, k, n).
    #[allow(clippy::too_many_arguments)]
    fn gemm_of(
        &mut self,
        label: &str,
        x: TensorId,
        (rows, k, n): (usize, usize, usize),
        (w, b): (Arg, Arg),
        act: Act,
        prologue: Prologue,
        residual: (Residual, Arg),
        out: TensorId,
    ) {
        let p = GemmParams {
            m: rows as u32,
            n: n as u32,
            k: k as u32,
            has_bias: (b != Arg::Unused) as u32,
            gate_rows: match prologue {
                Prologue::Gate(_) => rows as u32,
                _ => 0,
            },
            ..Default::default()
        };
        let (gate_arg, ln_arg) = match prologue {
            Prologue::Plain => (Arg::Unused, Arg::Unused),
            Prologue::Gate(g) => (Arg::Tensor(g), Arg::Unused),
            Prologue::Norm(ln) => (Arg::Unused, ln),
        };
        self.graph.push(
            label,
            GemmOp {
                p,
                act,
                residual: residual.0,
                norm: matches!(prologue, Prologue::Norm(_)),
                variant: GemmVariant::choose(rows, n, k, self.policy),
            },
            vec![
                Arg::Tensor(x),
                w,
                b,
                gate_arg,
                residual.1,
                ln_arg,
                Arg::Tensor(out),
            ],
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
        self.linear_of(label, x, rows, l, act, Prologue::Plain, residual, out);
    }

    #[allow(clippy::too_many_arguments)]
    fn linear_of(
        &mut self,
        label: &str,
        x: TensorId,
        rows: usize,
        l: &Linear,
        act: Act,
        prologue: Prologue,
        residual: (Residual, Arg),
        out: TensorId,
    ) {
        let (n, k) = (l.out_features, l.in_features);
        let bias = l.bias.clone();
        let w = &l.weight;
        self.gemm(label, x, rows, w, n, k, bias, act, prologue, residual, out);
    }

    /// A Linear of LayerNorm(x): the norm fused into the GEMM's loads of x where the policy
    /// fuses, else a LayerNorm op before it.
    #[allow(clippy::too_many_arguments)]
    fn normed_linear(
        &mut self,
        label: &str,
        norm_label: &str,
        ln: &thermalloc_core::model::LayerNorm,
        x: TensorId,
        rows: usize,
        l: &Linear,
        act: Act,
        out: TensorId,
    ) {
        if !self.policy.fuse {
            let normed = self.layer_norm(norm_label, x, rows, ln);
            let none = (Residual::None, Arg::Unused);
            return self.linear(label, normed, rows, l, act, none, out);
        }
        let gamma_beta = [ln.weight.as_slice(), ln.bias.as_slice()].concat();
        let norm = Prologue::Norm(self.weight(norm_label, gamma_beta));
        let none = (Residual::None, Arg::Unused);
        self.linear_of(label, x, rows, l, act, norm, none, out);
    }

    fn conv1x1(
        &mut self,
        label: &str,
        x: FeatureMap,
        cb: &ConvBn,
        act: Act,
        gate: Option<TensorId>,
        residual: Option<FeatureMap>,
    ) -> FeatureMap {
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
            gate.map_or(Prologue::Plain, Prologue::Gate),
            res,
            out.id,
        );
        out
    }

    fn preprocess(&mut self) -> FeatureMap {
        let c = &self.model.config;
        let p = PreParams::of(c);
        let op = |stage| PreOp { p, stage };
        let input = self.act("input", c.input_height, c.input_width, 3);
        use IoBuffer::*;
        let io = Arg::Io;
        let g = &mut self.graph;
        g.push(
            "frame_range",
            op(PreStage::FrameRange),
            vec![io(Frames), io(Raw), io(Ranges)],
        );
        g.push(
            "scale_contrast",
            op(PreStage::ScaleContrast),
            vec![io(Frames), io(Raw), io(Ranges), io(Pre)],
        );
        if c.sharpen != 0.0 {
            g.push(
                "blur_rows",
                op(PreStage::BlurRows),
                vec![io(Frames), io(Pre), io(Taps), io(Tmp)],
            );
            g.push(
                "blur_cols_sharpen",
                op(PreStage::BlurColsSharpen),
                vec![io(Frames), io(Tmp), io(Taps), io(Pre)],
            );
        }
        g.push(
            "resize_normalize",
            op(PreStage::ResizeNormalize),
            vec![io(Frames), io(Pre), Arg::Tensor(input.id)],
        );
        input
    }

    fn build(mut self) -> BuiltGraph {
        let model = self.model;
        let input = self.preprocess();
        let features = match &model.backbone {
            Backbone::EfficientNet(net) => self.efficientnet(net, input),
            Backbone::ResNet(net) => self.resnet(net, input),
        };
        debug_assert_eq!(
            (features.h, features.w, features.c),
            (
                model.feature_size.0,
                model.feature_size.1,
                model.config.backbone.out_channels()
            )
        );
        let pooled = match &model.neck {
            Neck::Transformer(t) => self.transformer(t, features),
            Neck::NoBridge => self.mean("pooled", features),
            Neck::Baseline(b) => self.baseline(b, features),
        };
        let pos = self.pose_head("fc_position", pooled, &model.fc_position);
        let rot = self.pose_head("fc_rotation", pooled, &model.fc_rotation);
        let c = &model.config;
        let out = self.graph.always_f32_tensor("pose", 7);
        let (m, s) = (c.position_mean, c.position_std);
        let p = PoseParams {
            batch: 0,
            log_quaternion: (c.rotation == Rotation::LogQuaternion) as u32,
            position_mean: [m[0], m[1], m[2], 0.0],
            position_std: [s[0], s[1], s[2], 0.0],
            ..Default::default()
        };
        self.graph.push(
            "pose",
            PoseOp { p },
            vec![Arg::Tensor(pos), Arg::Tensor(rot), Arg::Tensor(out)],
        );
        BuiltGraph {
            graph: self.graph,
            weights: self.weights,
            pose: out,
            fronts: self.fronts,
        }
    }
}

/// The graph of a model with the contents of its weight buffers, made without a device.
pub struct BuiltGraph {
    pub graph: Graph,
    pub weights: Vec<(String, Vec<f32>)>,
    /// The [B, 7] output.
    pub pose: TensorId,
    /// Every expanding MBConv block whose front the fused kernel fits, fused here or not: what
    /// the tuner's structural choice chooses among.
    pub fronts: Vec<FusableFront>,
}

/// An expanding MBConv block's front as the fused kernel would run it.
#[derive(Clone, Debug)]
pub struct FusableFront {
    /// The block's index among the backbone's blocks, and its name in the graph.
    pub index: usize,
    pub block: String,
    pub op: MbConvOp,
}

pub fn build_graph(model: &Model, policy: VariantPolicy) -> BuiltGraph {
    Builder {
        model,
        policy,
        graph: Graph::default(),
        weights: Vec::new(),
        fronts: Vec::new(),
    }
    .build()
}
