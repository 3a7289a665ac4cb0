//! A causal pose filter over time: a constant-velocity Kalman filter on position (each axis)
//! and on rotation (an error state on the unit sphere, with an angular velocity), with a gate
//! that rejects a per-frame pose too far from the prediction — a thermal camera's
//! non-uniformity correction freezes or shifts frames, and a relocalizer confuses two similar
//! streets for a few frames — and starts again after several rejections in a row. It only sees
//! the frames given so far, so it runs live. Time is counted in frames (the frame index), so
//! its noises are per frame.

use crate::model::config::Config;
use crate::pose::Pose;
use glam::{DQuat, DVec3, Vec3};

/// The filter's noises and gates. [`FilterOptions::for_config`] sets them from the weights'
/// position statistics; every field can be overridden.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct FilterOptions {
    /// σ of a per-frame position, per axis (metres).
    pub position_noise: [f64; 3],
    /// σ of the velocity's random walk, per axis (metres per frame per √frame).
    pub position_process: [f64; 3],
    /// σ of a per-frame rotation (degrees).
    pub rotation_noise_deg: f64,
    /// σ of the angular velocity's random walk (degrees per frame per √frame).
    pub rotation_process_deg: f64,
    /// Squared Mahalanobis distance (3 degrees of freedom) beyond which a frame's position is
    /// rejected and the predicted one given instead.
    pub position_gate: f64,
    pub rotation_gate: f64,
    /// Rejections in a row after which position starts again from the frame's own.
    pub position_restart_after: u32,
    pub rotation_restart_after: u32,
}

/// The defaults, picked by a grid over these fractions and noises on two held-out synthetic
/// passes (README, "The pose filter"). A relocalizer's error is about as large along every
/// axis, however flat the training trajectory (z barely varies, its std is centimetres, its
/// error is not), so position noises are isotropic, fractions of the RMS of `position_std`:
/// a per-frame error of 0.3 of it, a velocity that wanders by 0.8 % of it a frame (0.2 % did
/// better on 400-frame passes but worse on a pass 2.7 times as fast per frame). Wrong places
/// last up to ten frames, so position coasts through 15 rejections; a turn changes heading
/// within a few frames, so rotation starts again after 5.
const POSITION_NOISE_OF_STD: f64 = 0.3;
const POSITION_PROCESS_OF_STD: f64 = 0.008;
/// No axis is trusted below a millimetre (weights whose position_std is zero).
const SMALLEST_SIGMA_M: f64 = 1e-3;

impl FilterOptions {
    /// The defaults for a model: position noises from its `position_std`.
    pub fn for_config(config: &Config) -> FilterOptions {
        let squares: f64 = config
            .position_std
            .iter()
            .map(|&s| (s as f64).powi(2))
            .sum();
        let rms = (squares / 3.0).sqrt();
        let of_std = |fraction: f64| [(fraction * rms).max(SMALLEST_SIGMA_M); 3];
        FilterOptions {
            position_noise: of_std(POSITION_NOISE_OF_STD),
            position_process: of_std(POSITION_PROCESS_OF_STD),
            rotation_noise_deg: 5.0,
            rotation_process_deg: 2.0,
            position_gate: 16.0,
            rotation_gate: 9.0,
            position_restart_after: 15,
            rotation_restart_after: 5,
        }
    }

    /// Every noise and gate a positive number, restarts at least 1: else the field and value.
    pub fn validate(&self) -> crate::Result<()> {
        let positive = |name: &str, v: f64| match v.is_finite() && v > 0.0 {
            true => Ok(()),
            false => Err(crate::Error::Invalid(format!(
                "pose filter: {name} is {v}; it must be a positive number"
            ))),
        };
        for axis in 0..3 {
            positive("position noise", self.position_noise[axis])?;
            positive("position process noise", self.position_process[axis])?;
        }
        positive("rotation noise", self.rotation_noise_deg)?;
        positive("rotation process noise", self.rotation_process_deg)?;
        positive("position gate", self.position_gate)?;
        positive("rotation gate", self.rotation_gate)?;
        if self.position_restart_after == 0 || self.rotation_restart_after == 0 {
            return Err(crate::Error::Invalid(
                "pose filter: a restart after 0 rejections; it must be at least 1".into(),
            ));
        }
        Ok(())
    }
}

/// The covariance of (value, rate) along one axis of a constant-velocity model.
#[derive(Clone, Copy, Debug)]
struct Covariance([[f64; 2]; 2]);

