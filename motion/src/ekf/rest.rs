//! Rest detection (the gyroscope bias measured while the sensor is still) and
//! realignment (the filter started over from the accelerometer when it was started
//! while moving, or after a gap in which the sensor turned): docs/orientation-filter.md,
//! "Rest detection and bias (11)" and "Start-up check and realignment at quasi-rest (13)".

use super::*;

/// Which realignment [`OrientationFilter::should_realign`] found due
/// ([`OrientationFilter::realignments`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Realignment {
    /// The start-up check's, at the end of the settling after an initialisation.
    Settling,
    /// A settled filter's (a gap while the sensor turned).
    Later,
}

impl OrientationFilter {
    /// The initial bias uncertainty is that of a calibrated gyroscope (below the level at
    /// which the rest detector, too, treats the bias as known).
    #[inline]
    pub(super) fn bias_known_at_start(&self) -> bool {
        self.settings.gyro_bias_sigma_init_rad_s
            < self.settings.rest_bias_stability_below_sigma_rad_s
    }

    /// Slow rotation and |a| near g: the accelerometer measures gravity alone. (An
    /// uncalibrated gyroscope whose bias is not known yet may read more than
    /// `realign_max_rate_rad_s` at rest: it becomes quasi-static once the rest detector
    /// has measured the bias.)
    #[inline]
    pub(super) fn is_quasi_static(&self, gyro: &Vector3<f64>, accel: &Vector3<f64>) -> bool {
        let st = &self.settings;
        (gyro - self.bias).norm_squared() < st.realign_max_rate_rad_s.powi(2)
            && (accel.norm() - GRAVITY_M_S2).abs() < st.realign_max_norm_error_m_s2
    }

    /// Whether the filter should start over from this reading (see
    /// [`Self::realignments`]): at the end of the first quasi-static `realign_after_s`
    /// when the accelerometer disagrees by more than `settle_max_error_rad` (else the
    /// filter settles as it is), or later when it disagrees by more than
    /// `realign_min_error_rad` for that long. Says which of the two it is.
    #[inline]
    pub(super) fn should_realign(&mut self, s: &ImuSample, dt: f64) -> Option<Realignment> {
        self.since_initialised_s += dt;
        if !self.settled && self.since_initialised_s >= self.settings.settle_after_s {
            self.settled = true;
        }
        if !self.is_quasi_static(&s.gyro_rad_s, &s.accel_m_s2) {
            self.quasi_static_s = 0.0;
            self.realign_disagree_s = 0.0;
            return None;
        }
        self.quasi_static_s += dt;
        let up = up_in_sensor(&self.q);
        if !self.settled {
            if self.quasi_static_s < self.settings.realign_after_s {
                return None;
            }
            self.settled = true;
            self.quasi_static_s = 0.0;
            let realign = !self.initialised_quasi_static
                || angle_exceeds(
                    &s.accel_m_s2,
                    &up,
                    self.settings.settle_max_error_rad,
                    self.settle_tan2,
                );
            return realign.then_some(Realignment::Settling);
        }
        if angle_exceeds(
            &s.accel_m_s2,
            &up,
            self.settings.realign_min_error_rad,
            self.realign_tan2,
        ) {
            self.realign_disagree_s += dt;
        } else {
            self.realign_disagree_s = 0.0;
        }
        (self.realign_disagree_s >= self.settings.realign_after_s).then_some(Realignment::Later)
    }

    /// Starts over from a quasi-static reading as [`Self::initialise`] does, keeping the
    /// gyroscope bias and its uncertainty: the inclination is levelled to the measured
    /// vertical by the smallest rotation (about a horizontal axis, so the heading is kept
    /// where the magnetometer cannot set it: 6D, or no reading yet), the attitude
    /// uncertainty is the initial one, the accelerometer low-pass restarts from this
    /// reading, and with the magnetometer the heading and the field reference are taken
    /// again from the next reading.
    #[inline]
    pub(super) fn realign(&mut self, accel: &Vector3<f64>, kind: Realignment) {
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
        if self.settings.use_magnetometer && kind == Realignment::Settling {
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
        } else if self.settings.use_magnetometer {
            // Later (the gap case), the reference was learned while the filter was right:
            // it is kept, and the heading is taken again from the first reading that
            // matches it against the levelled vertical. A field rejected then (a magnet,
            // a steel table: norm or dip off) never sets the heading; it is carried by the
            // gyroscope until the field matches again. Measured on the simulator (ideal
            // sensors, uncalibrated settings, a 33 uT episode at the hand, seed 5261):
            // re-taking the reference during the episode took the bent field as north and
            // left the hand 164 deg off, wrist flexion 83 deg RMSE.
            self.heading_initialised = false;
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
    #[inline]
    pub(super) fn detect_rest(
        &mut self,
        gyro: &Vector3<f64>,
        accel: Option<&Vector3<f64>>,
        dt: f64,
    ) {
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
}
