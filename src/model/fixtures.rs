//! Deterministic fixtures: random weights of any config (§3 and §6's systems) written as a PyTorch
//! `state_dict` would be (any backbone naming), and synthetic thermal frames.

use crate::data::test_frames::{synthetic_frame, FIXTURE_FRAMES};
use crate::error::{Error, Result};
use crate::model::arch::{self, HEAD_OUT, STEM_OUT};
use crate::model::config::{Architecture, BackboneKind, Bridge, Config};
use crate::model::keys;
use crate::model::resnet::{self, BasicBlock, ResNet};
use crate::model::weights::CONFIG_KEY;
use crate::model::{
    AtLocAttention, Backbone, Baseline, BatchNorm, ConvBn, EfficientNet, LayerNorm, Linear, MbConv,
    Model, Naming, Neck, Tokenizer, Transformer, TransformerLayer,
};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use safetensors::Dtype;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// The small config the tests and the bundled fixture use: 64×96 input (a 2×3 token grid)
/// and a narrow transformer, with every preprocessing step switched on.
pub fn tiny_config() -> Config {
    Config {
        input_height: 64,
        input_width: 96,
        dim: 32,
        depth: 2,
        heads: 2,
        dim_head: 16,
        mlp_dim: 64,
        head_hidden: 16,
        position_mean: [10.0, -5.0, 2.0],
        position_std: [50.0, 30.0, 5.0],
        contrast: 1.2,
        brightness: -10.0,
        sharpen: 1.0,
        sigma: 1.0,
        ..Config::default()
    }
}

struct Init {
    rng: Pcg64,
}

impl Init {
    fn uniform(&mut self, n: usize, lo: f32, hi: f32) -> Vec<f32> {
        (0..n).map(|_| self.rng.random_range(lo..hi)).collect()
    }

    fn symmetric(&mut self, n: usize, bound: f32) -> Vec<f32> {
        self.uniform(n, -bound, bound)
    }

    /// Variance-preserving uniform conv weights times `gain`, and a plausible BN.
    fn conv_bn(&mut self, out_ch: usize, in_per_group: usize, kernel: usize, gain: f32) -> ConvBn {
        let fan_in = (in_per_group * kernel * kernel) as f32;
        ConvBn {
            weight: self.symmetric(
                out_ch * in_per_group * kernel * kernel,
                gain * (3.0 / fan_in).sqrt(),
            ),
            out_ch,
            in_per_group,
            kernel,
            bn: BatchNorm {
                weight: self.uniform(out_ch, 0.8, 1.2),
                bias: self.symmetric(out_ch, 0.1),
                running_mean: self.symmetric(out_ch, 0.1),
                running_var: self.uniform(out_ch, 0.5, 1.5),
            },
        }
    }

    /// PyTorch's default Linear init: U(±1/√in) for weight and bias.
    fn linear(&mut self, out: usize, inp: usize, bias: bool) -> Linear {
        let bound = 1.0 / (inp as f32).sqrt();
        Linear {
            weight: self.symmetric(out * inp, bound),
            bias: bias.then(|| self.symmetric(out, bound)),
            out_features: out,
            in_features: inp,
        }
    }

    fn layer_norm(&mut self, dim: usize) -> LayerNorm {
        LayerNorm {
            weight: self.uniform(dim, 0.8, 1.2),
            bias: self.symmetric(dim, 0.1),
        }
    }
}

