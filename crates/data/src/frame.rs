//! Frames from files: PNG or TIFF decoded and written, a one-frame FLIR `.fff` and a FLIR
//! radiometric JPEG decoded. The frame
//! itself is a value of the core crate; a container's frames are found by `source::open`.

use std::path::Path;
use thermalloc_core::error::{Error, Result};
use thermalloc_core::frame::check_size;
pub use thermalloc_core::frame::{
    check_budget, synthetic_frame, Frame, Pixels, DEFAULT_MAX_PIXELS, MAX_FRAME_SIDE,
};

/// What a frame is as a file: decoded from one, or written to one. A trait because the frame
/// is the core crate's value, and only this crate knows image formats.
pub trait FrameFile: Sized {
    /// Decodes a frame file: PNG or TIFF, a FLIR `.fff` of one frame or a radiometric JPEG (a
    /// recording's frames are `source::open`'s references), within [`DEFAULT_MAX_PIXELS`].
    fn load(path: &Path) -> Result<Self> {
        Self::load_within(path, DEFAULT_MAX_PIXELS)
    }
    /// [`FrameFile::load`] with a pixel budget: a frame whose header says more is refused
    /// (`Error::FrameTooLarge`) before its pixels are allocated.
    fn load_within(path: &Path, max_pixels: usize) -> Result<Self>;
    /// Decodes PNG, TIFF, FFF or FLIR radiometric JPEG bytes (told apart by their signature);
    /// `origin` names them in errors.
    fn decode(bytes: &[u8], origin: &Path) -> Result<Self> {
        Self::decode_within(bytes, origin, DEFAULT_MAX_PIXELS)
    }
    /// [`FrameFile::decode`] with a pixel budget, checked against the header first.
    fn decode_within(bytes: &[u8], origin: &Path, max_pixels: usize) -> Result<Self>;
    /// Writes the frame at its own bit depth, as TIFF where the path ends in `.tif` or
    /// `.tiff`, else as PNG; encoded in memory and written atomically, so a failed write leaves
    /// any earlier file at `path` as it was.
    fn save(&self, path: &Path) -> Result<()>;
}

impl FrameFile for Frame {
    fn load_within(path: &Path, max_pixels: usize) -> Result<Frame> {
        if crate::flir::is_flir_file(path) {
            return crate::flir::load_single(path, max_pixels);
        }
        if path.is_dir() {
            return Err(Error::Frame {
                path: path.to_path_buf(),
                msg: "a folder, not a frame file (give it as an input: its frames are read)".into(),
            });
        }
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Frame::decode_within(&bytes, path, max_pixels)
    }

    fn decode_within(bytes: &[u8], origin: &Path, max_pixels: usize) -> Result<Frame> {
        let path = origin;
        let bad = |msg: String| Error::Frame {
            path: path.to_path_buf(),
            msg,
        };
        if crate::flir::is_fff(bytes) {
            return crate::flir::decode_fff(bytes, origin, 0, max_pixels);
        }
        if crate::flir::is_jpeg(bytes) {
            return crate::flir::decode_jpeg(bytes, origin, max_pixels);
        }
        let format = image::guess_format(bytes).ok();
        match format {
            Some(image::ImageFormat::Png | image::ImageFormat::Tiff) => {}
            _ => return Err(bad(not_a_frame(bytes, origin))),
        }
        if let Some(kind) = png_colour_type(bytes).and_then(colour_type_refused) {
            return Err(bad(format!(
                "{kind}: a single-channel (grayscale) 8- or 16-bit PNG was expected"
            )));
        }
        let reader = || {
            image::ImageReader::new(std::io::Cursor::new(bytes))
                .with_guessed_format()
                .map_err(|e| Error::io(path, e))
        };
        // The header alone first: a small file may say it is gigapixels.
        let (w, h) = reader()?
            .into_dimensions()
            .map_err(|e| bad(format!("cannot decode as PNG or TIFF: {e}")))?;
        check_budget(path, w as usize, h as usize, max_pixels)?;
        let mut reader = reader()?;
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

    fn save(&self, path: &Path) -> Result<()> {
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
            Some(Ok(())) => thermalloc_core::files::write_atomically(path, bytes.get_ref()),
            Some(Err(e)) => Err(Error::Frame {
                path: path.to_path_buf(),
                msg: format!("cannot encode {format:?}: {e}"),
            }),
            None => unreachable!("Frame constructors check the pixel count"),
        }
    }
}

