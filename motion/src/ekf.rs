//! Orientation filter (multiplicative EKF) for one IMU.
//!
//! The thesis filter (BRIEF.md: state quaternion + gyro bias, accelerometer and
//! magnetometer updates, magnetometer for heading only) rebuilt as an error-state
//! ("multiplicative") EKF, after Markley 2003 (J. Guid. Control Dyn. 26(2)) and Sola 2017
//! ("Quaternion kinematics for the error-state Kalman filter", arXiv:1711.02508):
//!
//! * nominal state: unit quaternion `q` (sensor -> ENU world, Hamilton, scalar first) and
//!   gyroscope bias `b` (rad/s);
//! * error state `dx = [dtheta, db]` (6), `q_true = q (x) Exp(dtheta)` with `dtheta` in the
//!   sensor frame, `b_true = b + db`; covariance `P` (6x6) of `dx`;
//! * after every update the error is injected into the nominal state and reset to zero,
//!   so the quaternion stays a unit quaternion by construction.
//!
//! Equations, Jacobians, the noise model and the disturbance logic are written out in
//! docs/orientation-filter.md; the comments below cite the numbered equations there.
//!
//! Layout: this file holds the state, the step ([`OrientationFilter::update`]), the
//! prediction and the accelerometer update; `settings.rs` the settings and their
//! defaults, `mag.rs` the magnetometer's heading update and disturbance handling,
//! `rest.rs` rest detection and realignment, `update.rs` the scalar measurement updates
//! and their restricted forms, `shared.rs` the body-level magnetic rule, `lowpass.rs` the
//! two low-pass filters, `tests.rs` the tests.

use nalgebra::{Matrix3, Matrix6, Quaternion, Rotation3, UnitQuaternion, Vector3, Vector6};
use std::ops::AddAssign;

mod lowpass;
mod mag;
mod rest;
mod settings;
mod shared;
mod update;

use lowpass::{Butterworth3, LowPass3};
use mag::OffsetTracker;
pub use settings::FilterSettings;
pub use shared::SharedRejection;

/// Standard gravity (m/s^2), used to normalise accelerometer noise to direction noise.
pub const GRAVITY_M_S2: f64 = 9.80665;

const DEG: f64 = std::f64::consts::PI / 180.0;

/// Attitude uncertainty (1 sigma per axis, rad) of a filter started from one still
/// reading: the inclination of a still accelerometer, the heading of one magnetometer
/// reading.
const INITIAL_ATTITUDE_SIGMA_RAD: f64 = 2.0 * DEG;

/// One IMU reading (already scaled to SI units; not necessarily calibrated).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuSample {
    /// Sample time (s); increasing, not necessarily uniform.
    pub t_s: f64,
    /// Angular rate in the sensor frame (rad/s), bias included.
    pub gyro_rad_s: Vector3<f64>,
    /// Specific force in the sensor frame (m/s^2): +g on the up axis at rest.
    pub accel_m_s2: Vector3<f64>,
    /// Magnetic field in the sensor frame (any consistent unit), `None` when the
    /// magnetometer gave no reading at this step (it runs slower than the gyroscope).
    pub mag: Option<Vector3<f64>>,
}

/// Heading standard deviation under which a correction counts in
/// [`OrientationFilter::heading_corrections_rad`], rad (2 deg).
const HEADING_SETTLED_SIGMA_RAD: f64 = 2.0 * std::f64::consts::PI / 180.0;

/// State of the magnetic-disturbance detector.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MagState {
    /// No magnetometer reading used yet (or 6D mode).
    NoReference,
    /// The field matches the learned reference: heading updates are applied.
    Undisturbed,
    /// The field differs from the reference: heading updates are suspended.
    Disturbed,
    /// Disturbed for longer than `mag_max_rejection_s`: updates with inflated noise.
    DisturbedLong,
}

/// Skew-symmetric cross-product matrix, `skew(a) b = a x b`.
#[inline]
fn skew(a: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -a.z, a.y, a.z, 0.0, -a.x, -a.y, a.x, 0.0)
}

