//! The model config of `../shared/spec/model.md` §2, read from the `thermalloc.config` metadata.

use crate::error::{Error, Result};
use serde_json::{Map, Value};

/// Backbone conv padding (§2 `padding`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Padding {
    /// (k-1)/2 on each side, as torchvision and timm.
    Symmetric,
    /// TF SAME: the odd extra row/column goes after (bottom/right).
    TfSame,
}

/// What the rotation head outputs (§2 `rotation`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Rotation {
    /// Four numbers (w, x, y, z).
    Quaternion,
    /// Three numbers v, exponentiated to a unit quaternion.
    LogQuaternion,
}

impl Rotation {
    pub fn outputs(self) -> usize {
        match self {
            Rotation::Quaternion => 4,
            Rotation::LogQuaternion => 3,
        }
    }
}

/// How 16-bit frames are brought to the 8-bit scale (§2 `raw_range`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum RawRange {
    /// The frame's own min..max.
    MinMax,
    /// A fixed [lo, hi].
    Fixed { lo: f32, hi: f32 },
}

/// Which of the paper's systems the file holds (§6 `architecture`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Architecture {
    /// §3 and its ablations (backbone and bridge vary).
    ThermalLoc,
    /// PoseNet as the MapNet authors build it (MapNet at inference).
    PoseNet,
    /// AtLoc, single image.
    AtLoc,
}

impl Architecture {
    pub const NAMES: [&str; 3] = ["thermalloc", "posenet", "atloc"];
    const ALL: [Architecture; 3] = [
        Architecture::ThermalLoc,
        Architecture::PoseNet,
        Architecture::AtLoc,
    ];

    pub fn name(self) -> &'static str {
        Self::NAMES[self as usize]
    }

    /// PoseNet and AtLoc: a ResNet, a feature Linear, `fc_xyz`/`fc_wpqr`.
    pub fn is_baseline(self) -> bool {
        self != Architecture::ThermalLoc
    }

    /// The prefix of the backbone's keys: PoseNet's and AtLoc's code call it `feature_extractor`.
    pub fn backbone_root(self) -> &'static str {
        match self.is_baseline() {
            true => "feature_extractor.",
            false => "backbone.",
        }
    }

    /// The keys of the position and rotation heads.
    pub fn head_names(self) -> [&'static str; 2] {
        match self.is_baseline() {
            true => ["fc_xyz", "fc_wpqr"],
            false => ["fc_position", "fc_rotation"],
        }
    }
}

/// The backbone CNN (§6 `backbone`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BackboneKind {
    EfficientNetB0,
    ResNet18,
    ResNet34,
}

impl BackboneKind {
    pub const NAMES: [&str; 3] = ["efficientnet_b0", "resnet18", "resnet34"];
    const ALL: [BackboneKind; 3] = [
        BackboneKind::EfficientNetB0,
        BackboneKind::ResNet18,
        BackboneKind::ResNet34,
    ];

    pub fn name(self) -> &'static str {
        Self::NAMES[self as usize]
    }

    pub fn is_resnet(self) -> bool {
        self != BackboneKind::EfficientNetB0
    }

    /// Channels of the feature map it gives.
    pub fn out_channels(self) -> usize {
        match self {
            BackboneKind::EfficientNetB0 => crate::model::arch::HEAD_OUT,
            _ => crate::model::resnet::OUT_CHANNELS,
        }
    }
}

/// How ThermalLoc's feature map becomes tokens (§6 `bridge`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Bridge {
    ShapeFirst,
    PatchFirst,
    Pooled,
    /// No transformer: the pooled features go to the heads.
    None,
}

impl Bridge {
    pub const NAMES: [&str; 4] = ["shape_first", "patch_first", "pooled", "none"];
    const ALL: [Bridge; 4] = [
        Bridge::ShapeFirst,
        Bridge::PatchFirst,
        Bridge::Pooled,
        Bridge::None,
    ];