/// An RGB image, 8 bits a channel and rows top to bottom, as PNG bytes (the plots).
pub fn rgb_png(width: u32, height: u32, rgb: Vec<u8>) -> Result<Vec<u8>> {
    let size = rgb.len();
    let image = image::RgbImage::from_raw(width, height, rgb).ok_or_else(|| {
        Error::Invalid(format!(
            "{size} bytes of RGB for a {width}×{height} image: expected {}",
            3 * width as u64 * height as u64
        ))
    })?;
    let mut bytes = std::io::Cursor::new(Vec::new());
    (image.write_to(&mut bytes, image::ImageFormat::Png))
        .map_err(|e| Error::Invalid(format!("cannot encode a PNG: {e}")))?;
    Ok(bytes.into_inner())
}

/// A PNG's colour type, from its IHDR chunk (the first, at byte 8).
fn png_colour_type(bytes: &[u8]) -> Option<u8> {
    (bytes.get(12..16)? == b"IHDR").then(|| bytes.get(25).copied())?
}

/// What a PNG of a colour type other than grayscale holds, named as its header says: the
/// decoder reports a palette image as the RGB it expands it to.
fn colour_type_refused(colour_type: u8) -> Option<String> {
    match colour_type {
        0 => None,
        2 => Some("an RGB PNG".into()),
        3 => Some("an indexed-colour (palette) PNG".into()),
        4 => Some("a grayscale PNG with alpha".into()),
        6 => Some("an RGBA PNG".into()),
        other => Some(format!("a PNG of colour type {other}")),
    }
}

/// Why bytes that are no frame format are refused: what the file seems to be, by its name
/// and its first bytes, and what is read instead.
fn not_a_frame(bytes: &[u8], origin: &Path) -> String {
    let name = origin
        .file_name()
        .map(|n| n.to_string_lossy().to_lowercase());
    let ext = origin
        .extension()
        .map(|e| e.to_string_lossy().to_lowercase());
    let readable = "thermalloc reads PNG and TIFF frames, FLIR .fff/.seq/.csq recordings and \
                    radiometric .jpg files, and bags (.mcap, .db3, .bag, a ROS 2 bag folder)";
    let seems = if name.as_deref() == Some("metadata.yaml") {
        let folder = origin.parent().unwrap_or(Path::new("."));
        return format!(
            "a ROS 2 bag's metadata.yaml: give the bag's folder ({}) instead",
            folder.display()
        );
    } else if bytes.starts_with(b"\x28\xb5\x2f\xfd") {
        "zstd-compressed data".to_string()
    } else if bytes.starts_with(b"\x89MCAP0\r\n") {
        "an MCAP file (without the .mcap extension that marks a bag)".into()
    } else if bytes.starts_with(b"#ROSBAG") {
        "a ROS 1 bag (without the .bag extension that marks one)".into()
    } else if bytes.starts_with(b"SQLite format 3\0") {
        "an sqlite3 database (a ROS 2 bag's is a .db3 in the bag's folder)".into()
    } else {
        let head: Vec<String> = bytes.iter().take(8).map(|b| format!("{b:02x}")).collect();
        match ext {
            Some(ext) => format!("a .{ext} file that begins {}", head.join(" ")),
            None => format!("a file that begins {}", head.join(" ")),
        }
    };
    format!("not a frame file: {seems}; {readable}")
}

fn is_tiff(path: &Path) -> bool {
    path.extension()
        .is_some_and(|x| x.eq_ignore_ascii_case("tif") || x.eq_ignore_ascii_case("tiff"))
}

/// Whether a path names a frame file: `.png`, `.tif` or `.tiff`, a FLIR `.fff`, `.seq` or
/// `.csq`, or a (radiometric) `.jpg`.
pub fn is_frame_file(path: &Path) -> bool {
    is_tiff(path)
        || crate::flir::is_flir_file(path)
        || crate::flir::is_jpeg_file(path)
        || path
            .extension()
            .is_some_and(|x| x.eq_ignore_ascii_case("png"))
}
