//! The accuracy metrics of `shared/spec/model.md` §5, in f64, and the paper's table rows.

use glam::{DQuat, Quat, Vec3};
use serde::Serialize;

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

/// The one median of the crate, as numpy takes it (§5): the middle value, and for an even
/// count the mean of the two middle values; NaN for no values.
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

/// One row of the paper's Table II: a sequence's frames and its median and mean errors.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Summary {
    pub sequence: String,
    pub frames: usize,
    pub unmatched_frames: usize,
    pub median_position_m: f64,
    pub median_rotation_deg: f64,
    pub mean_position_m: f64,
    pub mean_rotation_deg: f64,
}

impl Summary {
    /// The row of one sequence from its per-frame errors (metres, degrees).
    pub fn of(sequence: &str, position: &[f64], rotation: &[f64], unmatched: usize) -> Summary {
        Summary {
            sequence: sequence.to_string(),
            frames: position.len(),
            unmatched_frames: unmatched,
            median_position_m: median(position),
            median_rotation_deg: median(rotation),
            mean_position_m: mean(position),
            mean_rotation_deg: mean(rotation),
        }
    }

    /// The paper's "Average" row: the mean of each column over the sequences.
    pub fn average(rows: &[Summary]) -> Summary {
        let col = |f: fn(&Summary) -> f64| mean(&rows.iter().map(f).collect::<Vec<_>>());
        Summary {
            sequence: "average".into(),
            frames: rows.iter().map(|r| r.frames).sum(),
            unmatched_frames: rows.iter().map(|r| r.unmatched_frames).sum(),
            median_position_m: col(|r| r.median_position_m),
            median_rotation_deg: col(|r| r.median_rotation_deg),
            mean_position_m: col(|r| r.mean_position_m),
            mean_rotation_deg: col(|r| r.mean_rotation_deg),
        }
    }
}

/// The nearest-rank percentile of sorted values: the smallest value with at least `fraction`
/// of them at or below it (rank ⌈fraction · n⌉); 0 for no value. The one definition the
/// stream's latencies and `bench`'s timings use.
pub fn percentile(sorted: &[f64], fraction: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let rank = (fraction * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_abs_diff_eq;

    #[test]
    fn percentile_is_the_nearest_rank() {
        let v: Vec<f64> = (1..=10).map(f64::from).collect();
        assert_eq!(percentile(&v, 0.9), 9.0);
        assert_eq!(percentile(&v, 0.91), 10.0);
        assert_eq!(percentile(&v, 0.5), 5.0);
        assert_eq!(percentile(&v, 0.0), 1.0);
        assert_eq!(percentile(&v[..1], 0.99), 1.0);
        assert_eq!(percentile(&[], 0.5), 0.0);
    }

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
    fn identical_poses_have_no_error() {
        let (p, q) = (Vec3::new(1.0, 2.0, 3.0), Quat::from_rotation_x(0.3));
        assert_eq!(position_error(p, p), 0.0);
        assert_abs_diff_eq!(rotation_error_deg(q, q), 0.0, epsilon = 1e-3);
    }

    #[test]
    fn medians_as_numpy() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), 2.5);
        assert!(median(&[]).is_nan());
    }

    #[test]
    fn the_average_row_averages_the_columns() {
        let a = Summary::of("a", &[1.0, 3.0], &[2.0, 2.0], 1);
        let b = Summary::of("b", &[5.0], &[4.0], 0);
        let avg = Summary::average(&[a, b]);
        assert_eq!((avg.frames, avg.unmatched_frames), (3, 1));
        assert_eq!(avg.median_position_m, 3.5);
        assert_eq!(avg.mean_rotation_deg, 3.0);
    }
}
