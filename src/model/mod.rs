//! The typed weights of one ThermalLoc model (§3), read from a [`TensorStore`] under any of the
//! three backbone namings. Both backends build from this; BN is kept unfolded here.

pub mod arch;
pub mod config;
pub mod cost;
pub mod fixtures;
pub mod naming;
pub mod preprocess;
pub mod weights;

use crate::error::{Error, Result};
use arch::{Block, HEAD_OUT, STEM_OUT};
use config::Config;
use naming::ConvNames;
pub use naming::Naming;
use std::path::Path;
use weights::TensorStore;

#[derive(Clone, Debug)]
pub struct BatchNorm {
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
    pub running_mean: Vec<f32>,
    pub running_var: Vec<f32>,
}

/// A bias-free conv followed by BN, weight [out, in/groups, k, k].
#[derive(Clone, Debug)]
pub struct ConvBn {
    pub weight: Vec<f32>,
    pub out_ch: usize,
    pub in_per_group: usize,
    pub kernel: usize,
    pub bn: BatchNorm,
}

/// y = x·Wᵀ + b, weight [out, in].
#[derive(Clone, Debug)]
pub struct Linear {
    pub weight: Vec<f32>,
    pub bias: Option<Vec<f32>>,
    pub out_features: usize,
    pub in_features: usize,
}

#[derive(Clone, Debug)]
pub struct LayerNorm {
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
}

#[derive(Clone, Debug)]
pub struct MbConv {
    pub spec: Block,
    pub expand: Option<ConvBn>,
    pub depthwise: ConvBn,
    /// SE reduce [squeeze, expanded] and expand [expanded, squeeze], both with bias.
    pub se_reduce: Linear,
    pub se_expand: Linear,
    pub project: ConvBn,
}

#[derive(Clone, Debug)]
pub struct TransformerLayer {
    pub attn_norm: LayerNorm,
    pub to_qkv: Linear,
    pub to_out: Option<Linear>,
    pub ff_norm: LayerNorm,
    pub ff1: Linear,
    pub ff2: Linear,
}

#[derive(Clone, Debug)]
pub struct Model {
    pub config: Config,
    pub naming: Naming,
    pub stem: ConvBn,
    pub blocks: Vec<MbConv>,
    pub head: ConvBn,
    /// Token grid (h, w) for the config's input size.
    pub grid: (usize, usize),
    pub embed: Linear,
    /// [N, dim].
    pub pos_embedding: Vec<f32>,
    pub layers: Vec<TransformerLayer>,
    pub final_norm: LayerNorm,
    /// One Linear, or Linear → GELU → Linear.
    pub fc_position: Vec<Linear>,
    pub fc_rotation: Vec<Linear>,
    /// File keys nothing took.
    pub unused_keys: Vec<String>,
}

/// An input size whose grid has `tokens` cells, the grid's aspect as close to the config's
/// input as the factors of `tokens` allow (each side 32× its grid side: B0 divides by 32).
pub fn input_size_for_tokens(c: &Config, tokens: usize) -> Option<(usize, usize)> {
    let aspect = c.input_width as f64 / c.input_height as f64;
    (1..=tokens)
        .filter(|h| tokens.is_multiple_of(*h))
        .map(|h| (h, tokens / h))
        .filter(|&(h, w)| {
            32 * h <= crate::model::config::MAX_INPUT_SIDE
                && 32 * w <= crate::model::config::MAX_INPUT_SIDE
        })
        .min_by(|a, b| {
            let off = |(h, w): (usize, usize)| ((w as f64 / h as f64) / aspect).ln().abs();
            off(*a).total_cmp(&off(*b))
        })
        .map(|(h, w)| (32 * h, 32 * w))
        .filter(|&(h, w)| {
            arch::feature_size(c.padding, h, w).0 * arch::feature_size(c.padding, h, w).1 == tokens
        })
}

