//! TUM trajectories, the robotics default: `timestamp tx ty tz qx qy qz qw` per line, `#`
//! comments. A dataset folder holds one (`groundtruth.txt` or `poses.txt` at its top) and frames
//! named by their timestamp in seconds (`1630106835.250000.png` or `.tiff`) anywhere under it.

use super::dataset::{folder_name, line_error, match_nearest, numbers, read, Sequence};
use super::frame::is_frame_file;
use crate::source::FrameRef;
use glam::{DQuat, Vec3};
use std::path::{Path, PathBuf};
use thermalloc_core::error::{Error, Result};
use thermalloc_core::pose::{unit_w_positive_f32, Pose};

/// The trajectory file names a TUM folder may have at its top, in the order they are looked for.
pub const TRAJECTORY_FILES: [&str; 2] = ["groundtruth.txt", "poses.txt"];

/// The folder's trajectory file, if it has one.
pub fn trajectory_file(dir: &Path) -> Option<PathBuf> {
    TRAJECTORY_FILES
        .iter()
        .map(|name| dir.join(name))
        .find(|p| p.is_file())
}

/// The timestamped poses of a TUM trajectory file, sorted by time.
pub fn read_trajectory(file: &Path) -> Result<Vec<(f64, Pose)>> {
    let text = read(file)?;
    let mut poses = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = line.split_whitespace().collect();
        if fields.len() != 8 {
            return Err(line_error(
                file,
                i + 1,
                format!(
                    "expected 8 fields (timestamp tx ty tz qx qy qz qw), found {}",
                    fields.len()
                ),
            ));
        }
        let v = numbers(file, i + 1, &fields)?;
        let q = DQuat::from_xyzw(v[4], v[5], v[6], v[7]);
        if q.length() == 0.0 {
            return Err(line_error(file, i + 1, "the quaternion has zero length"));
        }
        poses.push((
            v[0],
            Pose {
                position: Vec3::new(v[1] as f32, v[2] as f32, v[3] as f32),
                rotation: unit_w_positive_f32(q),
            },
        ));
    }
    if poses.is_empty() {
        return Err(Error::Invalid(format!("{} holds no poses", file.display())));
    }
    poses.sort_by(|a, b| a.0.total_cmp(&b.0));
    Ok(poses)
}

/// A frame file's timestamp in seconds: its name without the extension, when that is a number.
pub fn frame_timestamp(path: &Path) -> Option<f64> {
    path.file_stem()?
        .to_str()?
        .parse::<f64>()
        .ok()
        .filter(|t| t.is_finite())
}

/// Frame files under `dir` (any depth) named by a timestamp: (seconds, path).
fn timestamped_frames(dir: &Path, out: &mut Vec<(f64, PathBuf)>) -> Result<()> {
    for entry in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
        let path = entry.map_err(|e| Error::io(dir, e))?.path();
        if path.is_dir() {
            timestamped_frames(&path, out)?;
        } else if let Some(t) = is_frame_file(&path)
            .then(|| frame_timestamp(&path))
            .flatten()
        {
            out.push((t, path));
        }
    }
    Ok(())
}

/// A TUM folder: each timestamped frame takes the nearest pose within `tolerance_s`; the rest
/// are skipped and counted.
pub fn read_tum(dir: &Path, tolerance_s: f64) -> Result<Sequence> {
    let file = trajectory_file(dir).ok_or_else(|| {
        Error::Invalid(format!(
            "{}: no {} at its top",
            dir.display(),
            TRAJECTORY_FILES.join(" or ")
        ))
    })?;
    let poses = read_trajectory(&file)?;
    let mut frames = Vec::new();
    timestamped_frames(dir, &mut frames)?;
    frames.sort_by(|a, b| a.0.total_cmp(&b.0).then_with(|| a.1.cmp(&b.1)));
    let frames = frames.into_iter().map(|(t, f)| (t, FrameRef::file(&f)));
    let (samples, unmatched) = match_nearest(&poses, frames, tolerance_s);
    if samples.is_empty() {
        return Err(Error::Invalid(format!(
            "{}: no frame named by a timestamp in seconds has a pose of {} within {tolerance_s} s",
            dir.display(),
            file.display()
        )));
    }
    Ok(Sequence {
        name: folder_name(dir),
        root: dir.to_path_buf(),
        samples,
        unmatched,
    })
}

/// Poses as a TUM trajectory: a `#` header, then `timestamp tx ty tz qx qy qz qw` per pose, the
/// timestamp written as given.
pub fn tum_trajectory<'a>(rows: impl IntoIterator<Item = (&'a str, Pose)>) -> String {
    let mut s = String::from("# timestamp tx ty tz qx qy qz qw\n");
    for (t, pose) in rows {
        let (p, q) = (pose.position, pose.rotation);
        s.push_str(&format!(
            "{t} {} {} {} {} {} {} {}\n",
            p.x, p.y, p.z, q.x, q.y, q.z, q.w
        ));
    }
    s
}
