//! The orientation filter on simulated recordings with exact ground truth: a known
//! trajectory q(t) gives gyro = body rate + bias, accel = R^T (0, 0, g) (+ linear
//! acceleration), mag = R^T m_world (+ disturbances).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use nalgebra::{UnitQuaternion, Vector3};
use telearm_motion::ekf::{FilterSettings, ImuSample, MagState, OrientationFilter};
use telearm_motion::metrics::error_angles;

const G: f64 = 9.81;

/// Berlin-like field: 20 uT north, 44 uT down (dip ~65 deg).
fn field_world() -> Vector3<f64> {
    Vector3::new(0.0, 20.0, -44.0)
}

/// Orientation of the test trajectory at time t (smooth, all three axes).
fn truth_at(t: f64, amplitude: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_euler_angles(
        amplitude * (0.7 * t).sin(),
        0.6 * amplitude * (0.45 * t + 1.0).sin(),
        0.3 + amplitude * 1.5 * (0.23 * t).sin(),
    )
}

struct Sim {
    dt: f64,
    bias: Vector3<f64>,
    amplitude: f64,
}

impl Sim {
    /// Sample k with body rate from the finite difference of the truth (exact for the
    /// integration the filter does).
    fn sample(
        &self,
        k: usize,
        mag_every: usize,
        field: impl Fn(f64) -> Vector3<f64>,
    ) -> (ImuSample, UnitQuaternion<f64>) {
        let t = k as f64 * self.dt;
        let q = truth_at(t, self.amplitude);
        let q_prev = truth_at(t - self.dt, self.amplitude);
        let rate = (q_prev.inverse() * q).scaled_axis() / self.dt;
        let accel = q.inverse() * Vector3::new(0.0, 0.0, G);
        let mag = k.is_multiple_of(mag_every).then(|| q.inverse() * field(t));
        (
            ImuSample {
                t_s: t,
                gyro_rad_s: rate + self.bias,
                accel_m_s2: accel,
                mag,
            },
            q,
        )
    }
}

#[test]
fn starts_in_enu_from_the_first_sample() {
    let q = UnitQuaternion::from_euler_angles(0.3, -0.5, 2.0);
    let mut f = OrientationFilter::new(FilterSettings::default());
    let est = f.update(&ImuSample {
        t_s: 0.0,
        gyro_rad_s: Vector3::zeros(),
        accel_m_s2: q.inverse() * Vector3::new(0.0, 0.0, G),
        mag: Some(q.inverse() * field_world()),
    });
    assert!(error_angles(&est, &q).total_rad.to_degrees() < 1e-6);
}

#[test]
fn tracks_motion_and_learns_the_gyro_bias() {
    // 100 Hz, 0.5 dps-class bias per axis (BROAD's is 0.3-0.6), mag at 50 Hz. A recording
    // starts at rest (BRIEF.md: at least 2 s in the calibration pose): 3 s still here.
    let sim = Sim {
        dt: 0.01,
        bias: Vector3::new(0.6, -0.4, 0.5).map(f64::to_radians),
        amplitude: 0.8,
    };
    let mut f = OrientationFilter::new(FilterSettings::default());
    let q0 = truth_at(0.0, sim.amplitude);
    for k in 0..300 {
        f.update(&ImuSample {
            t_s: -3.0 + k as f64 * sim.dt,
            gyro_rad_s: sim.bias,
            accel_m_s2: q0.inverse() * Vector3::new(0.0, 0.0, G),
            mag: Some(q0.inverse() * field_world()),
        });
    }
    let mut worst_late = 0.0f64;
    for k in 0..12_000 {
        let (s, q) = sim.sample(k, 2, |_| field_world());
        let est = f.update(&s);
        if k > 6000 {
            worst_late = worst_late.max(error_angles(&est, &q).total_rad.to_degrees());
        }
    }
    assert!(worst_late < 0.5, "error {worst_late} deg after convergence");
    let err = (f.gyro_bias_rad_s() - sim.bias).norm().to_degrees();
    assert!(err < 0.05, "bias error {err} dps");
}

#[test]
fn rest_is_detected_and_bias_converges_at_rest() {
    let bias = Vector3::new(0.02, -0.01, 0.015);
    let q = UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3);
    let mut f = OrientationFilter::new(FilterSettings::default());
    for k in 0..1000 {
        f.update(&ImuSample {
            t_s: k as f64 * 0.01,
            gyro_rad_s: bias,
            accel_m_s2: q.inverse() * Vector3::new(0.0, 0.0, G),
            mag: Some(q.inverse() * field_world()),
        });
    }
    assert!(f.is_at_rest());
    assert!((f.gyro_bias_rad_s() - bias).norm() < 0.02f64.to_radians());
}

