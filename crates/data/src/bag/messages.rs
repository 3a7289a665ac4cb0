//! The few message types a bag gives frames and poses in, decoded: CDR and ROS 1.

use super::Stamp;
use crate::frame::Frame;
use crate::frame::FrameFile;
use glam::{DQuat, Vec3};
use std::path::Path;
use thermalloc_core::pose::{unit_w_positive_f32, Pose};

const ENCODINGS: &str = "mono16, 16UC1, mono8, 8UC1";

/// How a bag's messages are serialised: CDR (ROS 2) or the ROS 1 serialisation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Wire {
    Cdr,
    Ros1,
}

/// Reads a serialised message: CDR (aligned to each field's size from the end of the 4-byte
/// encapsulation header, in its byte order) or ROS 1 (packed, little-endian).
struct Fields<'a> {
    data: &'a [u8],
    at: usize,
    wire: Wire,
    little: bool,
}

impl<'a> Fields<'a> {
    fn new(data: &'a [u8], wire: Wire) -> std::result::Result<Fields<'a>, String> {
        match wire {
            Wire::Ros1 => Ok(Fields {
                data,
                at: 0,
                wire,
                little: true,
            }),
            Wire::Cdr => {
                if data.len() < 4 {
                    return Err("a CDR message shorter than its 4-byte header".into());
                }
                let little = match data[1] {
                    0 => false,
                    1 => true,
                    other => {
                        return Err(format!(
                            "CDR encapsulation {other}: plain CDR (0 or 1) was expected"
                        ))
                    }
                };
                Ok(Fields {
                    data,
                    at: 4,
                    wire,
                    little,
                })
            }
        }
    }

    fn take(&mut self, n: usize, align: usize) -> std::result::Result<&'a [u8], String> {
        if self.wire == Wire::Cdr {
            let offset = self.at - 4;
            self.at = 4 + offset.div_ceil(align) * align;
        }
        let end = self
            .at
            .checked_add(n)
            .filter(|&e| e <= self.data.len())
            .ok_or_else(|| {
                format!(
                    "the message is cut short: {n} bytes wanted at byte {} of {}",
                    self.at,
                    self.data.len()
                )
            })?;
        let bytes = &self.data[self.at..end];
        self.at = end;
        Ok(bytes)
    }

    fn u8(&mut self) -> std::result::Result<u8, String> {
        Ok(self.take(1, 1)?[0])
    }

    fn u32(&mut self) -> std::result::Result<u32, String> {
        let b: [u8; 4] = self.take(4, 4)?.try_into().expect("4 bytes");
        Ok(if self.little {
            u32::from_le_bytes(b)
        } else {
            u32::from_be_bytes(b)
        })
    }

    fn f64(&mut self) -> std::result::Result<f64, String> {
        let b: [u8; 8] = self.take(8, 8)?.try_into().expect("8 bytes");
        Ok(if self.little {
            f64::from_le_bytes(b)
        } else {
            f64::from_be_bytes(b)
        })
    }

    fn bytes(&mut self) -> std::result::Result<&'a [u8], String> {
        let n = self.u32()? as usize;
        self.take(n, 1)
    }

    fn string(&mut self) -> std::result::Result<String, String> {
        let mut b = self.bytes()?;
        if self.wire == Wire::Cdr {
            // CDR strings count and carry their NUL.
            b = b.strip_suffix(&[0]).unwrap_or(b);
        }
        Ok(String::from_utf8_lossy(b).into_owned())
    }

    /// `std_msgs/Header`: its stamp and frame_id (ROS 1's has a `seq` first).
    fn header(&mut self) -> std::result::Result<(Stamp, String), String> {
        if self.wire == Wire::Ros1 {
            self.u32()?;
        }
        let sec = self.u32()? as i32;
        let nanosec = self.u32()?;
        Ok((Stamp { sec, nanosec }, self.string()?))
    }

    /// `geometry_msgs/Pose`: position, then orientation x, y, z, w.
    fn pose(&mut self) -> std::result::Result<Pose, String> {
        let v: Vec<f64> = (0..7)
            .map(|_| self.f64())
            .collect::<std::result::Result<_, _>>()?;
        let q = DQuat::from_xyzw(v[3], v[4], v[5], v[6]);
        Ok(Pose {
            position: Vec3::new(v[0] as f32, v[1] as f32, v[2] as f32),
            rotation: unit_w_positive_f32(q),
        })
    }
}

/// A `sensor_msgs/Image` as a frame.
/// The header stamp an image message starts with, its pixels left alone.
pub(super) fn decode_stamp(data: &[u8], wire: Wire) -> std::result::Result<Stamp, String> {
    Ok(Fields::new(data, wire)?.header()?.0)
}

