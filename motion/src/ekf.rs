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
//! Size: over 800 lines, half of it the tests against hand-computed vectors and recordings;
//! the filter's settings, step and corrections are one struct that is read as a whole.

use nalgebra::{Matrix3, Matrix6, Quaternion, Rotation3, UnitQuaternion, Vector3, Vector6};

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

/// Tuning of the filter. Every field has a physical unit; [`FilterSettings::default`]
/// is the one set used for every recording (no per-trial tuning).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FilterSettings {
    /// Use the magnetometer (9D). `false`: 6D, heading is free (starts at 0).
    pub use_magnetometer: bool,
    /// Gyroscope white noise density (rad/s/sqrt(Hz)). Default 1e-3, 5.7x the MPU-9250
    /// datasheet's 0.01 dps/sqrt(Hz) (1.75e-4): it also stands for the gyro errors the
    /// model leaves out (g-sensitivity, bias instability, the BROAD sensor's own noise).
    /// Chosen by the held-out protocol (docs/orientation-filter.md, "Held-out
    /// evaluation"): every fold picks it over the datasheet value, and fixing the
    /// datasheet value gives 2.088 deg held-out mean total RMSE against 1.918.
    pub gyro_noise_rad_s_sqrt_hz: f64,
    /// Relative gyroscope scale-factor / cross-axis error (1 = 100 %) modelled as extra
    /// angle noise proportional to the rotation angle of each step. Default 0.01 (the
    /// datasheet allows +-3 % sensitivity tolerance and +-2 % cross-axis sensitivity;
    /// a factory-trimmed or calibrated part is near 1 %).
    pub gyro_scale_error: f64,
    /// Initial gyroscope bias uncertainty, 1 sigma (rad/s). Default 3 dps (an
    /// uncalibrated MPU-9250: datasheet zero-rate tolerance +-5 dps, typical 1-3 dps).
    pub gyro_bias_sigma_init_rad_s: f64,
    /// Gyroscope bias random walk (rad/s/sqrt(s)). Default 1e-5 (0.006 dps over 100 s,
    /// 0.03 dps over an hour: a bias that drifts with temperature only). VQF's motion
    /// bias model (0.1 dps over 100 s, Laidig & Seel 2023) made the bias chase
    /// magnetometer errors here. Not searched by the held-out protocol.
    pub gyro_bias_random_walk_rad_s_sqrt_s: f64,
    /// Largest bias the filter will believe (rad/s); estimates are clipped to it, and
    /// rest needs a low-passed rate below it. Default 8 dps (the +-5 dps per-axis
    /// zero-rate tolerance of the MPU-9250 is up to 8.7 dps in norm).
    pub gyro_bias_clip_rad_s: f64,
    /// Noise density of the measured up direction (rad*sqrt(s)): one reading taken
    /// `dt` after the previous one has 1-sigma noise `value / sqrt(dt)`, so the filter
    /// behaves the same at any sampling rate. It models the residual of the low-passed
    /// gravity direction (what is left of linear acceleration, vibration), far above the
    /// datasheet's white noise (300 ug/sqrt(Hz) = 3e-4 rad*sqrt(s)), which alone would make
    /// the filter trust the accelerometer too much. Default 5e-5: searched by the held-out
    /// protocol (1e-5 to 2e-4); the folds pick 1e-5 or 2e-5, which improves the held-out
    /// mean by 0.003 deg only, so the value stays.
    pub accel_direction_noise_rad_sqrt_s: f64,
    /// Time constant of the accelerometer correction during motion (s): the gravity
    /// direction is low-pass filtered over this time in a quasi-inertial frame, which
    /// averages out the arm's (zero-mean) linear accelerations. Default 3 s.
    pub accel_tau_s: f64,
    /// Extra direction noise density per m/s^2 of | |a| - g | (rad*sqrt(s) per m/s^2):
    /// a sensor that accelerates gives less trustworthy gravity.
    pub accel_norm_noise_rad_sqrt_s_per_m_s2: f64,
    /// Innovation gate of the accelerometer update, Mahalanobis distance squared
    /// (chi-squared, 2 degrees of freedom). Default 16.
    pub accel_gate_chi2: f64,
    /// Accelerometer update skipped when | |a| - g | exceeds this (m/s^2). Default 3.
    pub accel_max_norm_error_m_s2: f64,
    /// Noise density of the magnetometer heading (rad*sqrt(s)); one reading `dt` after
    /// the previous has 1-sigma `value / sqrt(dt)`. Models residual soft/hard iron and
    /// small field inhomogeneity, which dominate the AK8963's 0.15-0.6 uT LSB noise.
    /// Default 0.03: searched by the held-out protocol (0.01-0.1), every fold picks it.
    pub mag_heading_noise_rad_sqrt_s: f64,
    /// How fast the magnetometer earns trust while its field keeps matching the
    /// reference (s; 0: never, the heading noise stays `mag_heading_noise_rad_sqrt_s`):
    /// the heading noise is multiplied by `max(mag_trust_floor, 1 / sqrt(1 + m / tau))`,
    /// `m` the time the field has matched the reference without a break (norm and dip
    /// within tolerance). Why: a field that has matched for minutes is the Earth's with
    /// growing likelihood, while the gyroscope's heading error in motion (scale factor,
    /// misalignment: larger than its noise model on slow rotations) grows; a constant
    /// noise must be high enough for the first seconds after a disturbance and is then
    /// too cautious (BROAD 04, slow rotation with breaks, 1.42x VQF without). Any mismatch
    /// restarts `m`, and a rejected or inflated (`DisturbedLong`) field never earns it.
    /// Default chosen by the held-out protocol (docs/orientation-filter.md, "Trust in a
    /// field that keeps matching").
    pub mag_trust_tau_s: f64,
    /// The least factor the trust may bring the heading noise to. Default 0.3: with the
    /// default noise densities the magnetometer then corrects the heading with a time
    /// constant of `0.3 * 0.03 / 1e-3 = 9 s`, VQF's published `tauMag` (not searched).
    pub mag_trust_floor: f64,
    /// Innovation gate of the magnetometer heading update (chi-squared, 1 dof).
    pub mag_gate_chi2: f64,
    /// Relative field-norm tolerance against the learned reference. Default 0.1.
    pub mag_norm_tolerance: f64,
    /// Dip-angle tolerance against the learned reference (rad). Default 10 deg.
    pub mag_dip_tolerance_rad: f64,
    /// Time constant with which the reference norm/dip follow an undisturbed field (s).
    pub mag_ref_tau_s: f64,
    /// After this long disturbed (s), the magnetometer is used again with
    /// `mag_rejection_factor` times the heading noise. Default 60 s.
    pub mag_max_rejection_s: f64,
    /// Noise multiplier for updates past `mag_max_rejection_s`. Default 2.
    pub mag_rejection_factor: f64,
    /// A field that matched the reference must have matched it for this long before
    /// heading updates resume after a disturbance (s). Default 0.5 s (VQF's
    /// `magMinUndisturbedTime`, Laidig & Seel 2023). Why: a field that moves with the
    /// sensor (a magnet attached to it) passes the norm and dip checks for moments at a
    /// time, at the orientations where the magnet's field happens to add up to a plausible
    /// norm and dip, and each such moment pulled the heading towards a wrong north.
    pub mag_min_undisturbed_s: f64,
    /// A disturbed field that stays fixed in the world frame (norm, dip and horizontal
    /// direction, in the gyro-propagated frame, within the tolerances of a candidate)
    /// while it turns in the sensor frame for this long becomes the new reference (s).
    /// Default 20 s (VQF's `magNewTime`).
    pub mag_new_reference_s: f64,
    /// Minimum rate at which the field must turn in the sensor frame, `|w x m/|m||`
    /// (rad/s), for time to count towards a new reference. Default 20 dps (VQF's
    /// `magNewMinGyr`, there on the plain rotation rate). Why on the field's own rate: a
    /// homogeneous field is fixed in the world, so in the sensor frame it turns as the
    /// gyroscope says and its world-frame vector stays put; a field that moves with the
    /// sensor (attached magnet: constant in the sensor frame) either turns in the world
    /// with the sensor (the 3D world-frame check fails) or, when the rotation is about
    /// the field itself, does not turn in the sensor frame (no evidence accrues). Either
    /// way it never becomes the reference by the time alone.
    pub mag_new_min_rate_rad_s: f64,
    /// Sensor-fixed offset (docs (14)): memory of the running mean of the residual
    /// `e = m - R^T m_ref` while the raw field is disturbed (s). A magnet attached to the
    /// sensor adds a constant `b` in the sensor frame, `m = R^T m_earth + b`, so `e = b`
    /// plus what the orientation error makes of `m_ref`; averaged over this long in the
    /// sensor frame while the sensor turns, the heading error's part (fixed in the world,
    /// turning in the sensor frame) averages out. Default 30 s (the gyro-only heading
    /// drifts ~0.1 dps during fast motion: 3 deg, 0.02 of the field, over that time).
    pub mag_offset_tau_s: f64,
    /// Largest RMS scatter of `e` about its mean, relative to the reference norm, for the
    /// offset to count as sensor-fixed (1). Default 0.05 (2.5 uT of a 50 uT field: a few
    /// degrees of heading drift plus the inclination error). A field fixed in the world
    /// (stationary magnet) turns in the sensor frame with the sensor and scatters by
    /// about its strength times the angle turned. 0 turns the offset estimate off.
    pub mag_offset_max_scatter: f64,
    /// Rest detection: max deviation of the gyroscope from its low-pass value (rad/s).
    pub rest_gyro_threshold_rad_s: f64,
    /// Rest detection: max deviation of the accelerometer from its low-pass (m/s^2).
    pub rest_accel_threshold_m_s2: f64,
    /// Rest detection: how long both must hold (s). Default 1.5 s.
    pub rest_min_duration_s: f64,
    /// Time constant of the rest-detection low-pass filters (s). Default 0.5 s.
    pub rest_filter_tau_s: f64,
    /// Noise of the bias measurement at rest, 1 sigma (rad/s). Default 0.03 dps.
    pub rest_bias_noise_rad_s: f64,
    /// Rest detection: largest change of the low-passed gyroscope (per axis, over the
    /// rest period so far) that still counts as rest (rad/s). Default 0.2 dps. At true
    /// rest the low-passed rate is the bias, constant within its noise (0.01 dps/sqrt(Hz)
    /// through the 0.5 s low-pass: 0.007 dps); a person holding a pose sways slowly
    /// (0.05-0.4 Hz, a few tenths of a dps), which passes `rest_gyro_threshold_rad_s` but
    /// would be learned as bias (measured on the simulator: 0.5-0.7 dps of bias error
    /// after the calibration pose, 2-5 deg of heading drift over 25 s).
    pub rest_bias_stability_rad_s: f64,
    /// The stability check above applies once the bias is known better than this
    /// (largest per-axis 1 sigma when a rest period begins, rad/s). Default 0.5 dps: an
    /// uncalibrated gyroscope (3 dps prior) still takes its first rest as it comes, sway
    /// included, because a bias off by a few tenths of a dps is far better than one off
    /// by a few dps.
    pub rest_bias_stability_below_sigma_rad_s: f64,
    /// Longest time step integrated in one go (s); larger gaps are integrated as this.
    pub max_dt_s: f64,
    /// Realignment (see [`OrientationFilter::realignments`]): while the sensor is quasi-
    /// static, an accelerometer that disagrees with the estimated inclination by more than
    /// this (rad) for `realign_after_s` means the state is wrong, not the measurement, and
    /// the filter starts over from the reading. Default 1.5 deg: at quasi-rest the
    /// (calibrated) accelerometer gives the vertical within a few tenths of a degree
    /// (postural sway accelerates the arm by mm/s^2), while a filter that keeps such an
    /// error sheds it only at a fraction of a degree per second (the bounded-influence
    /// update, eq. 12, limits the correction per step to `gate * P / |innovation|`) and
    /// meanwhile learns it as gyro bias (measured on the simulator: an upper arm left
    /// 3.0 deg off by a jump into the calibration pose, 0.6 dps of bias after 5 s). Over
    /// 160 simulated restarts mid-exercise (seed 11) the worst elbow RMSE after the
    /// calibration was 2.4 deg with 3 deg here, 1.3 deg with 1.5 deg; no BROAD trial
    /// realigns with either.
    pub realign_min_error_rad: f64,
    /// At the first quasi-static period after an initialisation from a reading that
    /// looked quasi-static too (see [`OrientationFilter::realignments`]), an accelerometer
    /// within this of the estimated inclination (rad) confirms that the sensor was still:
    /// the filter keeps its state. Default 1 deg (a still start agrees within a few
    /// tenths of a degree; one reading at the turning point of a movement can look still).
    pub settle_max_error_rad: f64,
    /// A filter that is not quasi-static for `realign_after_s` within this long after its
    /// initialisation settles anyway, without realigning, and learns its bias from then
    /// on (s). Default 10 s: by then the accelerometer low-pass (`accel_tau_s`) has
    /// forgotten the initialising reading, and a sensor that never rests (BROAD-like
    /// continuous motion) needs the bias estimate.
    pub settle_after_s: f64,
    /// How long the sensor must be quasi-static (and, once settled, the disagreement
    /// last) before the filter realigns (s). Default 0.5 s. Infinite: never (the filter
    /// is settled from its initialisation on).
    pub realign_after_s: f64,
    /// Quasi-static: bias-corrected rotation rate below this (rad/s). Default 5 dps (the
    /// centripetal and tangential accelerations of an arm segment turning that slowly are
    /// below 0.05 m/s^2, 0.3 deg of the vertical).
    pub realign_max_rate_rad_s: f64,
    /// Quasi-static: | |a| - g | below this (m/s^2). Default 0.5 m/s^2.
    pub realign_max_norm_error_m_s2: f64,
}

