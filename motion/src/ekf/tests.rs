use super::*;
use crate::metrics::error_angles;

const G: f64 = 9.81;
const DT: f64 = 0.01;

/// The restricted updates (6b) and (11) against the Joseph form written out with the
/// restricted gain, `(I - k h) P (I - k h)^T + k r k^T`, on a random covariance: the
/// same correction and covariance to 1e-15, the removed directions untouched.
#[test]
fn restricted_updates_are_the_joseph_form_of_their_gain() {
    let mut rng = crate::test_rng::Rng(0x9E37_79B9_7F4A_7C15);
    let a = Matrix6::from_fn(|_, _| rng.uniform(-1.0, 1.0));
    let p0 = a * a.transpose() * 1e-3 + Matrix6::identity() * 1e-4;
    let up = Vector3::new(0.3, -0.2, 0.93).normalize();
    let row3 = up.cross(&Vector3::x()).normalize();
    let (nu, r) = (0.01, 2e-4);
    let joseph = |k: &Vector6<f64>, h: &Vector6<f64>| {
        let ikh = Matrix6::identity() - k * h.transpose();
        ikh * p0 * ikh.transpose() + k * k.transpose() * r
    };
    for heading in [true, false] {
        let mut f = OrientationFilter::new(FilterSettings {
            use_magnetometer: false,
            accel_heading_6d: heading,
            ..FilterSettings::default()
        });
        f.p = p0;
        let mut dx = Vector6::zeros();
        f.update_tilt_only(&mut dx, &row3, &up, nu, r, f64::INFINITY);
        let h = Vector6::new(row3.x, row3.y, row3.z, 0.0, 0.0, 0.0);
        let mut k = p0 * h / ((h.transpose() * p0 * h)[(0, 0)] + r);
        let (ka, kb) = (up.dot(&k.fixed_rows::<3>(0)), up.dot(&k.fixed_rows::<3>(3)));
        for i in 0..3 {
            k[3 + i] -= up[i] * kb;
            if !heading {
                k[i] -= up[i] * ka;
            }
        }
        assert!((dx - k * nu).amax() < 1e-15, "{dx} {}", k * nu);
        assert!((f.p - joseph(&k, &h)).amax() < 1e-15);
        assert!(up.dot(&dx.fixed_rows::<3>(3)).abs() < 1e-17);
        if !heading {
            assert!(up.dot(&dx.fixed_rows::<3>(0)).abs() < 1e-17);
        }
    }
    let mut f = OrientationFilter::new(FilterSettings::default());
    f.p = p0;
    let mut dx = Vector6::zeros();
    f.update_bias_only(&mut dx, 1, nu, r);
    let h = Vector6::new(0.0, 0.0, 0.0, 0.0, 1.0, 0.0);
    let mut k = p0 * h / (p0[(4, 4)] + r);
    k[0] = 0.0;
    k[1] = 0.0;
    k[2] = 0.0;
    assert!((dx - k * nu).amax() < 1e-15);
    assert!((f.p - joseph(&k, &h)).amax() < 1e-15);
    assert_eq!(f.p.fixed_view::<3, 3>(0, 0), p0.fixed_view::<3, 3>(0, 0));
}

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
fn swing(q0: &UnitQuaternion<f64>, t: f64) -> (UnitQuaternion<f64>, Vector3<f64>, Vector3<f64>) {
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
        let qb = qa * UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 120f64.to_radians(), 0.0));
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

/// The same gap inside a magnetic disturbance (a 30 uT magnet's field added in the
/// world, norm and dip off): the realignment levels the filter but does not take the
/// magnet's field as north; once the field is the Earth's again the heading is taken
/// from it. Before, the realignment restarted the reference from the disturbed field:
/// the heading followed the magnet, and the Earth's field was then rejected as a
/// disturbance.
#[test]
fn a_realignment_inside_a_disturbance_keeps_the_reference() {
    let settings = FilterSettings::calibrated();
    let mut f = OrientationFilter::new(settings);
    let qa = UnitQuaternion::from_euler_angles(0.2, 0.1, -0.5);
    let qb = qa * UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 120f64.to_radians(), 0.0));
    let magnet = Vector3::new(30.0, -10.0, 5.0);
    let at = |t: f64, q: &UnitQuaternion<f64>, disturbed: bool| {
        let mut r = reading(t, q, Vector3::zeros(), Vector3::zeros());
        if disturbed {
            r.mag = Some(q.inverse() * (field_world() + magnet));
        }
        r
    };
    for k in 0..200 {
        f.update(&at(k as f64 * DT, &qa, false));
    }
    for k in 200..250 {
        f.update(&at(k as f64 * DT, &qa, true));
    }
    assert_eq!(f.mag_state(), MagState::Disturbed);
    // The gap (2.5 .. 3 s) while the sensor turns, then still in the disturbed field.
    for k in 300..500 {
        f.update(&at(k as f64 * DT, &qb, true));
    }
    assert_eq!(f.realignments(), 1);
    assert!(matches!(
        f.mag_state(),
        MagState::Disturbed | MagState::DisturbedLong
    ));
    // The Earth's field again.
    let mut last = UnitQuaternion::identity();
    for k in 500..800 {
        last = f.update(&at(k as f64 * DT, &qb, false));
    }
    let e = error_angles(&last, &qb);
    assert_eq!(f.mag_state(), MagState::Undisturbed);
    assert!(e.total_rad.to_degrees() < 1.0, "{e:?}");
}

/// The magnetometer's small-angle atan2 against the library's, inside its series
/// range, on its edge and outside it (where it is the library's).
#[test]
fn small_angle_atan2_is_the_library_s() {
    let mut worst = 0.0f64;
    for i in -1000..=1000 {
        for x in [1e-9, 0.3, 1.0, 47.0] {
            for scale in [0.1, 0.5, 3.0] {
                let y = x * scale * f64::from(i) / 1000.0;
                for x in [x, -x] {
                    let d = (mag::atan2_small(y, x) - y.atan2(x)).abs();
                    worst = worst.max(d);
                }
            }
        }
    }
    assert!(worst < 5e-16, "{worst:e}");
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