/// The per-sensor orientation filter.
#[derive(Debug, Clone)]
pub struct OrientationFilter {
    settings: FilterSettings,
    q: UnitQuaternion<f64>,
    bias: Vector3<f64>,
    p: Matrix6<f64>,
    last_t_s: Option<f64>,
    initialised: bool,
    heading_initialised: bool,
    /// The body-level rule ([`SharedRejection`]) rejects this sensor's field for now.
    mag_vetoed: bool,
    /// The last reading's distance from the reference, as a fraction of the detector's
    /// tolerances ([`OrientationFilter::mag_deviation`]).
    mag_deviation: f64,
    // rest detection
    rest_gyro_lp: LowPass3,
    rest_accel_lp: LowPass3,
    rest_time_s: f64,
    /// Per-axis range of the low-passed gyroscope during the current rest period.
    rest_lp_min: Vector3<f64>,
    rest_lp_max: Vector3<f64>,
    /// Whether the current rest period is subject to the stability check.
    rest_check_stability: bool,
    at_rest: bool,
    /// Sum of the heading (world-vertical) parts of every correction the measurements
    /// applied (rad): [`OrientationFilter::heading_corrections_rad`].
    heading_corrections_rad: f64,
    // accelerometer low-pass in the quasi-inertial frame
    q_inertial: UnitQuaternion<f64>,
    accel_inertial_lp: Butterworth3,
    dt_nominal_s: f64,
    // magnetic disturbance
    mag_state: MagState,
    mag_ref_norm: f64,
    mag_ref_dip_rad: f64,
    mag_disturbed_s: f64,
    mag_candidate_norm: f64,
    mag_candidate_dip_rad: f64,
    mag_candidate_s: f64,
    /// Horizontal direction (rad, from world north towards east) of the reference field
    /// and of the candidate, in the filter's world frame: 0 for the field the filter
    /// started from (it defines north), the gyro-propagated direction of a field adopted
    /// later, so that adopting it does not turn the heading.
    mag_ref_heading_rad: f64,
    mag_candidate_heading_rad: f64,
    /// How long the field has matched the reference since it last did not (s).
    mag_match_s: f64,
    last_mag_t_s: Option<f64>,
    /// Estimate of a sensor-fixed field offset (docs (14)).
    offset: OffsetTracker,
    /// Whether the last heading update used the offset-corrected field.
    offset_in_use: bool,
    /// Bias-corrected rate of the last prediction (rad/s, sensor frame).
    last_omega: Vector3<f64>,
    // realignment
    /// False from the initialisation until its first `realign_after_s` of quasi-rest
    /// (one reading cannot tell whether the sensor moved) or `settle_after_s`: meanwhile
    /// the accelerometer and magnetometer do not update a calibrated gyroscope's bias.
    settled: bool,
    /// Whether the initialising reading looked quasi-static.
    initialised_quasi_static: bool,
    since_initialised_s: f64,
    quasi_static_s: f64,
    realign_disagree_s: f64,
    realignments: u32,
    /// `tan^2` of `settle_max_error_rad` (the settings are fixed at construction):
    /// [`angle_exceeds`] without an atan2 per sample.
    settle_tan2: f64,
    /// `tan^2` of `realign_min_error_rad`, likewise.
    realign_tan2: f64,
    /// The reference field as a world vector and the (norm, dip, heading) it was made
    /// from: the offset estimate (14) needs it on every disturbed reading, while the
    /// reference changes only on undisturbed ones.
    mag_ref_world: ([f64; 3], Vector3<f64>),
}

