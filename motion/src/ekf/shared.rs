//! A body-level rule for the magnetometers of one body's sensors: a disturbance that one
//! sensor's detector rejects is rejected by every sensor whose own reading has moved
//! towards its tolerances too.
//!
//! Why: each filter's detector (docs/orientation-filter.md (10)) decides alone, on its
//! own reference and its own estimate of the vertical. A field that changes the whole
//! room's (a loudspeaker, a steel door: the same vector added at every sensor) changes
//! every sensor's norm and dip by the same amount, near the tolerances they may fall on
//! either side of: measured on the simulator's short sessions (seed 6101, a 33 uT episode
//! at every segment), the upper arm rejected it while the thorax, just within its
//! tolerances, took the bent field as north and turned 20 deg, and shoulder flexion's
//! other angles reached 8.19 deg RMSE. A local disturbance (a magnet at the upper arm, a
//! steel table at the forearm and hand) leaves the other sensors' readings where their
//! references are (deviation near 0), so the rule leaves them alone; a field bent without
//! a change of norm or dip is rejected by none, and the joints' constraint is what holds it
//! (crate::heading).

use super::{MagState, OrientationFilter};

/// The body-level rejection rule, with its documented default.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SharedRejection {
    /// Off: each filter's detector decides alone.
    pub enabled: bool,
    /// While any of the body's sensors rejects its field, every other sensor whose
    /// reading is at least this fraction of its tolerances from its reference
    /// ([`OrientationFilter::mag_deviation`]) rejects it too. Default 0.5.
    pub fraction: f64,
}

impl Default for SharedRejection {
    fn default() -> Self {
        SharedRejection {
            enabled: true,
            fraction: 0.5,
        }
    }
}

impl SharedRejection {
    /// Sets each filter's veto ([`OrientationFilter::set_mag_veto`]) from the filters'
    /// states after the last reading: call it once per time step, before the step's
    /// readings are given to the filters. A veto lasts while a sensor rejects a reading
    /// beyond its own tolerances and the vetoed one's own reading stays off its
    /// reference: when the field is back, the deviations fall and the veto lifts.
    pub fn apply(&self, filters: &mut [OrientationFilter]) {
        let rejecting = |f: &OrientationFilter| {
            matches!(f.mag_state(), MagState::Disturbed | MagState::DisturbedLong)
        };
        // Only a sensor beyond its own tolerances starts it: a vetoed one, rejecting
        // because of the veto, cannot keep itself vetoed.
        let any = self.enabled
            && filters
                .iter()
                .any(|f| rejecting(f) && f.mag_deviation() >= 1.0);
        for f in filters.iter_mut() {
            let veto = any && f.mag_deviation() >= self.fraction;
            f.set_mag_veto(veto);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ekf::{FilterSettings, ImuSample};
    use nalgebra::{UnitQuaternion, Vector3};

    const DT: f64 = 0.01;

    /// A sensor at `q` turning at `rate_world` (rad/s, world frame) in the field
    /// `field_world`.
    fn reading(
        t_s: f64,
        q: &UnitQuaternion<f64>,
        rate_world: Vector3<f64>,
        field_world: Vector3<f64>,
    ) -> ImuSample {
        ImuSample {
            t_s,
            gyro_rad_s: q.inverse() * rate_world,
            accel_m_s2: q.inverse() * Vector3::new(0.0, 0.0, 9.81),
            mag: Some(q.inverse() * field_world),
        }
    }

    /// A still sensor and one turning slowly about the vertical (so that a field fixed in
    /// the world turns in its frame: not a sensor-fixed offset, (14)); from 3 s the field
    /// changes at both, beyond the first one's tolerances (norm +15 %) and to 0.7 of the
    /// second's (norm +7 %, its direction turned 20 deg), or (`local`) at the first alone.
    /// Returns the second's heading error at the end (deg) and its state.
    fn second_sensor_error_deg(rule: SharedRejection, local: bool) -> (f64, MagState) {
        let earth = Vector3::new(0.0, 20.0, -44.0);
        let qa = UnitQuaternion::from_euler_angles(0.1, -0.2, 0.4);
        let qb0 = UnitQuaternion::from_euler_angles(-0.3, 0.1, 2.0);
        let rate = Vector3::new(0.0, 0.0, 10f64.to_radians());
        let turned = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 20f64.to_radians());
        let mut filters = [
            OrientationFilter::new(FilterSettings::calibrated()),
            OrientationFilter::new(FilterSettings::calibrated()),
        ];
        let (mut qb, mut qb_est) = (qb0, qb0);
        for k in 0..3000 {
            let t = k as f64 * DT;
            let disturbed = t >= 3.0;
            qb = UnitQuaternion::from_scaled_axis(rate * t) * qb0;
            rule.apply(&mut filters);
            let field_a = if disturbed { earth * 1.15 } else { earth };
            let field_b = if disturbed && !local {
                turned * earth * 1.07
            } else {
                earth
            };
            filters[0].update(&reading(t, &qa, Vector3::zeros(), field_a));
            qb_est = filters[1].update(&reading(t, &qb, rate, field_b));
        }
        let error = (qb_est * qb.inverse()).angle().to_degrees();
        (error, filters[1].mag_state())
    }

    #[test]
    fn a_shared_disturbance_is_rejected_where_it_is_only_near_the_tolerances() {
        let off = SharedRejection {
            enabled: false,
            ..SharedRejection::default()
        };
        let (error_alone, state_alone) = second_sensor_error_deg(off, false);
        let (error_shared, state_shared) =
            second_sensor_error_deg(SharedRejection::default(), false);
        // Alone, the second sensor takes the bent field (within its tolerances) as north
        // (measured 21.3 deg off after 27 s; with the rule 0.055, the one reading taken
        // before the veto, which acts from the next step).
        assert_eq!(state_alone, MagState::Undisturbed);
        assert!(error_alone > 5.0, "{error_alone}");
        // With the rule it rejects it; its (exact) gyroscope carries the heading.
        assert!(
            matches!(state_shared, MagState::Disturbed | MagState::DisturbedLong),
            "{state_shared:?}"
        );
        assert!(error_shared < 0.5, "{error_shared}");
    }

    #[test]
    fn a_local_disturbance_leaves_the_other_sensors_alone() {
        let off = SharedRejection {
            enabled: false,
            ..SharedRejection::default()
        };
        let (error, state) = second_sensor_error_deg(SharedRejection::default(), true);
        assert_eq!(state, MagState::Undisturbed);
        assert_eq!(error, second_sensor_error_deg(off, true).0);
        assert!(error < 0.5, "{error}");
    }
}
