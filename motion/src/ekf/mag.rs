//! The magnetometer's part of the filter: the heading update, eqs. (9)-(10), with the
//! disturbance state machine ([`MagState`]: reference, rejection, adoption of a new
//! field, inflated noise after `mag_max_rejection_s`) and the estimate of a field that
//! moves with the sensor, docs (14) (an attached magnet must never become the
//! reference). docs/orientation-filter.md, "Magnetometer: heading only (9)-(10)", states the rules.

use super::*;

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
pub(super) struct OffsetTracker {
    b: Vector3<f64>,
    scatter2: f64,
    /// The same mean and mean square of `R e`, in the world frame.
    b_world: Vector3<f64>,
    scatter2_world: f64,
    age_s: f64,
    rotation_rad: f64,
}

impl OffsetTracker {
    #[inline]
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
    #[inline]
    fn verified(&self, max_scatter: f64) -> bool {
        self.rotation_rad >= OFFSET_MIN_ROTATION_RAD
            && self.scatter2 < max_scatter * max_scatter
            && self.scatter2 < OFFSET_MAX_SCATTER_RATIO.powi(2) * self.scatter2_world
    }
}

impl OrientationFilter {
    /// Sensor-fixed offset, docs (14): while the raw field is disturbed, the residual
    /// `e = m - R^T m_ref` (`m_ref` the reference field as a world vector: norm, dip and
    /// horizontal direction) is averaged in the sensor frame. For a magnet attached to
    /// the sensor, `m = R^T m_earth + b`, so `e = b` up to the orientation error. Once the
    /// sensor has turned `OFFSET_MIN_ROTATION_RAD` with `e` constant in the sensor frame
    /// (scatter below `mag_offset_max_scatter`), the corrected field `m - b` is returned
    /// if it passes the reference's norm and dip tests.
    #[inline]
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
    #[inline]
    pub(super) fn update_mag(&mut self, dx: &mut Vector6<f64>, raw: &Vector3<f64>, t_s: f64) {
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
        let (norm_off, dip_off) = (
            (raw_norm - self.mag_ref_norm).abs(),
            (raw_dip - self.mag_ref_dip_rad).abs(),
        );
        self.mag_deviation = (norm_off / (tol_norm * self.mag_ref_norm)).max(dip_off / tol_dip);
        let raw_matches =
            norm_off < tol_norm * self.mag_ref_norm && dip_off < tol_dip && !self.mag_vetoed;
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
        } else if !self.mag_vetoed
            && let Some(corrected) = self.offset_corrected(raw, dt, &matches)
        {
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
        if horizontal2 < (0.05 * norm).powi(2) {
            return; // field nearly vertical: heading unobservable
        }
        // The field's horizontal direction (heading h_f = atan2(x, y), from north towards
        // east) against the reference's h_r: nu = h_f - h_r wrapped, as the angle of the
        // field turned by -h_r, atan2(sin(h_f - h_r), cos(h_f - h_r)) with both expanded.
        // The same number as wrap(atan2(x, y) - h_r) to rounding, and nearly always a
        // small angle, which `atan2_small` takes without the library's atan2.
        let (sr, cr) = if self.mag_ref_heading_rad == 0.0 {
            (0.0, 1.0)
        } else {
            self.mag_ref_heading_rad.sin_cos()
        };
        let nu = atan2_small(
            m_world.x * cr - m_world.y * sr,
            m_world.y * cr + m_world.x * sr,
        );
        if !self.heading_initialised {
            if noise_factor != 1.0 {
                return; // a long-rejected field (DisturbedLong) never sets the heading
            }
            // First usable reading (the first samples had none, or a realignment): set
            // the heading directly.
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

/// `y.atan2(x)`, by its Taylor series when `x > 0` and `|y| <= x / 10` (an angle under
/// 5.7 deg: the heading innovation of nearly every reading), else by the library. The
/// series `z - z^3/3 + ... - z^15/15` (z = y / x) leaves out `z^17 / 17 < 6e-19` there,
/// below the double's resolution of the result. Measured with callgrind on the paired
/// benchmark (BROAD 06, 3 rounds): the filter's update went from 1028.8 M to 1018.4 M
/// instructions (-1.0 %; the library's atan2 took 136 a reading), the results are
/// unchanged to the printed digit.
#[inline]
pub(super) fn atan2_small(y: f64, x: f64) -> f64 {
    if x > 0.0 && y.abs() <= 0.1 * x {
        let z = y / x;
        let t = z * z;
        let series = 1.0
            + t * (-1.0 / 3.0
                + t * (1.0 / 5.0
                    + t * (-1.0 / 7.0
                        + t * (1.0 / 9.0 + t * (-1.0 / 11.0 + t * (1.0 / 13.0 - t / 15.0))))));
        z * series
    } else {
        y.atan2(x)
    }
}