impl OrientationFilter {
    /// A filter that initialises itself from the first sample.
    pub fn new(settings: FilterSettings) -> Self {
        OrientationFilter {
            settings,
            q: UnitQuaternion::identity(),
            bias: Vector3::zeros(),
            p: Matrix6::zeros(),
            last_t_s: None,
            initialised: false,
            heading_initialised: false,
            mag_vetoed: false,
            mag_deviation: 0.0,
            rest_gyro_lp: LowPass3::new(),
            rest_accel_lp: LowPass3::new(),
            rest_time_s: 0.0,
            rest_lp_min: Vector3::zeros(),
            rest_lp_max: Vector3::zeros(),
            rest_check_stability: false,
            at_rest: false,
            heading_corrections_rad: 0.0,
            q_inertial: UnitQuaternion::identity(),
            accel_inertial_lp: Butterworth3::new(),
            dt_nominal_s: 0.0,
            mag_state: MagState::NoReference,
            mag_ref_norm: 0.0,
            mag_ref_dip_rad: 0.0,
            mag_disturbed_s: 0.0,
            mag_candidate_norm: 0.0,
            mag_candidate_dip_rad: 0.0,
            mag_candidate_s: 0.0,
            mag_ref_heading_rad: 0.0,
            mag_candidate_heading_rad: 0.0,
            mag_match_s: 0.0,
            last_mag_t_s: None,
            offset: OffsetTracker::default(),
            offset_in_use: false,
            last_omega: Vector3::zeros(),
            settled: false,
            initialised_quasi_static: false,
            since_initialised_s: 0.0,
            quasi_static_s: 0.0,
            realign_disagree_s: 0.0,
            realignments: 0,
            settle_tan2: settings.settle_max_error_rad.tan().powi(2),
            realign_tan2: settings.realign_min_error_rad.tan().powi(2),
            mag_ref_world: ([f64::NAN; 3], Vector3::zeros()),
        }
    }

    /// The settings in use.
    pub fn settings(&self) -> &FilterSettings {
        &self.settings
    }

    /// Current orientation (sensor -> ENU world).
    pub fn orientation(&self) -> UnitQuaternion<f64> {
        self.q
    }

    /// Current gyroscope bias estimate (rad/s, sensor frame).
    pub fn gyro_bias_rad_s(&self) -> Vector3<f64> {
        self.bias
    }

    /// 1-sigma uncertainty of the bias estimate per axis (rad/s).
    pub fn gyro_bias_sigma_rad_s(&self) -> Vector3<f64> {
        Vector3::new(
            self.p[(3, 3)].sqrt(),
            self.p[(4, 4)].sqrt(),
            self.p[(5, 5)].sqrt(),
        )
    }

    /// 1-sigma uncertainty of the orientation per sensor axis (rad).
    pub fn attitude_sigma_rad(&self) -> Vector3<f64> {
        Vector3::new(
            self.p[(0, 0)].sqrt(),
            self.p[(1, 1)].sqrt(),
            self.p[(2, 2)].sqrt(),
        )
    }

    /// 1-sigma uncertainty of the heading, the rotation about the world's vertical (rad):
    /// `sqrt(z_S^T P_att z_S)` with `z_S = q^-1 z_W`, the vertical in the sensor frame,
    /// since the attitude error `dtheta` is a sensor-frame rotation (`q <- q exp(dtheta)`).
    /// It grows by the gyroscope's noise and bias uncertainty while nothing corrects the
    /// heading (6D, or a rejected field) and shrinks when the magnetometer is used
    /// (telearm_motion::trust reports it per disturbance).
    pub fn heading_sigma_rad(&self) -> f64 {
        let z_s = self.q.inverse() * Vector3::z();
        let p_att = self.p.fixed_view::<3, 3>(0, 0);
        (z_s.transpose() * p_att * z_s)[(0, 0)].max(0.0).sqrt()
    }

    /// How many times the filter started over from a quasi-static reading (slow
    /// rotation, |a| near g: the accelerometer measures gravity alone), keeping its
    /// gyroscope bias estimate, as if it had been started at that moment:
    ///
    /// * at most once, at the end of the first `realign_after_s` of quasi-rest within
    ///   `settle_after_s` of the initialisation, unless the initialising reading looked quasi-static and the
    ///   accelerometer agrees within `settle_max_error_rad` (a still start keeps its
    ///   state): the initialising reading may have been taken while the sensor moved (an
    ///   agent started or a board re-plugged mid-exercise), the arm's acceleration then
    ///   tilted the measured vertical (and with it the heading), and the low-pass of the
    ///   accelerometer started from that reading. Until then the accelerometer and
    ///   magnetometer do not update a bias known from the sensor calibration
    ///   (`gyro_bias_sigma_init_rad_s` below `rest_bias_stability_below_sigma_rad_s`):
    ///   through the attitude-bias covariance the filter would take the initial error
    ///   for bias (measured on the simulator, forearm
    ///   and hand of an agent started mid-exercise: 0.9 and 2.1 dps after 4 s against a
    ///   calibrated residual below 0.1 dps, then 3-7 deg of drift per repetition for tens
    ///   of seconds);
    /// * whenever the quasi-static accelerometer contradicts the inclination by more than
    ///   `realign_min_error_rad` for `realign_after_s`: the input had a gap while the
    ///   sensor turned (a gap is integrated as at most `max_dt_s`), or the error is left
    ///   from an initialisation; the filter would shed it only over tens of seconds to
    ///   minutes.
    pub fn realignments(&self) -> u32 {
        self.realignments
    }

