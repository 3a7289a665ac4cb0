//! Thermal frames: single-channel 8- or 16-bit images, decoded from PNG or TIFF or given as
//! pixels. What the bit depth means is §4 of the contract: 8-bit values are on the 8-bit scale
//! as they are; 16-bit values (raw counts, e.g. 14-bit in 16) go through `raw_range`.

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

/// The `width × height` pixels of a strided buffer, contiguous.
fn rows<T: Copy>(pixels: &[T], width: usize, height: usize, stride: usize) -> Result<Vec<T>> {
    let bad = |msg: String| Error::Frame {
        path: PathBuf::from("<memory>"),
        msg,
    };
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

    /// Decodes a single-channel 8- or 16-bit PNG or TIFF.
    /// Decodes a frame file: PNG or TIFF, or a FLIR `.fff`; `rec.seq#3` is frame 3 of a FLIR
    /// recording (as [`collect_frame_paths`] names them).
    pub fn load(path: &Path) -> Result<Frame> {
        if crate::data::bag::split_frame_path(path).is_some() {
            return crate::data::bag::load_frame(path);
        }
        if let Some((file, index)) = crate::data::flir::split_frame_path(path) {
            return crate::data::flir::load_frame(&file, index);
        }
        if crate::data::flir::is_flir_file(path) {
            return crate::data::flir::load_single(path);
        }
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Frame::decode(&bytes, path)
    }

    /// Decodes PNG or TIFF bytes (told apart by their signature); `origin` names them in errors.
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
            .map_err(|e| bad(format!("cannot decode as PNG or TIFF: {e}")))?;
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
                    "expected a single-channel (grayscale) 8- or 16-bit PNG or TIFF, found {:?}",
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

    /// Writes the frame at its own bit depth, as TIFF where the path ends in `.tif` or
    /// `.tiff`, else as PNG; encoded in memory and written atomically, so a failed write leaves
    /// any earlier file at `path` as it was.
    pub fn save(&self, path: &Path) -> Result<()> {
        let format = if is_tiff(path) {
            image::ImageFormat::Tiff
        } else {
            image::ImageFormat::Png
        };
        let (w, h) = (self.width as u32, self.height as u32);
        let mut bytes = std::io::Cursor::new(Vec::new());
        let result = match &self.pixels {
            Pixels::Eight(p) => {
                image::GrayImage::from_raw(w, h, p.clone()).map(|i| i.write_to(&mut bytes, format))
            }
            Pixels::Sixteen(p) => {
                image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w, h, p.clone())
                    .map(|i| i.write_to(&mut bytes, format))
            }
        };
        match result {
            Some(Ok(())) => crate::data::files::write_atomically(path, bytes.get_ref()),
            Some(Err(e)) => Err(Error::Frame {
                path: path.to_path_buf(),
                msg: format!("cannot encode {format:?}: {e}"),
            }),
            None => unreachable!("Frame constructors check the pixel count"),
        }
    }
}

fn is_tiff(path: &Path) -> bool {
    path.extension()
        .is_some_and(|x| x.eq_ignore_ascii_case("tif") || x.eq_ignore_ascii_case("tiff"))
}

/// Whether a path names a frame file: `.png`, `.tif` or `.tiff`, or a FLIR `.fff` or `.seq`.
pub fn is_frame_file(path: &Path) -> bool {
    is_tiff(path)
        || crate::data::flir::is_flir_file(path)
        || path
            .extension()
            .is_some_and(|x| x.eq_ignore_ascii_case("png"))
}

/// Frame `i` of a container file (a FLIR recording, a bag): `rec.seq#3`.
pub(crate) fn indexed_path(container: &Path, i: usize) -> PathBuf {
    let mut name = container.as_os_str().to_os_string();
    name.push(format!("#{i}"));
    PathBuf::from(name)
}

/// `rec.seq#3` as (rec.seq, 3), where the part before `#` is a container `is_container` takes
/// and the whole is not a file of its own.
pub(crate) fn split_indexed_path(
    path: &Path,
    is_container: fn(&Path) -> bool,
) -> Option<(PathBuf, usize)> {
    let (file, index) = path.to_str()?.rsplit_once('#')?;
    let file = Path::new(file);
    (is_container(file) && !path.exists()).then_some(())?;
    Some((file.to_path_buf(), index.parse().ok()?))
}

/// The frames a list of frame paths and directories names, directories expanded in name
/// order, FLIR recordings and bags into their frames in order (`rec.seq#0`, `run.mcap#0`, …).
pub fn collect_frame_paths(inputs: &[PathBuf]) -> Result<Vec<PathBuf>> {
    collect_frame_paths_on(inputs, None)
}

/// As [`collect_frame_paths`], a bag's frames from `image_topic` (else its only image topic).
pub fn collect_frame_paths_on(
    inputs: &[PathBuf],
    image_topic: Option<&str>,
) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for path in collect_files(inputs)? {
        if crate::data::bag::is_bag(&path) {
            out.extend(crate::data::bag::frame_paths(&path, image_topic)?);
        } else if crate::data::flir::is_flir_file(&path) && path.is_file() {
            out.extend(crate::data::flir::frame_paths(&path)?);
        } else {
            out.push(path);
        }
    }
    Ok(out)
}

fn collect_files(inputs: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for input in inputs {
        if input.is_dir() && !crate::data::bag::is_bag(input) {
            let mut found: Vec<PathBuf> = std::fs::read_dir(input)
                .map_err(|e| Error::io(input, e))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| is_frame_file(p))
                .collect();
            found.sort();
            if found.is_empty() {
                return Err(Error::Frame {
                    path: input.clone(),
                    msg: "directory holds no .png, .tiff, .fff or .seq frames".into(),
                });
            }
            out.extend(found);
        } else {
            out.push(input.clone());
        }
    }
    Ok(out)
}
