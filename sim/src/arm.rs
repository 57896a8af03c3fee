//! The arm: segment geometry, sensor mounting, and the true kinematics of each sensor
//! (orientation, angular rate, specific force, magnetic field in the sensor frame).

use crate::exercise::{Exercise, FACE_HOLD_S, FACE_TURN_S, FREE_REST_S, Trajectory, ramp};
use crate::imu::Environment;
use crate::kinematics::{JointAngles, Segment, Side, body_frame, segment_orientations};
use crate::rng::SimRng;
use nalgebra::{UnitQuaternion, Vector3};

/// Segment lengths and the shoulder position (metres).
#[derive(Debug, Clone, PartialEq)]
pub struct Geometry {
    /// Shoulder joint centre to elbow joint centre.
    pub upper_arm_m: f64,
    /// Elbow to wrist.
    pub forearm_m: f64,
    /// Wrist to the hand sensor, along the hand.
    pub hand_sensor_m: f64,
    /// Right shoulder joint centre in the thorax frame (X anterior, Y up, Z right), with
    /// the thorax frame's origin at the trunk's sway pivot (lumbar spine). The left
    /// shoulder is the mirror image (Z negated).
    pub right_shoulder_in_thorax_m: Vector3<f64>,
    /// World position of the sway pivot.
    pub pivot_world_m: Vector3<f64>,
}

impl Default for Geometry {
    fn default() -> Self {
        Self {
            upper_arm_m: 0.30,
            forearm_m: 0.26,
            hand_sensor_m: 0.08,
            right_shoulder_in_thorax_m: Vector3::new(0.0, 0.45, 0.18),
            pivot_world_m: Vector3::new(0.0, 0.0, 1.0),
        }
    }
}

/// How one sensor is strapped to its segment.
#[derive(Debug, Clone, PartialEq)]
pub struct Mount {
    pub segment: Segment,
    /// Orientation of the sensor in the segment frame (q_seg,S); q_W,S = q_W,seg q_seg,S.
    /// The agent's segment calibration estimates its inverse R_S,seg.
    pub q_seg_sensor: UnitQuaternion<f64>,
    /// Sensor position in the segment frame, from the segment's proximal joint centre
    /// (thorax: from the sway pivot).
    pub offset_m: Vector3<f64>,
}

impl Mount {
    /// A random mount on `segment`: any orientation, a plausible place on the skin.
    pub fn random(rng: &mut SimRng, segment: Segment, side: Side, geometry: &Geometry) -> Self {
        let q_seg_sensor = rng.rotation();
        let around = rng.range(0.0, 2.0 * core::f64::consts::PI);
        let offset_m = match segment {
            // On the sternum, a little off-centre.
            Segment::Thorax => Vector3::new(
                0.11 + rng.symmetric(0.01),
                0.33 + rng.symmetric(0.04),
                rng.symmetric(0.03),
            ),
            Segment::UpperArm => {
                let along = geometry.upper_arm_m * rng.range(0.35, 0.65);
                let r = 0.045;
                Vector3::new(r * around.cos(), -along, r * around.sin())
            }
            Segment::Forearm => {
                let along = geometry.forearm_m * rng.range(0.55, 0.85);
                let r = 0.032;
                Vector3::new(r * around.cos(), -along, r * around.sin())
            }
            // On the back of the hand: lateral (+Z) for the right arm in the
            // calibration pose (the palm faces the thigh), medial... mirrored for the left.
            Segment::Hand => Vector3::new(
                rng.symmetric(0.01),
                -geometry.hand_sensor_m,
                side.sign() * 0.02,
            ),
        };
        Self {
            segment,
            q_seg_sensor,
            offset_m,
        }
    }
}

/// World orientations and joint centres of all segments at one instant.
#[derive(Debug, Clone, PartialEq)]
pub struct Pose {
    /// q_W,seg for [thorax, upper arm, forearm, hand].
    pub q_w_seg: [UnitQuaternion<f64>; 4],
    /// Proximal joint centre of each segment in the world: [pivot, shoulder, elbow, wrist].
    pub origin_m: [Vector3<f64>; 4],
    pub angles: JointAngles,
}

/// Ideal (error-free) inertial and magnetic signals in the sensor frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IdealImu {
    /// Angular rate, rad/s, sensor (MPU-9250 accel/gyro) frame.
    pub gyro_rad_s: Vector3<f64>,
    /// Specific force f = R^T (a - g), m/s^2, sensor frame (at rest: +g up).
    pub specific_force_mps2: Vector3<f64>,
    /// Magnetic field, uT, sensor frame (MPU-9250 axes).
    pub mag_ut: Vector3<f64>,
}