#[test]
fn irregular_steps_and_missing_magnetometer_cells() {
    let bias = Vector3::new(0.3, 0.2, -0.4).map(f64::to_radians);
    let mut f = OrientationFilter::new(FilterSettings::default());
    // Jittered time steps 5-15 ms, mag present only every 7th sample (and NaN sometimes).
    let mut t = 0.0;
    let mut q_prev = truth_at(0.0, 0.6);
    let mut worst = 0.0f64;
    for k in 0..10_000 {
        let dt = 0.005 + 0.01 * (((k * 7919) % 101) as f64 / 100.0);
        t += dt;
        let q = truth_at(t, 0.6);
        let rate = (q_prev.inverse() * q).scaled_axis() / dt;
        q_prev = q;
        let mag = match k % 7 {
            0 => Some(q.inverse() * field_world()),
            3 => Some(Vector3::new(f64::NAN, 1.0, 1.0)),
            _ => None,
        };
        let est = f.update(&ImuSample {
            t_s: t,
            gyro_rad_s: rate + bias,
            accel_m_s2: q.inverse() * Vector3::new(0.0, 0.0, G),
            mag,
        });
        if t > 60.0 {
            worst = worst.max(error_angles(&est, &q).total_rad.to_degrees());
        }
    }
    assert!(worst < 1.0, "{worst} deg");
}

#[test]
fn magnetic_disturbance_is_rejected_then_a_new_field_is_learned() {
    let sim = Sim {
        dt: 0.01,
        bias: Vector3::zeros(),
        amplitude: 1.2,
    };
    // 0-30 s clean; 30-45 s a magnet adds 30 uT east in the world (norm and dip change);
    // 45 s on: a new homogeneous field (stronger, other dip) as in another room.
    let disturbed = |t: f64| {
        if t < 30.0 {
            field_world()
        } else if t < 45.0 {
            field_world() + Vector3::new(30.0, 0.0, 0.0)
        } else {
            Vector3::new(0.0, 30.0, -30.0)
        }
    };
    let mut f = OrientationFilter::new(FilterSettings::default());
    let mut worst_disturbed = 0.0f64;
    let mut saw_disturbed = false;
    for k in 0..(120.0 / sim.dt) as usize {
        let (s, q) = sim.sample(k, 1, disturbed);
        let est = f.update(&s);
        let t = s.t_s;
        if (31.0..45.0).contains(&t) {
            saw_disturbed |= f.mag_state() == MagState::Disturbed;
            worst_disturbed = worst_disturbed.max(error_angles(&est, &q).heading_rad.to_degrees());
        }
        if t > 119.0 {
            // The new field became the reference.
            assert_eq!(f.mag_state(), MagState::Undisturbed, "at {t}");
            let (norm, _) = f.mag_reference().unwrap();
            assert!(
                (norm - 30.0 * 2f64.sqrt()).abs() < 2.0,
                "reference norm {norm}"
            );
        }
    }
    assert!(saw_disturbed);
    // A 30 uT east disturbance would pull the heading by ~56 deg; rejection keeps it small.
    assert!(
        worst_disturbed < 2.0,
        "heading error {worst_disturbed} deg while disturbed"
    );
}

/// A magnet attached to the sensor: a constant field in the sensor frame (a hard-iron
/// offset), so its world-frame direction turns with the sensor. It must never become the
/// reference, at any strength, however long it stays (here 90 s, past the 60 s rejection
/// limit): the heading is carried by the gyroscope, and the filter goes back to the
/// Earth's field when the magnet is removed.
#[test]
fn a_magnet_that_moves_with_the_sensor_never_becomes_the_reference() {
    let sim = Sim {
        dt: 0.01,
        bias: Vector3::zeros(),
        amplitude: 1.2,
    };
    let offset_dir = Vector3::new(0.3, -0.5, 0.8).normalize();
    for strength_ut in [10.0, 30.0, 100.0, 500.0] {
        let attached = |t: f64| (20.0..110.0).contains(&t);
        let mut f = OrientationFilter::new(FilterSettings::default());
        let mut worst = 0.0f64;
        for k in 0..(130.0 / sim.dt) as usize {
            let (mut s, q) = sim.sample(k, 1, |_| field_world());
            if attached(s.t_s) {
                s.mag = s.mag.map(|m| m + offset_dir * strength_ut);
            }
            let est = f.update(&s);
            worst = worst.max(error_angles(&est, &q).heading_rad.to_degrees());
            if attached(s.t_s) {
                let (norm, _) = f.mag_reference().unwrap();
                assert!(
                    (norm - field_world().norm()).abs() < 0.1 * field_world().norm(),
                    "{strength_ut} uT at {:.1} s: reference norm {norm}",
                    s.t_s
                );
            }
        }
        assert_eq!(f.mag_state(), MagState::Undisturbed, "{strength_ut} uT");
        // Exact gyroscope: the heading only moves by what the field pulls in while the
        // magnet's field happens to pass the norm and dip checks. Measured: 0.00 deg from
        // 100 uT on (it never does), 2.7 deg at 30 uT, 12.0 deg at 10 uT: an offset of half
        // the horizontal field passes them at some orientations, since norm and dip cannot
        // see a disturbance along the horizontal, and a per-sample heading test failed on
        // the real trials (docs/orientation-filter.md, "Robustness by scenario").
        let bound = match strength_ut {
            s if s < 20.0 => 15.0,
            s if s < 50.0 => 4.0,
            _ => 0.5,
        };
        assert!(worst < bound, "{strength_ut} uT: heading error {worst} deg");
    }
}