impl Default for FilterSettings {
    fn default() -> Self {
        FilterSettings {
            use_magnetometer: true,
            gyro_noise_rad_s_sqrt_hz: 1e-3,
            gyro_scale_error: 0.01,
            gyro_bias_sigma_init_rad_s: 3.0 * DEG,
            gyro_bias_random_walk_rad_s_sqrt_s: 1e-5,
            gyro_bias_clip_rad_s: 8.0 * DEG,
            accel_direction_noise_rad_sqrt_s: 5e-5,
            accel_tau_s: 3.0,
            accel_norm_noise_rad_sqrt_s_per_m_s2: 0.0,
            accel_gate_chi2: 16.0,
            accel_max_norm_error_m_s2: 100.0,
            mag_heading_noise_rad_sqrt_s: 0.03,
            mag_trust_tau_s: 60.0,
            mag_trust_floor: 0.3,
            mag_gate_chi2: 25.0,
            mag_norm_tolerance: 0.1,
            mag_dip_tolerance_rad: 10.0 * DEG,
            mag_ref_tau_s: 20.0,
            mag_max_rejection_s: 60.0,
            mag_rejection_factor: 2.0,
            mag_min_undisturbed_s: 0.5,
            mag_new_reference_s: 20.0,
            mag_new_min_rate_rad_s: 20.0 * DEG,
            mag_offset_tau_s: 30.0,
            mag_offset_max_scatter: 0.1,
            rest_gyro_threshold_rad_s: 2.0 * DEG,
            rest_accel_threshold_m_s2: 0.5,
            rest_min_duration_s: 1.5,
            rest_filter_tau_s: 0.5,
            rest_bias_noise_rad_s: 0.03 * DEG,
            rest_bias_stability_rad_s: 0.2 * DEG,
            rest_bias_stability_below_sigma_rad_s: 0.5 * DEG,
            max_dt_s: 0.1,
            realign_min_error_rad: 1.5 * DEG,
            settle_max_error_rad: 1.0 * DEG,
            settle_after_s: 10.0,
            realign_after_s: 0.5,
            realign_max_rate_rad_s: 5.0 * DEG,
            realign_max_norm_error_m_s2: 0.5,
        }
    }
}