impl Model {
    pub fn tokens(&self) -> usize {
        self.grid.0 * self.grid.1
    }

    /// The same weights at another input size, for speed and memory figures only: the
    /// position embedding, which fits one token count, is replaced by zeros.
    pub fn resized_for_figures(&self, height: usize, width: usize) -> Result<Model> {
        let mut m = self.clone();
        m.config.input_height = height;
        m.config.input_width = width;
        if height == 0
            || width == 0
            || height > crate::model::config::MAX_INPUT_SIDE
            || width > crate::model::config::MAX_INPUT_SIDE
        {
            return Err(Error::Invalid(format!(
                "input size {height}×{width} is outside 1..={}",
                crate::model::config::MAX_INPUT_SIDE
            )));
        }
        m.grid = arch::feature_size(m.config.padding, height, width);
        m.pos_embedding = vec![0.0; m.tokens() * m.config.dim];
        Ok(m)
    }
}

fn batch_norm(store: &mut TensorStore, prefix: &str, ch: usize) -> Result<BatchNorm> {
    Ok(BatchNorm {
        weight: store.take(&format!("{prefix}.weight"), &[ch])?,
        bias: store.take(&format!("{prefix}.bias"), &[ch])?,
        running_mean: store.take(&format!("{prefix}.running_mean"), &[ch])?,
        running_var: store.take(&format!("{prefix}.running_var"), &[ch])?,
    })
}

fn conv_bn(
    store: &mut TensorStore,
    names: &ConvNames,
    out_ch: usize,
    in_per_group: usize,
    kernel: usize,
) -> Result<ConvBn> {
    Ok(ConvBn {
        weight: store.take(
            &format!("{}.weight", names.conv),
            &[out_ch, in_per_group, kernel, kernel],
        )?,
        out_ch,
        in_per_group,
        kernel,
        bn: batch_norm(store, &names.bn, out_ch)?,
    })
}

/// A Linear stored as a 1×1 conv ([out, in, 1, 1]) with bias, as SE layers are.
fn conv1x1_linear(store: &mut TensorStore, prefix: &str, out: usize, inp: usize) -> Result<Linear> {
    Ok(Linear {
        weight: store.take(&format!("{prefix}.weight"), &[out, inp, 1, 1])?,
        bias: Some(store.take(&format!("{prefix}.bias"), &[out])?),
        out_features: out,
        in_features: inp,
    })
}

fn linear(
    store: &mut TensorStore,
    prefix: &str,
    out: usize,
    inp: usize,
    bias: bool,
) -> Result<Linear> {
    Ok(Linear {
        weight: store.take(&format!("{prefix}.weight"), &[out, inp])?,
        bias: if bias {
            Some(store.take(&format!("{prefix}.bias"), &[out])?)
        } else {
            None
        },
        out_features: out,
        in_features: inp,
    })
}

fn layer_norm(store: &mut TensorStore, prefix: &str, dim: usize) -> Result<LayerNorm> {
    Ok(LayerNorm {
        weight: store.take(&format!("{prefix}.weight"), &[dim])?,
        bias: store.take(&format!("{prefix}.bias"), &[dim])?,
    })
}

fn pose_head(
    store: &mut TensorStore,
    name: &str,
    c: &Config,
    outputs: usize,
) -> Result<Vec<Linear>> {
    if c.head_hidden == 0 {
        Ok(vec![linear(store, name, outputs, c.dim, true)?])
    } else {
        Ok(vec![
            linear(store, &format!("{name}.0"), c.head_hidden, c.dim, true)?,
            linear(store, &format!("{name}.2"), outputs, c.head_hidden, true)?,
        ])
    }
}

impl Model {
    /// Reads and checks a weights file (§1–§3).
    pub fn load(path: &Path) -> Result<Model> {
        let mut store = TensorStore::open(path)?;
        let config = store.config()?;
        Model::from_store(&mut store, config)
    }