#[test]
fn six_d_mode_ignores_the_magnetometer() {
    let sim = Sim {
        dt: 0.01,
        bias: Vector3::zeros(),
        amplitude: 0.8,
    };
    let settings = FilterSettings {
        use_magnetometer: false,
        ..FilterSettings::default()
    };
    let mut a = OrientationFilter::new(settings);
    let mut b = OrientationFilter::new(settings);
    for k in 0..3000 {
        let (s, q) = sim.sample(k, 1, |_| field_world());
        let qa = a.update(&s);
        let qb = b.update(&ImuSample { mag: None, ..s });
        assert_eq!(qa, qb);
        if k > 1000 {
            assert!(error_angles(&qa, &q).inclination_rad.to_degrees() < 0.5);
        }
    }
    assert_eq!(a.mag_state(), MagState::NoReference);
}

#[test]
fn non_finite_and_zero_inputs_do_not_poison_the_state() {
    let mut f = OrientationFilter::new(FilterSettings::default());
    let level = Vector3::new(0.0, 0.0, G);
    f.update(&ImuSample {
        t_s: 0.0,
        gyro_rad_s: Vector3::zeros(),
        accel_m_s2: level,
        mag: Some(field_world()),
    });
    f.update(&ImuSample {
        t_s: 0.01,
        gyro_rad_s: Vector3::new(f64::NAN, 0.0, 0.0),
        accel_m_s2: Vector3::zeros(),
        mag: Some(Vector3::zeros()),
    });
    f.update(&ImuSample {
        t_s: 0.01,
        gyro_rad_s: Vector3::zeros(),
        accel_m_s2: level,
        mag: None,
    });
    let q = f.update(&ImuSample {
        t_s: 0.02,
        gyro_rad_s: Vector3::zeros(),
        accel_m_s2: level,
        mag: Some(field_world()),
    });
    assert!(q.coords.iter().all(|v| v.is_finite()));
    assert!(
        error_angles(&q, &UnitQuaternion::identity())
            .total_rad
            .to_degrees()
            < 1e-6
    );
}

/// The sensor-fixed offset estimate (docs/orientation-filter.md, (14)): with a magnet
/// attached to the sensor for 90 s, the field minus the estimated offset is the Earth's
/// field again, so the heading keeps its magnetometer correction instead of relying on
/// moments where the raw field happens to look plausible. Worst heading error with the
/// estimate against without it (`mag_offset_max_scatter = 0`), same motion.
#[test]
fn an_attached_magnet_is_estimated_as_a_sensor_fixed_offset() {
    let sim = Sim {
        dt: 0.01,
        bias: Vector3::zeros(),
        amplitude: 1.2,
    };
    let offset_dir = Vector3::new(0.3, -0.5, 0.8).normalize();
    let run = |strength_ut: f64, settings: FilterSettings| {
        let mut f = OrientationFilter::new(settings);
        let mut worst = 0.0f64;
        for k in 0..(130.0 / sim.dt) as usize {
            let (mut s, q) = sim.sample(k, 1, |_| field_world());
            if (20.0..110.0).contains(&s.t_s) {
                s.mag = s.mag.map(|m| m + offset_dir * strength_ut);
            }
            let est = f.update(&s);
            if s.t_s > 25.0 {
                worst = worst.max(error_angles(&est, &q).heading_rad.to_degrees());
            }
        }
        worst
    };
    for strength_ut in [10.0, 30.0, 100.0] {
        let with = run(strength_ut, FilterSettings::default());
        let without = run(
            strength_ut,
            FilterSettings {
                mag_offset_max_scatter: 0.0,
                ..FilterSettings::default()
            },
        );
        eprintln!(
            "{strength_ut} uT: worst heading {with:.2} deg with the offset estimate, {without:.2} without"
        );
        // Measured: 3.27 vs 11.96 deg at 10 uT, 0.31 vs 2.72 at 30 uT, 0.00 at 100 uT.
        let bound = match strength_ut {
            s if s < 20.0 => 5.0,
            s if s < 50.0 => 1.0,
            _ => 0.5,
        };
        assert!(
            with < bound && with <= without + 0.1,
            "{strength_ut} uT: {with} vs {without}"
        );
    }
}