pub(super) fn decode_image(
    data: &[u8],
    wire: Wire,
    max_pixels: usize,
) -> std::result::Result<(Stamp, Frame), String> {
    let mut f = Fields::new(data, wire)?;
    let (stamp, _) = f.header()?;
    let height = f.u32()? as usize;
    let width = f.u32()? as usize;
    let encoding = f.string()?;
    let big_endian = f.u8()? != 0;
    let step = f.u32()? as usize;
    let pixels = f.bytes()?;
    // Sizes first: an image of height 4·10⁹ and width 0 has no pixels to check against the
    // budget, and would walk its rows for minutes (found by fuzz/).
    let side = thermalloc_core::frame::MAX_FRAME_SIDE;
    if !(1..=side).contains(&width) || !(1..=side).contains(&height) {
        return Err(format!(
            "a {width}×{height} image: each side from 1 to {side} pixels was expected"
        ));
    }
    if width.saturating_mul(height) > max_pixels {
        return Err(format!(
            "a {width}×{height} image is {} pixels, over the budget of {max_pixels} (max_pixels)",
            width.saturating_mul(height)
        ));
    }
    let bytes_per_pixel = match encoding.as_str() {
        "mono16" | "16UC1" => 2,
        "mono8" | "8UC1" => 1,
        other => {
            return Err(format!(
                "an image of encoding {other:?}: a single-channel thermal image ({ENCODINGS}) \
                 was expected"
            ))
        }
    };
    if step < width * bytes_per_pixel || pixels.len() < step * height {
        return Err(format!(
            "a {width}×{height} {encoding} image with step {step} holds {} bytes of pixels: \
             the step must be at least width × {bytes_per_pixel} and the data step × height",
            pixels.len()
        ));
    }
    let rows = (0..height).map(|y| &pixels[y * step..][..width * bytes_per_pixel]);
    let frame = match bytes_per_pixel {
        2 => {
            let values = rows
                .flat_map(|r| r.chunks_exact(2))
                .map(|b| match big_endian {
                    true => u16::from_be_bytes([b[0], b[1]]),
                    false => u16::from_le_bytes([b[0], b[1]]),
                })
                .collect();
            Frame::from_u16(width, height, values)
        }
        _ => Frame::from_u8(width, height, rows.flatten().copied().collect()),
    };
    Ok((stamp, frame.map_err(|e| e.to_string())?))
}

/// The 12-byte header image_transport's compressedDepth codec puts before its PNG: the
/// compression format (an int32) and two float32 depth-quantisation parameters.
const COMPRESSED_DEPTH_HEADER_BYTES: usize = 12;

/// A `sensor_msgs/CompressedImage` as a frame: a PNG (image_transport's `compressed`), or
/// image_transport's `compressedDepth` PNG of a 16UC1 image after its 12-byte header.
pub(super) fn decode_compressed(
    data: &[u8],
    wire: Wire,
    max_pixels: usize,
) -> std::result::Result<(Stamp, Frame), String> {
    let mut f = Fields::new(data, wire)?;
    let (stamp, _) = f.header()?;
    let format = f.string()?;
    let mut bytes = f.bytes()?;
    let lower = format.to_lowercase();
    if lower.contains("compresseddepth") {
        if lower.contains("rvl") {
            return Err(format!(
                "a CompressedImage of format {format:?}: compressedDepth's RVL codec is not \
                 read; its PNG codec (`compressedDepth png`, the default) is"
            ));
        }
        if !lower.starts_with("16uc1") && !lower.starts_with("mono16") {
            return Err(format!(
                "a CompressedImage of format {format:?}: compressedDepth PNG of a 16UC1 image \
                 (its raw counts) is read; a 32FC1 one holds quantised inverse depth"
            ));
        }
        bytes = bytes.get(COMPRESSED_DEPTH_HEADER_BYTES..).ok_or_else(|| {
            format!(
                "a compressedDepth image of {} bytes, shorter than its 12-byte header",
                bytes.len()
            )
        })?;
    } else if !lower.contains("png") {
        return Err(format!(
            "a CompressedImage of format {format:?}: PNG (8- or 16-bit grayscale) and \
             compressedDepth PNG are the ones read"
        ));
    }
    if !bytes.starts_with(b"\x89PNG") {
        let head: Vec<String> = bytes.iter().take(8).map(|b| format!("{b:02x}")).collect();
        return Err(format!(
            "a CompressedImage of format {format:?} whose data is no PNG (it begins {})",
            head.join(" ")
        ));
    }
    let frame = Frame::decode_within(bytes, Path::new(""), max_pixels).map_err(|e| match e {
        thermalloc_core::error::Error::Frame { msg, .. } => msg,
        thermalloc_core::error::Error::FrameTooLarge {
            width,
            height,
            max_pixels,
            ..
        } => format!(
            "a {width}×{height} PNG is {} pixels, over the budget of {max_pixels} (max_pixels)",
            width.saturating_mul(height)
        ),
        other => other.to_string(),
    })?;
    Ok((stamp, frame))
}

/// A serialised pose message of a type of `POSE_TYPES` (PoseStamped,
/// PoseWithCovarianceStamped or Odometry; `kind` in the ROS 1 spelling) as its header stamp and
/// pose; what is wrong with it, else.
pub fn decode_pose_message(
    data: &[u8],
    wire: Wire,
    kind: &str,
) -> std::result::Result<(Stamp, Pose), String> {
    let mut f = Fields::new(data, wire)?;
    let (stamp, _) = f.header()?;
    if kind == "nav_msgs/Odometry" {
        f.string()?; // child_frame_id
    }
    Ok((stamp, f.pose()?))
}