/// A model of this config (any §6 system) with random weights, the same for the same seed.
pub fn random_model(config: &Config, seed: u64) -> Model {
    let mut r = Init {
        rng: Pcg64::seed_from_u64(seed),
    };
    let c = &config.clone().resolved();
    let backbone = match c.backbone {
        BackboneKind::EfficientNetB0 => Backbone::EfficientNet(random_efficientnet(&mut r)),
        kind => Backbone::ResNet(random_resnet(&mut r, kind)),
    };
    let feature_size = arch::feature_size(c, c.input_height, c.input_width);
    let channels = c.backbone.out_channels();
    let neck = if c.architecture.is_baseline() {
        let d = c.feat_dim;
        let attention = (c.architecture == Architecture::AtLoc).then(|| AtLocAttention {
            g: r.linear(d / 8, d, true),
            theta: r.linear(d / 8, d, true),
            phi: r.linear(d / 8, d, true),
            w: r.linear(d, d / 8, true),
        });
        Neck::Baseline(Baseline {
            fc: r.linear(d, channels, true),
            attention,
        })
    } else if c.runs_transformer() {
        // Layers drawn before the bridge, as the first fixtures were (their bytes stay put).
        let inner = c.inner();
        let layers = (0..c.depth)
            .map(|_| TransformerLayer {
                attn_norm: r.layer_norm(c.dim),
                to_qkv: r.linear(3 * inner, c.dim, false),
                to_out: c.has_to_out().then(|| r.linear(c.dim, inner, true)),
                ff_norm: r.layer_norm(c.dim),
                ff1: r.linear(c.mlp_dim, c.dim, true),
                ff2: r.linear(c.dim, c.mlp_dim, true),
            })
            .collect();
        let tokenizer = match c.bridge {
            Bridge::PatchFirst => {
                let width = c.patch_size[0] * c.patch_size[1] * channels;
                Tokenizer::PatchFirst {
                    norm_in: r.layer_norm(width),
                    linear: r.linear(c.dim, width, true),
                    norm_out: r.layer_norm(c.dim),
                }
            }
            Bridge::Pooled => Tokenizer::Pooled(r.linear(c.dim, channels, true)),
            _ => Tokenizer::ShapeFirst(r.linear(c.dim, channels, true)),
        };
        let n = c.tokens_for(c.input_height, c.input_width);
        let pos_embedding = r.symmetric(n * c.dim, 0.5);
        Neck::Transformer(Transformer {
            tokenizer,
            pos_embedding,
            layers,
            final_norm: r.layer_norm(c.dim),
        })
    } else {
        Neck::NoBridge
    };
    let inp = c.head_input();
    let head_layers = |r: &mut Init, outputs: usize| {
        if c.head_hidden == 0 || c.architecture.is_baseline() {
            vec![r.linear(outputs, inp, true)]
        } else {
            vec![
                r.linear(c.head_hidden, inp, true),
                r.linear(outputs, c.head_hidden, true),
            ]
        }
    };
    Model {
        config: c.clone(),
        backbone,
        feature_size,
        neck,
        fc_position: head_layers(&mut r, 3),
        fc_rotation: head_layers(&mut r, c.rotation.outputs()),
        unused_keys: Vec::new(),
    }
}

fn random_efficientnet(r: &mut Init) -> EfficientNet {
    let stem = r.conv_bn(STEM_OUT, 3, 3, 1.0);
    let blocks = arch::blocks()
        .into_iter()
        .map(|s| {
            let mut se_expand = r.linear(s.expanded, s.squeeze, true);
            // Gates around 0.7, as a trained SE has, rather than around 0.5.
            se_expand.bias = Some(r.uniform(s.expanded, 0.5, 1.5));
            MbConv {
                expand: s
                    .has_expand()
                    .then(|| r.conv_bn(s.expanded, s.in_ch, 1, 1.5)),
                depthwise: r.conv_bn(s.expanded, 1, s.kernel, 1.5),
                se_reduce: r.linear(s.squeeze, s.expanded, true),
                se_expand,
                project: r.conv_bn(s.out_ch, s.expanded, 1, 1.0),
                spec: s,
            }
        })
        .collect();
    EfficientNet {
        naming: Naming::Torchvision,
        stem,
        blocks,
        head: r.conv_bn(HEAD_OUT, 320, 1, 1.5),
    }
}

fn random_resnet(r: &mut Init, kind: BackboneKind) -> ResNet {
    let stem = r.conv_bn(resnet::STEM_OUT, 3, resnet::STEM_KERNEL, 1.0);
    let blocks = resnet::specs(kind)
        .into_iter()
        .map(|s| BasicBlock {
            conv1: r.conv_bn(s.out_ch, s.in_ch, 3, 1.5),
            // The residual branch kept smaller than the shortcut, so 16 blocks stay bounded.
            conv2: r.conv_bn(s.out_ch, s.out_ch, 3, 0.5),
            downsample: s
                .has_downsample()
                .then(|| r.conv_bn(s.out_ch, s.in_ch, 1, 1.0)),
            spec: s,
        })
        .collect();
    ResNet { kind, stem, blocks }
}

/// A named tensor of a state_dict.
pub type Entry = (String, Vec<usize>, Vec<f32>);

fn push_conv_bn(out: &mut Vec<Entry>, conv: &str, bn: &str, cb: &ConvBn) {
    out.push((
        format!("{conv}.weight"),
        vec![cb.out_ch, cb.in_per_group, cb.kernel, cb.kernel],
        cb.weight.clone(),
    ));
    let n = cb.out_ch;
    out.push((format!("{bn}.weight"), vec![n], cb.bn.weight.clone()));
    out.push((format!("{bn}.bias"), vec![n], cb.bn.bias.clone()));
    out.push((
        format!("{bn}.running_mean"),
        vec![n],
        cb.bn.running_mean.clone(),
    ));
    out.push((
        format!("{bn}.running_var"),
        vec![n],
        cb.bn.running_var.clone(),
    ));
}

