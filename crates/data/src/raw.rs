//! Raw camera streams: frames of one size and pixel format back to back, as ffmpeg
//! (`-f rawvideo -pix_fmt gray16le`) or GStreamer (`video/x-raw,format=GRAY16_LE ! fdsink`)
//! write them from a V4L2 thermal camera.

use crate::frame::Frame;
use std::io::{ErrorKind, Read};
use thermalloc_core::error::{Error, Result};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PixelFormat {
    /// 16-bit little-endian counts (ffmpeg's gray16le, GStreamer's GRAY16_LE, V4L2's Y16).
    Gray16le,
    /// 8-bit values.
    Gray8,
}

impl PixelFormat {
    pub fn name(self) -> &'static str {
        match self {
            PixelFormat::Gray16le => "gray16le",
            PixelFormat::Gray8 => "gray8",
        }
    }

    pub fn bytes_per_pixel(self) -> usize {
        match self {
            PixelFormat::Gray16le => 2,
            PixelFormat::Gray8 => 1,
        }
    }
}

impl std::str::FromStr for PixelFormat {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<PixelFormat, String> {
        match s {
            "gray16le" => Ok(PixelFormat::Gray16le),
            "gray8" | "gray" => Ok(PixelFormat::Gray8),
            other => Err(format!(
                "pixel format {other:?}: expected \"gray16le\" or \"gray8\""
            )),
        }
    }
}

/// The frames of a raw stream, in order. A stream that ends inside a frame gives, after the
/// whole frames, an error naming the byte offset where the cut frame began.
pub struct RawFrames<R> {
    reader: R,
    /// What the stream is, for errors: a path or "standard input".
    origin: String,
    width: usize,
    height: usize,
    format: PixelFormat,
    bytes: Vec<u8>,
    offset: u64,
    frames: u64,
    done: bool,
}

impl<R: Read> RawFrames<R> {
    pub fn new(
        reader: R,
        origin: &str,
        width: usize,
        height: usize,
        format: PixelFormat,
    ) -> Result<RawFrames<R>> {
        let size = width
            .checked_mul(height)
            .and_then(|p| p.checked_mul(format.bytes_per_pixel()))
            .filter(|&b| b > 0)
            .ok_or_else(|| {
                Error::Invalid(format!(
                    "raw frames of {width}×{height} pixels: width and height must be at least 1"
                ))
            })?;
        Ok(RawFrames {
            reader,
            origin: origin.to_string(),
            width,
            height,
            format,
            bytes: vec![0; size],
            offset: 0,
            frames: 0,
            done: false,
        })
    }

    pub fn frame_bytes(&self) -> usize {
        self.bytes.len()
    }

    /// Fills the frame buffer; how many bytes came before the end of the stream.
    fn fill(&mut self) -> std::io::Result<usize> {
        let mut got = 0;
        while got < self.bytes.len() {
            match self.reader.read(&mut self.bytes[got..]) {
                Ok(0) => break,
                Ok(n) => got += n,
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) => return Err(e),
            }
        }
        Ok(got)
    }

    fn decode(&self) -> Result<Frame> {
        match self.format {
            PixelFormat::Gray16le => {
                let pixels = (self.bytes.chunks_exact(2))
                    .map(|b| u16::from_le_bytes([b[0], b[1]]))
                    .collect();
                Frame::from_u16(self.width, self.height, pixels)
            }
            PixelFormat::Gray8 => Frame::from_u8(self.width, self.height, self.bytes.clone()),
        }
    }
}

impl<R: Read> Iterator for RawFrames<R> {
    type Item = Result<Frame>;

    fn next(&mut self) -> Option<Result<Frame>> {
        if self.done {
            return None;
        }
        let got = match self.fill() {
            Ok(got) => got,
            Err(e) => {
                self.done = true;
                let msg = format!(
                    "{}: reading at byte offset {}: {e}",
                    self.origin, self.offset
                );
                return Some(Err(Error::Invalid(msg)));
            }
        };
        if got == self.bytes.len() {
            self.offset += got as u64;
            self.frames += 1;
            return Some(self.decode());
        }
        self.done = true;
        if got == 0 {
            return None;
        }
        Some(Err(Error::Invalid(format!(
            "{}: a truncated frame at byte offset {}: {got} of the {} bytes of a {}×{} {} frame; \
             the stream's {} bytes are not a whole number of frames (check --width, --height \
             and --pix-fmt); the {} whole frames before it were read",
            self.origin,
            self.offset,
            self.bytes.len(),
            self.width,
            self.height,
            self.format.name(),
            self.offset + got as u64,
            self.frames
        ))))
    }
}