    pub fn name(self) -> &'static str {
        Self::NAMES[self as usize]
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Config {
    pub architecture: Architecture,
    pub backbone: BackboneKind,
    pub bridge: Bridge,
    /// Patch height and width on the feature map (patch_first).
    pub patch_size: [usize; 2],
    /// Feature width of PoseNet and AtLoc.
    pub feat_dim: usize,
    pub input_height: usize,
    pub input_width: usize,
    pub padding: Padding,
    pub bn_eps: f32,
    pub dim: usize,
    pub depth: usize,
    pub heads: usize,
    pub dim_head: usize,
    pub mlp_dim: usize,
    pub head_hidden: usize,
    pub rotation: Rotation,
    pub position_mean: [f32; 3],
    pub position_std: [f32; 3],
    pub pixel_mean: [f32; 3],
    pub pixel_std: [f32; 3],
    pub raw_range: RawRange,
    pub contrast: f32,
    pub brightness: f32,
    pub sharpen: f32,
    pub sigma: f32,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            architecture: Architecture::ThermalLoc,
            backbone: BackboneKind::EfficientNetB0,
            bridge: Bridge::ShapeFirst,
            patch_size: [3, 3],
            feat_dim: 2048,
            input_height: 270,
            input_width: 480,
            padding: Padding::Symmetric,
            bn_eps: 1e-5,
            dim: 512,
            depth: 6,
            heads: 8,
            dim_head: 64,
            mlp_dim: 1024,
            head_hidden: 256,
            rotation: Rotation::Quaternion,
            position_mean: [0.0; 3],
            position_std: [1.0; 3],
            pixel_mean: [0.485, 0.456, 0.406],
            pixel_std: [0.229, 0.224, 0.225],
            raw_range: RawRange::MinMax,
            contrast: 1.0,
            brightness: 0.0,
            sharpen: 1.0,
            sigma: 1.0,
        }
    }
}

/// The largest input side accepted, so that buffer sizes stay within any adapter's reach.
pub const MAX_INPUT_SIDE: usize = 8192;

/// Every field name of §2, in the order the spec lists them.
pub const FIELDS: &[&str] = &[
    "input_height",
    "input_width",
    "padding",
    "bn_eps",
    "dim",
    "depth",
    "heads",
    "dim_head",
    "mlp_dim",
    "head_hidden",
    "rotation",
    "position_mean",
    "position_std",
    "pixel_mean",
    "pixel_std",
    "raw_range",
    "contrast",
    "brightness",
    "sharpen",
    "sigma",
];

/// The fields §6 adds (the paper's other systems).
pub const SYSTEM_FIELDS: &[&str] = &[
    "architecture",
    "backbone",
    "bridge",
    "patch_size",
    "feat_dim",
];

/// The value of a string field among `names`, as the matching entry of `values`.
fn named_choice<T: Copy>(name: &str, v: &Value, names: &[&str], values: &[T]) -> Result<T> {
    let s = choice(name, v, names)?;
    Ok(values[names.iter().position(|n| *n == s).unwrap_or(0)])
}

fn usize_field(name: &str, v: &Value, min: usize, max: usize) -> Result<usize> {
    let n = v
        .as_u64()
        .ok_or_else(|| Error::field(name, format!("expected a whole number, found {v}")))?;
    let n = usize::try_from(n).unwrap_or(usize::MAX);
    if n < min || n > max {
        return Err(Error::field(
            name,
            format!("{n} is out of range {min}..={max}"),
        ));
    }
    Ok(n)
}

fn f32_field(name: &str, v: &Value) -> Result<f32> {
    let x = v
        .as_f64()
        .ok_or_else(|| Error::field(name, format!("expected a number, found {v}")))?;
    let x = x as f32;
    if !x.is_finite() {
        return Err(Error::field(name, format!("{v} is not a finite f32")));
    }
    Ok(x)
}

fn vec3_field(name: &str, v: &Value) -> Result<[f32; 3]> {
    let items = v
        .as_array()
        .filter(|a| a.len() == 3)
        .ok_or_else(|| Error::field(name, format!("expected an array of 3 numbers, found {v}")))?;
    let mut out = [0.0; 3];
    for (o, item) in out.iter_mut().zip(items) {
        *o = f32_field(name, item)?;
    }
    Ok(out)
}

fn choice<'a>(name: &str, v: &'a Value, allowed: &[&str]) -> Result<&'a str> {
    match v.as_str() {
        Some(s) if allowed.contains(&s) => Ok(s),
        _ => Err(Error::field(
            name,
            format!("expected one of {allowed:?}, found {v}"),
        )),
    }
}

impl Config {
    /// Parses the `thermalloc.config` JSON text; missing fields take their defaults.
    pub fn from_json(text: &str) -> Result<Config> {
        let value: Value =
            serde_json::from_str(text).map_err(|e| Error::ConfigJson(e.to_string()))?;
        let map = value
            .as_object()
            .ok_or_else(|| Error::ConfigJson(format!("expected a JSON object, found {value}")))?;
        Config::from_map(map)
    }