impl Covariance {
    /// At a first measurement: the value as uncertain as a measurement, the rate unknown on
    /// the same scale per frame.
    fn starting(noise_var: f64) -> Covariance {
        Covariance([[noise_var, 0.0], [0.0, noise_var]])
    }

    /// P ← F P Fᵀ + Q for F = [[1, dt], [0, 1]] and white noise of density `process_var` on
    /// the rate.
    fn predict(&mut self, dt: f64, process_var: f64) {
        let [[a, b], [c, d]] = self.0;
        let (a, b, c) = (a + dt * (b + c) + dt * dt * d, b + dt * d, c + dt * d);
        let q = process_var;
        self.0 = [
            [a + q * dt.powi(3) / 3.0, b + q * dt * dt / 2.0],
            [c + q * dt * dt / 2.0, d + q * dt],
        ];
    }

    /// The variance of a measured value around the prediction.
    fn innovation_var(&self, noise_var: f64) -> f64 {
        self.0[0][0] + noise_var
    }

    /// The gain of a value measured with innovation variance `s`, and P ← (I − K H) P.
    fn update(&mut self, s: f64) -> [f64; 2] {
        let [[a, b], [c, d]] = self.0;
        let k = [a / s, c / s];
        self.0 = [[a - k[0] * a, b - k[0] * b], [c - k[1] * a, d - k[1] * b]];
        k
    }
}

/// What the filter did with a frame's position or rotation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Verdict {
    /// The first frame, or the first after a restart: the frame's own is taken.
    Started,
    /// It agreed with the prediction and was blended into it.
    Accepted,
    /// It was too far from the prediction; the prediction is given.
    Rejected,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Filtered {
    pub pose: Pose,
    pub position: Verdict,
    pub rotation: Verdict,
}

impl Filtered {
    /// Neither part was rejected.
    pub fn agreed(&self) -> bool {
        self.position != Verdict::Rejected && self.rotation != Verdict::Rejected
    }
}

/// Position: three independent constant-velocity axes.
#[derive(Clone, Debug)]
struct Track {
    position: DVec3,
    /// Metres per frame.
    velocity: DVec3,
    cov: [Covariance; 3],
    rejected_in_a_row: u32,
}

/// Rotation: an error state about the current estimate, with an angular velocity.
#[derive(Clone, Debug)]
struct Spin {
    /// Kept continuous (not flipped to w ≥ 0) so the error to the next one stays small.
    rotation: DQuat,
    /// Radians per frame, about world axes.
    angular_velocity: DVec3,
    /// One for all three axes: the rotation's noises are isotropic.
    cov: Covariance,
    rejected_in_a_row: u32,
}

#[derive(Clone, Debug)]
struct State {
    frame: u64,
    track: Track,
    spin: Spin,
}

pub struct PoseFilter {
    options: FilterOptions,
    state: Option<State>,
}

/// The rotation vector (axis × angle, radians) of a unit quaternion, on the short way round.
fn log(q: DQuat) -> DVec3 {
    let q = if q.w < 0.0 { -q } else { q };
    let v = DVec3::new(q.x, q.y, q.z);
    let s = v.length();
    if s < 1e-12 {
        return 2.0 * v;
    }
    v * (2.0 * s.atan2(q.w) / s)
}

fn exp(r: DVec3) -> DQuat {
    DQuat::from_scaled_axis(r)
}

fn to_f64(pose: &Pose) -> (DVec3, DQuat) {
    let (p, q) = (pose.position, pose.rotation);
    (
        DVec3::new(p.x as f64, p.y as f64, p.z as f64),
        DQuat::from_xyzw(q.x as f64, q.y as f64, q.z as f64, q.w as f64).normalize(),
    )
}

fn to_pose(position: DVec3, rotation: DQuat) -> Pose {
    Pose {
        position: Vec3::new(position.x as f32, position.y as f32, position.z as f32),
        rotation: crate::pose::unit_w_positive_f32(rotation),
    }
}

impl Track {
    fn starting(o: &FilterOptions, position: DVec3, velocity: DVec3) -> Track {
        Track {
            position,
            velocity,
            cov: o.position_noise.map(|s| Covariance::starting(s * s)),
            rejected_in_a_row: 0,
        }
    }

