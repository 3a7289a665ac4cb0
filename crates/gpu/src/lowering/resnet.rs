//! The lowering of §6's ResNet backbones (convs with BN, ReLU and the shortcut fused, the
//! stem's max-pool) and of PoseNet's and AtLoc's feature head.

use super::{fold_bn, Builder, FeatureMap, Prologue};
use crate::graph::{Arg, TensorId};
use crate::kernels::atloc::{AtLocOp, AtLocParams};
use crate::kernels::conv::{ConvOp, ConvParams, ConvVariant, Im2colOp};
use crate::kernels::gemm::Residual;
use crate::kernels::maxpool::{MaxPoolOp, MaxPoolParams};
use crate::kernels::Act;
use thermalloc_core::model::resnet::{conv_out, ResNet};
use thermalloc_core::model::{Baseline, ConvBn, Linear};

impl Builder<'_> {
    /// conv (k×k, stride, pad (k−1)/2) → BN → (+ shortcut) → act: im2col and one GEMM whose
    /// epilogue does the rest, or one implicit-GEMM conv dispatch when the policy says so.
    fn conv(
        &mut self,
        label: &str,
        x: FeatureMap,
        cb: &ConvBn,
        stride: usize,
        act: Act,
        shortcut: Option<FeatureMap>,
    ) -> FeatureMap {
        let k = cb.kernel;
        let pad = (k - 1) / 2;
        let (oh, ow) = (conv_out(x.h, k, stride, pad), conv_out(x.w, k, stride, pad));
        let out = self.act(label, oh, ow, cb.out_ch);
        let (w, b) = fold_bn(cb, self.model.config.bn_eps);
        let w_layout = ConvOp::layout_weight(&w, cb.out_ch, x.c, k);
        let b = self.weight(&format!("{label}.bias"), b);
        let p = ConvParams {
            batch: 0,
            height: x.h as u32,
            width: x.w as u32,
            in_ch: x.c as u32,
            out_height: oh as u32,
            out_width: ow as u32,
            out_ch: cb.out_ch as u32,
            kernel: k as u32,
            stride: stride as u32,
            pad_top: pad as u32,
            pad_left: pad as u32,
            has_residual: shortcut.is_some() as u32,
        };
        if !self.policy.implicit_conv {
            let cols = Im2colOp::columns(&p) as usize;
            let a = self.graph.tensor(format!("{label}.im2col"), oh * ow * cols);
            self.graph.push(
                format!("{label}.im2col"),
                Im2colOp {
                    p,
                    coalesced: self.policy.workgroup_tiles,
                },
                vec![Arg::Tensor(x.id), Arg::Tensor(a)],
            );
            let mut w_kn = w_layout;
            w_kn.resize(cols * cb.out_ch, 0.0);
            let w = self.weight(&format!("{label}.weight"), w_kn);
            let residual = match shortcut {
                Some(s) => (Residual::Shortcut, Arg::Tensor(s.id)),
                None => (Residual::None, Arg::Unused),
            };
            let shape = (oh * ow, cols, cb.out_ch);
            self.gemm_of(
                label,
                a,
                shape,
                (w, b),
                act,
                Prologue::Plain,
                residual,
                out.id,
            );
            return out;
        }
        let w = self.weight(&format!("{label}.weight"), w_layout);
        let residual = shortcut.map_or(Arg::Unused, |s| Arg::Tensor(s.id));
        self.graph.push(
            label,
            ConvOp {
                p,
                act,
                variant: ConvVariant::choose(&p),
            },
            vec![Arg::Tensor(x.id), w, b, residual, Arg::Tensor(out.id)],
        );
        out
    }

    /// torchvision's ResNet without avgpool and fc: [H, W, 3] → [h, w, 512].
    pub(super) fn resnet(&mut self, net: &ResNet, input: FeatureMap) -> FeatureMap {
        let stem = self.conv("conv1", input, &net.stem, 2, Act::Relu, None);
        let (oh, ow) = (conv_out(stem.h, 3, 2, 1), conv_out(stem.w, 3, 2, 1));
        let pooled = self.act("maxpool", oh, ow, stem.c);
        let p = MaxPoolParams {
            batch: 0,
            height: stem.h as u32,
            width: stem.w as u32,
            channels: stem.c as u32,
            out_height: oh as u32,
            out_width: ow as u32,
            kernel: 3,
            stride: 2,
            pad: 1,
            ..Default::default()
        };
        self.graph.push(
            "maxpool",
            MaxPoolOp { p },
            vec![Arg::Tensor(stem.id), Arg::Tensor(pooled.id)],
        );
        let mut x = pooled;
        for b in &net.blocks {
            let name = b.spec.prefix("");
            let s = b.spec.stride;
            let shortcut = match &b.downsample {
                Some(d) => self.conv(&format!("{name}.downsample"), x, d, s, Act::None, None),
                None => x,
            };
            let y = self.conv(&format!("{name}.conv1"), x, &b.conv1, s, Act::Relu, None);
            x = self.conv(
                &format!("{name}.conv2"),
                y,
                &b.conv2,
                1,
                Act::Relu,
                Some(shortcut),
            );
        }
        x
    }

    /// PoseNet's relu(fc(mean)), and AtLoc's W(softmax(φ·θᵀ)·g) + x after it.
    pub(super) fn baseline(&mut self, b: &Baseline, features: FeatureMap) -> TensorId {
        let none = (Residual::None, Arg::Unused);
        let mean = self.mean("avgpool", features);
        let d = b.fc.out_features;
        let x = self.graph.tensor("feature_extractor.fc", d);
        self.linear("feature_extractor.fc", mean, 1, &b.fc, Act::Relu, none, x);
        let Some(a) = &b.attention else {
            return x;
        };
        // g, θ and φ read the same x: one GEMM of their stacked weights.
        let fused = Linear {
            weight: [&a.g.weight, &a.theta.weight, &a.phi.weight]
                .map(|w| w.as_slice())
                .concat(),
            bias: Some(
                [&a.g, &a.theta, &a.phi]
                    .map(|l| l.bias.clone().unwrap_or_default())
                    .concat(),
            ),
            out_features: 3 * a.g.out_features,
            in_features: d,
        };
        let gtp = self.graph.tensor("att.g_theta_phi", fused.out_features);
        self.linear("att.g_theta_phi", x, 1, &fused, Act::None, none, gtp);
        let inner = a.g.out_features;
        let y = self.graph.tensor("att.softmax", inner);
        let p = AtLocParams {
            batch: 0,
            d: inner as u32,
            ..Default::default()
        };
        self.graph.push(
            "att.softmax",
            AtLocOp { p },
            vec![Arg::Tensor(gtp), Arg::Tensor(y)],
        );
        let z = self.graph.tensor("att.W", d);
        let residual = (Residual::Same, Arg::Tensor(x));
        self.linear("att.W", y, 1, &a.w, Act::None, residual, z);
        z
    }
}
