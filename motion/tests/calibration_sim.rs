//! Calibration and filter on the simulator's MPU-9250-like recordings (telearm-sim), whose
//! drawn sensor errors (hard/soft iron, accelerometer offsets and scales, gyro bias) and
//! true orientations are the ground truth.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use nalgebra::{Matrix3, Vector3};
use telearm_motion::calibration::{AccelSixFaceCalibrator, MagEllipsoidCalibrator};
use telearm_motion::ekf::{FilterSettings, ImuSample, OrientationFilter};
use telearm_motion::metrics::RmseAccumulator;
use telearm_sim::{Exercise, RecordConfig, Segment, Side, record};

#[test]
fn magnetometer_fit_recovers_the_simulated_hard_and_soft_iron() {
    let rec = record(&RecordConfig::new(Exercise::SensorTumble, Side::Right, 7));
    let single = rec.single(Segment::Forearm);
    let mut c = MagEllipsoidCalibrator::new();
    for r in &single.readings {
        if let Some(m) = r.mag_ut {
            c.push(&m);
        }
    }
    let cal = c.finish().expect("tumble recording should calibrate");
    let e = &single.sensor_errors;
    let b = e.mag_hard_iron_ut;
    eprintln!("fit {:?} truth {b:?}", cal.hard_iron);
    for i in 0..3 {
        // 14/16-bit AK8963 quantisation (0.15 uT) and noise: within 1 uT.
        assert!(
            (cal.hard_iron[i] - b[i]).abs() < 1.0,
            "{:?} vs {b:?}",
            cal.hard_iron
        );
    }
    // A^-1 A |h| = I for a symmetric soft-iron matrix (the symmetric root, eq. C8).
    let inv = Matrix3::from_fn(|i, j| cal.soft_iron_inv[i][j]);
    let field = rec.config.environment.earth_field_ut().norm();
    let prod = inv * e.mag_soft_iron * field;
    eprintln!("{prod}");
    assert!((prod - Matrix3::identity()).abs().max() < 0.02, "{prod}");
    assert!(cal.quality.coverage > 0.7);
}

#[test]
fn six_face_recovers_the_simulated_accelerometer_errors() {
    let rec = record(&RecordConfig::new(Exercise::SensorSixFace, Side::Right, 11));
    let single = rec.single(Segment::Hand);
    let mut c = AccelSixFaceCalibrator::new();
    let mut last_t = single.t_s[0];
    for (t, r) in single.t_s.iter().zip(&single.readings) {
        c.push(t - last_t, &r.gyro_rad_s, &r.accel_mps2);
        last_t = *t;
    }
    let cal = c.finish().expect("six-face recording should calibrate");
    let e = &single.sensor_errors;
    eprintln!(
        "fit {cal:?} truth {:?} {:?}",
        e.accel_offset_mps2, e.accel_scale
    );
    for i in 0..3 {
        assert!(
            (cal.offset_m_s2[i] - e.accel_offset_mps2[i]).abs() < 0.03,
            "{cal:?}"
        );
        assert!((cal.scale[i] - e.accel_scale[i]).abs() < 0.005, "{cal:?}");
    }
}

/// The agent's pipeline on one sensor: calibrate the magnetometer (tumble) and the
/// accelerometer (six faces) of a simulated sensor, then run the filter on an exercise of
/// the same sensor (same seed = same drawn errors) with both calibrations applied.
#[test]
fn calibrated_pipeline_tracks_a_simulated_exercise() {
    let seed = 21;
    let mut worst = (0.0f64, 0.0f64);
    for seg in [Segment::UpperArm, Segment::Forearm, Segment::Hand] {
        let tumble = record(&RecordConfig::new(
            Exercise::SensorTumble,
            Side::Right,
            seed,
        ))
        .single(seg);
        let six = record(&RecordConfig::new(
            Exercise::SensorSixFace,
            Side::Right,
            seed,
        ))
        .single(seg);
        let exercise = record(&RecordConfig::new(Exercise::Reach, Side::Right, seed)).single(seg);
        assert_eq!(
            tumble.sensor_errors, exercise.sensor_errors,
            "same seed, same sensor"
        );

        let mut mag = MagEllipsoidCalibrator::new();
        tumble
            .readings
            .iter()
            .filter_map(|r| r.mag_ut)
            .for_each(|m| mag.push(&m));
        let mag = mag.finish().unwrap();
        let mut acc = AccelSixFaceCalibrator::new();
        let mut last_t = six.t_s[0];
        for (t, r) in six.t_s.iter().zip(&six.readings) {
            acc.push(t - last_t, &r.gyro_rad_s, &r.accel_mps2);
            last_t = *t;
        }
        let acc = acc.finish().unwrap();

        let mut f = OrientationFilter::new(FilterSettings::default());
        let mut rmse = RmseAccumulator::new();
        for ((t, r), q) in exercise
            .t_s
            .iter()
            .zip(&exercise.readings)
            .zip(&exercise.truth_q)
        {
            let est = f.update(&ImuSample {
                t_s: *t,
                gyro_rad_s: r.gyro_rad_s,
                accel_m_s2: acc.apply(&r.accel_mps2),
                mag: r.mag_ut.map(|m: Vector3<f64>| mag.apply(&m)),
            });
            rmse.add(&est, q);
        }
        let r = rmse.finish();
        eprintln!("{seg:?}: {r:?}");
        worst = (worst.0.max(r.total), worst.1.max(r.inclination));
    }
    // Measured (seed 21, 36 s reach, scored from the first sample): total 2.4-3.5 deg
    // (heading dominates: the magnetometer correction is slow by design), inclination
    // 0.93-1.21 deg. Bounds with ~30 % margin.
    assert!(
        worst.0 < 4.5 && worst.1 < 1.6,
        "worst total / inclination RMSE {worst:?} deg"
    );
}