    fn from_map(map: &Map<String, Value>) -> Result<Config> {
        let mut c = Config::default();
        let mut backbone_given = false;
        for (name, v) in map {
            let name = name.as_str();
            match name {
                "input_height" => c.input_height = usize_field(name, v, 1, MAX_INPUT_SIDE)?,
                "input_width" => c.input_width = usize_field(name, v, 1, MAX_INPUT_SIDE)?,
                "padding" => {
                    c.padding = match choice(name, v, &["symmetric", "tf_same"])? {
                        "symmetric" => Padding::Symmetric,
                        _ => Padding::TfSame,
                    }
                }
                "bn_eps" => c.bn_eps = f32_field(name, v)?,
                "dim" => c.dim = usize_field(name, v, 1, 65536)?,
                "depth" => c.depth = usize_field(name, v, 1, 1024)?,
                "heads" => c.heads = usize_field(name, v, 1, 1024)?,
                "dim_head" => c.dim_head = usize_field(name, v, 1, 65536)?,
                "mlp_dim" => c.mlp_dim = usize_field(name, v, 1, 1 << 20)?,
                "head_hidden" => c.head_hidden = usize_field(name, v, 0, 1 << 20)?,
                "rotation" => {
                    c.rotation = match choice(name, v, &["quaternion", "log_quaternion"])? {
                        "quaternion" => Rotation::Quaternion,
                        _ => Rotation::LogQuaternion,
                    }
                }
                "position_mean" => c.position_mean = vec3_field(name, v)?,
                "position_std" => c.position_std = vec3_field(name, v)?,
                "pixel_mean" => c.pixel_mean = vec3_field(name, v)?,
                "pixel_std" => c.pixel_std = vec3_field(name, v)?,
                "raw_range" => {
                    c.raw_range = if v.as_str() == Some("minmax") {
                        RawRange::MinMax
                    } else {
                        let pair = v.as_array().filter(|a| a.len() == 2).ok_or_else(|| {
                            Error::field(
                                name,
                                format!("expected \"minmax\" or [lo, hi], found {v}"),
                            )
                        })?;
                        RawRange::Fixed {
                            lo: f32_field(name, &pair[0])?,
                            hi: f32_field(name, &pair[1])?,
                        }
                    }
                }
                "contrast" => c.contrast = f32_field(name, v)?,
                "brightness" => c.brightness = f32_field(name, v)?,
                "sharpen" => c.sharpen = f32_field(name, v)?,
                "sigma" => c.sigma = f32_field(name, v)?,
                "architecture" => {
                    c.architecture =
                        named_choice(name, v, &Architecture::NAMES, &Architecture::ALL)?
                }
                "backbone" => {
                    backbone_given = true;
                    c.backbone = named_choice(name, v, &BackboneKind::NAMES, &BackboneKind::ALL)?
                }
                "bridge" => c.bridge = named_choice(name, v, &Bridge::NAMES, &Bridge::ALL)?,
                "patch_size" => {
                    let pair = v.as_array().filter(|a| a.len() == 2).ok_or_else(|| {
                        Error::field(name, format!("expected [height, width], found {v}"))
                    })?;
                    c.patch_size = [
                        usize_field(name, &pair[0], 1, MAX_INPUT_SIDE)?,
                        usize_field(name, &pair[1], 1, MAX_INPUT_SIDE)?,
                    ];
                }
                "feat_dim" => c.feat_dim = usize_field(name, v, 1, 1 << 20)?,
                _ => {
                    return Err(Error::field(
                        name,
                        format!(
                            "unknown field; the known fields are {FIELDS:?} and §6's \
                             {SYSTEM_FIELDS:?}"
                        ),
                    ))
                }
            }
        }
        if !backbone_given && c.architecture.is_baseline() {
            c.backbone = BackboneKind::ResNet34;
        }
        let c = c.resolved();
        c.validate()?;
        Ok(c)
    }

    /// The config as the chosen system reads it: PoseNet and AtLoc give a log quaternion
    /// whatever `rotation` says (§6), as their code does.
    pub fn resolved(mut self) -> Config {
        if self.architecture.is_baseline() {
            self.rotation = Rotation::LogQuaternion;
        }
        self
    }

