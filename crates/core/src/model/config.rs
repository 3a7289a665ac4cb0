//! The model config of `../shared/spec/model.md` §2, read from the `thermalloc.config` metadata.

use crate::error::{Error, Result};
use serde::de::Error as _;
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use serde_json::{Map, Value};

/// A config enum whose JSON form is one of its names: the enum, `NAMES`, `name()`, and serde
/// both ways (a name it lacks is an error listing them).
macro_rules! named {
    ($(#[$m:meta])* pub enum $E:ident { $($(#[$vm:meta])* $V:ident = $n:literal,)+ }) => {
        $(#[$m])*
        #[derive(Clone, Copy, Debug, PartialEq, Eq)]
        pub enum $E {
            $($(#[$vm])* $V,)+
        }

        impl $E {
            pub const NAMES: &[&str] = &[$($n),+];
            const ALL: &[$E] = &[$($E::$V),+];

            pub fn name(self) -> &'static str {
                Self::NAMES[self as usize]
            }
        }

        impl Serialize for $E {
            fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
                s.serialize_str(self.name())
            }
        }

        impl<'de> Deserialize<'de> for $E {
            fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
                let v = Value::deserialize(d)?;
                match v.as_str().and_then(|s| Self::NAMES.iter().position(|n| *n == s)) {
                    Some(i) => Ok(Self::ALL[i]),
                    None => Err(D::Error::custom(format!(
                        "expected one of {:?}, found {v}",
                        Self::NAMES
                    ))),
                }
            }
        }
    };
}

named! {
    /// Backbone conv padding (§2 `padding`).
    pub enum Padding {
        /// (k-1)/2 on each side, as torchvision and timm.
        Symmetric = "symmetric",
        /// TF SAME: the odd extra row/column goes after (bottom/right).
        TfSame = "tf_same",
    }
}

named! {
    /// What the rotation head outputs (§2 `rotation`).
    pub enum Rotation {
        /// Four numbers (w, x, y, z).
        Quaternion = "quaternion",
        /// Three numbers v, exponentiated to a unit quaternion.
        LogQuaternion = "log_quaternion",
    }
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

impl Serialize for RawRange {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        match *self {
            RawRange::MinMax => s.serialize_str("minmax"),
            RawRange::Fixed { lo, hi } => [lo, hi].serialize(s),
        }
    }
}

impl<'de> Deserialize<'de> for RawRange {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let v = Value::deserialize(d)?;
        if v.as_str() == Some("minmax") {
            return Ok(RawRange::MinMax);
        }
        match v.as_array().map(Vec::as_slice) {
            Some([lo, hi]) => Ok(RawRange::Fixed {
                lo: field::finite_value(lo).map_err(D::Error::custom)?,
                hi: field::finite_value(hi).map_err(D::Error::custom)?,
            }),
            _ => Err(D::Error::custom(format!(
                "expected \"minmax\" or [lo, hi], found {v}"
            ))),
        }
    }
}

named! {
    /// Which of the paper's systems the file holds (§6 `architecture`).
    pub enum Architecture {
        /// §3 and its ablations (backbone and bridge vary).
        ThermalLoc = "thermalloc",
        /// PoseNet as the MapNet authors build it (MapNet at inference).
        PoseNet = "posenet",
        /// AtLoc, single image.
        AtLoc = "atloc",
    }
}

