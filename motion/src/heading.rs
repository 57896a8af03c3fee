//! Relative heading from the joints: the elbow and the wrist have two degrees of freedom
//! each, and that constraint tells the forearm's heading relative to the upper arm and the
//! hand's relative to the forearm, whatever the magnetometers at the forearm and hand say.
//!
//! Why: a steel table or a radiator near the forearm and hand bends the field there (its
//! norm and dip may not change at all, so no filter can tell), and within a minute the
//! forearm's and hand's filters follow the wrong north. Their heading then differs from the
//! upper arm's by tens of degrees, which reads as pronation and elbow flexion errors of
//! 10-25 deg (motion/tests/long_sessions.rs). As in the heading-offset estimation of
//! Laidig, Seel and colleagues (Laidig, Schauer, Seel: "Exploiting kinematic constraints
//! to compensate magnetic disturbances when calculating joint angles of approximate hinge
//! joints from orientation estimates of inertial sensors", ICORR 2017; for 2-DoF joints
//! Laidig, Weygers, Seel, Sensors 22:9850, 2022), each child segment carries a heading
//! offset `delta` (a rotation about the world's vertical) that the joint's missing degree
//! of freedom observes:
//!
//! * elbow: `R_ua^T Rz(-delta_fa) R_fa = Rz(flexion) Rx(carrying) Ry(pronation)` has no
//!   carrying angle (the segment calibration makes it 0 in the pose; the elbow turns only
//!   about its flexion axis and the forearm's long axis);
//! * wrist: `R_fa'^T Rz(-delta_fa - delta_h) R_h = Rx(flexion) Rz(deviation) Ry(twist)` has
//!   no twist about the hand's long axis.
//!
//! Each offset is a scalar Kalman filter: a random walk (`offset_walk_deg_sqrt_s`), and per
//! sample the residual `r(delta)` (carrying angle, twist) with its slope `H = dr/d delta`
//! (numerically): `K = P H / (H^2 P + R)`, `delta += K (0 - r)`, `P = (1 - K H) P`. The
//! slope is the observability: a heading error is visible in the carrying angle only when
//! the vertical is neither the forearm's long axis (arm hanging: the error reads as
//! pronation) nor the elbow's flexion axis; the wrist's twist sees the hand's heading best
//! when the forearm hangs. Below `min_slope` nothing is learned and the offset is held.
//! The residual noise (soft tissue, the filters' inclination errors, the segment
//! calibration's small misalignment) is correlated over about `residual_correlation_s`, so
//! the per-sample variance is inflated by the samples in that time: the estimate moves as
//! if one independent `residual_noise_deg` measurement came per correlation time.
//!
//! With clean magnetometers the offsets stay near 0 (their noise is the price: measured in
//! tests/long_sessions.rs beside the disturbed case).

use nalgebra::{UnitQuaternion, Vector3};

use crate::joints::{SegmentOrientations, Side, arm_pose};

/// Settings of [`JointHeading`], with documented defaults.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeadingSettings {
    /// Off: the segments pass unchanged.
    pub enabled: bool,
    /// How fast a segment's heading offset may wander beyond what the filters' own
    /// heading corrections tell (random walk), deg / sqrt(s). Default 0.3: the
    /// calibrated gyroscopes' residual bias and scale errors; without the filters'
    /// corrections ([`JointHeading::set_filter_corrections`]) use about 1 (a disturbance
    /// turns a filter's heading by tens of degrees over tens of seconds).
    pub offset_walk_deg_sqrt_s: f64,
    /// Noise of the residual (carrying angle, wrist twist), deg. Default 3.
    pub residual_noise_deg: f64,
    /// Correlation time of that noise, s. Default 1.
    pub residual_correlation_s: f64,
    /// Least |d residual / d offset| (rad/rad) for the residual to count. Default 0.25.
    pub min_slope: f64,
    /// Largest offset, deg: an estimate beyond it is clamped (the constraint never turns
    /// a segment around). Default 90.
    pub max_offset_deg: f64,
    /// How much of the filters' relative heading corrections passes into the angles, deg.
    /// A child's filter that corrects its heading relative to its parent's by up to this
    /// much in all is believed: that is the magnetometers removing the calibrated
    /// gyroscopes' relative drift (a residual bias of about 0.04 dps: 1-2 deg over a
    /// 30-60 s exercise). Beyond it the offset takes the correction up, as a field bent at
    /// the child (a 40 deg turn of the field at the forearm) would otherwise turn the
    /// segment. 0: every correction is taken up. Default 2, chosen on the tuning seeds
    /// (docs/joint-angles.md, "Heading from the joints": 1 and 2 helped the short
    /// sessions alike, 3 and more let the bent field through).
    pub correction_passband_deg: f64,
}

