//! The `state_dict` keys of the necks and the pose heads (§3, §6) in one place: the loader
//! reads them and the fixtures write them. The backbones' keys, which depend on the naming,
//! are `naming.rs`'s (EfficientNet) and `resnet.rs`'s.

/// The Shape-First (and pooled) bridge's token Linear.
pub const EMBED: &str = "embed";
/// Patch-First's LayerNorm → Linear → LayerNorm (vit-pytorch's `to_patch_embedding` indices).
pub const PATCH_EMBEDDING: [&str; 3] = [
    "to_patch_embedding.1",
    "to_patch_embedding.2",
    "to_patch_embedding.3",
];
pub const POS_EMBEDDING: &str = "pos_embedding";
pub const FINAL_NORM: &str = "transformer.norm";
/// PoseNet's and AtLoc's feature Linear.
pub const FEATURE_FC: &str = "feature_extractor.fc";
/// AtLoc's non-local attention: g, theta, phi, W.
pub const ATLOC_ATTENTION: [&str; 4] = ["att.g", "att.theta", "att.phi", "att.W"];

/// The keys of transformer layer `i`, as vit-pytorch's module tree names them.
pub struct LayerKeys {
    pub attn_norm: String,
    pub to_qkv: String,
    pub to_out: String,
    pub ff_norm: String,
    pub ff1: String,
    pub ff2: String,
}

impl LayerKeys {
    pub fn of(i: usize) -> LayerKeys {
        let key = |rest: &str| format!("transformer.layers.{i}.{rest}");
        LayerKeys {
            attn_norm: key("0.norm"),
            to_qkv: key("0.to_qkv"),
            to_out: key("0.to_out.0"),
            ff_norm: key("1.net.0"),
            ff1: key("1.net.1"),
            ff2: key("1.net.4"),
        }
    }
}

/// A pose head of Linear → GELU → Linear: its Linears' keys (`nn.Sequential` indices 0, 2).
pub fn head_layers(name: &str) -> [String; 2] {
    [format!("{name}.0"), format!("{name}.2")]
}
