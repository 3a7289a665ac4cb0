//! Evaluation data as users keep it: a folder with `poses.csv` and its frames, the STheReO
//! layout (`image/stereo_thermal_14_left/<stamp_ns>.png`, `pose/global_pose.csv`), or a TUM
//! trajectory with frames named by their timestamps ([`super::tum`]).

use crate::source::FrameRef;
use crate::stamp::Stamp;
use glam::{DQuat, Quat, Vec3};
use std::path::{Path, PathBuf};
use thermalloc_core::error::{Error, Result};
use thermalloc_core::pose::{unit_w_positive_f32, Pose};

/// The header of `poses.csv` (and of `infer`'s output).
pub const POSES_HEADER: &str = "frame,x,y,z,qw,qx,qy,qz";
/// STheReO's thermal frames and poses, relative to the sequence folder.
pub const STEREO_FRAMES: &str = "image/stereo_thermal_14_left";
pub const STEREO_POSES: &str = "pose/global_pose.csv";
/// Frames further than this from every pose are skipped (seconds).
pub const DEFAULT_TOLERANCE_S: f64 = 0.25;

#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    /// The frame: a file of the folder (named as `poses.csv` names it), or a bag's message.
    pub frame: FrameRef,
    pub truth: Pose,
}

#[derive(Clone, Debug)]
pub struct Sequence {
    /// The folder's name.
    pub name: String,
    pub root: PathBuf,
    pub samples: Vec<Sample>,
    /// Frames with no pose within the tolerance (STheReO), skipped.
    pub unmatched: usize,
}

pub(crate) fn line_error(file: &Path, line: usize, msg: impl std::fmt::Display) -> Error {
    Error::Invalid(format!("{} line {line}: {msg}", file.display()))
}

pub(crate) fn numbers(file: &Path, line: usize, fields: &[&str]) -> Result<Vec<f64>> {
    fields
        .iter()
        .map(|f| {
            f.trim()
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| {
                    line_error(file, line, format!("{:?} is not a finite number", f.trim()))
                })
        })
        .collect()
}

pub(crate) fn read(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|e| Error::io(path, e))
}

/// A folder with `poses.csv` (header `frame,x,y,z,qw,qx,qy,qz`, frames relative to it).
pub fn read_poses_csv(dir: &Path) -> Result<Sequence> {
    let file = dir.join("poses.csv");
    let text = read(&file)?;
    let mut lines = text.lines().enumerate();
    match lines.next() {
        Some((_, h)) if h.trim() == POSES_HEADER => {}
        other => {
            return Err(line_error(
                &file,
                1,
                format!(
                    "expected the header {POSES_HEADER:?}, found {:?}",
                    other.map(|(_, h)| h).unwrap_or("")
                ),
            ))
        }
    }
    let mut samples = Vec::new();
    for (i, line) in lines {
        let n = i + 1;
        if line.trim().is_empty() {
            continue;
        }
        let fields: Vec<&str> = line.split(',').collect();
        if fields.len() != 8 {
            return Err(line_error(
                &file,
                n,
                format!("expected 8 comma-separated fields, found {}", fields.len()),
            ));
        }
        let v = numbers(&file, n, &fields[1..])?;
        let frame = dir.join(fields[0].trim());
        if !frame.is_file() {
            return Err(line_error(
                &file,
                n,
                format!("frame {} does not exist", frame.display()),
            ));
        }
        let q = DQuat::from_xyzw(v[4], v[5], v[6], v[3]);
        if q.length() == 0.0 {
            return Err(line_error(&file, n, "the quaternion has zero length"));
        }
        samples.push(Sample {
            frame: FrameRef::file(&frame),
            truth: Pose {
                position: Vec3::new(v[0] as f32, v[1] as f32, v[2] as f32),
                rotation: unit_w_positive_f32(q),
            },
        });
    }
    if samples.is_empty() {
        return Err(Error::Invalid(format!(
            "{} lists no frames",
            file.display()
        )));
    }
    Ok(Sequence {
        name: folder_name(dir),
        root: dir.to_path_buf(),
        samples,
        unmatched: 0,
    })
}

pub(crate) fn folder_name(dir: &Path) -> String {
    let canonical = dir.canonicalize().unwrap_or_else(|_| dir.to_path_buf());
    canonical
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| dir.display().to_string())
}

/// R = Rz(yaw)·Ry(pitch)·Rx(roll), angles in degrees, as a unit quaternion with w ≥ 0.
pub fn rotation_from_rpy_deg(roll: f64, pitch: f64, yaw: f64) -> Quat {
    let q = DQuat::from_rotation_z(yaw.to_radians())
        * DQuat::from_rotation_y(pitch.to_radians())
        * DQuat::from_rotation_x(roll.to_radians());
    unit_w_positive_f32(q)
}