impl Default for HeadingSettings {
    fn default() -> Self {
        HeadingSettings {
            enabled: true,
            offset_walk_deg_sqrt_s: 0.3,
            residual_noise_deg: 3.0,
            residual_correlation_s: 1.0,
            min_slope: 0.25,
            max_offset_deg: 90.0,
            correction_passband_deg: 2.0,
        }
    }
}

/// One heading offset and its variance (rad, rad^2).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Offset {
    delta_rad: f64,
    var_rad2: f64,
    /// The part of the filters' relative corrections let through (rad, within the
    /// passband).
    passed_rad: f64,
}

impl Offset {
    /// Takes up the part of a relative filter correction `moved` (rad) that would carry
    /// the corrections let through so far beyond the passband `band` (rad).
    fn take_up(&mut self, moved: f64, band: f64) {
        let passed = (self.passed_rad + moved).clamp(-band, band);
        self.delta_rad += moved - (passed - self.passed_rad);
        self.passed_rad = passed;
    }
}

/// The heading offsets of the forearm (relative to the upper arm) and of the hand
/// (relative to the forearm), tracked sample by sample.
#[derive(Debug, Clone, PartialEq)]
pub struct JointHeading {
    settings: HeadingSettings,
    side: Side,
    forearm: Offset,
    hand: Offset,
    last_t_s: Option<f64>,
    /// The filters' heading corrections (rad, [`OrientationFilter::heading_corrections_rad`],
    /// segment order) given with the last step, and with the one before.
    ///
    /// [`OrientationFilter::heading_corrections_rad`]: crate::ekf::OrientationFilter::heading_corrections_rad
    corrections: Option<[f64; 4]>,
    applied_corrections: Option<[f64; 4]>,
    /// After [`JointHeading::reset`] (the filters restarted): the time of the first step,
    /// from which for [`RESTART_SETTLE_S`] the filters' corrections are not predicted
    /// with (they remove the restart's own heading error, which the offsets do not have).
    settling_from_s: Option<f64>,
    settling: bool,
    /// False while a sensor of the arm is out: its orientation is a stale copy, whose
    /// carrying angle says nothing; the offsets are then held (applied, not learned).
    learning: bool,
}

/// After a restart of the filters, how long their corrections are taken as removing
/// their own start-up error rather than moving an established heading, s. Measured: a
/// re-plug mid-exercise, the restarted filters' corrections over the next seconds turned
/// the predicted offsets by 4-5 deg that the headings never had
/// (agent/src/pipeline.rs, re-plug test).
pub const RESTART_SETTLE_S: f64 = 10.0;

/// Slope step for the numerical derivative, rad.
const SLOPE_STEP_RAD: f64 = 1e-3;

fn yaw(rad: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), rad)
}

impl JointHeading {
    pub fn new(settings: HeadingSettings, side: Side) -> Self {
        JointHeading {
            settings,
            side,
            forearm: Offset::default(),
            hand: Offset::default(),
            last_t_s: None,
            corrections: None,
            applied_corrections: None,
            settling_from_s: None,
            settling: false,
            learning: true,
        }
    }

    /// Hold the offsets (`false`, e.g. while a sensor of the arm is out and its
    /// orientation is stale) or learn them again (`true`, the default).
    pub fn set_learning(&mut self, learning: bool) {
        self.learning = learning;
    }

    /// The orientation filters' heading corrections so far (rad, thorax, upper arm,
    /// forearm, hand), given before each [`JointHeading::correct`]: the offsets then
    /// move by what the filters did (the prediction). Without them the offsets only
    /// follow the joints.
    pub fn set_filter_corrections(&mut self, corrections: [f64; 4]) {
        self.corrections = Some(corrections);
    }

