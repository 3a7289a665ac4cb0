//! The transformer half of the lowering: the Shape-First bridge, the layers (their pre-norms
//! fused into the GEMMs after them), the final norm, the token mean and the pose heads.

use super::{Act4, Builder, Prologue};
use crate::gpu::graph::{Arg, TensorId};
use crate::gpu::kernels::attention::{AttentionOp, AttentionParams, AttentionVariant};
use crate::gpu::kernels::gemm::Residual;
use crate::gpu::kernels::layernorm::{LayerNormOp, LayerNormParams};
use crate::gpu::kernels::pooling::{PoolOp, PoolParams};
use crate::gpu::kernels::Act;
use crate::model::Linear;

impl Builder<'_> {
    pub(super) fn layer_norm(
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
            LayerNormOp { p },
            vec![Arg::Tensor(x), g, b, Arg::Tensor(out)],
        );
        out
    }

    /// Bridge, transformer, pooling: tokens [N, 1280] → pooled [dim].
    pub(super) fn transformer(&mut self, features: Act4) -> TensorId {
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
        let xn = self.layer_norm("transformer.norm", x, n, &model.final_norm);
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