    fn step(&mut self, o: &FilterOptions, dt: f64, measured: DVec3) -> Verdict {
        self.position += self.velocity * dt;
        for (axis, cov) in self.cov.iter_mut().enumerate() {
            cov.predict(dt, o.position_process[axis].powi(2));
        }
        let innovation = measured - self.position;
        let s: [f64; 3] =
            std::array::from_fn(|a| self.cov[a].innovation_var(o.position_noise[a].powi(2)));
        let d2: f64 = (0..3).map(|a| innovation[a].powi(2) / s[a]).sum();
        if d2 > o.position_gate {
            self.rejected_in_a_row += 1;
            if self.rejected_in_a_row < o.position_restart_after {
                return Verdict::Rejected;
            }
            // The camera went on moving: keep its velocity.
            *self = Track::starting(o, measured, self.velocity);
            return Verdict::Started;
        }
        self.rejected_in_a_row = 0;
        for axis in 0..3 {
            let k = self.cov[axis].update(s[axis]);
            self.position[axis] += k[0] * innovation[axis];
            self.velocity[axis] += k[1] * innovation[axis];
        }
        Verdict::Accepted
    }
}

impl Spin {
    fn starting(o: &FilterOptions, rotation: DQuat, angular_velocity: DVec3) -> Spin {
        Spin {
            rotation,
            angular_velocity,
            cov: Covariance::starting(o.rotation_noise_deg.to_radians().powi(2)),
            rejected_in_a_row: 0,
        }
    }

    fn step(&mut self, o: &FilterOptions, dt: f64, measured: DQuat) -> Verdict {
        self.rotation = (exp(self.angular_velocity * dt) * self.rotation).normalize();
        self.cov
            .predict(dt, o.rotation_process_deg.to_radians().powi(2));
        // The measured rotation on the prediction's side of the sphere.
        let measured = match measured.dot(self.rotation) < 0.0 {
            true => -measured,
            false => measured,
        };
        let error = log(measured * self.rotation.inverse());
        let s = self
            .cov
            .innovation_var(o.rotation_noise_deg.to_radians().powi(2));
        if error.length_squared() / s > o.rotation_gate {
            self.rejected_in_a_row += 1;
            if self.rejected_in_a_row < o.rotation_restart_after {
                return Verdict::Rejected;
            }
            *self = Spin::starting(o, measured, self.angular_velocity);
            return Verdict::Started;
        }
        self.rejected_in_a_row = 0;
        let k = self.cov.update(s);
        self.rotation = (exp(error * k[0]) * self.rotation).normalize();
        self.angular_velocity += error * k[1];
        Verdict::Accepted
    }
}

impl PoseFilter {
    pub fn new(options: FilterOptions) -> crate::Result<PoseFilter> {
        options.validate()?;
        Ok(PoseFilter {
            options,
            state: None,
        })
    }

    pub fn options(&self) -> &FilterOptions {
        &self.options
    }

    /// The pose the model of motion expects at `frame`, from the frames before it; None before
    /// the first.
    pub fn predict(&self, frame: u64) -> Option<Pose> {
        let s = self.state.as_ref()?;
        let dt = frame.saturating_sub(s.frame) as f64;
        Some(to_pose(
            s.track.position + s.track.velocity * dt,
            exp(s.spin.angular_velocity * dt) * s.spin.rotation,
        ))
    }

    /// The filtered pose of `frame` given its per-frame pose. Indices increase; a gap is frames
    /// not seen (dropped, or unreadable).
    pub fn update(&mut self, frame: u64, measured: &Pose) -> Filtered {
        let (position, rotation) = to_f64(measured);
        let o = &self.options;
        let Some(s) = self.state.as_mut() else {
            let state = self.state.insert(State {
                frame,
                track: Track::starting(o, position, DVec3::ZERO),
                spin: Spin::starting(o, rotation, DVec3::ZERO),
            });
            return Filtered {
                pose: to_pose(state.track.position, state.spin.rotation),
                position: Verdict::Started,
                rotation: Verdict::Started,
            };
        };
        let dt = frame.saturating_sub(s.frame).max(1) as f64;
        s.frame = frame;
        let position = s.track.step(o, dt, position);
        let rotation = s.spin.step(o, dt, rotation);
        Filtered {
            pose: to_pose(s.track.position, s.spin.rotation),
            position,
            rotation,
        }
    }
}

/// Filters a whole sequence in order, frame indices given: what `infer --filter` and
/// `eval --filter` write.
pub fn filter_sequence(
    options: &FilterOptions,
    poses: impl IntoIterator<Item = (u64, Pose)>,
) -> crate::Result<Vec<Filtered>> {
    let mut filter = PoseFilter::new(options.clone())?;
    Ok(poses
        .into_iter()
        .map(|(frame, pose)| filter.update(frame, &pose))
        .collect())
}

