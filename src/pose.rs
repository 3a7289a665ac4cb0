//! Camera poses and the last step of §3: position de-normalised, rotation made a unit
//! quaternion on the w ≥ 0 hemisphere.

use crate::config::{Config, Rotation};
use glam::{Quat, Vec3};

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    /// Metres.
    pub position: Vec3,
    /// Unit quaternion, w ≥ 0.
    pub rotation: Quat,
}

impl Pose {
    /// (x, y, z, qw, qx, qy, qz), the order of the CSV columns.
    pub fn to_array(&self) -> [f32; 7] {
        let (p, q) = (self.position, self.rotation);
        [p.x, p.y, p.z, q.w, q.x, q.y, q.z]
    }

    pub fn from_array(a: [f32; 7]) -> Pose {
        Pose {
            position: Vec3::new(a[0], a[1], a[2]),
            rotation: Quat::from_xyzw(a[4], a[5], a[6], a[3]),
        }
    }
}

/// The reference (f64) form of the pose step, from the raw head outputs.
pub fn finish_pose(position: &[f64], rotation: &[f64], config: &Config) -> Pose {
    let p: Vec<f64> = (0..3)
        .map(|i| position[i] * config.position_std[i] as f64 + config.position_mean[i] as f64)
        .collect();
    let mut q = match config.rotation {
        Rotation::Quaternion => [rotation[0], rotation[1], rotation[2], rotation[3]],
        Rotation::LogQuaternion => {
            let norm = rotation.iter().map(|v| v * v).sum::<f64>().sqrt();
            if norm == 0.0 {
                [1.0, 0.0, 0.0, 0.0]
            } else {
                let s = norm.sin() / norm;
                [
                    norm.cos(),
                    s * rotation[0],
                    s * rotation[1],
                    s * rotation[2],
                ]
            }
        }
    };
    let len = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if len == 0.0 {
        q = [1.0, 0.0, 0.0, 0.0];
    } else {
        let sign = if q[0] < 0.0 { -1.0 } else { 1.0 };
        for v in &mut q {
            *v *= sign / len;
        }
    }
    Pose {
        position: Vec3::new(p[0] as f32, p[1] as f32, p[2] as f32),
        rotation: Quat::from_xyzw(q[1] as f32, q[2] as f32, q[3] as f32, q[0] as f32),
    }
}