fn push_linear(out: &mut Vec<Entry>, name: &str, l: &Linear, conv1x1: bool) {
    let mut shape = vec![l.out_features, l.in_features];
    if conv1x1 {
        shape.extend([1, 1]);
    }
    out.push((format!("{name}.weight"), shape, l.weight.clone()));
    if let Some(b) = &l.bias {
        out.push((format!("{name}.bias"), vec![l.out_features], b.clone()));
    }
}

fn push_layer_norm(out: &mut Vec<Entry>, name: &str, ln: &LayerNorm) {
    out.push((
        format!("{name}.weight"),
        vec![ln.weight.len()],
        ln.weight.clone(),
    ));
    out.push((format!("{name}.bias"), vec![ln.bias.len()], ln.bias.clone()));
}

/// The model as the `state_dict` of its PyTorch module (§3, §6), an EfficientNet backbone named
/// as `naming`.
pub fn state_dict(m: &Model, naming: Naming) -> Vec<Entry> {
    let c = &m.config;
    let mut out = Vec::new();
    let root = c.architecture.backbone_root();
    match &m.backbone {
        Backbone::EfficientNet(e) => push_efficientnet(&mut out, e, naming),
        Backbone::ResNet(net) => {
            let (conv, bn) = resnet::stem_names(root);
            push_conv_bn(&mut out, &conv, &bn, &net.stem);
            for b in &net.blocks {
                let [c1, c2, ds] = resnet::conv_names(&b.spec, root);
                push_conv_bn(&mut out, &c1.0, &c1.1, &b.conv1);
                push_conv_bn(&mut out, &c2.0, &c2.1, &b.conv2);
                if let Some(d) = &b.downsample {
                    push_conv_bn(&mut out, &ds.0, &ds.1, d);
                }
            }
        }
    }
    match &m.neck {
        Neck::Transformer(t) => push_transformer(&mut out, c, t),
        Neck::NoBridge => {}
        Neck::Baseline(b) => {
            push_linear(&mut out, keys::FEATURE_FC, &b.fc, false);
            if let Some(a) = &b.attention {
                for (key, l) in keys::ATLOC_ATTENTION
                    .into_iter()
                    .zip([&a.g, &a.theta, &a.phi, &a.w])
                {
                    push_linear(&mut out, key, l, false);
                }
            }
        }
    }
    let names = c.architecture.head_names();
    for (name, layers) in names.into_iter().zip([&m.fc_position, &m.fc_rotation]) {
        match layers.as_slice() {
            [one] => push_linear(&mut out, name, one, false),
            [first, last] => {
                let [first_key, last_key] = keys::head_layers(name);
                push_linear(&mut out, &first_key, first, false);
                push_linear(&mut out, &last_key, last, false);
            }
            _ => unreachable!("a pose head has one or two Linears"),
        }
    }
    out
}

fn push_efficientnet(out: &mut Vec<Entry>, e: &EfficientNet, naming: Naming) {
    let stem = naming.stem();
    push_conv_bn(out, &stem.conv, &stem.bn, &e.stem);
    for (i, b) in e.blocks.iter().enumerate() {
        let (expand, dw, proj, se) = naming.block(&b.spec, i);
        if let (Some(n), Some(cb)) = (expand, &b.expand) {
            push_conv_bn(out, &n.conv, &n.bn, cb);
        }
        push_conv_bn(out, &dw.conv, &dw.bn, &b.depthwise);
        push_linear(out, &se[0], &b.se_reduce, true);
        push_linear(out, &se[1], &b.se_expand, true);
        push_conv_bn(out, &proj.conv, &proj.bn, &b.project);
    }
    let head = naming.head();
    push_conv_bn(out, &head.conv, &head.bn, &e.head);
}