/// A sensor's own motion when it is off the body (calibration motions).
#[derive(Debug, Clone, PartialEq)]
pub enum FreeMotion {
    /// q(t) = q0 Rz(psi) Ry(theta) Rx(phi) Rz(chi) with psi, phi turning at constant
    /// rates, theta swinging +-80 deg and chi turning slowly (6-12 dps, its rate set by
    /// `phases_rad[1]`), all after a smooth start at `FREE_REST_S`: the sensor passes
    /// through most orientations within a minute. The position circles by 5 cm.
    Tumble {
        q0: UnitQuaternion<f64>,
        rates_rad_s: [f64; 3],
        phases_rad: [f64; 3],
        centre_m: Vector3<f64>,
    },
    /// Rests on each face in turn (+z up, -z up, +x up, -x up, +y up, -y up), each at a
    /// random heading, turning between them with a raised-cosine slerp.
    SixFace {
        faces: Vec<UnitQuaternion<f64>>,
        centre_m: Vector3<f64>,
    },
}

/// Time since the free motion started, with a smooth (C1) start: 0 before
/// `FREE_REST_S`, (t - t0)^2 / 2 during the first second, then t - t0 - 1/2.
fn warped_time(t: f64) -> f64 {
    let u = t - FREE_REST_S;
    if u <= 0.0 {
        0.0
    } else if u < 1.0 {
        0.5 * u * u
    } else {
        u - 0.5
    }
}

impl FreeMotion {
    fn random(rng: &mut SimRng, exercise: Exercise, k: usize) -> Self {
        // On a table in front of the patient, 10 cm apart.
        let centre_m = Vector3::new(0.4, 0.1 * k as f64, 0.8);
        match exercise {
            Exercise::SensorSixFace => {
                let up = [
                    (Vector3::z(), 0.0),
                    (Vector3::x(), core::f64::consts::PI),
                    (Vector3::y(), -core::f64::consts::FRAC_PI_2),
                    (Vector3::y(), core::f64::consts::FRAC_PI_2),
                    (Vector3::x(), core::f64::consts::FRAC_PI_2),
                    (Vector3::x(), -core::f64::consts::FRAC_PI_2),
                ];
                // Each entry rotates the sensor so that a different body axis points up.
                let faces = up
                    .iter()
                    .map(|(axis, angle)| {
                        let heading = rng.range(0.0, 2.0 * core::f64::consts::PI);
                        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), heading)
                            * UnitQuaternion::from_axis_angle(
                                &nalgebra::Unit::new_normalize(*axis),
                                *angle,
                            )
                    })
                    .collect();
                FreeMotion::SixFace { faces, centre_m }
            }
            _ => FreeMotion::Tumble {
                q0: rng.rotation(),
                rates_rad_s: [
                    rng.range(20.0, 35.0).to_radians(),
                    rng.range(0.35, 0.5),
                    rng.range(35.0, 55.0).to_radians(),
                ],
                phases_rad: [
                    rng.range(0.0, 6.3),
                    rng.range(0.0, 6.3),
                    rng.range(0.0, 6.3),
                ],
                centre_m,
            },
        }
    }

    fn orientation(&self, t: f64) -> UnitQuaternion<f64> {
        match self {
            FreeMotion::Tumble {
                q0,
                rates_rad_s: w,
                phases_rad: p,
                ..
            } => {
                let s = warped_time(t);
                let psi = w[0] * s;
                // theta(0) = 0 so that the motion starts from q0 at rest, and the swing is
                // symmetric (+-80 deg): with a phase offset (sin(w s + p) - sin p) the tilt
                // range shifted by up to 80 deg, and the field never reached the directions
                // on one side (measured: 57-69 % magnetometer coverage after 4 minutes).
                let theta = 80f64.to_radians() * (w[1] * s).sin();
                let phi = w[2] * s;
                // A slow fourth turn: with three rates alone some draws stay on a subset
                // of directions (measured: one sensor of seed 1120 stuck at 67 % of the
                // magnetometer bins after 4 minutes).
                let chi = (6.0 + 6.0 * p[1] / 6.3).to_radians() * s;
                q0 * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), psi)
                    * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), theta)
                    * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), phi)
                    * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), chi)
            }
            FreeMotion::SixFace { faces, .. } => {
                let period = FACE_TURN_S + FACE_HOLD_S;
                let u = t - FREE_REST_S;
                if u <= 0.0 || faces.is_empty() {
                    return faces.first().copied().unwrap_or_default();
                }
                // Face i is held from FREE_REST_S + i*period + FACE_TURN_S; face 0 from 0.
                let i = (u / period).floor() as usize;
                let within = u - i as f64 * period;
                let from = faces[i.min(faces.len() - 1)];
                let to = faces[(i + 1).min(faces.len() - 1)];
                if within < FACE_HOLD_S {
                    from
                } else {
                    from.slerp(&to, ramp((within - FACE_HOLD_S) / FACE_TURN_S))
                }
            }
        }
    }

    fn position(&self, t: f64) -> Vector3<f64> {
        match self {
            FreeMotion::Tumble {
                centre_m,
                phases_rad,
                ..
            } => {
                let s = warped_time(t);
                let a = 0.3 * 2.0 * core::f64::consts::PI * s + phases_rad[0];
                let a0 = phases_rad[0];
                centre_m + Vector3::new(a.cos() - a0.cos(), a.sin() - a0.sin(), 0.0) * 0.05
            }
            FreeMotion::SixFace { centre_m, .. } => *centre_m,
        }
    }
}