    /// The current offsets (forearm, hand), deg.
    pub fn offsets_deg(&self) -> (f64, f64) {
        (
            self.forearm.delta_rad.to_degrees(),
            self.hand.delta_rad.to_degrees(),
        )
    }

    /// The offsets' 1-sigma uncertainties (forearm, hand), deg: how well the joints know
    /// the relative heading they correct.
    pub fn offset_sigmas_deg(&self) -> (f64, f64) {
        (
            self.forearm.var_rad2.max(0.0).sqrt().to_degrees(),
            self.hand.var_rad2.max(0.0).sqrt().to_degrees(),
        )
    }

    /// Forget the offsets (a new segment calibration: the filters agree again).
    pub fn reset(&mut self) {
        self.forearm = Offset::default();
        self.hand = Offset::default();
        self.last_t_s = None;
        self.applied_corrections = None;
        self.settling_from_s = None;
        self.settling = true;
    }

    /// One Kalman step of `offset` on `residual(delta)`.
    fn update(
        settings: &HeadingSettings,
        learning: bool,
        offset: &mut Offset,
        dt_s: f64,
        residual: impl Fn(f64) -> f64,
    ) {
        let walk = settings.offset_walk_deg_sqrt_s.to_radians();
        offset.var_rad2 += walk * walk * dt_s;
        // Held (a sensor of the arm out): the variance grows, no residual counts.
        if !learning {
            return;
        }
        let r0 = residual(offset.delta_rad);
        let slope = (residual(offset.delta_rad + SLOPE_STEP_RAD) - r0) / SLOPE_STEP_RAD;
        if !r0.is_finite() || !slope.is_finite() || slope.abs() < settings.min_slope {
            return;
        }
        let sigma = settings.residual_noise_deg.to_radians();
        let r_var = sigma * sigma * (settings.residual_correlation_s / dt_s.max(1e-4)).max(1.0);
        let gain = offset.var_rad2 * slope / (slope * slope * offset.var_rad2 + r_var);
        let max = settings.max_offset_deg.to_radians();
        offset.delta_rad = (offset.delta_rad - gain * r0).clamp(-max, max);
        offset.var_rad2 *= 1.0 - gain * slope;
    }