    /// Checks the relations between fields that a single field's parse cannot see.
    pub fn validate(&self) -> Result<()> {
        if self.bn_eps <= 0.0 {
            return Err(Error::field(
                "bn_eps",
                format!("{} must be > 0", self.bn_eps),
            ));
        }
        if self.sigma <= 0.0 {
            return Err(Error::field("sigma", format!("{} must be > 0", self.sigma)));
        }
        if self.sharpen < 0.0 {
            return Err(Error::field(
                "sharpen",
                format!("{} must be >= 0", self.sharpen),
            ));
        }
        if self.pixel_std.iter().any(|&s| s <= 0.0) {
            return Err(Error::field(
                "pixel_std",
                format!("{:?}: every entry must be > 0", self.pixel_std),
            ));
        }
        if let RawRange::Fixed { lo, hi } = self.raw_range {
            if lo > hi {
                return Err(Error::field(
                    "raw_range",
                    format!("[{lo}, {hi}]: lo must not exceed hi"),
                ));
            }
        }
        if self.architecture.is_baseline() && !self.backbone.is_resnet() {
            return Err(Error::field(
                "backbone",
                format!(
                    "{} runs on a ResNet (resnet18 or resnet34), not {}",
                    self.architecture.name(),
                    self.backbone.name()
                ),
            ));
        }
        if self.backbone.is_resnet() && self.padding != Padding::Symmetric {
            return Err(Error::field(
                "padding",
                format!(
                    "\"tf_same\" does not apply to a ResNet backbone ({}): it pads \"symmetric\"",
                    self.backbone.name()
                ),
            ));
        }
        if self.architecture == Architecture::AtLoc && !self.feat_dim.is_multiple_of(8) {
            return Err(Error::field(
                "feat_dim",
                format!(
                    "{} is not a multiple of 8, as AtLoc's attention needs",
                    self.feat_dim
                ),
            ));
        }
        if self.runs_transformer() && self.bridge == Bridge::PatchFirst {
            let (h, w) =
                crate::model::arch::feature_size(self, self.input_height, self.input_width);
            let [p1, p2] = self.patch_size;
            if !h.is_multiple_of(p1) || !w.is_multiple_of(p2) {
                return Err(Error::field(
                    "patch_size",
                    format!(
                        "[{p1}, {p2}] does not divide the {h}×{w} feature map of a {}×{} input",
                        self.input_height, self.input_width
                    ),
                ));
            }
        }
        if self.sigma > 64.0 {
            return Err(Error::field(
                "sigma",
                format!("{} is above the supported 64", self.sigma),
            ));
        }
        Ok(())
    }

    /// Whether the model has the transformer of §3 (ThermalLoc with a bridge other than none).
    pub fn runs_transformer(&self) -> bool {
        self.architecture == Architecture::ThermalLoc && self.bridge != Bridge::None
    }

    /// Tokens the transformer sees for an input of this size (0 without a transformer).
    pub fn tokens_for(&self, height: usize, width: usize) -> usize {
        let (h, w) = crate::model::arch::feature_size(self, height, width);
        match (self.runs_transformer(), self.bridge) {
            (false, _) => 0,
            (_, Bridge::PatchFirst) => (h / self.patch_size[0]) * (w / self.patch_size[1]),
            (_, Bridge::Pooled) => 1,
            _ => h * w,
        }
    }

    /// Width of the vector the pose heads read.
    pub fn head_input(&self) -> usize {
        match (self.architecture.is_baseline(), self.runs_transformer()) {
            (true, _) => self.feat_dim,
            (false, true) => self.dim,
            (false, false) => self.backbone.out_channels(),
        }
    }

    /// Inner width of attention, heads·dim_head.
    pub fn inner(&self) -> usize {
        self.heads * self.dim_head
    }

    /// Whether `to_out` exists (vit-pytorch drops it for one head of full width).
    pub fn has_to_out(&self) -> bool {
        !(self.heads == 1 && self.dim_head == self.dim)
    }

    /// Gaussian radius ceil(3σ) of §4.
    pub fn blur_radius(&self) -> usize {
        (3.0 * self.sigma as f64).ceil() as usize
    }

    /// The config as the JSON object that `thermalloc.config` holds.
    pub fn to_json(&self) -> String {
        // f32 fields in their shortest decimal form (0.229, not 0.2290000021457672).
        let short = |x: f32| -> f64 { x.to_string().parse().unwrap_or(x as f64) };
        let short3 = |v: [f32; 3]| v.map(short);
        let raw_range = match self.raw_range {
            RawRange::MinMax => Value::from("minmax"),
            RawRange::Fixed { lo, hi } => Value::from(vec![short(lo), short(hi)]),
        };
        serde_json::json!({
            "architecture": self.architecture.name(),
            "backbone": self.backbone.name(),
            "bridge": self.bridge.name(),
            "patch_size": self.patch_size,
            "feat_dim": self.feat_dim,
            "input_height": self.input_height,
            "input_width": self.input_width,
            "padding": match self.padding { Padding::Symmetric => "symmetric", Padding::TfSame => "tf_same" },
            "bn_eps": short(self.bn_eps),
            "dim": self.dim,
            "depth": self.depth,
            "heads": self.heads,
            "dim_head": self.dim_head,
            "mlp_dim": self.mlp_dim,
            "head_hidden": self.head_hidden,
            "rotation": match self.rotation { Rotation::Quaternion => "quaternion", Rotation::LogQuaternion => "log_quaternion" },
            "position_mean": short3(self.position_mean),
            "position_std": short3(self.position_std),
            "pixel_mean": short3(self.pixel_mean),
            "pixel_std": short3(self.pixel_std),
            "raw_range": raw_range,
            "contrast": short(self.contrast),
            "brightness": short(self.brightness),
            "sharpen": short(self.sharpen),
            "sigma": short(self.sigma),
        })
        .to_string()
    }
}
