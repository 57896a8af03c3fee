//! Orientation error metrics of the BROAD benchmark (total, heading, inclination).
//!
//! Laidig, Caruso, Cereatti, Seel, "BROAD - A Benchmark for Robust Inertial Orientation
//! Estimation", Data 6(7):72, 2021: with the error quaternion in the reference frame
//! `q_err = q_est (x) conj(q_true) = (w, x, y, z)`,
//!
//! * total error       = 2 acos |w|
//! * heading error     = 2 atan |z / w|        (rotation about the vertical)
//! * inclination error = 2 acos sqrt(w^2 + z^2) (the rest: tilt of the vertical axis)
//!
//! and a trial's score is the RMSE of each over the samples with `movement = 1` whose truth
//! is finite. No alignment, no time shift.

use nalgebra::UnitQuaternion;

/// Error angles between an estimate and the truth (radians).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ErrorAngles {
    pub total_rad: f64,
    pub heading_rad: f64,
    pub inclination_rad: f64,
}

/// Error of `estimate` against `truth` (both sensor -> reference frame).
pub fn error_angles(estimate: &UnitQuaternion<f64>, truth: &UnitQuaternion<f64>) -> ErrorAngles {
    let e = estimate.quaternion() * truth.quaternion().conjugate();
    let n = e.norm();
    let (w, z) = if n > 0.0 {
        (e.w / n, e.k / n)
    } else {
        (1.0, 0.0)
    };
    let w_abs = w.abs().min(1.0);
    let total_rad = 2.0 * w_abs.acos();
    let heading_rad = if w_abs > 0.0 {
        2.0 * (z / w).abs().atan()
    } else {
        std::f64::consts::PI
    };
    let inclination_rad = 2.0 * (w * w + z * z).sqrt().min(1.0).acos();
    ErrorAngles {
        total_rad,
        heading_rad,
        inclination_rad,
    }
}

/// Root-mean-square errors in degrees.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RmseDeg {
    pub total: f64,
    pub heading: f64,
    pub inclination: f64,
    /// Number of samples scored.
    pub samples: usize,
}

/// Accumulates squared errors sample by sample.
#[derive(Debug, Clone, Copy, Default)]
pub struct RmseAccumulator {
    sum_total: f64,
    sum_heading: f64,
    sum_inclination: f64,
    n: usize,
}

impl RmseAccumulator {
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds one sample; non-finite truth (occluded markers) is ignored.
    pub fn add(&mut self, estimate: &UnitQuaternion<f64>, truth: &UnitQuaternion<f64>) {
        let t = truth.quaternion();
        if !(t.w.is_finite() && t.i.is_finite() && t.j.is_finite() && t.k.is_finite()) {
            return;
        }
        let e = error_angles(estimate, truth);
        self.sum_total += e.total_rad * e.total_rad;
        self.sum_heading += e.heading_rad * e.heading_rad;
        self.sum_inclination += e.inclination_rad * e.inclination_rad;
        self.n += 1;
    }

    /// The RMSEs in degrees (NaN when no sample was scored).
    pub fn finish(&self) -> RmseDeg {
        let f = |s: f64| {
            if self.n == 0 {
                f64::NAN
            } else {
                (s / self.n as f64).sqrt().to_degrees()
            }
        };
        RmseDeg {
            total: f(self.sum_total),
            heading: f(self.sum_heading),
            inclination: f(self.sum_inclination),
            samples: self.n,
        }
    }
}

/// RMSE of `estimates` against `truth` over the samples whose `scored` flag is set
/// (BROAD: movement == 1). Slices are paired by index; extra elements are ignored.
pub fn rmse_deg(
    estimates: &[UnitQuaternion<f64>],
    truth: &[UnitQuaternion<f64>],
    scored: &[bool],
) -> RmseDeg {
    let mut acc = RmseAccumulator::new();
    for ((e, t), &s) in estimates.iter().zip(truth).zip(scored) {
        if s {
            acc.add(e, t);
        }
    }
    acc.finish()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Quaternion, Vector3};

    #[test]
    fn pure_heading_and_pure_tilt_errors_separate() {
        let truth = UnitQuaternion::from_euler_angles(0.3, -0.2, 1.0);
        // 10 deg about world z applied on the left: heading only.
        let yaw = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 10f64.to_radians());
        let e = error_angles(&(yaw * truth), &truth);
        assert!((e.total_rad.to_degrees() - 10.0).abs() < 1e-9);
        assert!((e.heading_rad.to_degrees() - 10.0).abs() < 1e-9);
        assert!(e.inclination_rad.abs() < 1e-7);
        // 4 deg about world x: inclination only.
        let tilt = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 4f64.to_radians());
        let e = error_angles(&(tilt * truth), &truth);
        assert!((e.inclination_rad.to_degrees() - 4.0).abs() < 1e-9);
        assert!(e.heading_rad.abs() < 1e-9);
        // Sign of the quaternion does not matter.
        let neg = UnitQuaternion::from_quaternion(-(tilt * truth).into_inner());
        assert!((error_angles(&neg, &truth).total_rad.to_degrees() - 4.0).abs() < 1e-9);
    }

    #[test]
    fn rmse_ignores_unscored_and_nan_truth() {
        let id = UnitQuaternion::identity();
        let e3 = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 3f64.to_radians());
        let e4 = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 4f64.to_radians());
        let nan = UnitQuaternion::new_unchecked(Quaternion::new(f64::NAN, 0.0, 0.0, 0.0));
        let r = rmse_deg(
            &[e3, e4, e3, id],
            &[id, id, nan, id],
            &[true, true, true, false],
        );
        assert_eq!(r.samples, 2);
        // sqrt((9 + 16) / 2)
        assert!((r.total - 12.5f64.sqrt()).abs() < 1e-9);
        assert!((r.heading - 12.5f64.sqrt()).abs() < 1e-9);
    }
}
