//! Thermal frames: single-channel 8- or 16-bit images, decoded from PNG or given as pixels.

use crate::error::{Error, Result};
use std::path::{Path, PathBuf};

/// The largest frame side accepted; larger frames are refused, not resized.
pub const MAX_FRAME_SIDE: usize = 16384;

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

fn check_size(origin: &Path, width: usize, height: usize, len: usize) -> Result<()> {
    let bad = |msg: String| Error::Frame {
        path: origin.to_path_buf(),
        msg,
    };
    if width == 0 || height == 0 {
        return Err(bad(format!("{width}×{height} has no pixels")));
    }
    if width > MAX_FRAME_SIDE || height > MAX_FRAME_SIDE {
        return Err(bad(format!(
            "{width}×{height} exceeds the {MAX_FRAME_SIDE}-pixel side limit"
        )));
    }
    if len != width * height {
        return Err(bad(format!(
            "{len} pixels given for a {width}×{height} frame"
        )));
    }
    Ok(())
}

impl Frame {
    pub fn from_u8(width: usize, height: usize, pixels: Vec<u8>) -> Result<Frame> {
        check_size(Path::new("<memory>"), width, height, pixels.len())?;
        Ok(Frame {
            width,
            height,
            pixels: Pixels::Eight(pixels),
        })
    }

    pub fn from_u16(width: usize, height: usize, pixels: Vec<u16>) -> Result<Frame> {
        check_size(Path::new("<memory>"), width, height, pixels.len())?;
        Ok(Frame {
            width,
            height,
            pixels: Pixels::Sixteen(pixels),
        })
    }

    /// Decodes a single-channel 8- or 16-bit PNG.
    pub fn load(path: &Path) -> Result<Frame> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Frame::decode(&bytes, path)
    }

    /// Decodes PNG bytes; `origin` names them in errors.
    pub fn decode(bytes: &[u8], origin: &Path) -> Result<Frame> {
        let path = origin;
        let bad = |msg: String| Error::Frame {
            path: path.to_path_buf(),
            msg,
        };
        let mut reader = image::ImageReader::new(std::io::Cursor::new(bytes))
            .with_guessed_format()
            .map_err(|e| Error::io(path, e))?;
        let mut limits = image::Limits::default();
        limits.max_image_width = Some(MAX_FRAME_SIDE as u32);
        limits.max_image_height = Some(MAX_FRAME_SIDE as u32);
        reader.limits(limits);
        let img = reader
            .decode()
            .map_err(|e| bad(format!("cannot decode as PNG: {e}")))?;
        let (width, height) = (img.width() as usize, img.height() as usize);
        let frame = match img {
            image::DynamicImage::ImageLuma8(b) => Frame {
                width,
                height,
                pixels: Pixels::Eight(b.into_raw()),
            },
            image::DynamicImage::ImageLuma16(b) => Frame {
                width,
                height,
                pixels: Pixels::Sixteen(b.into_raw()),
            },
            other => {
                return Err(bad(format!(
                    "expected a single-channel (grayscale) 8- or 16-bit PNG, found {:?}",
                    other.color()
                )))
            }
        };
        check_size(path, width, height, width * height)?;
        Ok(frame)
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

    /// Writes the frame as a PNG of its own bit depth.
    pub fn save_png(&self, path: &Path) -> Result<()> {
        let (w, h) = (self.width as u32, self.height as u32);
        let result = match &self.pixels {
            Pixels::Eight(p) => image::GrayImage::from_raw(w, h, p.clone()).map(|i| i.save(path)),
            Pixels::Sixteen(p) => {
                image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w, h, p.clone())
                    .map(|i| i.save(path))
            }
        };
        match result {
            Some(Ok(())) => Ok(()),
            Some(Err(e)) => Err(Error::Frame {
                path: path.to_path_buf(),
                msg: format!("cannot write PNG: {e}"),
            }),
            None => unreachable!("Frame constructors check the pixel count"),
        }
    }
}

/// The PNG files a list of frame paths and directories names, directories expanded in name order.
pub fn collect_frame_paths(inputs: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for input in inputs {
        if input.is_dir() {
            let mut found: Vec<PathBuf> = std::fs::read_dir(input)
                .map_err(|e| Error::io(input, e))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|x| x.eq_ignore_ascii_case("png")))
                .collect();
            found.sort();
            if found.is_empty() {
                return Err(Error::Frame {
                    path: input.clone(),
                    msg: "directory holds no .png frames".into(),
                });
            }
            out.extend(found);
        } else {
            out.push(input.clone());
        }
    }
    Ok(out)
}