impl FilterSettings {
    /// The defaults for a sensor whose readings have the agent's sensor calibration
    /// applied (`calibration::SensorCalibration::apply`: gyroscope bias removed): the
    /// initial bias uncertainty is that of the calibration, 0.1 dps (the still mean is
    /// within 0.04 dps of the simulator's true bias; the MPU-9250 bias then wanders),
    /// instead of the 3 dps of an uncalibrated part. With it the filter does not take the
    /// postural sway of the calibration pose for bias (`rest_bias_stability_rad_s`).
    pub fn calibrated() -> Self {
        FilterSettings {
            gyro_bias_sigma_init_rad_s: 0.1 * DEG,
            ..FilterSettings::default()
        }
    }
}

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

/// First-order low-pass with a time constant, tolerant of irregular steps.
#[derive(Debug, Clone, Copy)]
struct LowPass3 {
    value: Vector3<f64>,
    initialised: bool,
}

impl LowPass3 {
    fn new() -> Self {
        LowPass3 {
            value: Vector3::zeros(),
            initialised: false,
        }
    }
    fn update(&mut self, x: &Vector3<f64>, dt: f64, tau: f64) -> Vector3<f64> {
        if !self.initialised {
            self.value = *x;
            self.initialised = true;
        } else {
            let alpha = dt / (tau + dt);
            self.value += alpha * (x - self.value);
        }
        self.value
    }
}

/// Second-order Butterworth low-pass, three channels, direct form II transposed.
/// Bilinear transform with pre-warping; cut-off `fc = sqrt(2) / (2 pi tau)` so that `tau`
/// is the time constant of the non-oscillating part of the step response (the
/// parametrisation of VQF, Laidig & Seel 2023, eq. 12).
#[derive(Debug, Clone, Copy)]
struct Butterworth3 {
    b: [f64; 3],
    a: [f64; 2],
    state: [[f64; 2]; 3],
    coeff_dt_s: f64,
    coeff_tau_s: f64,
    last: Vector3<f64>,
    initialised: bool,
}

impl Butterworth3 {
    fn new() -> Self {
        Butterworth3 {
            b: [0.0; 3],
            a: [0.0; 2],
            state: [[0.0; 2]; 3],
            coeff_dt_s: 0.0,
            coeff_tau_s: 0.0,
            last: Vector3::zeros(),
            initialised: false,
        }
    }

    fn set_coefficients(&mut self, dt: f64, tau: f64) {
        let fc = std::f64::consts::SQRT_2 / (2.0 * std::f64::consts::PI * tau);
        let c = (std::f64::consts::PI * fc * dt).tan();
        let d = c * c + std::f64::consts::SQRT_2 * c + 1.0;
        let b0 = c * c / d;
        self.b = [b0, 2.0 * b0, b0];
        self.a = [
            2.0 * (c * c - 1.0) / d,
            (1.0 - std::f64::consts::SQRT_2 * c + c * c) / d,
        ];
        self.coeff_dt_s = dt;
        self.coeff_tau_s = tau;
    }

    /// Steady state at `x` (output = input = x).
    fn reset(&mut self, x: &Vector3<f64>) {
        for i in 0..3 {
            self.state[i] = [x[i] * (1.0 - self.b[0]), x[i] * (self.b[2] - self.a[1])];
        }
        self.last = *x;
        self.initialised = true;
    }

    fn update(&mut self, x: &Vector3<f64>, dt: f64, tau: f64) -> Vector3<f64> {
        if tau <= 0.0 || dt <= 0.0 {
            self.last = *x;
            return *x;
        }
        // Recompute for a new (nominal) step; the state is re-seated at the last output
        // so the output stays continuous.
        if (dt - self.coeff_dt_s).abs() > 0.05 * self.coeff_dt_s || tau != self.coeff_tau_s {
            self.set_coefficients(dt, tau);
            if self.initialised {
                let last = self.last;
                self.reset(&last);
            }
        }
        if !self.initialised {
            self.reset(x);
            return *x;
        }
        let mut y = Vector3::zeros();
        for i in 0..3 {
            let yi = self.b[0] * x[i] + self.state[i][0];
            self.state[i][0] = self.b[1] * x[i] - self.a[0] * yi + self.state[i][1];
            self.state[i][1] = self.b[2] * x[i] - self.a[1] * yi;
            y[i] = yi;
        }
        self.last = y;
        y
    }
}

/// Skew-symmetric cross-product matrix, `skew(a) b = a x b`.
fn skew(a: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -a.z, a.y, a.z, 0.0, -a.x, -a.y, a.x, 0.0)
}