fn push_transformer(out: &mut Vec<Entry>, c: &Config, t: &Transformer) {
    match &t.tokenizer {
        Tokenizer::ShapeFirst(l) | Tokenizer::Pooled(l) => push_linear(out, keys::EMBED, l, false),
        Tokenizer::PatchFirst {
            norm_in,
            linear,
            norm_out,
        } => {
            let [norm_in_key, embed_key, norm_out_key] = keys::PATCH_EMBEDDING;
            push_layer_norm(out, norm_in_key, norm_in);
            push_linear(out, embed_key, linear, false);
            push_layer_norm(out, norm_out_key, norm_out);
        }
    }
    let n = t.pos_embedding.len() / c.dim;
    out.push((
        keys::POS_EMBEDDING.into(),
        vec![1, n, c.dim],
        t.pos_embedding.clone(),
    ));
    for (i, l) in t.layers.iter().enumerate() {
        let k = keys::LayerKeys::of(i);
        push_layer_norm(out, &k.attn_norm, &l.attn_norm);
        push_linear(out, &k.to_qkv, &l.to_qkv, false);
        if let Some(o) = &l.to_out {
            push_linear(out, &k.to_out, o, false);
        }
        push_layer_norm(out, &k.ff_norm, &l.ff_norm);
        push_linear(out, &k.ff1, &l.ff1, false);
        push_linear(out, &k.ff2, &l.ff2, false);
    }
    push_layer_norm(out, keys::FINAL_NORM, &t.final_norm);
}

/// Writes f32 tensors to safetensors, with the config as `thermalloc.config` when given.
pub fn save(path: &Path, tensors: &[Entry], config: Option<&Config>) -> Result<()> {
    save_with_metadata(
        path,
        tensors,
        config.map(Config::to_json).as_deref(),
        Dtype::F32,
    )
}

/// The bytes of f32 values stored as `dtype` (F32, F16 or BF16), little-endian.
pub fn encode(values: &[f32], dtype: Dtype) -> Vec<u8> {
    match dtype {
        Dtype::F16 => values
            .iter()
            .flat_map(|&v| half::f16::from_f32(v).to_le_bytes())
            .collect(),
        Dtype::BF16 => values
            .iter()
            .flat_map(|&v| half::bf16::from_f32(v).to_le_bytes())
            .collect(),
        _ => values.iter().flat_map(|v| v.to_le_bytes()).collect(),
    }
}

/// As `save`, with any `thermalloc.config` text (malformed ones too, for tests) and the
/// tensors stored as `dtype` (F32, F16 or BF16).
pub fn save_with_metadata(
    path: &Path,
    tensors: &[Entry],
    config_json: Option<&str>,
    dtype: Dtype,
) -> Result<()> {
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(k, s, d)| (k.clone(), s.clone(), encode(d, dtype)))
        .collect();
    save_raw(
        path,
        bytes
            .iter()
            .map(|(k, s, b)| (k.as_str(), dtype, s.clone(), b.as_slice())),
        config_json,
    )
}

/// Writes tensors given as raw bytes of any dtype.
pub fn save_raw<'a>(
    path: &Path,
    tensors: impl IntoIterator<Item = (&'a str, Dtype, Vec<usize>, &'a [u8])>,
    config_json: Option<&str>,
) -> Result<()> {
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = tensors
        .into_iter()
        .map(|(k, dtype, s, b)| {
            let view = safetensors::tensor::TensorView::new(dtype, s, b)
                .map_err(|e| Error::Invalid(format!("tensor {k}: {e}")))?;
            Ok((k.to_string(), view))
        })
        .collect::<Result<_>>()?;
    let meta = config_json.map(|c| HashMap::from([(CONFIG_KEY.to_string(), c.to_string())]));
    let bytes = safetensors::serialize(views, meta).map_err(|e| Error::WeightsFile {
        path: path.to_path_buf(),
        msg: format!("cannot serialise: {e}"),
    })?;
    crate::data::files::write_atomically(path, &bytes)
}

pub const TINY_SEED: u64 = 20261212;

/// Writes `tiny.safetensors` and the frames into `dir`, and `default.safetensors` (the
/// contract's default config, ~70 MB) when asked.
pub fn write_fixtures(dir: &Path, with_default: bool) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let mut written = Vec::new();
    let tiny = tiny_config();
    let path = dir.join("tiny.safetensors");
    save(
        &path,
        &state_dict(&random_model(&tiny, TINY_SEED), Naming::Torchvision),
        Some(&tiny),
    )?;
    written.push(path);
    let frames = dir.join("frames");
    std::fs::create_dir_all(&frames).map_err(|e| Error::io(&frames, e))?;
    for &(name, w, h, sixteen, seed) in FIXTURE_FRAMES {
        let path = frames.join(name);
        synthetic_frame(w, h, sixteen, seed).save(&path)?;
        written.push(path);
    }
    if with_default {
        let c = Config::default();
        let path = dir.join("default.safetensors");
        save(
            &path,
            &state_dict(&random_model(&c, TINY_SEED + 1), Naming::Torchvision),
            Some(&c),
        )?;
        written.push(path);
    }
    Ok(written)
}