    /// The heading the measurement updates (magnetometer, accelerometer, realignments)
    /// have turned the estimate by since the start, rad, once the heading had settled:
    /// the sum of each applied correction's component about the world's vertical
    /// (`(q dtheta) . z_W` for a body-frame correction `dtheta`), counted while the
    /// heading's standard deviation is under 2 deg (the first heading and the corrections
    /// that only remove a start's own error are not). Between two instants its
    /// change is how far the filter moved its heading on the measurements' word rather
    /// than the gyroscope's, so the difference of two sensors' changes is how their
    /// relative heading changed when one trusted a field the other did not see
    /// (telearm_motion::heading predicts the joints' heading offsets with it).
    pub fn heading_corrections_rad(&self) -> f64 {
        self.heading_corrections_rad
    }

    /// Whether the sensor is currently detected at rest.
    pub fn is_at_rest(&self) -> bool {
        self.at_rest
    }

    /// State of the magnetic-disturbance detector.
    pub fn mag_state(&self) -> MagState {
        self.mag_state
    }

    /// How far the last magnetometer reading was from the reference, as a fraction of the
    /// detector's tolerances: `max(|n - n_ref| / (tol_n n_ref), |dip - dip_ref| / tol_dip)`
    /// (1 and more: the detector (10) calls it disturbed). 0 before any reference.
    pub fn mag_deviation(&self) -> f64 {
        self.mag_deviation
    }

    /// Reject the field from the next reading on whatever the detector says (`true`), or
    /// leave it to the detector again (`false`): the body-level rule of
    /// [`SharedRejection`]. A vetoed reading is a disturbed one: no heading update, no
    /// reference learning, and the field must match again for `mag_min_undisturbed_s`
    /// after the veto ends.
    pub fn set_mag_veto(&mut self, vetoed: bool) {
        self.mag_vetoed = vetoed;
    }

    /// The learned magnetic reference: (norm in input units, dip angle in rad, positive
    /// when the field points down as in the northern hemisphere).
    pub fn mag_reference(&self) -> Option<(f64, f64)> {
        (self.mag_state != MagState::NoReference)
            .then_some((self.mag_ref_norm, self.mag_ref_dip_rad))
    }