    /// Builds from a store with a given config (the file's, or one a caller overrides).
    pub fn from_store(store: &mut TensorStore, config: Config) -> Result<Model> {
        config.validate()?;
        let naming = Naming::detect(store)?;
        let c = &config;
        let stem = conv_bn(store, &naming.stem(), STEM_OUT, 3, 3)?;
        let mut blocks = Vec::new();
        for (i, spec) in arch::blocks().into_iter().enumerate() {
            let (expand_names, dw_names, proj_names, se_names) = naming.block(&spec, i);
            let expand = match expand_names {
                Some(n) => Some(conv_bn(store, &n, spec.expanded, spec.in_ch, 1)?),
                None => None,
            };
            blocks.push(MbConv {
                expand,
                depthwise: conv_bn(store, &dw_names, spec.expanded, 1, spec.kernel)?,
                se_reduce: conv1x1_linear(store, &se_names[0], spec.squeeze, spec.expanded)?,
                se_expand: conv1x1_linear(store, &se_names[1], spec.expanded, spec.squeeze)?,
                project: conv_bn(store, &proj_names, spec.out_ch, spec.expanded, 1)?,
                spec,
            });
        }
        let head = conv_bn(store, &naming.head(), HEAD_OUT, 320, 1)?;

        let grid = arch::feature_size(c.padding, c.input_height, c.input_width);
        let n = grid.0 * grid.1;
        let embed = linear(store, "embed", c.dim, HEAD_OUT, true)?;
        let pos = store.take_any("pos_embedding", &[1, n, c.dim])?;
        if pos.shape != [1, n, c.dim] && pos.shape != [n, c.dim] {
            let found_n = match pos.shape.as_slice() {
                [1, t, d] | [t, d] if *d == c.dim => Some(*t),
                _ => None,
            };
            let fits = found_n
                .and_then(|t| input_size_for_tokens(c, t))
                .map(|(h, w)| {
                    format!(
                        "; its N = {} fits an input of {h}×{w}",
                        found_n.unwrap_or(0)
                    )
                })
                .unwrap_or_default();
            return Err(Error::ShapeMismatch {
                key: format!(
                    "pos_embedding (input {}×{} gives a {}×{} grid, N = {n}{fits})",
                    c.input_height, c.input_width, grid.0, grid.1
                ),
                expected: vec![1, n, c.dim],
                found: pos.shape,
            });
        }

        let inner = c.inner();
        let mut layers = Vec::new();
        for i in 0..c.depth {
            let p = format!("transformer.layers.{i}");
            layers.push(TransformerLayer {
                attn_norm: layer_norm(store, &format!("{p}.0.norm"), c.dim)?,
                to_qkv: linear(store, &format!("{p}.0.to_qkv"), 3 * inner, c.dim, false)?,
                to_out: if c.has_to_out() {
                    Some(linear(
                        store,
                        &format!("{p}.0.to_out.0"),
                        c.dim,
                        inner,
                        true,
                    )?)
                } else {
                    None
                },
                ff_norm: layer_norm(store, &format!("{p}.1.net.0"), c.dim)?,
                ff1: linear(store, &format!("{p}.1.net.1"), c.mlp_dim, c.dim, true)?,
                ff2: linear(store, &format!("{p}.1.net.4"), c.dim, c.mlp_dim, true)?,
            });
        }
        let final_norm = layer_norm(store, "transformer.norm", c.dim)?;
        let fc_position = pose_head(store, "fc_position", c, 3)?;
        let fc_rotation = pose_head(store, "fc_rotation", c, c.rotation.outputs())?;
        let unused_keys = store.unused().into_iter().map(String::from).collect();
        Ok(Model {
            config,
            naming,
            stem,
            blocks,
            head,
            grid,
            embed,
            pos_embedding: pos.data,
            layers,
            final_norm,
            fc_position,
            fc_rotation,
            unused_keys,
        })
    }
}
