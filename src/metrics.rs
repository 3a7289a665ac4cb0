//! The accuracy metrics and the training loss of `shared/spec/model.md` §5, in f64.

use glam::{DQuat, DVec3, Quat, Vec3};

fn unit(q: Quat) -> DQuat {
    DQuat::from_xyzw(q.x as f64, q.y as f64, q.z as f64, q.w as f64).normalize()
}

/// Euclidean distance in metres.
pub fn position_error(predicted: Vec3, truth: Vec3) -> f64 {
    (predicted.as_dvec3() - truth.as_dvec3()).length()
}

/// 2·acos(min(1, |q̂·q|)) in degrees, both unit-normalised: q and −q are the same rotation.
pub fn rotation_error_deg(predicted: Quat, truth: Quat) -> f64 {
    let d = unit(predicted).dot(unit(truth)).abs().min(1.0);
    2.0 * d.acos().to_degrees()
}

/// The median as numpy takes it: for an even count, the mean of the two middle values.
pub fn median(values: &[f64]) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

pub fn mean(values: &[f64]) -> f64 {
    values.iter().sum::<f64>() / values.len() as f64
}

/// log q = acos(w)·v/‖v‖ for the unit quaternion on the w ≥ 0 hemisphere; 0 when v = 0.
pub fn log_quaternion(q: Quat) -> DVec3 {
    let mut q = unit(q);
    if q.w < 0.0 {
        q = -q;
    }
    let v = DVec3::new(q.x, q.y, q.z);
    let norm = v.length();
    if norm == 0.0 {
        DVec3::ZERO
    } else {
        v * (q.w.min(1.0).acos() / norm)
    }
}

/// The paper's loss over a batch: mean|l − l̂|·e^−β + β + mean|log q − log q̂|·e^−γ + γ, the
/// means over every component of every pose (as `torch.abs(a - b).mean()`).
pub fn pose_loss(predicted: &[(Vec3, Quat)], truth: &[(Vec3, Quat)], beta: f64, gamma: f64) -> f64 {
    assert_eq!(
        predicted.len(),
        truth.len(),
        "one prediction per ground-truth pose"
    );
    let n = (3 * predicted.len()) as f64;
    let (mut l_pos, mut l_rot) = (0.0, 0.0);
    for ((pp, pq), (tp, tq)) in predicted.iter().zip(truth) {
        let dp = (pp.as_dvec3() - tp.as_dvec3()).abs();
        let dq = (log_quaternion(*pq) - log_quaternion(*tq)).abs();
        l_pos += dp.x + dp.y + dp.z;
        l_rot += dq.x + dq.y + dq.z;
    }
    (l_pos / n) * (-beta).exp() + beta + (l_rot / n) * (-gamma).exp() + gamma
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_abs_diff_eq;

    #[test]
    fn q_and_minus_q_are_zero_degrees_apart() {
        let q = Quat::from_rotation_y(0.7);
        assert_abs_diff_eq!(rotation_error_deg(q, -q), 0.0, epsilon = 1e-3);
    }

    #[test]
    fn a_quarter_turn_is_ninety_degrees() {
        let a = Quat::IDENTITY;
        let b = Quat::from_rotation_z(std::f32::consts::FRAC_PI_2);
        assert_abs_diff_eq!(rotation_error_deg(a, b), 90.0, epsilon = 1e-4);
        // Normalisation first: a scaled quaternion is the same rotation.
        assert_abs_diff_eq!(rotation_error_deg(a * 3.0, b), 90.0, epsilon = 1e-4);
    }

    #[test]
    fn identical_poses_have_no_error_and_the_loss_is_its_offsets() {
        let p = (Vec3::new(1.0, 2.0, 3.0), Quat::from_rotation_x(0.3));
        assert_eq!(position_error(p.0, p.0), 0.0);
        assert_abs_diff_eq!(rotation_error_deg(p.1, p.1), 0.0, epsilon = 1e-3);
        assert_abs_diff_eq!(pose_loss(&[p], &[p], -3.0, 0.0), -3.0, epsilon = 1e-12);
    }

    #[test]
    fn loss_by_hand() {
        // Position off by (3, 0, 0): mean |Δ| = 1. Rotation: 0.2 rad about x against identity:
        // log q = (0.1, 0, 0), mean |Δ| = 0.1/3. β = −3, γ = 0.
        let pred = [(Vec3::new(3.0, 0.0, 0.0), Quat::from_rotation_x(0.2))];
        let truth = [(Vec3::ZERO, Quat::IDENTITY)];
        let want = 1.0 * 3f64.exp() - 3.0 + (0.1 / 3.0) * 1.0 + 0.0;
        assert_abs_diff_eq!(pose_loss(&pred, &truth, -3.0, 0.0), want, epsilon = 1e-6);
    }

    #[test]
    fn medians_as_numpy() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), 2.5);
        assert!(median(&[]).is_nan());
        assert_eq!(log_quaternion(Quat::IDENTITY), DVec3::ZERO);
    }
}
