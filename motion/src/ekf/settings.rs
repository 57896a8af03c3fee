//! The filter's settings: one struct with a documented default and unit per field
//! (docs/orientation-filter.md, "Settings and defaults"), in the style of x-io Fusion's and VQF's.

use super::*;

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
    /// Noise of the bias measurement at rest, 1 sigma per sample (rad/s). Default 0.03
    /// dps.
    pub rest_bias_noise_rad_s: f64,
    /// Slow motion a worn sensor makes while it is detected at rest (postural sway,
    /// breathing), as an error of the rest measurement that is the same over the whole
    /// rest period: 1 sigma of the mean rate over one second of rest, falling with the
    /// square root of the rest's length (rad/s * sqrt(s); eq. 11 adds `(this)^2 / dt` to
    /// each sample's variance, so that `T` seconds of rest are worth one measurement of
    /// sigma `this / sqrt(T)`, whatever the sample rate). 6D, and 9D with `rest_sway_9d`
    /// (the thorax): for an arm sensor in 9D the rest measurement is what holds the bias
    /// against the errors the motion teaches it (a unit test of swings and pauses learned
    /// 0.77 dps of bias that was not there, and drifted 8 deg, with it on in 9D).
    /// Default 0: a sensor at rest on a table (BROAD).
    /// [`FilterSettings::calibrated`] (a worn sensor): 1 dps * sqrt(s).
    /// Without it, a trunk that swayed slowly enough for 1.5 s to pass the rest detector
    /// was measured as a bias 0.1-0.3 dps off, 100 times more confidently than that (the
    /// samples of one rest are not independent): in 6D the thorax's heading then drifted
    /// at that rate (26 deg in 5 minutes with ideal simulated sensors).
    pub rest_bias_sway_rad_s_sqrt_s: f64,
    /// 6D only: whether the accelerometer may correct the heading through the heading's
    /// correlation with the inclination (eq. 6b). Default true: a segment that turns
    /// through many orientations (upper arm, forearm, hand) tilts its vertical bias into
    /// the accelerometer's view, and the correlation carries real information about its
    /// heading (without it, the exercised angle of a 3-minute 6D session reached 4.5 deg
    /// instead of 1.9). [`FilterSettings::for_segment`] sets it false for the thorax,
    /// which barely tilts: its heading and vertical bias are not observable, and the
    /// correlation carried only the accelerometer's errors into the heading (86 deg in
    /// 5 minutes on the simulator, 10 deg without).
    pub accel_heading_6d: bool,
    /// Whether the rest measurement carries `rest_bias_sway_rad_s_sqrt_s` in 9D too (in
    /// 6D it always does). Default false. [`FilterSettings::for_segment`] sets it for the
    /// thorax: the trunk sways at every pause and moves too little for the motion to teach
    /// its bias wrongly, and with the full-weight rest a sway taken for rest turned a
    /// calibrated thorax's heading 4 deg in one step and left its vertical bias 0.3 dps
    /// off, which the magnetometer (correcting the heading over minutes) had not removed
    /// 20 s later (simulator, seed 7250: shoulder rotation 7.07 deg RMSE, under 2 with
    /// this). With `FilterSettings::default()` (no sway) it changes nothing.
    pub rest_sway_9d: bool,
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
            rest_bias_sway_rad_s_sqrt_s: 0.0,
            accel_heading_6d: true,
            rest_sway_9d: false,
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
    /// A worn sensor is never still: its rest measurements carry the body's sway
    /// (`rest_bias_sway_rad_s_sqrt_s`, 1 dps * sqrt(s): a second of rest measures the
    /// bias to 1 dps, ten times less precisely than the calibration; in 6D only).
    pub fn calibrated() -> Self {
        FilterSettings {
            gyro_bias_sigma_init_rad_s: 0.1 * DEG,
            rest_bias_sway_rad_s_sqrt_s: 1.0 * DEG,
            ..FilterSettings::default()
        }
    }

    /// These settings for the filter of the sensor on `segment`: the thorax's
    /// accelerometer does not correct its heading in 6D (`accel_heading_6d`), and its rest
    /// measurement carries the trunk's sway in 9D too (`rest_sway_9d`).
    pub fn for_segment(self, segment: telearm_body::Segment) -> Self {
        FilterSettings {
            accel_heading_6d: self.accel_heading_6d && segment != telearm_body::Segment::Thorax,
            rest_sway_9d: self.rest_sway_9d || segment == telearm_body::Segment::Thorax,
            ..self
        }
    }
}