    /// Corrects the forearm and hand headings of `segments` (time `t_s`, increasing) and
    /// learns the offsets from this sample.
    pub fn correct(&mut self, t_s: f64, segments: &SegmentOrientations) -> SegmentOrientations {
        if !self.settings.enabled {
            return *segments;
        }
        let dt = self
            .last_t_s
            .map_or(0.0, |last| (t_s - last).clamp(0.0, 1.0));
        self.last_t_s = Some(t_s);
        // Prediction: a filter that turned its heading on its measurements moved its
        // segment's heading relative to its neighbour's by as much (the gyroscopes agree);
        // the offset takes that up beyond the passband (`correction_passband_deg`: the
        // gyroscopes' own drift, which the correction rightly removes).
        if self.settling {
            let from = *self.settling_from_s.get_or_insert(t_s);
            self.settling = t_s - from < RESTART_SETTLE_S;
        }
        if let Some(now) = self.corrections {
            if let Some(before) = self.applied_corrections
                && !self.settling
            {
                let moved = |k: usize| now[k] - before[k];
                let band = self.settings.correction_passband_deg.max(0.0).to_radians();
                self.forearm.take_up(moved(2) - moved(1), band);
                self.hand.take_up(moved(3) - moved(2), band);
            }
            self.applied_corrections = Some(now);
        }
        let side = self.side;
        let s = *segments;
        let settings = self.settings;
        let learning = self.learning;
        // Elbow: the carrying angle of the upper arm and the corrected forearm.
        Self::update(&settings, learning, &mut self.forearm, dt, |d| {
            let seg = SegmentOrientations {
                forearm: yaw(-d) * s.forearm,
                ..s
            };
            arm_pose(&seg, side).elbow_carrying_deg.to_radians()
        });
        let forearm = yaw(-self.forearm.delta_rad) * s.forearm;
        let d_fa = self.forearm.delta_rad;
        // Wrist: the twist between the corrected forearm and the hand, which moves with the
        // forearm's correction (forearm and hand usually lie in the same disturbed field).
        Self::update(&settings, learning, &mut self.hand, dt, |d| {
            let seg = SegmentOrientations {
                forearm,
                hand: yaw(-(d_fa + d)) * s.hand,
                ..s
            };
            arm_pose(&seg, side).wrist_twist_deg.to_radians()
        });
        SegmentOrientations {
            forearm,
            hand: yaw(-(d_fa + self.hand.delta_rad)) * s.hand,
            ..s
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::joints::{ArmPose, JointAngles, forward_kinematics};

    /// A standing patient's thorax facing `facing_rad` from east: segment Y (superior) is
    /// the world's up (ENU z), X anterior horizontal.
    fn upright(facing_rad: f64) -> UnitQuaternion<f64> {
        yaw(facing_rad)
            * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::FRAC_PI_2)
    }

    /// The passband, by hand (deg): 1 and 1.5 of relative correction pass (the second
    /// only up to the 2 deg band, 0.5 taken up), -4 passes whole (it brings the passed
    /// amount from +2 to -2), the next -1 is taken up whole.
    #[test]
    fn corrections_pass_up_to_the_band_and_the_rest_is_taken_up() {
        let band = 2f64.to_radians();
        let mut o = Offset::default();
        let mut taken = Vec::new();
        for moved in [1.0, 1.5, -4.0, -1.0] {
            let before = o.delta_rad;
            o.take_up(f64::to_radians(moved), band);
            taken.push((o.delta_rad - before).to_degrees());
        }
        for (got, want) in taken.iter().zip([0.0, 0.5, 0.0, -1.0]) {
            assert!((got - want).abs() < 1e-9, "{taken:?}");
        }
        assert!((o.passed_rad.to_degrees() + 2.0).abs() < 1e-9);
    }

    /// A forearm and hand turned 30 deg about the vertical (their filters' wrong north)
    /// while the elbow flexes with the upper arm vertical: the carrying angle sees it, the
    /// offset converges and the angles come back.
    #[test]
    fn a_wrong_forearm_heading_is_found_from_the_carrying_angle() {
        let mut h = JointHeading::new(HeadingSettings::default(), Side::Right);
        let wrong = yaw(30f64.to_radians());
        let mut last = JointAngles::from_array([0.0; 7]);
        let mut truth = last;
        for k in 0..6000 {
            let t = k as f64 * 0.01;
            // Elbow 20-110 deg, some pronation, shoulder still.
            let elbow = 65.0 + 45.0 * (t * 1.3).sin();
            let angles = JointAngles::from_array([0.0, 0.0, 0.0, elbow, 20.0, 5.0, 0.0]);
            let s = forward_kinematics(&ArmPose::from_angles(angles), &upright(0.3), Side::Right);
            let disturbed = SegmentOrientations {
                forearm: wrong * s.forearm,
                hand: wrong * s.hand,
                ..s
            };
            let fixed = h.correct(t, &disturbed);
            last = arm_pose(&fixed, Side::Right).angles;
            truth = angles;
        }
        let (d_fa, d_h) = h.offsets_deg();
        assert!((d_fa - 30.0).abs() < 1.0, "forearm offset {d_fa}");
        assert!(d_h.abs() < 1.0, "hand offset {d_h}");
        for (got, want) in last.to_array().iter().zip(truth.to_array()) {
            assert!((got - want).abs() < 1.0, "{last:?} vs {truth:?}");
        }
    }

    /// With agreeing filters (no offset) the correction stays at 0 and changes nothing.
    #[test]
    fn agreeing_segments_are_left_alone() {
        let mut h = JointHeading::new(HeadingSettings::default(), Side::Left);
        for k in 0..3000 {
            let t = k as f64 * 0.01;
            let angles = JointAngles::from_array([
                40.0 * (t * 0.7).sin(),
                10.0,
                0.0,
                60.0 + 40.0 * (t * 1.1).sin(),
                30.0 * (t * 0.9).cos(),
                10.0 * (t * 1.7).sin(),
                5.0,
            ]);
            let s = forward_kinematics(&ArmPose::from_angles(angles), &upright(1.0), Side::Left);
            let fixed = h.correct(t, &s);
            let got = arm_pose(&fixed, Side::Left).angles.to_array();
            for (g, w) in got.iter().zip(angles.to_array()) {
                assert!((g - w).abs() < 0.05, "{got:?} vs {angles:?}");
            }
        }
    }
}