impl Architecture {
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

named! {
    /// The backbone CNN (§6 `backbone`).
    pub enum BackboneKind {
        EfficientNetB0 = "efficientnet_b0",
        ResNet18 = "resnet18",
        ResNet34 = "resnet34",
    }
}

impl BackboneKind {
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

named! {
    /// How ThermalLoc's feature map becomes tokens (§6 `bridge`).
    pub enum Bridge {
        ShapeFirst = "shape_first",
        PatchFirst = "patch_first",
        Pooled = "pooled",
        /// No transformer: the pooled features go to the heads.
        None = "none",
    }
}

/// §2's fields and §6's, in one place: serde reads and writes them (missing fields take their
/// defaults, unknown ones are errors), each field's own checks named beside it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    pub architecture: Architecture,
    pub backbone: BackboneKind,
    pub bridge: Bridge,
    /// Patch height and width on the feature map (patch_first).
    #[serde(deserialize_with = "field::patch")]
    pub patch_size: [usize; 2],
    /// Feature width of PoseNet and AtLoc.
    #[serde(deserialize_with = "field::whole::<_, 1, { 1 << 20 }>")]
    pub feat_dim: usize,
    #[serde(deserialize_with = "field::whole::<_, 1, MAX_INPUT_SIDE>")]
    pub input_height: usize,
    #[serde(deserialize_with = "field::whole::<_, 1, MAX_INPUT_SIDE>")]
    pub input_width: usize,
    pub padding: Padding,
    #[serde(deserialize_with = "field::finite")]
    pub bn_eps: f32,
    #[serde(deserialize_with = "field::whole::<_, 1, 65536>")]
    pub dim: usize,
    #[serde(deserialize_with = "field::whole::<_, 1, 1024>")]
    pub depth: usize,
    #[serde(deserialize_with = "field::whole::<_, 1, 1024>")]
    pub heads: usize,
    #[serde(deserialize_with = "field::whole::<_, 1, 65536>")]
    pub dim_head: usize,
    #[serde(deserialize_with = "field::whole::<_, 1, { 1 << 20 }>")]
    pub mlp_dim: usize,
    #[serde(deserialize_with = "field::whole::<_, 0, { 1 << 20 }>")]
    pub head_hidden: usize,
    pub rotation: Rotation,
    #[serde(deserialize_with = "field::finite3")]
    pub position_mean: [f32; 3],
    #[serde(deserialize_with = "field::finite3")]
    pub position_std: [f32; 3],
    #[serde(deserialize_with = "field::finite3")]
    pub pixel_mean: [f32; 3],
    #[serde(deserialize_with = "field::finite3")]
    pub pixel_std: [f32; 3],
    pub raw_range: RawRange,
    #[serde(deserialize_with = "field::finite")]
    pub contrast: f32,
    #[serde(deserialize_with = "field::finite")]
    pub brightness: f32,
    #[serde(deserialize_with = "field::finite")]
    pub sharpen: f32,
    #[serde(deserialize_with = "field::finite")]
    pub sigma: f32,
}

/// The checks of one field that its Rust type cannot say, in the words the errors use.
mod field {
    use super::MAX_INPUT_SIDE;
    use serde::de::Error as _;
    use serde::{Deserialize, Deserializer};
    use serde_json::Value;

    fn whole_value(v: &Value, min: usize, max: usize) -> Result<usize, String> {
        let n = v
            .as_u64()
            .ok_or_else(|| format!("expected a whole number, found {v}"))?;
        let n = usize::try_from(n).unwrap_or(usize::MAX);
        if n < min || n > max {
            return Err(format!("{n} is out of range {min}..={max}"));
        }
        Ok(n)
    }

    pub fn finite_value(v: &Value) -> Result<f32, String> {
        let x = v
            .as_f64()
            .ok_or_else(|| format!("expected a number, found {v}"))? as f32;
        match x.is_finite() {
            true => Ok(x),
            false => Err(format!("{v} is not a finite f32")),
        }
    }

    pub fn whole<'de, D: Deserializer<'de>, const MIN: usize, const MAX: usize>(
        d: D,
    ) -> Result<usize, D::Error> {
        whole_value(&Value::deserialize(d)?, MIN, MAX).map_err(D::Error::custom)
    }

    pub fn finite<'de, D: Deserializer<'de>>(d: D) -> Result<f32, D::Error> {
        finite_value(&Value::deserialize(d)?).map_err(D::Error::custom)
    }

