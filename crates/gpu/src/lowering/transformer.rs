//! The transformer half of the lowering: the bridges (Shape-First, Patch-First, pooled), the
//! layers (their pre-norms fused into the GEMMs after them), the final norm, the token mean and
//! the pose heads.

use super::{Builder, FeatureMap, Prologue};
use crate::graph::{Arg, TensorId};
use crate::kernels::attention::{AttentionOp, AttentionParams, AttentionVariant};
use crate::kernels::gemm::Residual;
use crate::kernels::layernorm::{LayerNormOp, LayerNormParams};
use crate::kernels::patches::{PatchOp, PatchParams};
use crate::kernels::pooling::{PoolOp, PoolParams};
use crate::kernels::Act;
use thermalloc_core::model::{LayerNorm, Linear, Tokenizer, Transformer};

impl Builder<'_> {
    pub(super) fn layer_norm(
        &mut self,
        label: &str,
        x: TensorId,
        rows: usize,
        ln: &LayerNorm,
    ) -> TensorId {
        self.layer_norm_then(label, x, rows, ln, None)
    }

    /// LayerNorm, then the per-image table `add` ([rows, dim]) added when given.
    fn layer_norm_then(
        &mut self,
        label: &str,
        x: TensorId,
        rows: usize,
        ln: &LayerNorm,
        add: Option<Arg>,
    ) -> TensorId {
        let dim = ln.weight.len();
        let out = self.graph.tensor(label, rows * dim);
        let g = self.weight(&format!("{label}.weight"), ln.weight.clone());
        let b = self.weight(&format!("{label}.bias"), ln.bias.clone());
        let p = LayerNormParams {
            rows: rows as u32,
            dim: dim as u32,
            residual_rows: if add.is_some() { rows as u32 } else { 0 },
            ..Default::default()
        };
        let mut args = vec![Arg::Tensor(x), g, b, Arg::Tensor(out)];
        args.extend(add);
        self.graph.push(label, LayerNormOp { p }, args);
        out
    }

    /// The mean over the rows (tokens or pixels) of each image: [rows, C] → [C].
    pub(super) fn mean(&mut self, label: &str, x: FeatureMap) -> TensorId {
        let pooled = self.graph.tensor(label, x.c);
        let p = PoolParams {
            batch: 0,
            tokens: (x.h * x.w) as u32,
            dim: x.c as u32,
            ..Default::default()
        };
        self.graph.push(
            label,
            PoolOp { p },
            vec![Arg::Tensor(x.id), Arg::Tensor(pooled)],
        );
        pooled
    }

    /// The bridge: the feature map [h·w, C] → tokens [N, dim], the position embedding added.
    fn tokens(&mut self, t: &Transformer, features: FeatureMap) -> (TensorId, usize) {
        let dim = self.model.config.dim;
        let pos = self.weight("pos_embedding", t.pos_embedding.clone());
        // Shape-First: the NHWC feature map already is [N, C] token-major; pooled: its mean is
        // the one token.
        let (embed, rows, source) = match &t.tokenizer {
            Tokenizer::ShapeFirst(embed) => (embed, features.h * features.w, features.id),
            Tokenizer::Pooled(embed) => (embed, 1, self.mean("pooled_features", features)),
            Tokenizer::PatchFirst {
                norm_in,
                linear,
                norm_out,
            } => return self.patch_tokens(features, norm_in, linear, norm_out, pos),
        };
        let x = self.graph.tensor("embed", rows * dim);
        let add = (Residual::PerImage { rows: rows as u32 }, pos);
        self.linear("embed", source, rows, embed, Act::None, add, x);
        (x, rows)
    }

    /// Patch-First: the patch gather, LayerNorm → Linear, then LayerNorm with `pos` added.
    fn patch_tokens(
        &mut self,
        features: FeatureMap,
        norm_in: &LayerNorm,
        linear: &Linear,
        norm_out: &LayerNorm,
        pos: Arg,
    ) -> (TensorId, usize) {
        let [p1, p2] = self.model.config.patch_size;
        let n = (features.h / p1) * (features.w / p2);
        let patches = self.graph.tensor("patches", n * p1 * p2 * features.c);
        let p = PatchParams {
            batch: 0,
            height: features.h as u32,
            width: features.w as u32,
            channels: features.c as u32,
            patch_h: p1 as u32,
            patch_w: p2 as u32,
            ..Default::default()
        };
        self.graph.push(
            "patches",
            PatchOp { p },
            vec![Arg::Tensor(features.id), Arg::Tensor(patches)],
        );
        let embedded = self.graph.tensor("patch_embed", n * linear.out_features);
        self.normed_linear(
            "patch_embed",
            "patch_embed.norm_in",
            norm_in,
            patches,
            n,
            linear,
            Act::None,
            embedded,
        );
        let x = self.layer_norm_then("patch_embed.norm_out", embedded, n, norm_out, Some(pos));
        (x, n)
    }

    /// Bridge, transformer, pooling: the feature map → pooled [dim].
    pub(super) fn transformer(&mut self, t: &Transformer, features: FeatureMap) -> TensorId {
        let model = self.model;
        let c = &model.config;
        let (dim, inner) = (c.dim, c.inner());
        let (mut x, n) = self.tokens(t, features);
        for (i, layer) in t.layers.iter().enumerate() {
            let name = format!("layer{i}");
            let qkv = self.graph.tensor(format!("{name}.qkv"), n * 3 * inner);
            self.normed_linear(
                &format!("{name}.to_qkv"),
                &format!("{name}.attn.norm"),
                &layer.attn_norm,
                x,
                n,
                &layer.to_qkv,
                Act::None,
                qkv,
            );
            let att = self.graph.tensor(format!("{name}.attention"), n * inner);
            let p = AttentionParams {
                batch: 0,
                tokens: n as u32,
                heads: c.heads as u32,
                dim_head: c.dim_head as u32,
                scale: (c.dim_head as f32).powf(-0.5),
                ..Default::default()
            };
            self.graph.push(
                format!("{name}.attention"),
                AttentionOp {
                    variant: AttentionVariant::choose(p.dim_head, self.policy),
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
                        Prologue::Plain,
                        residual,
                        x1,
                    );
                }
            }
            let hid = self
                .graph
                .tensor(format!("{name}.ff.hidden"), n * c.mlp_dim);
            self.normed_linear(
                &format!("{name}.ff1"),
                &format!("{name}.ff.norm"),
                &layer.ff_norm,
                x1,
                n,
                &layer.ff1,
                Act::Gelu,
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
        let xn = self.layer_norm("transformer.norm", x, n, &t.final_norm);
        let pooled = self.graph.tensor("pooled", dim);
        let p = PoolParams {
            batch: 0,
            tokens: n as u32,
            dim: dim as u32,
            ..Default::default()
        };
        self.graph.push(
            "token_mean",
            PoolOp { p },
            vec![Arg::Tensor(xn), Arg::Tensor(pooled)],
        );
        pooled
    }

    pub(super) fn pose_head(&mut self, label: &str, x: TensorId, layers: &[Linear]) -> TensorId {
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
}