/// Smallest rotation (rad, integrated `|w| dt`) since the offset estimate began before it
/// may be used, docs (14): until the sensor has turned, a field fixed in the world and a
/// field fixed to the sensor look the same (both are constant in the sensor frame).
/// 90 deg: a world-fixed disturbance of strength `D` then scatters by about `D / 2`, far
/// above `mag_offset_max_scatter` for any disturbance worth correcting.
const OFFSET_MIN_ROTATION_RAD: f64 = 90.0 * DEG;

/// The residual must scatter at most this fraction as much in the sensor frame as in the
/// world frame, docs (14): constant in the sensor frame and turning in the world is a
/// field that moves with the sensor; the orientation error's part of the residual (and a
/// world-fixed disturbance) is the other way round, and a field that varies in space
/// (a stationary magnet passed by) scatters in both.
const OFFSET_MAX_SCATTER_RATIO: f64 = 0.5;

/// Running estimate of a sensor-fixed field offset `b` (docs (14)): exponentially
/// weighted mean of the residual `e = m - R^T m_ref` in the sensor frame (a growing-window
/// mean until `mag_offset_tau_s`), the mean square of `e` about it, and the rotation
/// since the estimate began.
#[derive(Debug, Clone, Copy, Default)]
struct OffsetTracker {
    b: Vector3<f64>,
    scatter2: f64,
    /// The same mean and mean square of `R e`, in the world frame.
    b_world: Vector3<f64>,
    scatter2_world: f64,
    age_s: f64,
    rotation_rad: f64,
}

impl OffsetTracker {
    fn update(
        &mut self,
        e: &Vector3<f64>,
        q: &UnitQuaternion<f64>,
        dt: f64,
        rate_rad_s: f64,
        tau_s: f64,
    ) {
        let alpha = if self.age_s <= 0.0 {
            1.0
        } else {
            dt / (self.age_s + dt).min(tau_s.max(dt))
        };
        self.b += alpha * (e - self.b);
        self.scatter2 += alpha * ((e - self.b).norm_squared() - self.scatter2);
        let e_world = q * e;
        self.b_world += alpha * (e_world - self.b_world);
        self.scatter2_world +=
            alpha * ((e_world - self.b_world).norm_squared() - self.scatter2_world);
        self.age_s += dt.max(1e-9);
        self.rotation_rad += rate_rad_s * dt;
    }