/// Central-difference step of the orientation and position trajectories (seconds).
pub const DIFF_STEP_S: f64 = 1e-3;

/// The patient: arm side, facing direction, trajectory and the sensors on the segments.
#[derive(Debug, Clone)]
pub struct Arm {
    pub side: Side,
    /// Facing direction, radians counter-clockwise from east.
    pub heading_rad: f64,
    pub geometry: Geometry,
    pub trajectory: Trajectory,
    /// One per sensor; sensor k sits on `mounts[k].segment`.
    pub mounts: Vec<Mount>,
    /// One per sensor for the calibration motions (sensors off the body), else empty.
    pub free: Vec<FreeMotion>,
}

impl Arm {
    /// A random patient (facing direction and mounts drawn from `seed`). Sensor k sits on
    /// segment k % 4 (thorax, upper arm, forearm, hand, thorax, ...).
    pub fn new(
        exercise: Exercise,
        side: Side,
        seed: u64,
        sensor_count: usize,
        repetitions: Option<u32>,
        duration_s: Option<f64>,
    ) -> Self {
        let trajectory = Trajectory::new(exercise, seed, repetitions, duration_s);
        Self::with_trajectory(trajectory, side, seed, sensor_count)
    }

    /// A random patient (as [`Arm::new`]) following a given trajectory, e.g. a session of
    /// several exercises ([`Trajectory::session`]).
    pub fn with_trajectory(
        trajectory: Trajectory,
        side: Side,
        seed: u64,
        sensor_count: usize,
    ) -> Self {
        let mut rng = SimRng::new(seed, 0x0061_726d);
        let geometry = Geometry::default();
        let heading_rad = rng.range(0.0, 2.0 * core::f64::consts::PI);
        let mounts = (0..sensor_count)
            .map(|k| Mount::random(&mut rng, Segment::ALL[k % 4], side, &geometry))
            .collect();
        let exercise = trajectory.truth().exercise;
        let free = if exercise.is_free_motion() {
            (0..sensor_count)
                .map(|k| FreeMotion::random(&mut rng, exercise, k))
                .collect()
        } else {
            Vec::new()
        };
        Self {
            side,
            heading_rad,
            geometry,
            trajectory,
            mounts,
            free,
        }
    }

    /// Orientation of the thorax in the world: facing direction times trunk sway.
    pub fn thorax(&self, t: f64) -> UnitQuaternion<f64> {
        body_frame(self.heading_rad) * self.trajectory.sway(t)
    }

    /// True pose at time t.
    pub fn pose(&self, t: f64) -> Pose {
        let angles = self.trajectory.angles(t);
        let q_w_seg = segment_orientations(&self.thorax(t), &angles, self.side);
        let g = &self.geometry;
        let mut shoulder = g.right_shoulder_in_thorax_m;
        shoulder.z *= self.side.sign();
        let down = |len: f64| Vector3::new(0.0, -len, 0.0);
        let pivot = g.pivot_world_m;
        let shoulder_w = pivot + q_w_seg[0] * shoulder;
        let elbow_w = shoulder_w + q_w_seg[1] * down(g.upper_arm_m);
        let wrist_w = elbow_w + q_w_seg[2] * down(g.forearm_m);
        Pose {
            q_w_seg,
            origin_m: [pivot, shoulder_w, elbow_w, wrist_w],
            angles,
        }
    }