/// Filters the poses of a sequence in frame order where some frames have none (skipped,
/// unreadable): a frame without a pose is a frame of time the filter predicts through. Each
/// pose is replaced by its filtered one; what the command line, Python and `eval` run.
pub fn filter_with_gaps(options: &FilterOptions, poses: &mut [Option<Pose>]) -> crate::Result<()> {
    let mut filter = PoseFilter::new(options.clone())?;
    for (frame, slot) in poses.iter_mut().enumerate() {
        if let Some(pose) = slot {
            *pose = filter.update(frame as u64, pose).pose;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose::metrics::rotation_error_deg as angle_deg;
    use glam::Quat;

    fn options() -> FilterOptions {
        FilterOptions {
            position_noise: [1.0; 3],
            position_process: [0.05; 3],
            rotation_noise_deg: 5.0,
            rotation_process_deg: 2.0,
            position_gate: 9.0,
            rotation_gate: 9.0,
            position_restart_after: 5,
            rotation_restart_after: 5,
        }
    }

    fn pose(x: f64, y: f64, yaw_deg: f64) -> Pose {
        let q = DQuat::from_rotation_z(yaw_deg.to_radians());
        to_pose(DVec3::new(x, y, 1.5), q)
    }

    /// A pseudo-random number in [-1, 1) of (frame, stream): noise no test can tune to.
    fn noise(frame: u64, stream: u64) -> f64 {
        let h = (frame.wrapping_mul(0x9E37_79B9_7F4A_7C15))
            .wrapping_add(stream.wrapping_mul(0xBF58_476D_1CE4_E5B9))
            .wrapping_mul(0x94D0_49BB_1331_11EB);
        (h >> 11) as f64 / (1u64 << 52) as f64 - 1.0
    }

    #[test]
    fn a_constant_velocity_is_predicted_after_a_few_frames() {
        let mut f = PoseFilter::new(options()).unwrap();
        assert_eq!(f.predict(0), None);
        for i in 0..30 {
            f.update(i, &pose(2.0 * i as f64, -(i as f64), 3.0 * i as f64));
        }
        // The exact line is learnt: the prediction 5 frames ahead is where the camera will be.
        let ahead = f.predict(34).unwrap();
        let truth = pose(68.0, -34.0, 102.0);
        assert!(
            (ahead.position - truth.position).length() < 0.05,
            "{ahead:?}"
        );
        assert!(angle_deg(ahead.rotation, truth.rotation) < 0.2, "{ahead:?}");
    }

    #[test]
    fn noise_is_smoothed_on_a_straight_line() {
        let o = options();
        let truth = |i: u64| pose(i as f64, 0.5 * i as f64, 0.0);
        let noisy = |i: u64| {
            let t = truth(i);
            let q = DQuat::from_rotation_z((4.0 * noise(i, 2)).to_radians());
            Pose {
                position: t.position + Vec3::new(noise(i, 0) as f32, noise(i, 1) as f32, 0.0),
                rotation: crate::pose::unit_w_positive_f32(q),
            }
        };
        let out = filter_sequence(&o, (0..200).map(|i| (i, noisy(i)))).unwrap();
        let mean = |f: &dyn Fn(u64) -> f64| (50..200).map(f).sum::<f64>() / 150.0;
        let raw = mean(&|i| (noisy(i).position - truth(i).position).length() as f64);
        let filtered =
            mean(&|i| (out[i as usize].pose.position - truth(i).position).length() as f64);
        let raw_rot = mean(&|i| angle_deg(noisy(i).rotation, truth(i).rotation));
        let filtered_rot = mean(&|i| angle_deg(out[i as usize].pose.rotation, truth(i).rotation));
        assert!(filtered < 0.5 * raw, "position {filtered} against {raw}");
        assert!(
            filtered_rot < 0.75 * raw_rot,
            "rotation {filtered_rot} against {raw_rot}"
        );
        assert!(out.iter().all(Filtered::agreed));
    }

    #[test]
    fn a_jump_is_rejected_and_the_prediction_given() {
        let mut f = PoseFilter::new(options()).unwrap();
        for i in 0..20 {
            assert!(f.update(i, &pose(i as f64, 0.0, 0.0)).agreed());
        }
        // A frame 40 m off (a confused street), then one turned by 90°.
        let jumped = f.update(20, &pose(60.0, 0.0, 0.0));
        assert_eq!(jumped.position, Verdict::Rejected);
        assert_eq!(jumped.rotation, Verdict::Accepted);
        assert!((jumped.pose.position.x - 20.0).abs() < 0.2, "{jumped:?}");
        let turned = f.update(21, &pose(21.0, 0.0, 90.0));
        assert_eq!(turned.rotation, Verdict::Rejected);
        assert_eq!(turned.position, Verdict::Accepted);
        assert!(
            angle_deg(turned.pose.rotation, Quat::IDENTITY) < 0.5,
            "{turned:?}"
        );
        // The track goes on where it was.
        let back = f.update(22, &pose(22.0, 0.0, 0.0));
        assert_eq!(
            (back.position, back.rotation),
            (Verdict::Accepted, Verdict::Accepted)
        );
    }

    #[test]
    fn a_real_turn_is_followed() {
        // Straight along x, then a quarter turn of radius 10 m at 1 m a frame, heading too.
        let o = options();
        let mut truth = Vec::new();
        for i in 0..20 {
            truth.push(pose(i as f64, 0.0, 0.0));
        }
        for k in 1..=16 {
            let a = k as f64 / 16.0 * std::f64::consts::FRAC_PI_2;
            truth.push(pose(
                19.0 + 10.0 * a.sin(),
                10.0 - 10.0 * a.cos(),
                a.to_degrees(),
            ));
        }
        for k in 1..=20 {
            truth.push(pose(29.0, 10.0 + k as f64, 90.0));
        }
        let out =
            filter_sequence(&o, truth.iter().enumerate().map(|(i, p)| (i as u64, *p))).unwrap();
        assert!(out.iter().all(Filtered::agreed), "{out:?}");
        for (i, (f, t)) in out.iter().zip(&truth).enumerate() {
            let d = (f.pose.position - t.position).length();
            let a = angle_deg(f.pose.rotation, t.rotation);
            assert!(d < 2.0 && a < 6.0, "frame {i}: {d} m, {a}° off");
        }
        // Settled on the new heading by the end.
        let last = out.last().unwrap().pose;
        assert!((last.position - truth.last().unwrap().position).length() < 0.3);
    }

    #[test]
    fn it_restarts_after_rejections_in_a_row() {
        let o = options();
        let mut f = PoseFilter::new(o.clone()).unwrap();
        for i in 0..20 {
            f.update(i, &pose(0.0, 0.0, 0.0));
        }
        // The camera was carried 100 m away while no frame came: the filter must follow after
        // `restart_after` frames, not coast forever.
        let verdicts: Vec<Verdict> = (20..30)
            .map(|i| f.update(i, &pose(100.0, 0.0, 0.0)).position)
            .collect();
        let restarts = o.position_restart_after as usize;
        assert!(verdicts[..restarts - 1]
            .iter()
            .all(|v| *v == Verdict::Rejected));
        assert_eq!(verdicts[restarts - 1], Verdict::Started);
        assert!(verdicts[restarts..].iter().all(|v| *v == Verdict::Accepted));
        assert!((f.predict(30).unwrap().position.x - 100.0).abs() < 1e-3);
    }

    #[test]
    fn the_quaternion_stays_unit_and_on_the_w_positive_side() {
        // Measurements on either side of the sphere, spinning past 180°.
        let mut f = PoseFilter::new(options()).unwrap();
        for i in 0..90u64 {
            let q = DQuat::from_rotation_z((4.0 * i as f64).to_radians());
            let q = if i % 2 == 0 { q } else { -q };
            let measured = Pose {
                position: Vec3::ZERO,
                rotation: Quat::from_xyzw(q.x as f32, q.y as f32, q.z as f32, q.w as f32),
            };
            let out = f.update(i, &measured);
            assert!((out.pose.rotation.length() - 1.0).abs() < 1e-6);
            assert!(out.pose.rotation.w >= 0.0);
            assert!(out.agreed(), "frame {i}");
            assert!(
                angle_deg(out.pose.rotation, measured.rotation) < 3.0,
                "frame {i}"
            );
        }
    }

    #[test]
    fn bad_options_are_named() {
        let mut o = options();
        o.rotation_noise_deg = 0.0;
        let e = PoseFilter::new(o).err().unwrap().to_string();
        assert!(e.contains("rotation noise is 0"), "{e}");
        let mut o = options();
        o.position_noise[1] = f64::NAN;
        assert!(PoseFilter::new(o).is_err());
    }
}
