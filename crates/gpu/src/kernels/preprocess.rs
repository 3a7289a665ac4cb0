//! `shaders/preprocess.wgsl`: §4 on the GPU for a batch of frames of any sizes, one entry
//! point per step.

use super::{bytes, f32_bytes, params, Batch, Interface, KernelOp, ParamsLayout};
use crate::spec::{Access, Grid, PipelineSpec, Shader};
use thermalloc_core::model::config::{Config, RawRange};

pub static SHADER: Shader = Shader {
    name: "preprocess",
    parts: &[include_str!("../../shaders/preprocess.wgsl")],
};

/// Where one frame lies in the raw buffer (an element of the frames storage buffer).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable, PartialEq)]
pub struct FrameInfo {
    pub width: u32,
    pub height: u32,
    pub offset: u32,
    pub sixteen_bit: u32,
}

params! {
    PreParams {
        out_height: u32,
        out_width: u32,
        radius: u32,
        minmax: u32,
        fixed_lo: f32,
        fixed_hi: f32,
        contrast: f32,
        brightness: f32,
        sharpen: f32,
        _pad0: u32,
        _pad1: u32,
        _pad2: u32,
        pixel_mean: [f32; 4],
        pixel_std: [f32; 4],
    }
}

impl PreParams {
    /// The preprocessing params of a config.
    pub fn of(c: &Config) -> PreParams {
        let (minmax, lo, hi) = match c.raw_range {
            RawRange::MinMax => (1, 0.0, 0.0),
            RawRange::Fixed { lo, hi } => (0, lo, hi),
        };
        let (m, s) = (c.pixel_mean, c.pixel_std);
        PreParams {
            out_height: c.input_height as u32,
            out_width: c.input_width as u32,
            radius: c.blur_radius() as u32,
            minmax,
            fixed_lo: lo,
            fixed_hi: hi,
            contrast: c.contrast,
            brightness: c.brightness,
            sharpen: c.sharpen,
            pixel_mean: [m[0], m[1], m[2], 0.0],
            pixel_std: [s[0], s[1], s[2], 1.0],
            ..Default::default()
        }
    }
}

/// The steps, each an entry point.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PreStage {
    /// frames, raw → ranges (each 16-bit frame's min and max).
    FrameRange,
    /// frames, raw, ranges → pre (steps 1 and 2).
    ScaleContrast,
    /// frames, pre, taps → tmp (step 3, rows).
    BlurRows,
    /// frames, tmp, taps → pre in place (step 3, columns and the sharpening).
    BlurColsSharpen,
    /// frames, pre → input NHWC [B, H, W, 3] (steps 4 and 5).
    ResizeNormalize,
}

impl PreStage {
    pub const ALL: [PreStage; 5] = [
        PreStage::FrameRange,
        PreStage::ScaleContrast,
        PreStage::BlurRows,
        PreStage::BlurColsSharpen,
        PreStage::ResizeNormalize,
    ];
}

#[derive(Clone, Debug, PartialEq)]
pub struct PreOp {
    pub p: PreParams,
    pub stage: PreStage,
}

impl KernelOp for PreOp {
    fn family(&self) -> &'static str {
        "preprocess"
    }

    fn always_f32(&self) -> bool {
        true
    }

    fn variant(&self) -> &'static str {
        self.pipeline().entry
    }

    fn pipeline(&self) -> PipelineSpec {
        use Access::*;
        let (entry, bindings): (_, &'static [(u32, Access)]) = match self.stage {
            PreStage::FrameRange => ("frame_range", &[(1, Read), (2, Read), (3, ReadWrite)]),
            PreStage::ScaleContrast => (
                "scale_contrast",
                &[(1, Read), (2, Read), (4, Read), (5, ReadWrite)],
            ),
            PreStage::BlurRows => (
                "blur_rows",
                &[(1, Read), (6, Read), (9, Read), (7, ReadWrite)],
            ),
            PreStage::BlurColsSharpen => (
                "blur_cols_sharpen",
                &[(1, Read), (8, Read), (9, Read), (5, ReadWrite)],
            ),
            PreStage::ResizeNormalize => {
                ("resize_normalize", &[(1, Read), (6, Read), (10, ReadWrite)])
            }
        };
        PipelineSpec::plain(&SHADER, entry, bindings)
    }

    fn uniform(&self, _batch: Batch) -> Vec<u8> {
        bytes(&self.p)
    }

    fn grid(&self, batch: Batch) -> Grid {
        let frames = batch.images;
        match self.stage {
            PreStage::FrameRange => Grid::WorkgroupPerFrame(frames),
            PreStage::ResizeNormalize => Grid::PerFrame {
                invocations: self.p.out_height * self.p.out_width,
                frames,
            },
            _ => Grid::PerFrame {
                invocations: batch.max_pixels,
                frames,
            },
        }
    }

    fn bytes_as_f32(&self, batch: Batch) -> u64 {
        let raw = (batch.images * batch.max_pixels) as u64;
        f32_bytes(match self.stage {
            PreStage::FrameRange => raw,
            PreStage::ScaleContrast | PreStage::BlurRows | PreStage::BlurColsSharpen => 2 * raw,
            PreStage::ResizeNormalize => {
                raw + 3 * (batch.images * self.p.out_height * self.p.out_width) as u64
            }
        })
    }
}

pub fn catalogue() -> Vec<Interface> {
    PreStage::ALL
        .iter()
        .map(|&stage| Interface {
            spec: PreOp {
                p: PreParams::default(),
                stage,
            }
            .pipeline(),
            params: ParamsLayout::of::<PreParams>(),
        })
        .collect()
}