    /// Sensor-fixed beyond doubt: turned enough, and `e` stayed put in the sensor frame.
    fn verified(&self, max_scatter: f64) -> bool {
        self.rotation_rad >= OFFSET_MIN_ROTATION_RAD
            && self.scatter2 < max_scatter * max_scatter
            && self.scatter2 < OFFSET_MAX_SCATTER_RATIO.powi(2) * self.scatter2_world
    }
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
                self.update_bias_at_rest(&mut dx);
            }
        }
        if accel_ok && gyro_ok && dt > 0.0 && self.should_realign(s, dt) {
            self.inject(&dx);
            dx = Vector6::zeros();
            self.realign(&s.accel_m_s2);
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

    /// The initial bias uncertainty is that of a calibrated gyroscope (below the level at
    /// which the rest detector, too, treats the bias as known).
    fn bias_known_at_start(&self) -> bool {
        self.settings.gyro_bias_sigma_init_rad_s
            < self.settings.rest_bias_stability_below_sigma_rad_s
    }

    /// Slow rotation and |a| near g: the accelerometer measures gravity alone. (An
    /// uncalibrated gyroscope whose bias is not known yet may read more than
    /// `realign_max_rate_rad_s` at rest: it becomes quasi-static once the rest detector
    /// has measured the bias.)
    fn is_quasi_static(&self, gyro: &Vector3<f64>, accel: &Vector3<f64>) -> bool {
        let st = &self.settings;
        (gyro - self.bias).norm_squared() < st.realign_max_rate_rad_s.powi(2)
            && (accel.norm() - GRAVITY_M_S2).abs() < st.realign_max_norm_error_m_s2
    }

    /// Whether the filter should start over from this reading (see
    /// [`Self::realignments`]): at the end of the first quasi-static `realign_after_s`
    /// when the accelerometer disagrees by more than `settle_max_error_rad` (else the
    /// filter settles as it is), or later when it disagrees by more than
    /// `realign_min_error_rad` for that long.
    fn should_realign(&mut self, s: &ImuSample, dt: f64) -> bool {
        let st = self.settings;
        self.since_initialised_s += dt;
        if !self.settled && self.since_initialised_s >= st.settle_after_s {
            self.settled = true;
        }
        if !self.is_quasi_static(&s.gyro_rad_s, &s.accel_m_s2) {
            self.quasi_static_s = 0.0;
            self.realign_disagree_s = 0.0;
            return false;
        }
        self.quasi_static_s += dt;
        let up = up_in_sensor(&self.q);
        if !self.settled {
            if self.quasi_static_s < st.realign_after_s {
                return false;
            }
            self.settled = true;
            self.quasi_static_s = 0.0;
            return !self.initialised_quasi_static
                || angle_exceeds(
                    &s.accel_m_s2,
                    &up,
                    st.settle_max_error_rad,
                    self.settle_tan2,
                );
        }
        if angle_exceeds(
            &s.accel_m_s2,
            &up,
            st.realign_min_error_rad,
            self.realign_tan2,
        ) {
            self.realign_disagree_s += dt;
        } else {
            self.realign_disagree_s = 0.0;
        }
        self.realign_disagree_s >= st.realign_after_s
    }

    /// Starts over from a quasi-static reading as [`Self::initialise`] does, keeping the
    /// gyroscope bias and its uncertainty: the inclination is levelled to the measured
    /// vertical by the smallest rotation (about a horizontal axis, so the heading is kept
    /// where the magnetometer cannot set it: 6D, or no reading yet), the attitude
    /// uncertainty is the initial one, the accelerometer low-pass restarts from this
    /// reading, and with the magnetometer the heading and the field reference are taken
    /// again from the next reading.
    fn realign(&mut self, accel: &Vector3<f64>) {
        let measured_up = accel.normalize();
        let estimated_up = up_in_sensor(&self.q);
        // q' measured_up = z_W = q estimated_up, so q' = q R with R measured -> estimated.
        let level =
            UnitQuaternion::rotation_between(&measured_up, &estimated_up).unwrap_or_else(|| {
                let (axis, _) = orthonormal_pair(&measured_up);
                UnitQuaternion::from_scaled_axis(axis * std::f64::consts::PI)
            });
        self.heading_corrections_rad += (self.q * level.scaled_axis()).z;
        self.q = UnitQuaternion::new_normalize((self.q * level).into_inner());
        let sa2 = INITIAL_ATTITUDE_SIGMA_RAD.powi(2);
        let p22 = self.p.fixed_view::<3, 3>(3, 3).into_owned();
        self.p = Matrix6::zeros();
        self.p
            .fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&(Matrix3::identity() * sa2));
        self.p.fixed_view_mut::<3, 3>(3, 3).copy_from(&p22);
        self.accel_inertial_lp.reset(&(self.q_inertial * accel));
        if self.settings.use_magnetometer {
            // The heading and the field's reference dip were derived against the wrong
            // vertical: both are taken again from the next reading, as at the start (the
            // Kalman updates would shed a large heading error only as 1 / (1 + n P0 / R)
            // over n readings: a fifth of it after 3 s).
            self.mag_state = MagState::NoReference;
            self.heading_initialised = false;
            self.mag_disturbed_s = 0.0;
            self.mag_candidate_s = 0.0;
            self.offset = OffsetTracker::default();
            self.offset_in_use = false;
        }
        self.settled = true;
        self.quasi_static_s = 0.0;
        self.realign_disagree_s = 0.0;
        self.realignments += 1;
    }

    /// VQF-style rest detection (Laidig & Seel 2023, sec. IV-B): gyroscope and
    /// accelerometer stay close to their low-pass values for `rest_min_duration_s`.
    fn detect_rest(&mut self, gyro: &Vector3<f64>, accel: Option<&Vector3<f64>>, dt: f64) {
        let st = &self.settings;
        let g_lp = self.rest_gyro_lp.update(gyro, dt, st.rest_filter_tau_s);
        // Squared norms against squared thresholds: the same test without a sqrt.
        let mut still = (gyro - g_lp).norm_squared() < st.rest_gyro_threshold_rad_s.powi(2)
            && g_lp.norm_squared() < st.gyro_bias_clip_rad_s.powi(2);
        if let Some(a) = accel {
            let a_lp = self.rest_accel_lp.update(a, dt, st.rest_filter_tau_s);
            still &= (a - a_lp).norm_squared() < st.rest_accel_threshold_m_s2.powi(2);
        }
        if still {
            // The low-passed rate must stay constant (it is the bias): a slowly changing
            // one is slow motion such as postural sway, not rest. Checked for rest periods
            // that begin with the bias already known (see the setting).
            if self.rest_time_s == 0.0 {
                self.rest_lp_min = g_lp;
                self.rest_lp_max = g_lp;
                self.rest_check_stability =
                    self.gyro_bias_sigma_rad_s().amax() < st.rest_bias_stability_below_sigma_rad_s;
            } else {
                self.rest_lp_min = self.rest_lp_min.inf(&g_lp);
                self.rest_lp_max = self.rest_lp_max.sup(&g_lp);
            }
            if self.rest_check_stability
                && (self.rest_lp_max - self.rest_lp_min).amax() > st.rest_bias_stability_rad_s
            {
                still = false;
            }
        }
        if still {
            self.rest_time_s += dt;
        } else {
            self.rest_time_s = 0.0;
        }
        self.at_rest = self.rest_time_s >= st.rest_min_duration_s;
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

    /// Scalar measurement update with row Jacobian `h`, innovation `nu`, variance `r`;
    /// eq. (7). An innovation beyond the gate (normalised squared innovation
    /// `nu^2 / s > gate_chi2`) is not thrown away but down-weighted: `r` is inflated so
    /// that it sits exactly on the gate (a Huber-type bounded-influence update, eq. 12).
    /// This bounds the damage of an outlier without ever locking the filter out.
    ///
    /// Scalar measurements of one sensor reading are processed sequentially on the same
    /// linearisation point: `dx` accumulates the correction (the innovation is reduced by
    /// `H dx` of the earlier ones) and is injected once by the caller.
    ///
    /// This entry point is for a row that touches only the attitude, `h = [h_theta, 0]`
    /// (the accelerometer's and magnetometer's): `P h^T = P[:, 0..3] h_theta^T` takes 18
    /// products instead of 36.
    fn update_attitude(
        &mut self,
        dx: &mut Vector6<f64>,
        h_theta: &Vector3<f64>,
        nu: f64,
        r: f64,
        gate_chi2: f64,
    ) {
        let ph: Vector6<f64> = self.p.fixed_columns::<3>(0) * h_theta;
        let hph = h_theta.dot(&ph.fixed_rows::<3>(0));
        let hdx = h_theta.dot(&dx.fixed_rows::<3>(0));
        self.apply_scalar(dx, &ph, hph, nu - hdx, r, gate_chi2);
    }

    /// [`Self::update_attitude`] for the row `h = e_(3+i)` (bias component `i` measured
    /// directly): `P h^T` is P's column.
    fn update_bias_component(
        &mut self,
        dx: &mut Vector6<f64>,
        i: usize,
        nu: f64,
        r: f64,
        gate_chi2: f64,
    ) {
        let ph: Vector6<f64> = self.p.column(3 + i).into_owned();
        let (hph, hdx) = (ph[3 + i], dx[3 + i]);
        self.apply_scalar(dx, &ph, hph, nu - hdx, r, gate_chi2);
    }

    /// The common part of the scalar updates, given `ph = P h^T`, `hph = h P h^T` and the
    /// innovation already reduced by `h dx`.
    fn apply_scalar(
        &mut self,
        dx: &mut Vector6<f64>,
        ph: &Vector6<f64>,
        hph: f64,
        nu: f64,
        r: f64,
        gate_chi2: f64,
    ) {
        let mut s = hph + r;
        if s.is_nan() || s <= 0.0 || !nu.is_finite() {
            return;
        }
        if nu * nu > gate_chi2 * s {
            // r inflated to s - hph: the innovation then sits exactly on the gate.
            s = nu * nu / gate_chi2;
        }
        // For the gain that is optimal for this (possibly inflated) r, the Joseph form
        // (I - K H) P (I - K H)^T + K r K^T equals P - (P H^T)(P H^T)^T / S exactly; the
        // latter costs 21 products on the upper triangle (mirrored, so P stays exactly
        // symmetric) instead of ~500.
        let k = ph * s.recip();
        *dx += k * nu;
        for a in 0..6 {
            for b in a..6 {
                let d = k[a] * ph[b];
                self.p[(a, b)] -= d;
                if a != b {
                    self.p[(b, a)] -= d;
                }
            }
        }
    }

    /// Bias measurement at rest, eq. (11): the low-passed gyroscope reads the bias.
    fn update_bias_at_rest(&mut self, dx: &mut Vector6<f64>) {
        let z = self.rest_gyro_lp.value;
        let r = self.settings.rest_bias_noise_rad_s.powi(2);
        for i in 0..3 {
            let nu = z[i] - self.bias[i];
            self.update_bias_component(dx, i, nu, r, f64::INFINITY);
        }
    }

    /// Accelerometer update, eqs. (5)-(6): measured up direction y = a/|a| against the
    /// predicted h = R^T e_z; H = [[h]x, 0].
    fn update_accel(&mut self, dx: &mut Vector6<f64>, accel: &Vector3<f64>, dt: f64) {
        let st = self.settings;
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
        let (u1, u2) = orthonormal_pair(&h);
        for (u, row3) in [(u1, -u2), (u2, u1)] {
            let innov = u.dot(&nu);
            self.update_attitude(dx, &row3, innov, sigma2, st.accel_gate_chi2);
        }
    }

    /// Sensor-fixed offset, docs (14): while the raw field is disturbed, the residual
    /// `e = m - R^T m_ref` (`m_ref` the reference field as a world vector: norm, dip and
    /// horizontal direction) is averaged in the sensor frame. For a magnet attached to
    /// the sensor, `m = R^T m_earth + b`, so `e = b` up to the orientation error. Once the
    /// sensor has turned `OFFSET_MIN_ROTATION_RAD` with `e` constant in the sensor frame
    /// (scatter below `mag_offset_max_scatter`), the corrected field `m - b` is returned
    /// if it passes the reference's norm and dip tests.
    fn offset_corrected(
        &mut self,
        raw: &Vector3<f64>,
        dt: f64,
        matches: &dyn Fn(&Vector3<f64>, f64, f64) -> bool,
    ) -> Option<Vector3<f64>> {
        let st = self.settings;
        if st.mag_offset_max_scatter <= 0.0 || !self.heading_initialised {
            return None;
        }
        let key = [
            self.mag_ref_norm,
            self.mag_ref_dip_rad,
            self.mag_ref_heading_rad,
        ];
        if key != self.mag_ref_world.0 {
            let (sd, cd) = self.mag_ref_dip_rad.sin_cos();
            let (sh, ch) = self.mag_ref_heading_rad.sin_cos();
            self.mag_ref_world = (key, self.mag_ref_norm * Vector3::new(cd * sh, cd * ch, -sd));
        }
        let m_ref_world = self.mag_ref_world.1;
        let e = raw - self.q.inverse() * m_ref_world;
        self.offset
            .update(&e, &self.q, dt, self.last_omega.norm(), st.mag_offset_tau_s);
        if !self
            .offset
            .verified(st.mag_offset_max_scatter * self.mag_ref_norm)
        {
            return None;
        }
        let corrected = raw - self.offset.b;
        matches(&corrected, self.mag_ref_norm, self.mag_ref_dip_rad).then_some(corrected)
    }

    /// Magnetometer heading update, eqs. (9)-(10): the field rotated to the world frame
    /// should have no east component; innovation = atan2(m_e, m_n), H = [h^T, 0]
    /// (heading error about world z, expressed in the sensor frame).
    fn update_mag(&mut self, dx: &mut Vector6<f64>, raw: &Vector3<f64>, t_s: f64) {
        let st = self.settings;
        let dt = match self.last_mag_t_s {
            Some(t0) => (t_s - t0).clamp(0.0, st.max_dt_s.max(1.0)),
            None => 0.0,
        };
        self.last_mag_t_s = Some(t_s);
        let up = up_in_sensor(&self.q);
        if self.mag_state == MagState::NoReference {
            self.mag_ref_norm = raw.norm();
            self.mag_ref_dip_rad = (-raw.dot(&up) / raw.norm()).clamp(-1.0, 1.0).asin();
            self.mag_ref_heading_rad = 0.0;
            self.mag_match_s = st.mag_min_undisturbed_s;
            self.mag_state = MagState::Undisturbed;
            self.offset = OffsetTracker::default();
            self.offset_in_use = false;
        }
        let tol_norm = st.mag_norm_tolerance;
        let tol_dip = st.mag_dip_tolerance_rad;
        let norm_dip = |m: &Vector3<f64>| {
            let norm = m.norm();
            (norm, (-m.dot(&up) / norm).clamp(-1.0, 1.0).asin())
        };
        let matches = |m: &Vector3<f64>, ref_norm: f64, ref_dip: f64| {
            let (norm, dip) = norm_dip(m);
            (norm - ref_norm).abs() < tol_norm * ref_norm && (dip - ref_dip).abs() < tol_dip
        };
        // Disturbance check of the raw field against the reference: norm and dip (VQF's
        // two tests), and the match must have lasted `mag_min_undisturbed_s` to end a
        // disturbance (also one that the offset estimate (14) was bridging).
        let (raw_norm, raw_dip) = norm_dip(raw);
        let raw_matches = (raw_norm - self.mag_ref_norm).abs() < tol_norm * self.mag_ref_norm
            && (raw_dip - self.mag_ref_dip_rad).abs() < tol_dip;
        self.mag_match_s = if raw_matches {
            self.mag_match_s + dt
        } else {
            0.0
        };
        // While the offset estimate is in use, a raw field that matches as well as the
        // corrected one (an attached magnet at an orientation where its field adds up to
        // a plausible norm and dip) does not end it; only one that matches where the
        // corrected one does not (the magnet was removed).
        let raw_undisturbed = raw_matches
            && ((self.mag_state == MagState::Undisturbed && !self.offset_in_use)
                || self.mag_match_s >= st.mag_min_undisturbed_s)
            && !(self.offset_in_use
                && matches(
                    &(raw - self.offset.b),
                    self.mag_ref_norm,
                    self.mag_ref_dip_rad,
                ));
        let mut mag = *raw;
        let mut noise_factor = 1.0;
        if raw_undisturbed {
            self.mag_state = MagState::Undisturbed;
            self.mag_disturbed_s = 0.0;
            self.mag_candidate_s = 0.0;
            self.offset = OffsetTracker::default();
            self.offset_in_use = false;
            if dt > 0.0 {
                let alpha = dt / (st.mag_ref_tau_s + dt);
                self.mag_ref_norm += alpha * (raw_norm - self.mag_ref_norm);
                self.mag_ref_dip_rad += alpha * (raw_dip - self.mag_ref_dip_rad);
            }
        } else if let Some(corrected) = self.offset_corrected(raw, dt, &matches) {
            mag = corrected;
            // (14): the field minus a verified sensor-fixed offset is the reference field.
            self.mag_state = MagState::Undisturbed;
            self.mag_disturbed_s = 0.0;
            self.mag_candidate_s = 0.0;
            self.offset_in_use = true;
        } else {
            self.offset_in_use = false;
            let mag = raw;
            let (norm, dip) = (raw_norm, raw_dip);
            let m_world = self.q * mag;
            let horizontal2 = m_world.x * m_world.x + m_world.y * m_world.y;
            let field_heading = m_world.x.atan2(m_world.y);
            let matches = |ref_norm: f64, ref_dip: f64| {
                (norm - ref_norm).abs() < st.mag_norm_tolerance * ref_norm
                    && (dip - ref_dip).abs() < st.mag_dip_tolerance_rad
            };
            self.mag_disturbed_s += dt;
            // Candidate new reference (e.g. the user moved to another room): a field that
            // stays fixed in the world frame in all three components - norm, dip and
            // horizontal direction, the latter against the gyro-propagated heading -
            // while it turns in the sensor frame is homogeneous. A field that moves with
            // the sensor fails one of the two (see `mag_new_min_rate_rad_s`).
            let consistent = self.mag_candidate_s > 0.0
                && matches(self.mag_candidate_norm, self.mag_candidate_dip_rad)
                && horizontal2 > (0.05 * norm).powi(2)
                && wrap_pi(field_heading - self.mag_candidate_heading_rad).abs()
                    < st.mag_dip_tolerance_rad;
            if consistent {
                let field_rate = self.last_omega.cross(mag).norm() / norm;
                if field_rate > st.mag_new_min_rate_rad_s {
                    self.mag_candidate_s += dt;
                }
                let alpha = dt / (1.0 + dt);
                self.mag_candidate_norm += alpha * (norm - self.mag_candidate_norm);
                self.mag_candidate_dip_rad += alpha * (dip - self.mag_candidate_dip_rad);
                self.mag_candidate_heading_rad +=
                    alpha * wrap_pi(field_heading - self.mag_candidate_heading_rad);
            } else {
                self.mag_candidate_norm = norm;
                self.mag_candidate_dip_rad = dip;
                self.mag_candidate_heading_rad = field_heading;
                self.mag_candidate_s = 1e-9;
            }
            if self.mag_candidate_s >= st.mag_new_reference_s {
                // Adopted with its own horizontal direction: the heading is kept as the
                // gyroscope carried it, not turned to make the new field point north.
                self.mag_ref_norm = self.mag_candidate_norm;
                self.mag_ref_dip_rad = self.mag_candidate_dip_rad;
                self.mag_ref_heading_rad = self.mag_candidate_heading_rad;
                self.mag_state = MagState::Undisturbed;
                self.mag_match_s = st.mag_min_undisturbed_s;
                self.mag_disturbed_s = 0.0;
                self.mag_candidate_s = 0.0;
            } else if self.mag_disturbed_s >= st.mag_max_rejection_s
                && self.mag_candidate_s >= 0.25 * st.mag_new_reference_s
            {
                // Long rejected, and the field has been fixed in the world while turning
                // in the sensor frame for a quarter of the time a new reference needs: an
                // odd but homogeneous field, used with inflated noise so that the heading
                // does not drift forever. A field that moves with the sensor resets the
                // candidate whenever the sensor turns about another axis than the
                // magnet's field and is not used (the gyroscope alone is better than a
                // wrong north; with 0.5 s here, a 500 uT offset on the simulator got
                // through for moments and turned the heading 2.3 deg).
                self.mag_state = MagState::DisturbedLong;
                noise_factor = st.mag_rejection_factor;
            } else {
                self.mag_state = MagState::Disturbed;
                return;
            }
        }

        // The field in the filter's world frame and its horizontal direction (from north
        // towards east): the heading measurement of eq. (9).
        let norm = if self.offset_in_use {
            mag.norm()
        } else {
            raw_norm
        };
        let m_world = self.q * mag;
        let horizontal2 = m_world.x * m_world.x + m_world.y * m_world.y;
        let field_heading = m_world.x.atan2(m_world.y);
        if horizontal2 < (0.05 * norm).powi(2) {
            return; // field nearly vertical: heading unobservable
        }
        let nu = wrap_pi(field_heading - self.mag_ref_heading_rad);
        if !self.heading_initialised {
            // First usable reading (the first samples had none): set the heading directly.
            self.q = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), nu) * self.q;
            self.heading_initialised = true;
            return;
        }
        let dt_reading = if dt > 0.0 {
            dt
        } else {
            self.dt_nominal_s.max(1e-3)
        };
        // Trust earned by a field that keeps matching (`mag_trust_tau_s`); not for an
        // inflated DisturbedLong update (noise_factor > 1).
        // trust = max(1 / sqrt(1 + t / tau), floor), used squared (no sqrt).
        let trust2 = if st.mag_trust_tau_s > 0.0 && noise_factor == 1.0 {
            (1.0 + self.mag_match_s / st.mag_trust_tau_s)
                .recip()
                .max(st.mag_trust_floor.max(0.0).powi(2))
        } else {
            1.0
        };
        let r = (st.mag_heading_noise_rad_sqrt_s * noise_factor).powi(2) * trust2 / dt_reading;
        self.update_attitude(dx, &up, nu, r, st.mag_gate_chi2);
    }
}

