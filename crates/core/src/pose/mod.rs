//! Camera poses and their math: the last step of §3 (position de-normalised, rotation made a
//! unit quaternion on the w ≥ 0 hemisphere), and the accuracy metrics of §5 in [`metrics`].

pub mod filter;
pub mod metrics;

use crate::model::config::{Config, Rotation};
use glam::{DQuat, Quat, Vec3};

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

/// The one hemisphere of §3: q normalised to unit length, then negated when w < 0 (w = 0
/// exactly is left as it is); a quaternion of zero length is the identity.
pub fn unit_w_positive(q: DQuat) -> DQuat {
    let len = q.length();
    if len == 0.0 {
        return DQuat::IDENTITY;
    }
    let sign = if q.w < 0.0 { -1.0 } else { 1.0 };
    q * (sign / len)
}

/// [`unit_w_positive`] in f32, the precision poses are kept in.
pub fn unit_w_positive_f32(q: DQuat) -> Quat {
    let q = unit_w_positive(q);
    Quat::from_xyzw(q.x as f32, q.y as f32, q.z as f32, q.w as f32)
}

/// The reference (f64) form of the pose step, from the raw head outputs.
pub fn finish_pose(position: &[f64], rotation: &[f64], config: &Config) -> Pose {
    let p: Vec<f64> = (0..3)
        .map(|i| position[i] * config.position_std[i] as f64 + config.position_mean[i] as f64)
        .collect();
    let (w, x, y, z) = match config.rotation {
        Rotation::Quaternion => (rotation[0], rotation[1], rotation[2], rotation[3]),
        Rotation::LogQuaternion => {
            let norm = rotation.iter().map(|v| v * v).sum::<f64>().sqrt();
            if norm == 0.0 {
                (1.0, 0.0, 0.0, 0.0)
            } else {
                let s = norm.sin() / norm;
                (
                    norm.cos(),
                    s * rotation[0],
                    s * rotation[1],
                    s * rotation[2],
                )
            }
        }
    };
    Pose {
        position: Vec3::new(p[0] as f32, p[1] as f32, p[2] as f32),
        rotation: unit_w_positive_f32(DQuat::from_xyzw(x, y, z, w)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_hemisphere_flip_keeps_w_non_negative() {
        let near = |a: DQuat, b: [f64; 4]| {
            let d = (a - DQuat::from_array(b)).length();
            assert!(d < 1e-12, "{a:?} is not {b:?}");
        };
        near(
            unit_w_positive(DQuat::from_xyzw(0.0, 0.0, 3.0, -4.0)),
            [0.0, 0.0, -0.6, 0.8],
        );
        // w = 0 exactly keeps its sign; zero length is the identity.
        near(
            unit_w_positive(DQuat::from_xyzw(0.0, -2.0, 0.0, 0.0)),
            [0.0, -1.0, 0.0, 0.0],
        );
        assert_eq!(
            unit_w_positive(DQuat::from_xyzw(0.0, 0.0, 0.0, 0.0)),
            DQuat::IDENTITY
        );
    }
}
