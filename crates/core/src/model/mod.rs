//! The typed weights of one model of the contract (§3, and §6's other systems), read from a
//! [`TensorStore`] under any of the accepted namings. Both backends build from this; BN is kept
//! unfolded here.

pub mod arch;
pub mod config;
pub mod cost;
pub mod keys;
pub mod naming;
pub mod neck;
pub mod preprocess;
pub mod resnet;
pub mod weights;

use crate::error::{Error, Result};
use arch::{Block, HEAD_OUT, STEM_OUT};
use config::{BackboneKind, Config};
use naming::ConvNames;
pub use naming::Naming;
pub use neck::{AtLocAttention, Baseline, Neck, Tokenizer, Transformer};
use resnet::ResNet;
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

/// EfficientNet-B0 (§3) under the naming its file uses.
#[derive(Clone, Debug)]
pub struct EfficientNet {
    pub naming: Naming,
    pub stem: ConvBn,
    pub blocks: Vec<MbConv>,
    pub head: ConvBn,
}

#[derive(Clone, Debug)]
pub enum Backbone {
    EfficientNet(EfficientNet),
    ResNet(ResNet),
}

#[derive(Clone, Debug)]
pub struct Model {
    pub config: Config,
    pub backbone: Backbone,
    /// The backbone's feature-map size (h, w) at the config's input size.
    pub feature_size: (usize, usize),
    /// What lies between the backbone and the pose heads.
    pub neck: Neck,
    /// One Linear, or Linear → GELU → Linear (`fc_xyz` and `fc_wpqr` for PoseNet and AtLoc).
    pub fc_position: Vec<Linear>,
    pub fc_rotation: Vec<Linear>,
    /// File keys nothing took.
    pub unused_keys: Vec<String>,
}

/// An input size whose grid has `tokens` cells, the grid's aspect as close to the config's
/// input as the factors of `tokens` allow (each side 32× its grid side: both backbones divide
/// by 32).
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
        .filter(|&(h, w)| c.tokens_for(h, w) == tokens)
}

impl Model {
    /// Tokens the transformer sees (0 without one).
    pub fn tokens(&self) -> usize {
        self.config
            .tokens_for(self.config.input_height, self.config.input_width)
    }

    /// The EfficientNet naming the file used; None for a ResNet (torchvision's names).
    pub fn naming(&self) -> Option<Naming> {
        match &self.backbone {
            Backbone::EfficientNet(e) => Some(e.naming),
            Backbone::ResNet(_) => None,
        }
    }

    pub fn efficientnet(&self) -> Option<&EfficientNet> {
        match &self.backbone {
            Backbone::EfficientNet(e) => Some(e),
            Backbone::ResNet(_) => None,
        }
    }

    /// The naming as `info` prints it.
    pub fn naming_name(&self) -> &'static str {
        self.naming().map_or("torchvision", Naming::name)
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
        m.feature_size = arch::feature_size(&m.config, height, width);
        let positions = m.tokens() * m.config.dim;
        if let Neck::Transformer(t) = &mut m.neck {
            t.pos_embedding = vec![0.0; positions];
        }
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
    conv_bn_named(store, &names.conv, &names.bn, out_ch, in_per_group, kernel)
}

pub(crate) fn conv_bn_named(
    store: &mut TensorStore,
    conv: &str,
    bn: &str,
    out_ch: usize,
    in_per_group: usize,
    kernel: usize,
) -> Result<ConvBn> {
    Ok(ConvBn {
        weight: store.take(
            &format!("{conv}.weight"),
            &[out_ch, in_per_group, kernel, kernel],
        )?,
        out_ch,
        in_per_group,
        kernel,
        bn: batch_norm(store, bn, out_ch)?,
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

pub(crate) fn linear(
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

pub(crate) fn layer_norm(store: &mut TensorStore, prefix: &str, dim: usize) -> Result<LayerNorm> {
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
    let inp = c.head_input();
    if c.head_hidden == 0 || c.architecture.is_baseline() {
        Ok(vec![linear(store, name, outputs, inp, true)?])
    } else {
        let [first, last] = keys::head_layers(name);
        Ok(vec![
            linear(store, &first, c.head_hidden, inp, true)?,
            linear(store, &last, outputs, c.head_hidden, true)?,
        ])
    }
}

impl Model {
    /// Reads and checks a weights file (§1–§3).
    pub fn load(path: &Path) -> Result<Model> {
        Model::with_its_config(TensorStore::open(path)?)
    }

    /// [`Model::load`] of a file's bytes (a browser reads no files), named `name` in errors.
    pub fn from_bytes(name: &Path, bytes: Vec<u8>) -> Result<Model> {
        Model::with_its_config(TensorStore::from_bytes(name, bytes)?)
    }

    /// The model of a store, by the config the store holds.
    fn with_its_config(mut store: TensorStore) -> Result<Model> {
        let config = store.config()?;
        Model::from_store(&mut store, config)
    }

    /// Builds from a store with a given config (the file's, or one a caller overrides).
    pub fn from_store(store: &mut TensorStore, config: Config) -> Result<Model> {
        let config = config.resolved();
        config.validate()?;
        let c = &config;
        // PoseNet and AtLoc name their ResNet `feature_extractor.`; MapNet's wrapper adds a
        // leading `mapnet.` to every key.
        let root = c.architecture.backbone_root();
        if c.architecture.is_baseline() && store.contains(&format!("mapnet.{root}conv1.weight")) {
            store.set_prefix("mapnet.");
        }
        let backbone = match c.backbone {
            BackboneKind::EfficientNetB0 => Backbone::EfficientNet(efficientnet(store)?),
            kind => Backbone::ResNet(resnet::load(store, root, kind)?),
        };
        let feature_size = arch::feature_size(c, c.input_height, c.input_width);
        let neck = neck::load(store, c, feature_size)?;
        let [pos_name, rot_name] = c.architecture.head_names();
        let fc_position = pose_head(store, pos_name, c, 3)?;
        let fc_rotation = pose_head(store, rot_name, c, c.rotation.outputs())?;
        let unused_keys = store.unused().into_iter().map(String::from).collect();
        Ok(Model {
            config,
            backbone,
            feature_size,
            neck,
            fc_position,
            fc_rotation,
            unused_keys,
        })
    }
}

/// EfficientNet-B0 under `backbone.`, in whichever of the three namings the file uses.
fn efficientnet(store: &mut TensorStore) -> Result<EfficientNet> {
    let naming = Naming::detect(store)?;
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
    Ok(EfficientNet {
        naming,
        stem,
        blocks,
        head,
    })
}