/// Angle wrapped to (-pi, pi].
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
fn angle_exceeds(a: &Vector3<f64>, b: &Vector3<f64>, theta: f64, tan2: f64) -> bool {
    if !(0.0..std::f64::consts::FRAC_PI_2).contains(&theta) {
        return angle_between(a, b) > theta;
    }
    let d = a.dot(b);
    d <= 0.0 || a.cross(b).norm_squared() > d * d * tan2
}

/// Angle between two vectors (rad), robust near 0 and pi.
fn angle_between(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    a.cross(b).norm().atan2(a.dot(b))
}

/// World up (e_z) in sensor coordinates, R(q)^T e_z: the third row of R(q).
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
mod tests {
    use super::*;
    use crate::metrics::error_angles;

    const G: f64 = 9.81;
    const DT: f64 = 0.01;

    #[test]
    fn the_series_exponential_is_the_exact_map() {
        // Against nalgebra's sin/cos map, for angles from 1e-9 rad to past the 0.05 rad
        // switch, on several axes.
        for axis in [
            Vector3::new(1.0, 0.0, 0.0),
            Vector3::new(0.3, -0.5, 0.8).normalize(),
            Vector3::new(-0.7, 0.7, 0.1).normalize(),
        ] {
            for angle in [1e-9, 1e-5, 1e-3, 0.01, 0.03, 0.049_999, 0.05, 0.2, 3.0] {
                let theta = axis * angle;
                let ours = exp_rotation(&theta);
                let exact = UnitQuaternion::from_scaled_axis(theta);
                let d = (ours.into_inner().coords - exact.into_inner().coords).amax();
                assert!(d < 2e-16, "angle {angle}: components differ by {d:e}");
                assert!((ours.into_inner().norm() - 1.0).abs() < 2e-16);
            }
        }
    }

