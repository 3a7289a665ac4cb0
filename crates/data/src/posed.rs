//! The poses of frames as [`open`](crate::open) found them, written as `infer` writes them: a
//! CSV named by each frame, a TUM trajectory timed by each frame, or an MCAP of PoseStamped
//! stamped by each frame. A frame with no pose (skipped) is left out; a frame with no time of
//! its own is timed by its index in seconds.

#[cfg(not(target_arch = "wasm32"))]
use crate::bag::poses_mcap;
use crate::dataset::poses_csv;
use crate::source::{FrameRef, Origin};
#[cfg(not(target_arch = "wasm32"))]
use crate::stamp::Stamp;
use crate::tum::tum_trajectory;
use thermalloc_core::error::{Error, Result};
use thermalloc_core::pose::Pose;

/// Frames and their poses, one for one.
pub struct Posed<'a> {
    frames: &'a [FrameRef],
    poses: &'a [Option<Pose>],
}

impl<'a> Posed<'a> {
    /// `poses[i]` is the pose of `frames[i]`, None where it has none.
    pub fn new(frames: &'a [FrameRef], poses: &'a [Option<Pose>]) -> Result<Posed<'a>> {
        if frames.len() != poses.len() {
            return Err(Error::Invalid(format!(
                "{} poses for {} frames: one each, None for a frame not posed",
                poses.len(),
                frames.len()
            )));
        }
        Ok(Posed { frames, poses })
    }

    /// Each posed frame with its index.
    fn rows(&self) -> impl Iterator<Item = (usize, &'a FrameRef, Pose)> + '_ {
        (self.frames.iter().zip(self.poses).enumerate())
            .filter_map(|(i, (frame, pose))| Some((i, frame, (*pose)?)))
    }

    /// `frame,x,y,z,qw,qx,qy,qz`, the frame by its name.
    pub fn csv(&self) -> String {
        poses_csv(self.rows().map(|(_, f, p)| (f.name.as_str(), p)))
    }

    /// A TUM trajectory: a file's name where it is a time (as written), a bag frame's header
    /// stamp, else the frame's index.
    pub fn tum(&self) -> String {
        let times: Vec<(String, Pose)> = self.rows().map(|(i, f, p)| (tum_time(f, i), p)).collect();
        tum_trajectory(times.iter().map(|(t, p)| (t.as_str(), *p)))
    }

    /// A ROS 2 MCAP of `geometry_msgs/PoseStamped` on `topic`, each stamped with its frame's
    /// stamp, else its index in seconds.
    #[cfg(not(target_arch = "wasm32"))]
    pub fn mcap(&self, topic: &str, frame_id: &str) -> Result<Vec<u8>> {
        let rows: Vec<(Stamp, Pose)> = (self.rows())
            .map(|(i, f, p)| {
                let stamp = f.stamp.unwrap_or_else(|| Stamp::from_seconds(i as f64));
                (stamp, p)
            })
            .collect();
        poses_mcap(&[(topic, rows)], frame_id)
    }
}

fn tum_time(frame: &FrameRef, index: usize) -> String {
    match (&frame.origin, frame.stamp) {
        (Origin::File { path }, Some(_)) => path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| index.to_string()),
        #[cfg(not(target_arch = "wasm32"))]
        (Origin::Bag(_), Some(s)) => format!("{}.{:09}", s.sec, s.nanosec),
        _ => index.to_string(),
    }
}
