//! torchvision's ResNet-18/34 without `avgpool` and `fc` (§6): its fixed shape and its weights,
//! `conv1`, `bn1`, `layerL.i.{conv1,bn1,conv2,bn2}`, `layerL.0.downsample.{0,1}`.

use super::config::BackboneKind;
use super::weights::TensorStore;
use super::{conv_bn_named, ConvBn};
use crate::error::Result;

pub const STEM_OUT: usize = 64;
pub const STEM_KERNEL: usize = 7;
pub const OUT_CHANNELS: usize = 512;
const WIDTHS: [usize; 4] = [64, 128, 256, 512];

/// One BasicBlock's place and shape: layer 1..=4, index inside it.
#[derive(Clone, Debug, PartialEq)]
pub struct BasicSpec {
    pub layer: usize,
    pub index: usize,
    pub in_ch: usize,
    pub out_ch: usize,
    pub stride: usize,
}

impl BasicSpec {
    /// Whether the shortcut goes through `downsample` (the shape changes).
    pub fn has_downsample(&self) -> bool {
        self.stride != 1 || self.in_ch != self.out_ch
    }

    pub fn prefix(&self, root: &str) -> String {
        format!("{root}layer{}.{}", self.layer, self.index)
    }
}

/// The BasicBlocks of a ResNet in order.
pub fn specs(kind: BackboneKind) -> Vec<BasicSpec> {
    let repeats = match kind {
        BackboneKind::ResNet18 => [2, 2, 2, 2],
        _ => [3, 4, 6, 3],
    };
    let mut out = Vec::new();
    let mut in_ch = STEM_OUT;
    for (l, (&width, &n)) in WIDTHS.iter().zip(&repeats).enumerate() {
        for index in 0..n {
            out.push(BasicSpec {
                layer: l + 1,
                index,
                in_ch,
                out_ch: width,
                stride: if index == 0 && l > 0 { 2 } else { 1 },
            });
            in_ch = width;
        }
    }
    out
}

/// Output size of a conv or pool on one axis with symmetric padding.
pub fn conv_out(input: usize, kernel: usize, stride: usize, pad: usize) -> usize {
    (input + 2 * pad).saturating_sub(kernel) / stride + 1
}

/// The stem conv 7×7/2 pad 3, then the max-pool 3×3/2 pad 1.
pub fn stem_sizes(side: usize) -> (usize, usize) {
    let conv = conv_out(side, STEM_KERNEL, 2, 3);
    (conv, conv_out(conv, 3, 2, 1))
}

/// Feature-map size after the stem, the pool and layers 2–4's stride-2 convs.
pub fn feature_size(height: usize, width: usize) -> (usize, usize) {
    let side = |s: usize| (0..3).fold(stem_sizes(s).1, |n, _| conv_out(n, 3, 2, 1));
    (side(height), side(width))
}

#[derive(Clone, Debug)]
pub struct BasicBlock {
    pub spec: BasicSpec,
    pub conv1: ConvBn,
    pub conv2: ConvBn,
    pub downsample: Option<ConvBn>,
}

#[derive(Clone, Debug)]
pub struct ResNet {
    pub kind: BackboneKind,
    pub stem: ConvBn,
    pub blocks: Vec<BasicBlock>,
}

/// Keys of a block's conv+BN pairs under `root` ("backbone." or "feature_extractor."): conv1,
/// conv2 and the downsample (used when it has one).
pub fn conv_names(spec: &BasicSpec, root: &str) -> [(String, String); 3] {
    let p = spec.prefix(root);
    [
        (format!("{p}.conv1"), format!("{p}.bn1")),
        (format!("{p}.conv2"), format!("{p}.bn2")),
        (format!("{p}.downsample.0"), format!("{p}.downsample.1")),
    ]
}

/// Keys of the stem's conv and BN under `root`.
pub fn stem_names(root: &str) -> (String, String) {
    (format!("{root}conv1"), format!("{root}bn1"))
}

pub fn load(store: &mut TensorStore, root: &str, kind: BackboneKind) -> Result<ResNet> {
    let (conv, bn) = stem_names(root);
    let stem = conv_bn_named(store, &conv, &bn, STEM_OUT, 3, STEM_KERNEL)?;
    let mut blocks = Vec::new();
    for spec in specs(kind) {
        let [c1, c2, ds] = conv_names(&spec, root);
        blocks.push(BasicBlock {
            conv1: conv_bn_named(store, &c1.0, &c1.1, spec.out_ch, spec.in_ch, 3)?,
            conv2: conv_bn_named(store, &c2.0, &c2.1, spec.out_ch, spec.out_ch, 3)?,
            downsample: match spec.has_downsample() {
                true => Some(conv_bn_named(
                    store,
                    &ds.0,
                    &ds.1,
                    spec.out_ch,
                    spec.in_ch,
                    1,
                )?),
                false => None,
            },
            spec,
        });
    }
    Ok(ResNet { kind, stem, blocks })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resnets_have_their_block_counts_and_a_9_by_15_map() {
        assert_eq!(specs(BackboneKind::ResNet18).len(), 8);
        assert_eq!(specs(BackboneKind::ResNet34).len(), 16);
        let downsampled: Vec<_> = specs(BackboneKind::ResNet34)
            .into_iter()
            .filter(BasicSpec::has_downsample)
            .map(|s| (s.layer, s.index))
            .collect();
        assert_eq!(downsampled, [(2, 0), (3, 0), (4, 0)]);
        assert_eq!(feature_size(270, 480), (9, 15));
        assert_eq!(stem_sizes(270), (135, 68));
    }
}