    pub fn finite3<'de, D: Deserializer<'de>>(d: D) -> Result<[f32; 3], D::Error> {
        let v = Value::deserialize(d)?;
        match v.as_array().map(Vec::as_slice) {
            Some([a, b, c]) => {
                let x = |v| finite_value(v).map_err(D::Error::custom);
                Ok([x(a)?, x(b)?, x(c)?])
            }
            _ => Err(D::Error::custom(format!(
                "expected an array of 3 numbers, found {v}"
            ))),
        }
    }

    pub fn patch<'de, D: Deserializer<'de>>(d: D) -> Result<[usize; 2], D::Error> {
        let v = Value::deserialize(d)?;
        match v.as_array().map(Vec::as_slice) {
            Some([h, w]) => {
                let side = |x| whole_value(x, 1, MAX_INPUT_SIDE).map_err(D::Error::custom);
                Ok([side(h)?, side(w)?])
            }
            _ => Err(D::Error::custom(format!(
                "expected [height, width], found {v}"
            ))),
        }
    }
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
        // Each field on its own first, so that an error names the field it is about.
        for (name, v) in map {
            let alone = Value::Object(Map::from_iter([(name.clone(), v.clone())]));
            if let Err(e) = Config::deserialize(alone) {
                let why = match FIELDS.iter().chain(SYSTEM_FIELDS).any(|f| f == name) {
                    true => e.to_string(),
                    false => format!(
                        "unknown field; the known fields are {FIELDS:?} and §6's \
                         {SYSTEM_FIELDS:?}"
                    ),
                };
                return Err(Error::field(name, why));
            }
        }
        let mut c = Config::deserialize(Value::Object(map.clone()))
            .map_err(|e| Error::ConfigJson(e.to_string()))?;
        if !map.contains_key("backbone") && c.architecture.is_baseline() {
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

    /// The config as the JSON object that `thermalloc.config` holds: every field, in name order,
    /// f32 values in their shortest decimal form (0.229, not 0.2290000021457672).
    pub fn to_json(&self) -> String {
        // serde_json writes an f32 in its shortest form; read back as a map, the keys sort.
        let text = serde_json::to_string(self).expect("a config serialises");
        let sorted: Value = serde_json::from_str(&text).expect("valid JSON");
        sorted.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The lists `info` prints the fields in are the fields serde reads and writes.
    #[test]
    fn the_field_lists_are_the_serialised_fields() {
        let value: Value = serde_json::from_str(&Config::default().to_json()).unwrap();
        let mut written: Vec<&str> = value
            .as_object()
            .unwrap()
            .keys()
            .map(|k| k.as_str())
            .collect();
        let mut listed: Vec<&str> = FIELDS.iter().chain(SYSTEM_FIELDS).copied().collect();
        written.sort();
        listed.sort();
        assert_eq!(written, listed);
    }

    /// A config of every kind of field read back from its JSON is itself.
    #[test]
    fn a_config_round_trips_through_its_json() {
        let c = Config {
            architecture: Architecture::ThermalLoc,
            backbone: BackboneKind::EfficientNetB0,
            bridge: Bridge::Pooled,
            patch_size: [2, 5],
            feat_dim: 64,
            input_height: 77,
            input_width: 101,
            padding: Padding::TfSame,
            bn_eps: 1e-3,
            rotation: Rotation::LogQuaternion,
            position_mean: [1.5, -2.25, 0.1],
            pixel_std: [0.229, 0.224, 0.225],
            raw_range: RawRange::Fixed {
                lo: 4500.5,
                hi: 11000.0,
            },
            contrast: 1.2,
            brightness: -10.0,
            sharpen: 0.0,
            ..Config::default()
        };
        let text = c.to_json();
        assert!(text.contains("\"pixel_std\":[0.229,0.224,0.225]"), "{text}");
        assert!(text.contains("\"raw_range\":[4500.5,11000.0]"), "{text}");
        assert_eq!(Config::from_json(&text).unwrap(), c);
    }
}
