//! Poses out as a ROS 2 MCAP of `geometry_msgs/msg/PoseStamped`.

use super::Stamp;
use std::collections::BTreeMap;
use thermalloc_core::error::{Error, Result};
use thermalloc_core::pose::Pose;

/// The ROS 2 definition of `geometry_msgs/msg/PoseStamped` with its dependencies, as MCAP's
/// `ros2msg` schema encoding carries it.
const POSE_STAMPED_SCHEMA: &str = "std_msgs/Header header
geometry_msgs/Pose pose
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
================================================================================
MSG: geometry_msgs/Pose
Point position
Quaternion orientation
================================================================================
MSG: geometry_msgs/Point
float64 x
float64 y
float64 z
================================================================================
MSG: geometry_msgs/Quaternion
float64 x 0
float64 y 0
float64 z 0
float64 w 1
";

/// A `geometry_msgs/PoseStamped` in little-endian CDR.
fn pose_stamped_cdr(stamp: Stamp, frame_id: &str, pose: &Pose) -> Vec<u8> {
    let mut out = vec![0, 1, 0, 0];
    out.extend(stamp.sec.to_le_bytes());
    out.extend(stamp.nanosec.to_le_bytes());
    out.extend((frame_id.len() as u32 + 1).to_le_bytes());
    out.extend(frame_id.as_bytes());
    out.push(0);
    while (out.len() - 4) % 8 != 0 {
        out.push(0);
    }
    let (p, q) = (pose.position, pose.rotation);
    for v in [p.x, p.y, p.z, q.x, q.y, q.z, q.w] {
        out.extend((v as f64).to_le_bytes());
    }
    out
}

/// Poses as an MCAP (profile `ros2`) of `geometry_msgs/msg/PoseStamped`, a topic each, each
/// pose with its stamp (also its log time) and `frame_id`.
pub fn poses_mcap(topics: &[(&str, Vec<(Stamp, Pose)>)], frame_id: &str) -> Result<Vec<u8>> {
    let failed = |e: mcap::McapError| Error::Invalid(format!("writing the MCAP: {e}"));
    let mut bytes = std::io::Cursor::new(Vec::new());
    {
        let mut w = mcap::WriteOptions::new()
            .profile("ros2")
            .create(&mut bytes)
            .map_err(failed)?;
        let schema = w
            .add_schema(
                "geometry_msgs/msg/PoseStamped",
                "ros2msg",
                POSE_STAMPED_SCHEMA.as_bytes(),
            )
            .map_err(failed)?;
        for (topic, rows) in topics {
            let channel = w
                .add_channel(schema, topic, "cdr", &BTreeMap::new())
                .map_err(failed)?;
            for (i, (stamp, pose)) in rows.iter().enumerate() {
                let time = stamp.nanoseconds().max(0) as u64;
                let header = mcap::records::MessageHeader {
                    channel_id: channel,
                    sequence: i as u32,
                    log_time: time,
                    publish_time: time,
                };
                w.write_to_known_channel(&header, &pose_stamped_cdr(*stamp, frame_id, pose))
                    .map_err(failed)?;
            }
        }
        w.finish().map_err(failed)?;
    }
    Ok(bytes.into_inner())
}
