//! EfficientNet-B0's fixed shape (§3), the conv arithmetic both backends share, and the
//! feature-map size of every backbone.

use crate::model::config::{Config, Padding};

/// One stage of B0: (expand, kernel, stride of the first block, out channels, repeats).
pub struct Stage {
    pub expand: usize,
    pub kernel: usize,
    pub stride: usize,
    pub out: usize,
    pub repeats: usize,
}

pub const STAGES: [Stage; 7] = [
    stage(1, 3, 1, 16, 1),
    stage(6, 3, 2, 24, 2),
    stage(6, 5, 2, 40, 2),
    stage(6, 3, 2, 80, 3),
    stage(6, 5, 1, 112, 3),
    stage(6, 5, 2, 192, 4),
    stage(6, 3, 1, 320, 1),
];

const fn stage(expand: usize, kernel: usize, stride: usize, out: usize, repeats: usize) -> Stage {
    Stage {
        expand,
        kernel,
        stride,
        out,
        repeats,
    }
}

pub const STEM_OUT: usize = 32;
pub const HEAD_OUT: usize = 1280;

/// One MBConv block with its channel counts resolved.
#[derive(Clone, Debug, PartialEq)]
pub struct Block {
    /// Stage index 0..7 and position inside the stage.
    pub stage: usize,
    pub index: usize,
    pub in_ch: usize,
    pub expanded: usize,
    pub out_ch: usize,
    pub kernel: usize,
    pub stride: usize,
    /// SE width: max(1, in_ch / 4).
    pub squeeze: usize,
}

impl Block {
    pub fn has_expand(&self) -> bool {
        self.expanded != self.in_ch
    }

    pub fn has_residual(&self) -> bool {
        self.stride == 1 && self.in_ch == self.out_ch
    }
}

/// The 16 blocks of B0 in order.
pub fn blocks() -> Vec<Block> {
    let mut out = Vec::new();
    let mut in_ch = STEM_OUT;
    for (s, st) in STAGES.iter().enumerate() {
        for j in 0..st.repeats {
            out.push(Block {
                stage: s,
                index: j,
                in_ch,
                expanded: in_ch * st.expand,
                out_ch: st.out,
                kernel: st.kernel,
                stride: if j == 0 { st.stride } else { 1 },
                squeeze: (in_ch / 4).max(1),
            });
            in_ch = st.out;
        }
    }
    out
}

/// Padding of one spatial axis: rows (or columns) added before and after, and the output size.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AxisPad {
    pub before: usize,
    pub after: usize,
    pub out: usize,
}

/// The conv arithmetic of §2 `padding` for one axis.
pub fn axis_pad(padding: Padding, input: usize, kernel: usize, stride: usize) -> AxisPad {
    let (before, after) = match padding {
        Padding::Symmetric => ((kernel - 1) / 2, (kernel - 1) / 2),
        Padding::TfSame => {
            let out = input.div_ceil(stride);
            let total = ((out - 1) * stride + kernel).saturating_sub(input);
            (total / 2, total - total / 2)
        }
    };
    let out = (input + before + after - kernel) / stride + 1;
    AxisPad { before, after, out }
}

/// Feature-map size (h, w) after the config's backbone for an input of `height`×`width`.
pub fn feature_size(c: &Config, height: usize, width: usize) -> (usize, usize) {
    match c.backbone.is_resnet() {
        true => crate::model::resnet::feature_size(height, width),
        false => b0_feature_size(c.padding, height, width),
    }
}

/// Feature-map size (h, w) after EfficientNet-B0.
pub fn b0_feature_size(padding: Padding, height: usize, width: usize) -> (usize, usize) {
    let mut h = axis_pad(padding, height, 3, 2).out;
    let mut w = axis_pad(padding, width, 3, 2).out;
    for b in blocks() {
        h = axis_pad(padding, h, b.kernel, b.stride).out;
        w = axis_pad(padding, w, b.kernel, b.stride).out;
    }
    (h, w)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn b0_has_sixteen_blocks_ending_at_320() {
        let b = blocks();
        assert_eq!(b.len(), 16);
        assert_eq!(b.last().unwrap().out_ch, 320);
        assert_eq!(b[1].in_ch, 16);
        assert_eq!(b[1].expanded, 96);
        assert_eq!(b[1].squeeze, 4);
    }

    #[test]
    fn default_input_gives_9_by_15_tokens() {
        assert_eq!(b0_feature_size(Padding::Symmetric, 270, 480), (9, 15));
        assert_eq!(b0_feature_size(Padding::Symmetric, 64, 96), (2, 3));
    }

    #[test]
    fn tf_same_pads_after() {
        let p = axis_pad(Padding::TfSame, 270, 3, 2);
        assert_eq!((p.before, p.after, p.out), (0, 1, 135));
        let p = axis_pad(Padding::TfSame, 135, 5, 2);
        assert_eq!((p.before, p.after, p.out), (2, 2, 68));
    }
}