    #[test]
    fn the_angle_test_without_atan2_agrees_with_the_angle() {
        let b = Vector3::new(0.1, -0.2, 0.97);
        for theta_deg in [0.0, 0.5, 1.0, 1.5, 10.0, 89.0, 120.0] {
            let theta = theta_deg * DEG;
            let tan2 = theta.tan().powi(2);
            // Vectors at known angles from b, away from the threshold by 1e-6 rad.
            let (u, _) = orthonormal_pair(&b.normalize());
            for delta in [-1e-6, 1e-6] {
                let phi = theta + delta;
                if phi < 0.0 {
                    continue;
                }
                let a = 9.8 * (b.normalize() * phi.cos() + u * phi.sin());
                assert_eq!(
                    angle_exceeds(&a, &b, theta, tan2),
                    delta > 0.0,
                    "theta {theta_deg} deg, delta {delta}"
                );
            }
        }
    }

    #[test]
    fn angles_wrap_to_the_half_open_interval() {
        use std::f64::consts::PI;
        for (a, want) in [
            (0.0, 0.0),
            (PI, PI),
            (-PI, PI),
            (1.5 * PI, -0.5 * PI),
            (-1.5 * PI, 0.5 * PI),
            (3.0 * PI, PI),
            (7.5 * PI, -0.5 * PI),
            (-7.5 * PI, 0.5 * PI),
        ] {
            let w = wrap_pi(a);
            assert!((w - want).abs() < 1e-12, "wrap_pi({a}) = {w}, want {want}");
            assert!(w > -PI && w <= PI);
        }
    }