    /// Processes one sample and returns the orientation after it.
    ///
    /// Non-finite gyroscope or accelerometer values skip the corresponding step (the
    /// estimate is held); a time that does not advance skips the prediction.
    pub fn update(&mut self, s: &ImuSample) -> UnitQuaternion<f64> {
        let gyro_ok = s.gyro_rad_s.iter().all(|v| v.is_finite());
        let accel_ok =
            s.accel_m_s2.iter().all(|v| v.is_finite()) && s.accel_m_s2.norm_squared() > 1e-12;
        let mag = if self.settings.use_magnetometer {
            s.mag
                .filter(|m| m.iter().all(|v| v.is_finite()) && m.norm_squared() > 0.0)
        } else {
            None
        };

        if !self.initialised {
            if accel_ok {
                self.initialise(&s.accel_m_s2, mag.as_ref());
                self.initialised_quasi_static =
                    gyro_ok && self.is_quasi_static(&s.gyro_rad_s, &s.accel_m_s2);
                self.last_t_s = Some(s.t_s);
            }
            return self.q;
        }

        let dt = match self.last_t_s {
            Some(t0) if s.t_s.is_finite() => (s.t_s - t0).clamp(0.0, self.settings.max_dt_s),
            _ => 0.0,
        };
        if s.t_s.is_finite() {
            self.last_t_s = Some(s.t_s);
        }

        // The sample's measurements (bias at rest, accelerometer, magnetometer) are one
        // EKF update on one linearisation point: their scalar rows are processed in turn
        // (each innovation reduced by `h dx` of the rows before it, `apply_scalar`) and
        // the correction is injected once (eq. 8), not once per sensor.
        let mut dx = Vector6::zeros();
        if gyro_ok && dt > 0.0 {
            self.detect_rest(&s.gyro_rad_s, accel_ok.then_some(&s.accel_m_s2), dt);
            self.predict(&s.gyro_rad_s, dt);
            if self.at_rest {
                self.update_bias_at_rest(&mut dx, dt);
            }
        }
        if accel_ok
            && gyro_ok
            && dt > 0.0
            && let Some(kind) = self.should_realign(s, dt)
        {
            self.inject(&dx);
            dx = Vector6::zeros();
            self.realign(&s.accel_m_s2, kind);
        }
        if accel_ok && dt > 0.0 {
            self.update_accel(&mut dx, &s.accel_m_s2, dt);
        }
        if let Some(m) = mag {
            self.update_mag(&mut dx, &m, s.t_s);
        }
        if dx != Vector6::zeros() {
            self.inject(&dx);
        }
        self.q
    }

    /// Orientation from one accelerometer reading (inclination) and, when given, one
    /// magnetometer reading (heading), eq. (1) of the docs.
    fn initialise(&mut self, accel: &Vector3<f64>, mag: Option<&Vector3<f64>>) {
        let up = accel.normalize();
        let heading_from_mag = mag.and_then(|m| {
            let east = m.cross(&up);
            (east.norm() > 1e-6 * m.norm()).then(|| east.normalize())
        });
        let rot = match heading_from_mag {
            Some(east) => {
                let north = up.cross(&east);
                // Rows are the world axes expressed in the sensor frame, so R maps
                // sensor vectors to world vectors.
                Rotation3::from_matrix_unchecked(Matrix3::from_rows(&[
                    east.transpose(),
                    north.transpose(),
                    up.transpose(),
                ]))
            }
            None => UnitQuaternion::rotation_between(&up, &Vector3::z())
                .unwrap_or_else(|| {
                    UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
                })
                .to_rotation_matrix(),
        };
        self.q = UnitQuaternion::from_rotation_matrix(&rot);
        self.heading_initialised = heading_from_mag.is_some();
        let sa = INITIAL_ATTITUDE_SIGMA_RAD;
        let sb = self.settings.gyro_bias_sigma_init_rad_s;
        self.p = Matrix6::from_diagonal(&Vector6::new(
            sa * sa,
            sa * sa,
            sa * sa,
            sb * sb,
            sb * sb,
            sb * sb,
        ));
        if let Some(m) = mag {
            self.mag_ref_norm = m.norm();
            self.mag_ref_dip_rad = (-m.dot(&up) / m.norm()).clamp(-1.0, 1.0).asin();
            self.mag_ref_heading_rad = 0.0;
            self.mag_match_s = self.settings.mag_min_undisturbed_s;
            self.mag_state = MagState::Undisturbed;
        }
        self.initialised = true;
        self.settled = !self.settings.realign_after_s.is_finite();
        self.since_initialised_s = 0.0;
        self.quasi_static_s = 0.0;
        self.realign_disagree_s = 0.0;
    }

