//! The scalar measurement updates of [`OrientationFilter`] (eq. 7 of
//! docs/orientation-filter.md) and their restricted forms: the general one
//! (`apply_scalar`), the row that touches only the attitude (`update_attitude`), the bias-only
//! rest measurement (`update_bias_only`) and the accelerometer's 6D tilt-only row
//! (`update_tilt_only`, eq. 6b). The callers (accelerometer, magnetometer, rest) are in
//! `ekf.rs`, `mag.rs` and `rest.rs`.

use super::*;

impl OrientationFilter {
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
    pub(super) fn update_attitude(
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

    /// The common part of the scalar updates, given `ph = P h^T`, `hph = h P h^T` and the
    /// innovation already reduced by `h dx`. Returns the innovation variance `s` used (after
    /// the gate), or None when the update was skipped.
    pub(super) fn apply_scalar(
        &mut self,
        dx: &mut Vector6<f64>,
        ph: &Vector6<f64>,
        hph: f64,
        nu: f64,
        r: f64,
        gate_chi2: f64,
    ) -> Option<f64> {
        let mut s = hph + r;
        if s.is_nan() || s <= 0.0 || !nu.is_finite() {
            return None;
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
        Some(s)
    }

    /// A direct measurement of bias component `i` (row `h = e_(3+i)`, so `P h^T` is P's
    /// column) that corrects the bias only: the gain's attitude rows are 0. For a gain
    /// that is not the optimal one the covariance takes the Joseph form,
    /// `(I - k h) P (I - k h)^T + k r k^T = P - k ph^T - ph k^T + s k k^T` (Simon 2006,
    /// "Optimal State Estimation", eq. 5.19); with `k = (ph - d) / s`, `d` the part of
    /// `ph` the restriction removed (here its attitude part), that is
    /// `P - (ph ph^T - d d^T) / s`: the attitude block is left unchanged, the others take
    /// the optimal update.
    pub(super) fn update_bias_only(&mut self, dx: &mut Vector6<f64>, i: usize, nu: f64, r: f64) {
        let ph: Vector6<f64> = self.p.column(3 + i).into_owned();
        let nu = nu - dx[3 + i];
        let s = ph[3 + i] + r;
        if s.is_nan() || s <= 0.0 || !nu.is_finite() {
            return;
        }
        let s_inv = s.recip();
        for b in 0..3 {
            dx[3 + b] += ph[3 + b] * s_inv * nu;
        }
        for a in 0..6 {
            for b in a.max(3)..6 {
                let u = ph[a] * ph[b] * s_inv;
                self.p[(a, b)] -= u;
                if a != b {
                    self.p[(b, a)] -= u;
                }
            }
        }
    }

    /// [`Self::update_attitude`] for the accelerometer in 6D (eq. 6b): the gain has no
    /// component along the vertical `up` (sensor frame) in the bias, and none in the
    /// attitude (the heading) unless `accel_heading_6d`. The accelerometer measures the
    /// inclination; what it says about the heading and the vertical bias comes only
    /// through their correlation with it, and with nothing else measuring the heading the
    /// heading's variance grows without bound (15 deg after 3 minutes), so that a small
    /// correlation turns a 0.1 deg inclination innovation (an accelerometer error, a
    /// linear acceleration) into a heading correction of most of a degree, and a bias
    /// correction along the vertical that nothing checks. Measured on the simulator (6D,
    /// 5 minutes, seed 3): the thorax's heading turned 86 deg, 80 of them by the
    /// accelerometer, and its vertical bias estimate went 0.25 dps the wrong way while
    /// the true bias walked 0.1 dps.
    pub(super) fn update_tilt_only(
        &mut self,
        dx: &mut Vector6<f64>,
        h_theta: &Vector3<f64>,
        up: &Vector3<f64>,
        nu: f64,
        r: f64,
        gate_chi2: f64,
    ) {
        let ph: Vector6<f64> = self.p.fixed_columns::<3>(0) * h_theta;
        let hph = h_theta.dot(&ph.fixed_rows::<3>(0));
        let nu = nu - h_theta.dot(&dx.fixed_rows::<3>(0));
        // The optimal update, then the part of it along `up` taken back: with `d` the
        // removed part of `P h^T` (`alpha up` in the attitude, `beta up` in the bias), the
        // restricted gain is `(ph - d) / s` and its covariance `P - (ph ph^T - d d^T) / s`
        // (see `update_bias_only`), i.e. the optimal one plus `d d^T / s`.
        let alpha = if self.settings.accel_heading_6d {
            0.0
        } else {
            up.dot(&ph.fixed_rows::<3>(0))
        };
        let beta = up.dot(&ph.fixed_rows::<3>(3));
        let Some(s) = self.apply_scalar(dx, &ph, hph, nu, r, gate_chi2) else {
            return;
        };
        let c = nu / s;
        let uu = up * up.transpose() * s.recip();
        for i in 0..3 {
            dx[i] -= alpha * up[i] * c;
            dx[3 + i] -= beta * up[i] * c;
        }
        let mut bb = self.p.fixed_view_mut::<3, 3>(3, 3);
        bb += uu * (beta * beta);
        if alpha != 0.0 {
            let ab = uu * (alpha * beta);
            self.p
                .fixed_view_mut::<3, 3>(0, 0)
                .add_assign(uu * (alpha * alpha));
            self.p.fixed_view_mut::<3, 3>(0, 3).add_assign(ab);
            self.p.fixed_view_mut::<3, 3>(3, 0).add_assign(ab);
        }
    }
}