    fn field_world() -> Vector3<f64> {
        Vector3::new(0.0, 20.0, -44.0)
    }

    /// A reading of a sensor at orientation `q` turning at `rate_rad_s` (sensor frame)
    /// with linear acceleration `lin_world_m_s2`.
    fn reading(
        t_s: f64,
        q: &UnitQuaternion<f64>,
        rate_rad_s: Vector3<f64>,
        lin_world_m_s2: Vector3<f64>,
    ) -> ImuSample {
        ImuSample {
            t_s,
            gyro_rad_s: rate_rad_s,
            accel_m_s2: q.inverse() * (Vector3::new(0.0, 0.0, G) + lin_world_m_s2),
            mag: Some(q.inverse() * field_world()),
        }
    }

    /// An arm-like swing about one sensor axis, 0.5 Hz, up to 144 dps, with 1-2 m/s^2 of
    /// linear acceleration (zero mean): orientation, body rate and acceleration at t.
    fn swing(
        q0: &UnitQuaternion<f64>,
        t: f64,
    ) -> (UnitQuaternion<f64>, Vector3<f64>, Vector3<f64>) {
        let axis = Vector3::new(1.0, 0.3, 0.0).normalize();
        let w = std::f64::consts::PI;
        let theta = 0.8 * (w * t + 0.7).sin();
        let rate = axis * 0.8 * w * (w * t + 0.7).cos();
        let lin = Vector3::new(2.0 * (w * t).cos(), 0.0, (2.0 * w * t).sin());
        (
            q0 * UnitQuaternion::from_scaled_axis(axis * theta),
            rate,
            lin,
        )
    }

    /// Started mid-swing (the agent restarted during an exercise), then held still, then
    /// swinging again: the first still half second realigns the filter, which is then as
    /// accurate as one started still, and its gyro bias was not corrupted by the
    /// initial error.
    #[test]
    fn a_filter_started_while_moving_realigns_when_held_still() {
        let q0 = UnitQuaternion::from_euler_angles(0.4, -0.2, 1.0);
        let bias = Vector3::new(0.03, -0.02, 0.04).map(f64::to_radians);
        let mut f = OrientationFilter::new(FilterSettings::calibrated());
        let (q_stop, _, _) = swing(&q0, 4.0);
        let (mut worst_before, mut worst_after) = (0.0f64, 0.0f64);
        for k in 0..1200 {
            let t = k as f64 * DT;
            let s = if t < 4.0 {
                let (q, rate, lin) = swing(&q0, t);
                (reading(t, &q, rate + bias, lin), q)
            } else if t < 7.0 {
                (reading(t, &q_stop, bias, Vector3::zeros()), q_stop)
            } else {
                let (q, rate, lin) = swing(&q0, t - 3.0);
                (reading(t, &q, rate + bias, lin), q)
            };
            let est = f.update(&s.0);
            let e = error_angles(&est, &s.1);
            if t < 4.0 {
                // Measured: 26 deg off at the start (the linear acceleration tilts the
                // first reading's vertical and with it the heading), 19 deg after 4 s.
                worst_before = worst_before.max(e.total_rad.to_degrees());
            } else if (5.0..7.0).contains(&t) {
                assert!(
                    e.inclination_rad.to_degrees() < 0.3 && e.total_rad.to_degrees() < 1.0,
                    "t = {t:.2}: {e:?}"
                );
                // The calibration gives 0.1 dps; the initial error did not get into it.
                let bias_err_dps = (f.gyro_bias_rad_s() - bias).norm().to_degrees();
                assert!(
                    bias_err_dps < 0.1,
                    "t = {t:.2}: bias off by {bias_err_dps} dps"
                );
            } else if t >= 7.0 {
                worst_after = worst_after.max(e.total_rad.to_degrees());
            }
        }
        assert!(
            worst_before > 10.0,
            "the start was not off: {worst_before} deg"
        );
        assert_eq!(f.realignments(), 1);
        assert!(worst_after < 2.0, "{worst_after} deg while swinging again");
    }

    /// The input stops for 1 s while the sensor turns 120 deg (a serial gap), then it is
    /// still: the gap is integrated as `max_dt_s` of zero rate, so the filter is 120 deg
    /// off; half a second of quasi-rest realigns it (9D: heading from the field again;
    /// 6D: the inclination).
    #[test]
    fn a_gap_while_the_sensor_turned_is_realigned_at_rest() {
        for use_magnetometer in [true, false] {
            let settings = FilterSettings {
                use_magnetometer,
                ..FilterSettings::calibrated()
            };
            let mut f = OrientationFilter::new(settings);
            let qa = UnitQuaternion::from_euler_angles(0.2, 0.1, -0.5);
            let qb =
                qa * UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 120f64.to_radians(), 0.0));
            for k in 0..200 {
                f.update(&reading(
                    k as f64 * DT,
                    &qa,
                    Vector3::zeros(),
                    Vector3::zeros(),
                ));
            }
            assert_eq!(f.realignments(), 0, "a still start keeps its state");
            let mut last = UnitQuaternion::identity();
            for k in 300..450 {
                last = f.update(&reading(
                    k as f64 * DT,
                    &qb,
                    Vector3::zeros(),
                    Vector3::zeros(),
                ));
            }
            let e = error_angles(&last, &qb);
            assert_eq!(f.realignments(), 1, "9D {use_magnetometer}");
            assert!(e.inclination_rad.to_degrees() < 0.5, "{e:?}");
            if use_magnetometer {
                assert!(e.total_rad.to_degrees() < 1.0, "{e:?}");
            }
        }
    }

    /// A still start and ordinary motion with pauses: no realignment, ever.
    #[test]
    fn ordinary_motion_is_never_realigned() {
        let q0 = UnitQuaternion::from_euler_angles(-0.3, 0.5, 2.0);
        let mut f = OrientationFilter::new(FilterSettings::calibrated());
        let mut worst = 0.0f64;
        for k in 0..3000 {
            let t = k as f64 * DT;
            // 2 s still, then 4 s swings and 2 s pauses (the orientation of the pause).
            let phase = (t - 2.0).max(0.0) % 6.0;
            let (q, rate, lin) = if t < 2.0 {
                (q0, Vector3::zeros(), Vector3::zeros())
            } else if phase < 4.0 {
                swing(&q0, phase - 0.7 / std::f64::consts::PI)
            } else {
                let (q, _, _) = swing(&q0, 4.0 - 0.7 / std::f64::consts::PI);
                (q, Vector3::zeros(), Vector3::zeros())
            };
            let est = f.update(&reading(t, &q, rate, lin));
            worst = worst.max(error_angles(&est, &q).total_rad.to_degrees());
        }
        assert_eq!(f.realignments(), 0);
        assert!(worst < 3.0, "{worst}");
    }
}