    /// Prediction, eqs. (2)-(4): q <- q (x) Exp((w - b) dt),
    /// P <- F P F^T + Q with F = [[Exp(-(w-b)dt), -I dt], [0, I]].
    fn predict(&mut self, gyro: &Vector3<f64>, dt: f64) {
        let st = &self.settings;
        let omega = gyro - self.bias;
        let angle = omega * dt;
        let dq = exp_rotation(&angle);
        self.q *= dq;
        self.q_inertial *= dq;
        self.q_inertial.renormalize_fast();
        self.q.renormalize_fast();
        self.last_omega = omega;

        // F P F^T exploiting the block structure: F = [[A, -dt I], [0, I]].
        let a = dq.to_rotation_matrix().into_inner().transpose();
        let p11 = self.p.fixed_view::<3, 3>(0, 0).into_owned();
        let p12 = self.p.fixed_view::<3, 3>(0, 3).into_owned();
        let p22 = self.p.fixed_view::<3, 3>(3, 3).into_owned();
        let ap12 = a * p12;
        let m12 = ap12 - p22 * dt; // first block row times the second column block
        let n11 = a * p11 * a.transpose() - (ap12 + ap12.transpose()) * dt + p22 * (dt * dt);
        // Not settled (maybe initialised while moving) with a bias known from the sensor
        // calibration: no attitude-bias correlation, so the accelerometer and
        // magnetometer innovations, which carry the initial error, do not reach the bias
        // (see `realignments`). An unknown bias (uncalibrated part) is learned from the
        // start: freezing it for as long as the sensor moves would leave the filter
        // drifting at the full bias and, once learning starts, with a large persistent
        // innovation to learn from (measured: 35 deg in the irregular-steps test).
        let m12 = if self.settled || !self.bias_known_at_start() {
            m12
        } else {
            Matrix3::zeros()
        };

        // Q: white rate noise, scale-factor error proportional to the step's angle,
        // bias random walk (eq. 4).
        let q_theta = st.gyro_noise_rad_s_sqrt_hz.powi(2) * dt
            + st.gyro_scale_error.powi(2) * angle.norm_squared();
        let q_bias = st.gyro_bias_random_walk_rad_s_sqrt_s.powi(2) * dt;

        self.p
            .fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&(n11 + Matrix3::identity() * q_theta));
        self.p.fixed_view_mut::<3, 3>(0, 3).copy_from(&m12);
        self.p
            .fixed_view_mut::<3, 3>(3, 0)
            .copy_from(&m12.transpose());
        self.p
            .fixed_view_mut::<3, 3>(3, 3)
            .copy_from(&(p22 + Matrix3::identity() * q_bias));
    }

    /// Injects an error-state correction into the nominal state and resets it (eq. 8).
    fn inject(&mut self, dx: &Vector6<f64>) {
        let dtheta = Vector3::new(dx[0], dx[1], dx[2]);
        // Counted only once the heading has converged (its standard deviation under
        // HEADING_SETTLED_SIGMA_RAD): a correction then moves an established heading (on
        // a field that may be wrong), while the first corrections after a start only
        // remove the start's own error and say nothing about a neighbour.
        // World up in the sensor frame; the correction's world z component is
        // `(R dtheta)_z = (R^T e_z) . dtheta`.
        let up = up_in_sensor(&self.q);
        let p11 = self.p.fixed_view::<3, 3>(0, 0);
        if (up.transpose() * p11 * up)[(0, 0)] < HEADING_SETTLED_SIGMA_RAD.powi(2) {
            self.heading_corrections_rad += up.dot(&dtheta);
        }
        self.q *= exp_rotation(&dtheta);
        let clip = self.settings.gyro_bias_clip_rad_s;
        for i in 0..3 {
            self.bias[i] = (self.bias[i] + dx[3 + i]).clamp(-clip, clip);
        }
        // Reset Jacobian G = blockdiag(I - [dtheta/2]x, I) (Sola 2017, eq. 287).
        if dtheta.norm_squared() > 1e-12 {
            let g = Matrix3::identity() - skew(&(dtheta * 0.5));
            let p11 = self.p.fixed_view::<3, 3>(0, 0).into_owned();
            let p12 = self.p.fixed_view::<3, 3>(0, 3).into_owned();
            self.p
                .fixed_view_mut::<3, 3>(0, 0)
                .copy_from(&(g * p11 * g.transpose()));
            let gp12 = g * p12;
            self.p.fixed_view_mut::<3, 3>(0, 3).copy_from(&gp12);
            self.p
                .fixed_view_mut::<3, 3>(3, 0)
                .copy_from(&gp12.transpose());
        }
    }

    /// Bias measurement at rest, eq. (11): the low-passed gyroscope reads the bias. For a
    /// worn sensor in 6D, or a worn thorax in 9D (`rest_bias_sway_rad_s_sqrt_s > 0`,
    /// `rest_sway_9d`), it corrects the bias only, never
    /// the orientation (the gain's attitude rows are 0): its error is the body's slow
    /// motion, and through the attitude-bias correlation the innovation would turn the
    /// heading by what that wrong bias would have integrated to since the last rest
    /// (measured in 6D: a trunk's sway taken for rest turned its heading by 25 deg in one
    /// step). The accelerometer, which measures the inclination at rest, runs in the same
    /// step. A sensor truly at rest (on a table, an uncalibrated gyroscope whose bias the
    /// rest reveals) keeps the full gain: there the correlation is right, and removes what
    /// the unknown bias turned the orientation by before the rest was detected.
    fn update_bias_at_rest(&mut self, dx: &mut Vector6<f64>, dt: f64) {
        let z = self.rest_gyro_lp.value;
        let st = &self.settings;
        let sway = if st.use_magnetometer && !st.rest_sway_9d {
            0.0
        } else {
            st.rest_bias_sway_rad_s_sqrt_s
        };
        let worn = sway > 0.0;
        let r = st.rest_bias_noise_rad_s.powi(2) + sway.powi(2) / dt;
        for i in 0..3 {
            let nu = z[i] - self.bias[i];
            if worn {
                self.update_bias_only(dx, i, nu, r);
            } else {
                let ph: Vector6<f64> = self.p.column(3 + i).into_owned();
                let (hph, hdx) = (ph[3 + i], dx[3 + i]);
                self.apply_scalar(dx, &ph, hph, nu - hdx, r, f64::INFINITY);
            }
        }
    }

    /// Accelerometer update, eqs. (5)-(6): measured up direction y = a/|a| against the
    /// predicted h = R^T e_z; H = [[h]x, 0].
    fn update_accel(&mut self, dx: &mut Vector6<f64>, accel: &Vector3<f64>, dt: f64) {
        let st = &self.settings;
        let norm_err = (accel.norm() - GRAVITY_M_S2).abs();
        if norm_err > st.accel_max_norm_error_m_s2 && !self.at_rest {
            return;
        }
        // Low-pass the specific force in a quasi-inertial frame I (the bias-corrected
        // gyroscope integrated without any correction, VQF's I_i frame, Laidig & Seel 2023
        // sec. IV-A): over the filter's time constant the arm's linear accelerations are
        // zero-mean (its position is bounded) and average out, while gravity, fixed in I
        // up to the slow gyro drift, passes with no lag. The filtered vector rotated back
        // to the sensor frame is the measured up direction (eq. 5).
        if self.dt_nominal_s <= 0.0 {
            self.dt_nominal_s = dt;
        } else {
            self.dt_nominal_s += 0.01 * (dt - self.dt_nominal_s);
        }
        let a_inertial = self.q_inertial * accel;
        let lp = if self.at_rest {
            self.accel_inertial_lp.reset(&a_inertial);
            a_inertial
        } else {
            self.accel_inertial_lp
                .update(&a_inertial, self.dt_nominal_s, st.accel_tau_s)
        };
        let y_raw = self.q_inertial.inverse() * lp;
        let y = y_raw * y_raw.norm().recip();
        let h = up_in_sensor(&self.q);
        let nu = y - h;
        let sigma2 = (st.accel_direction_noise_rad_sqrt_s.powi(2)
            + (st.accel_norm_noise_rad_sqrt_s_per_m_s2 * norm_err).powi(2))
            / dt;
        // Two independent directions orthogonal to h carry the information; update along
        // them as two scalar measurements (the component along h is second order).
        // The row of direction u is `u^T [h]x`, i.e. `(h x u)` negated; with
        // `u2 = h x u1` (h a unit vector) the rows are `-u2` for u1 and `u1` for u2.
        let (gate, use_mag) = (st.accel_gate_chi2, st.use_magnetometer);
        let (u1, u2) = orthonormal_pair(&h);
        for (u, row3) in [(u1, -u2), (u2, u1)] {
            let innov = u.dot(&nu);
            if use_mag {
                self.update_attitude(dx, &row3, innov, sigma2, gate);
            } else {
                self.update_tilt_only(dx, &row3, &h, innov, sigma2, gate);
            }
        }
    }
}

