//! The three backbone namings a checkpoint may use (torchvision, timm, efficientnet_pytorch),
//! told apart by their keys.

use super::arch::Block;
use super::weights::TensorStore;
use crate::error::{Error, Result};

/// Which EfficientNet implementation named the backbone's tensors.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Naming {
    Torchvision,
    Timm,
    EfficientNetPytorch,
}

/// The names of one conv+BN pair.
pub struct ConvNames {
    pub conv: String,
    pub bn: String,
}

impl Naming {
    /// The stem key that tells each naming apart.
    fn marker(self) -> &'static str {
        match self {
            Naming::Torchvision => "backbone.features.0.0.weight",
            Naming::Timm => "backbone.conv_stem.weight",
            Naming::EfficientNetPytorch => "backbone._conv_stem.weight",
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Naming::Torchvision => "torchvision",
            Naming::Timm => "timm",
            Naming::EfficientNetPytorch => "efficientnet_pytorch",
        }
    }

    pub(crate) fn detect(store: &TensorStore) -> Result<Naming> {
        let all = [
            Naming::Torchvision,
            Naming::Timm,
            Naming::EfficientNetPytorch,
        ];
        let found: Vec<Naming> = all
            .into_iter()
            .filter(|n| store.contains(n.marker()))
            .collect();
        match found.as_slice() {
            [one] => Ok(*one),
            [] => Err(Error::WeightsFile {
                path: store.path.clone(),
                msg: format!(
                    "no EfficientNet-B0 backbone found: expected one of the keys {:?}",
                    all.map(Naming::marker)
                ),
            }),
            many => Err(Error::WeightsFile {
                path: store.path.clone(),
                msg: format!(
                    "the backbone mixes namings {:?}: keep exactly one",
                    many.iter().map(|n| n.name()).collect::<Vec<_>>()
                ),
            }),
        }
    }

    pub fn stem(self) -> ConvNames {
        let (conv, bn) = match self {
            Naming::Torchvision => ("features.0.0", "features.0.1"),
            Naming::Timm => ("conv_stem", "bn1"),
            Naming::EfficientNetPytorch => ("_conv_stem", "_bn0"),
        };
        ConvNames {
            conv: format!("backbone.{conv}"),
            bn: format!("backbone.{bn}"),
        }
    }

    pub fn head(self) -> ConvNames {
        let (conv, bn) = match self {
            Naming::Torchvision => ("features.8.0", "features.8.1"),
            Naming::Timm => ("conv_head", "bn2"),
            Naming::EfficientNetPytorch => ("_conv_head", "_bn1"),
        };
        ConvNames {
            conv: format!("backbone.{conv}"),
            bn: format!("backbone.{bn}"),
        }
    }

    /// Names of a block's (expand, depthwise, project) conv+BN pairs and its SE (reduce, expand).
    pub fn block(
        self,
        b: &Block,
        flat_index: usize,
    ) -> (Option<ConvNames>, ConvNames, ConvNames, [String; 2]) {
        let pair = |conv: String, bn: String| ConvNames { conv, bn };
        match self {
            Naming::Torchvision => {
                let p = format!("backbone.features.{}.{}.block", b.stage + 1, b.index);
                let off = usize::from(b.has_expand());
                let expand = b
                    .has_expand()
                    .then(|| pair(format!("{p}.0.0"), format!("{p}.0.1")));
                (
                    expand,
                    pair(format!("{p}.{off}.0"), format!("{p}.{off}.1")),
                    pair(format!("{p}.{}.0", off + 2), format!("{p}.{}.1", off + 2)),
                    [
                        format!("{p}.{}.fc1", off + 1),
                        format!("{p}.{}.fc2", off + 1),
                    ],
                )
            }
            Naming::Timm => {
                let p = format!("backbone.blocks.{}.{}", b.stage, b.index);
                let se = [format!("{p}.se.conv_reduce"), format!("{p}.se.conv_expand")];
                if b.has_expand() {
                    (
                        Some(pair(format!("{p}.conv_pw"), format!("{p}.bn1"))),
                        pair(format!("{p}.conv_dw"), format!("{p}.bn2")),
                        pair(format!("{p}.conv_pwl"), format!("{p}.bn3")),
                        se,
                    )
                } else {
                    (
                        None,
                        pair(format!("{p}.conv_dw"), format!("{p}.bn1")),
                        pair(format!("{p}.conv_pw"), format!("{p}.bn2")),
                        se,
                    )
                }
            }
            Naming::EfficientNetPytorch => {
                let p = format!("backbone._blocks.{flat_index}");
                let expand = b
                    .has_expand()
                    .then(|| pair(format!("{p}._expand_conv"), format!("{p}._bn0")));
                (
                    expand,
                    pair(format!("{p}._depthwise_conv"), format!("{p}._bn1")),
                    pair(format!("{p}._project_conv"), format!("{p}._bn2")),
                    [format!("{p}._se_reduce"), format!("{p}._se_expand")],
                )
            }
        }
    }
}