    /// q_W,S of sensor k at time t.
    pub fn sensor_orientation(&self, t: f64, k: usize) -> UnitQuaternion<f64> {
        if let Some(f) = self.free.get(k) {
            return f.orientation(t);
        }
        let m = &self.mounts[k];
        self.pose(t).q_w_seg[m.segment.index()] * m.q_seg_sensor
    }

    /// World position of sensor k at time t.
    pub fn sensor_position(&self, t: f64, k: usize) -> Vector3<f64> {
        if let Some(f) = self.free.get(k) {
            return f.position(t);
        }
        let m = &self.mounts[k];
        let p = self.pose(t);
        let s = m.segment.index();
        p.origin_m[s] + p.q_w_seg[s] * m.offset_m
    }

    /// Ideal IMU signals of sensor k at time t.
    ///
    /// Angular rate: q(t+h) = q(t-h) exp(w_S 2h / 2) for a body-frame rate, so
    /// w_S = log(q(t-h)^-1 q(t+h)) / (2h) (central difference, error O(h^2)).
    /// Specific force: f_S = R_WS^T (a_W - g_W), a_W the central second difference of the
    /// sensor's world position, g_W = (0, 0, -g). Field: m_S = R_WS^T m_W(t).
    pub fn ideal_imu(&self, t: f64, k: usize, env: &Environment) -> IdealImu {
        let h = DIFF_STEP_S;
        let q0 = self.sensor_orientation(t, k);
        let qm = self.sensor_orientation(t - h, k);
        let qp = self.sensor_orientation(t + h, k);
        let gyro_rad_s = (qm.inverse() * qp).scaled_axis() / (2.0 * h);
        let p0 = self.sensor_position(t, k);
        let pm = self.sensor_position(t - h, k);
        let pp = self.sensor_position(t + h, k);
        let a = (pp - 2.0 * p0 + pm) / (h * h);
        let g = Vector3::new(0.0, 0.0, -env.gravity_mps2);
        let r_inv = q0.inverse();
        IdealImu {
            gyro_rad_s,
            specific_force_mps2: r_inv * (a - g),
            mag_ut: r_inv * env.field_at_ut(t, self.mounts[k].segment),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn integrating_the_gyro_reproduces_the_true_orientation() {
        let env = Environment::default();
        for ex in [Exercise::CombHair, Exercise::ShoulderRotation] {
            let arm = Arm::new(ex, Side::Left, 11, 4, Some(1), None);
            for k in 0..4 {
                // Midpoint integration at 1 kHz over the calibration raise and the first
                // repetition.
                let dt = 1e-3;
                let (t0, t1) = (2.5, 16.0);
                let mut q = arm.sensor_orientation(t0, k);
                let n = ((t1 - t0) / dt).round() as usize;
                for i in 0..n {
                    let tm = t0 + (i as f64 + 0.5) * dt;
                    let w = arm.ideal_imu(tm, k, &env).gyro_rad_s;
                    q *= UnitQuaternion::from_scaled_axis(w * dt);
                }
                let truth = arm.sensor_orientation(t0 + n as f64 * dt, k);
                let err = (q.inverse() * truth).angle().to_degrees();
                assert!(err < 0.05, "{ex:?} sensor {k}: {err} deg");
            }
        }
    }

    #[test]
    fn accelerometer_at_rest_reads_g_up_and_field_has_configured_dip() {
        let env = Environment::default();
        let arm = Arm::new(Exercise::Still, Side::Right, 2, 4, None, None);
        for k in 0..4 {
            let s = arm.ideal_imu(1.0, k, &env);
            let q = arm.sensor_orientation(1.0, k);
            let up = q * s.specific_force_mps2;
            // Only sway (< 1 deg/s^2-scale motion) moves the sensor: up within 0.05 m/s^2.
            assert!(
                (up - Vector3::new(0.0, 0.0, 9.81)).norm() < 0.05,
                "{k}: {up}"
            );
            let m = q * s.mag_ut;
            assert!((m.norm() - 48.0).abs() < 1e-9);
            let dip = (-m.z).atan2((m.x * m.x + m.y * m.y).sqrt()).to_degrees();
            assert!((dip - 60.0).abs() < 1e-9, "dip {dip}");
            assert!(m.x.abs() < 1e-9 && m.y > 0.0, "north is +y: {m}");
        }
    }

    #[test]
    fn forward_raise_puts_the_hand_in_front_at_shoulder_height() {
        let arm = Arm::new(Exercise::Still, Side::Right, 4, 4, None, None);
        // Peak of the calibration raise.
        let p = arm.pose(3.0 + 1.5 + 0.2);
        let fwd = body_frame(arm.heading_rad) * Vector3::x();
        let reach = p.origin_m[3] - p.origin_m[1];
        // Humerus + forearm = 0.56 m forward (within the sway and co-movement).
        assert!((reach.dot(&fwd) - 0.56).abs() < 0.02, "{}", reach.dot(&fwd));
        assert!(reach.z.abs() < 0.05, "{}", reach.z);
    }

    #[test]
    fn tumble_visits_every_direction_and_six_face_rests_on_each_face() {
        let env = Environment::default();
        let arm = Arm::new(Exercise::SensorTumble, Side::Right, 3, 2, None, None);
        // Gravity direction in the sensor frame must visit every octant within 60 s.
        let mut octants = [false; 8];
        for i in 0..600 {
            let f = arm
                .ideal_imu(2.0 + i as f64 * 0.1, 1, &env)
                .specific_force_mps2;
            let o =
                usize::from(f.x > 0.0) | usize::from(f.y > 0.0) << 1 | usize::from(f.z > 0.0) << 2;
            octants[o] = true;
        }
        assert!(octants.iter().all(|v| *v), "{octants:?}");
        // At rest before the tumble.
        assert!(arm.ideal_imu(1.0, 0, &env).gyro_rad_s.norm() < 1e-9);
        let arm = Arm::new(Exercise::SensorSixFace, Side::Right, 3, 1, None, None);
        let mut ups = Vec::new();
        for face in 0..6 {
            let t = FREE_REST_S + face as f64 * (FACE_TURN_S + FACE_HOLD_S) + 2.0;
            let s = arm.ideal_imu(t, 0, &env);
            assert!(s.gyro_rad_s.norm() < 1e-9, "still on face {face}");
            let f = s.specific_force_mps2 / 9.81;
            let axis = (0..3)
                .max_by(|&a, &b| f[a].abs().total_cmp(&f[b].abs()))
                .unwrap_or(0);
            assert!((f[axis].abs() - 1.0).abs() < 1e-6, "{f}");
            ups.push((axis, f[axis] > 0.0));
        }
        ups.sort();
        ups.dedup();
        assert_eq!(ups.len(), 6, "six different faces: {ups:?}");
    }

    #[test]
    fn double_integrating_the_specific_force_reproduces_the_sensor_path() {
        // a_W = R_WS f_S + g_W; integrating it twice from the true initial velocity must
        // land on the true position (elbow flexion: forearm and hand sensors swing).
        let env = Environment::default();
        let arm = Arm::new(Exercise::ElbowFlexion, Side::Right, 8, 4, Some(1), None);
        let g = Vector3::new(0.0, 0.0, -9.81);
        for k in [2, 3] {
            let (t0, dt, n) = (8.5, 1e-3, 2000);
            let mut p = arm.sensor_position(t0, k);
            let mut v =
                (arm.sensor_position(t0 + 1e-4, k) - arm.sensor_position(t0 - 1e-4, k)) / 2e-4;
            let acc = |t: f64| {
                arm.sensor_orientation(t, k) * arm.ideal_imu(t, k, &env).specific_force_mps2 + g
            };
            let mut peak: f64 = 0.0;
            for i in 0..n {
                let t = t0 + i as f64 * dt;
                let (a0, am, a1) = (acc(t), acc(t + 0.5 * dt), acc(t + dt));
                peak = peak.max((a0 - g).norm() - 9.81);
                // Simpson on each step for velocity and position.
                let v_mid = v + (a0 + am) * (0.25 * dt);
                let v1 = v + (a0 + 4.0 * am + a1) * (dt / 6.0);
                p += (v + 4.0 * v_mid + v1) * (dt / 6.0);
                v = v1;
            }
            let truth = arm.sensor_position(t0 + n as f64 * dt, k);
            assert!(
                (p - truth).norm() < 1e-3,
                "sensor {k}: {} m",
                (p - truth).norm()
            );
            assert!(peak > 0.1, "the motion must accelerate the sensor: {peak}");
        }
    }
}