/// Angle wrapped to (-pi, pi].
#[inline]
fn wrap_pi(a: f64) -> f64 {
    use std::f64::consts::PI;
    // The filter's differences of two wrapped angles lie in (-2 pi, 2 pi]: one add, no
    // division (rem_euclid) on that path.
    if a > -PI && a <= PI {
        return a;
    }
    if a > PI && a <= 3.0 * PI {
        return a - 2.0 * PI;
    }
    if a <= -PI && a > -3.0 * PI {
        return a + 2.0 * PI;
    }
    let two_pi = 2.0 * PI;
    let r = a.rem_euclid(two_pi);
    if r > PI { r - two_pi } else { r }
}

/// Whether the angle between `a` and `b` exceeds `theta`, given `tan2 = tan(theta)^2`:
/// `atan2(|a x b|, a . b) > theta` is, for theta under 90 deg, `a . b <= 0` or
/// `|a x b|^2 > (a . b)^2 tan^2(theta)`, with no atan2 or sqrt.
#[inline]
fn angle_exceeds(a: &Vector3<f64>, b: &Vector3<f64>, theta: f64, tan2: f64) -> bool {
    if !(0.0..std::f64::consts::FRAC_PI_2).contains(&theta) {
        return angle_between(a, b) > theta;
    }
    let d = a.dot(b);
    d <= 0.0 || a.cross(b).norm_squared() > d * d * tan2
}