/// The STheReO layout: frames named by their nanosecond stamps, each matched to the nearest
/// pose of `global_pose.csv` (`t_sec,E,N,alt,roll_deg,pitch_deg,yaw_deg`, no header) within
/// `tolerance_s`; position = (E, N, alt).
pub fn read_stereo(dir: &Path, tolerance_s: f64) -> Result<Sequence> {
    let file = dir.join(STEREO_POSES);
    let text = read(&file)?;
    let mut poses: Vec<(f64, Pose)> = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let fields: Vec<&str> = line.split(',').collect();
        if fields.len() != 7 {
            return Err(line_error(
                &file,
                i + 1,
                format!("expected 7 comma-separated fields, found {}", fields.len()),
            ));
        }
        let v = numbers(&file, i + 1, &fields)?;
        poses.push((
            v[0],
            Pose {
                position: Vec3::new(v[1] as f32, v[2] as f32, v[3] as f32),
                rotation: rotation_from_rpy_deg(v[4], v[5], v[6]),
            },
        ));
    }
    if poses.is_empty() {
        return Err(Error::Invalid(format!("{} holds no poses", file.display())));
    }
    poses.sort_by(|a, b| a.0.total_cmp(&b.0));
    let frames_dir = dir.join(STEREO_FRAMES);
    let mut frames: Vec<(u64, PathBuf)> = Vec::new();
    for entry in std::fs::read_dir(&frames_dir).map_err(|e| Error::io(&frames_dir, e))? {
        let path = entry.map_err(|e| Error::io(&frames_dir, e))?.path();
        if path
            .extension()
            .is_some_and(|x| x.eq_ignore_ascii_case("png"))
        {
            let stamp = path
                .file_stem()
                .and_then(|s| s.to_str())
                .and_then(|s| s.parse::<u64>().ok());
            match stamp {
                Some(ns) => frames.push((ns, path)),
                None => {
                    return Err(Error::Frame {
                        path,
                        msg: "a STheReO frame is named by its stamp in nanoseconds".into(),
                    })
                }
            }
        }
    }
    frames.sort();
    let frames = frames.into_iter().map(|(ns, f)| {
        let t = ns as f64 * 1e-9;
        let stamp = Some(Stamp::from_seconds(t));
        (
            t,
            FrameRef {
                stamp,
                ..FrameRef::file(&f)
            },
        )
    });
    let (samples, unmatched) = match_nearest(&poses, frames, tolerance_s);
    if samples.is_empty() {
        return Err(Error::Invalid(format!(
            "{}: no frame of {} has a pose within {tolerance_s} s",
            dir.display(),
            frames_dir.display()
        )));
    }
    Ok(Sequence {
        name: folder_name(dir),
        root: dir.to_path_buf(),
        samples,
        unmatched,
    })
}

/// Each frame (time in seconds, reference) takes the pose nearest in time, when that is within
/// `tolerance_s`; the others are counted. `poses` are sorted by time and not empty.
pub(crate) fn match_nearest(
    poses: &[(f64, Pose)],
    frames: impl IntoIterator<Item = (f64, FrameRef)>,
    tolerance_s: f64,
) -> (Vec<Sample>, usize) {
    let mut samples = Vec::new();
    let mut unmatched = 0;
    for (t, frame) in frames {
        let i = poses.partition_point(|p| p.0 < t);
        let nearest = [i.checked_sub(1), Some(i)]
            .into_iter()
            .flatten()
            .filter_map(|j| poses.get(j))
            .min_by(|a, b| (a.0 - t).abs().total_cmp(&(b.0 - t).abs()))
            .expect("poses is not empty");
        if (nearest.0 - t).abs() <= tolerance_s {
            samples.push(Sample {
                frame,
                truth: nearest.1,
            });
        } else {
            unmatched += 1;
        }
    }
    (samples, unmatched)
}

/// Any of the three layouts, told apart by what the folder holds.
pub fn open(dir: &Path, tolerance_s: f64) -> Result<Sequence> {
    if dir.join("poses.csv").is_file() {
        read_poses_csv(dir)
    } else if dir.join(STEREO_POSES).is_file() {
        read_stereo(dir, tolerance_s)
    } else if super::tum::trajectory_file(dir).is_some() {
        super::tum::read_tum(dir, tolerance_s)
    } else {
        Err(Error::Invalid(format!(
            "{}: none of poses.csv, {STEREO_POSES}, {} is there",
            dir.display(),
            super::tum::TRAJECTORY_FILES.join(", ")
        )))
    }
}

/// Writes `poses.csv` rows (the `infer` columns) for frames named relative to the file.
pub fn poses_csv<'a>(rows: impl IntoIterator<Item = (&'a str, Pose)>) -> String {
    let mut s = format!("{POSES_HEADER}\n");
    for (name, pose) in rows {
        let a = pose.to_array();
        let cols: Vec<String> = a.iter().map(f32::to_string).collect();
        s.push_str(&format!("{name},{}\n", cols.join(",")));
    }
    s
}
