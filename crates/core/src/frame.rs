//! Thermal frames as values: single-channel 8- or 16-bit pixels, row-major (the data crate
//! decodes them from files). What the bit depth means is §4 of the contract: 8-bit values are on the 8-bit scale
//! as they are; 16-bit values (raw counts, e.g. 14-bit in 16) go through `raw_range`.

use crate::error::{Error, Result};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use std::path::Path;

/// The largest frame side accepted; larger frames are refused, not resized.
pub const MAX_FRAME_SIDE: usize = 16384;

/// The most pixels a frame may have, unless told otherwise (`max_pixels` on every surface):
/// 4096 × 4096, 32 MiB at 16 bits, 50 times a 640×512 thermal frame. A frame file's header is
/// checked against it before a pixel is allocated.
pub const DEFAULT_MAX_PIXELS: usize = 4096 * 4096;

/// A frame of `width × height` checked against a pixel budget.
pub fn check_budget(origin: &Path, width: usize, height: usize, max_pixels: usize) -> Result<()> {
    match width.saturating_mul(height) > max_pixels {
        true => Err(Error::FrameTooLarge {
            path: origin.to_path_buf(),
            width,
            height,
            max_pixels,
        }),
        false => Ok(()),
    }
}

#[derive(Clone, Debug, PartialEq)]
pub enum Pixels {
    Eight(Vec<u8>),
    Sixteen(Vec<u16>),
}

/// One thermal frame, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    pub width: usize,
    pub height: usize,
    pub pixels: Pixels,
}

/// What is wrong with a frame of `width × height` given `len` pixels, if anything.
fn size_problem(width: usize, height: usize, len: usize) -> Option<String> {
    if width == 0 || height == 0 {
        return Some(format!("{width}×{height} has no pixels"));
    }
    if width > MAX_FRAME_SIDE || height > MAX_FRAME_SIDE {
        return Some(format!(
            "{width}×{height} exceeds the {MAX_FRAME_SIDE}-pixel side limit"
        ));
    }
    (len != width * height).then(|| format!("{len} pixels given for a {width}×{height} frame"))
}

/// A frame's size checked, its errors naming the file it came from.
pub fn check_size(origin: &Path, width: usize, height: usize, len: usize) -> Result<()> {
    match size_problem(width, height, len) {
        Some(msg) => Err(Error::Frame {
            path: origin.to_path_buf(),
            msg,
        }),
        None => Ok(()),
    }
}

/// A frame's size checked where it comes from no file (a buffer, a decoded message): the
/// caller's error names where it came from.
fn check_buffer(width: usize, height: usize, len: usize) -> Result<()> {
    match size_problem(width, height, len) {
        Some(msg) => Err(Error::Invalid(format!("a frame of {msg}"))),
        None => Ok(()),
    }
}

/// The `width × height` pixels of a strided buffer, contiguous.
fn rows<T: Copy>(pixels: &[T], width: usize, height: usize, stride: usize) -> Result<Vec<T>> {
    let bad = |msg: String| Error::Invalid(format!("a frame's buffer: {msg}"));
    if stride < width {
        return Err(bad(format!(
            "row stride {stride} is below the width {width}"
        )));
    }
    let need = match height {
        0 => 0,
        h => (h - 1) * stride + width,
    };
    if pixels.len() < need {
        return Err(bad(format!(
            "{} pixels given; {height} rows of {width} with stride {stride} need {need}",
            pixels.len()
        )));
    }
    if stride == width {
        return Ok(pixels[..need].to_vec());
    }
    let mut out = Vec::with_capacity(width * height);
    for y in 0..height {
        out.extend_from_slice(&pixels[y * stride..][..width]);
    }
    Ok(out)
}

impl Frame {
    pub fn from_u8(width: usize, height: usize, pixels: Vec<u8>) -> Result<Frame> {
        check_buffer(width, height, pixels.len())?;
        Ok(Frame {
            width,
            height,
            pixels: Pixels::Eight(pixels),
        })
    }

    pub fn from_u16(width: usize, height: usize, pixels: Vec<u16>) -> Result<Frame> {
        check_buffer(width, height, pixels.len())?;
        Ok(Frame {
            width,
            height,
            pixels: Pixels::Sixteen(pixels),
        })
    }

    /// A frame copied once from a borrowed buffer (a camera callback's): `height` rows of
    /// `width` pixels, each row `stride` pixels after the one before.
    pub fn from_u16_rows(
        pixels: &[u16],
        width: usize,
        height: usize,
        stride: usize,
    ) -> Result<Frame> {
        Frame::from_u16(width, height, rows(pixels, width, height, stride)?)
    }

    /// As [`Frame::from_u16_rows`], for 8-bit pixels.
    pub fn from_u8_rows(
        pixels: &[u8],
        width: usize,
        height: usize,
        stride: usize,
    ) -> Result<Frame> {
        Frame::from_u8(width, height, rows(pixels, width, height, stride)?)
    }

    pub fn pixel_count(&self) -> usize {
        self.width * self.height
    }

    pub fn is_sixteen_bit(&self) -> bool {
        matches!(self.pixels, Pixels::Sixteen(_))
    }

    /// The raw values as f32 (exact for 8 and 16 bits).
    pub fn values_f32(&self) -> impl Iterator<Item = f32> + '_ {
        let (eight, sixteen): (&[u8], &[u16]) = match &self.pixels {
            Pixels::Eight(p) => (p, &[]),
            Pixels::Sixteen(p) => (&[], p),
        };
        eight
            .iter()
            .map(|&v| v as f32)
            .chain(sixteen.iter().map(|&v| v as f32))
    }
}

/// A synthetic thermal frame: a sky-to-ground gradient, warm blobs, sensor noise and column
/// non-uniformity; 16-bit frames hold 14-bit values.
pub fn synthetic_frame(width: usize, height: usize, sixteen_bit: bool, seed: u64) -> Frame {
    let mut rng = Pcg64::seed_from_u64(seed);
    let blobs: Vec<(f32, f32, f32, f32)> = (0..6)
        .map(|_| {
            (
                rng.random_range(0.0..width as f32),
                rng.random_range(0.0..height as f32),
                rng.random_range(2.0..(width.max(height) as f32 / 4.0).max(3.0)),
                rng.random_range(0.2..0.6),
            )
        })
        .collect();
    let columns: Vec<f32> = (0..width).map(|_| rng.random_range(-0.02..0.02)).collect();
    let mut values = Vec::with_capacity(width * height);
    for y in 0..height {
        for (x, column) in columns.iter().enumerate() {
            let mut v = 0.2 + 0.3 * y as f32 / height as f32 + column;
            for &(bx, by, r, heat) in &blobs {
                let d2 = ((x as f32 - bx).powi(2) + (y as f32 - by).powi(2)) / (r * r);
                v += heat * (-d2).exp();
            }
            v += rng.random_range(-0.02..0.02);
            values.push(v.clamp(0.0, 1.0));
        }
    }
    if sixteen_bit {
        let px = values
            .iter()
            .map(|v| (4000.0 + v * 8000.0) as u16)
            .collect();
        Frame::from_u16(width, height, px).expect("a valid size")
    } else {
        let px = values.iter().map(|v| (v * 255.0) as u8).collect();
        Frame::from_u8(width, height, px).expect("a valid size")
    }
}