/// Angle between two vectors (rad), robust near 0 and pi.
#[inline]
fn angle_between(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    a.cross(b).norm().atan2(a.dot(b))
}

/// World up (e_z) in sensor coordinates, R(q)^T e_z: the third row of R(q).
#[inline]
fn up_in_sensor(q: &UnitQuaternion<f64>) -> Vector3<f64> {
    let (w, x, y, z) = (q.w, q.i, q.j, q.k);
    Vector3::new(
        2.0 * (x * z - w * y),
        2.0 * (y * z + w * x),
        w * w - x * x - y * y + z * z,
    )
}

/// Exp(theta) = (cos(|theta|/2), sin(|theta|/2) theta/|theta|), for a gyroscope step
/// and for an update's correction. Below 0.05 rad (a step at 820 dps and 285 Hz, or
/// 2860 dps at 1 kHz: every arm movement) by the Taylor series of both factors in
/// `t = |theta|^2`, whose first omitted terms are `t^4 / 10 321 920` (cos) and
/// `t^4 / 185 794 560` (sin / |theta|): under 4e-18 at 0.05 rad, below double precision,
/// with no sqrt, sin or cos. Larger angles take the exact map.
#[inline]
fn exp_rotation(theta: &Vector3<f64>) -> UnitQuaternion<f64> {
    let t = theta.norm_squared();
    if t < 0.05 * 0.05 {
        // cos(x/2) = 1 - t/8 + t^2/384 - t^3/46080, sin(x/2)/x = 1/2 - t/48 + t^2/3840
        // - t^3/645120 (x = |theta|, t = x^2).
        let c = 1.0 + t * (-1.0 / 8.0 + t * (1.0 / 384.0 - t / 46_080.0));
        let s = 0.5 + t * (-1.0 / 48.0 + t * (1.0 / 3840.0 - t / 645_120.0));
        UnitQuaternion::new_unchecked(Quaternion::new(c, s * theta.x, s * theta.y, s * theta.z))
    } else {
        UnitQuaternion::from_scaled_axis(*theta)
    }
}

/// Two unit vectors orthogonal to unit `h` and to each other.
#[inline]
fn orthonormal_pair(h: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let seed = if h.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let c = h.cross(&seed);
    let u1 = c * c.norm().recip();
    let u2 = h.cross(&u1);
    (u1, u2)
}

/// Quaternion from (w, x, y, z) components, normalised.
pub fn quat_wxyz(w: f64, x: f64, y: f64, z: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z))
}

#[cfg(test)]
mod tests;
