//! What lies between the backbone's feature map and the pose heads: the bridges and the
//! transformer of ThermalLoc (§3, §6), the plain mean ("none"), or PoseNet's and AtLoc's
//! feature Linear and attention.

use super::config::{Bridge, Config};
use super::keys;
use super::weights::TensorStore;
use super::{input_size_for_tokens, layer_norm, linear, LayerNorm, Linear, TransformerLayer};
use crate::error::{Error, Result};

#[derive(Clone, Debug)]
pub enum Tokenizer {
    /// Shape-First: `embed` on every pixel, token y·w + x.
    ShapeFirst(Linear),
    /// Pooled (ViNT-like): `embed` on the mean over h×w, one token.
    Pooled(Linear),
    /// Patch-First: `to_patch_embedding.{1,2,3}`, LayerNorm → Linear → LayerNorm.
    PatchFirst {
        norm_in: LayerNorm,
        linear: Linear,
        norm_out: LayerNorm,
    },
}

#[derive(Clone, Debug)]
pub struct Transformer {
    pub tokenizer: Tokenizer,
    /// [N, dim].
    pub pos_embedding: Vec<f32>,
    pub layers: Vec<TransformerLayer>,
    pub final_norm: LayerNorm,
}

/// AtLoc's AttentionBlock: g, θ, φ [D/8, D] and W [D, D/8], all with bias.
#[derive(Clone, Debug)]
pub struct AtLocAttention {
    pub g: Linear,
    pub theta: Linear,
    pub phi: Linear,
    pub w: Linear,
}

/// PoseNet and AtLoc after the ResNet's global mean: `feature_extractor.fc` then ReLU, and for
/// AtLoc the attention.
#[derive(Clone, Debug)]
pub struct Baseline {
    pub fc: Linear,
    pub attention: Option<AtLocAttention>,
}

#[derive(Clone, Debug)]
pub enum Neck {
    Transformer(Transformer),
    /// Bridge "none": no tokens; the heads take the mean over h×w.
    NoBridge,
    Baseline(Baseline),
}

impl Neck {
    pub fn transformer(&self) -> Option<&Transformer> {
        match self {
            Neck::Transformer(t) => Some(t),
            _ => None,
        }
    }
}

/// Reads the neck the config names, the backbone's feature map being `feature_size`.
pub(crate) fn load(
    store: &mut TensorStore,
    c: &Config,
    feature_size: (usize, usize),
) -> Result<Neck> {
    let channels = c.backbone.out_channels();
    if c.architecture.is_baseline() {
        let d = c.feat_dim;
        let fc = linear(store, keys::FEATURE_FC, d, channels, true)?;
        let [g, theta, phi, w] = keys::ATLOC_ATTENTION;
        let attention = match c.architecture {
            super::config::Architecture::AtLoc => Some(AtLocAttention {
                g: linear(store, g, d / 8, d, true)?,
                theta: linear(store, theta, d / 8, d, true)?,
                phi: linear(store, phi, d / 8, d, true)?,
                w: linear(store, w, d, d / 8, true)?,
            }),
            _ => None,
        };
        return Ok(Neck::Baseline(Baseline { fc, attention }));
    }
    let tokenizer = match c.bridge {
        Bridge::None => return Ok(Neck::NoBridge),
        Bridge::ShapeFirst => {
            Tokenizer::ShapeFirst(linear(store, keys::EMBED, c.dim, channels, true)?)
        }
        Bridge::Pooled => Tokenizer::Pooled(linear(store, keys::EMBED, c.dim, channels, true)?),
        Bridge::PatchFirst => {
            let width = c.patch_size[0] * c.patch_size[1] * channels;
            let [norm_in, embed, norm_out] = keys::PATCH_EMBEDDING;
            Tokenizer::PatchFirst {
                norm_in: layer_norm(store, norm_in, width)?,
                linear: linear(store, embed, c.dim, width, true)?,
                norm_out: layer_norm(store, norm_out, c.dim)?,
            }
        }
    };
    let pos_embedding = pos_embedding(store, c, feature_size)?;
    let inner = c.inner();
    let mut layers = Vec::new();
    for i in 0..c.depth {
        let k = keys::LayerKeys::of(i);
        layers.push(TransformerLayer {
            attn_norm: layer_norm(store, &k.attn_norm, c.dim)?,
            to_qkv: linear(store, &k.to_qkv, 3 * inner, c.dim, false)?,
            to_out: if c.has_to_out() {
                Some(linear(store, &k.to_out, c.dim, inner, true)?)
            } else {
                None
            },
            ff_norm: layer_norm(store, &k.ff_norm, c.dim)?,
            ff1: linear(store, &k.ff1, c.mlp_dim, c.dim, true)?,
            ff2: linear(store, &k.ff2, c.dim, c.mlp_dim, true)?,
        });
    }
    Ok(Neck::Transformer(Transformer {
        tokenizer,
        pos_embedding,
        layers,
        final_norm: layer_norm(store, keys::FINAL_NORM, c.dim)?,
    }))
}

/// `pos_embedding` [1, N, dim] or [N, dim]; a file made for another token count is refused,
/// saying which input size it fits.
fn pos_embedding(
    store: &mut TensorStore,
    c: &Config,
    feature_size: (usize, usize),
) -> Result<Vec<f32>> {
    let n = c.tokens_for(c.input_height, c.input_width);
    let pos = store.take_any(keys::POS_EMBEDDING, &[1, n, c.dim])?;
    if pos.shape == [1, n, c.dim] || pos.shape == [n, c.dim] {
        return Ok(pos.data);
    }
    let found_n = match pos.shape.as_slice() {
        [1, t, d] | [t, d] if *d == c.dim => Some(*t),
        _ => None,
    };
    let fits = found_n
        .filter(|_| c.bridge == Bridge::ShapeFirst)
        .and_then(|t| input_size_for_tokens(c, t))
        .map(|(h, w)| {
            format!(
                "; its N = {} fits an input of {h}×{w}",
                found_n.unwrap_or(0)
            )
        })
        .unwrap_or_default();
    Err(Error::ShapeMismatch {
        key: format!(
            "pos_embedding (input {}×{} gives a {}×{} feature map, N = {n}{fits})",
            c.input_height, c.input_width, feature_size.0, feature_size.1
        ),
        expected: vec![1, n, c.dim],
        found: pos.shape,
    })
}
