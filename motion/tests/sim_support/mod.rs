//! What the simulator-based tests share: the sensor calibration the patient makes before
//! strapping the sensors on.
#![allow(dead_code)]

use telearm_motion::calibration::{CalibrationProcedure, ProcedureStatus, SensorCalibration};
use telearm_sim::imu::ErrorModel;
use telearm_sim::{Exercise, RecordConfig, record};

/// Longest turning of step 2 of the sensor calibration, s.
pub const TUMBLE_MAX_S: f64 = 240.0;

/// The sensor calibration the patient makes before strapping the sensors on, exactly as
/// `telearm-agent calibrate --simulate` drives it: step 1 on the simulator's six-face
/// motion, step 2 on its tumble (same seed: same four sensors and drawn errors).
pub fn sensor_calibration(seed: u64) -> Result<Vec<SensorCalibration>, String> {
    sensor_calibration_with(seed, &ErrorModel::mpu9250())
}

/// [`sensor_calibration`] of sensors with the given errors (the session must use the
/// same: same seed, same sensors).
pub fn sensor_calibration_with(
    seed: u64,
    errors: &ErrorModel,
) -> Result<Vec<SensorCalibration>, String> {
    let mut p = CalibrationProcedure::new(4);
    for exercise in [Exercise::SensorSixFace, Exercise::SensorTumble] {
        let mut cfg = RecordConfig::new(exercise, telearm_sim::Side::Right, seed);
        if exercise == Exercise::SensorTumble {
            // The patient turns until every sensor shows 100 % (the simulator's default
            // minute is not always enough for 70 % coverage of every sensor).
            cfg.duration_s = Some(TUMBLE_MAX_S);
        }
        cfg.errors = errors.clone();
        let rec = record(&cfg);
        for (i, (t, row)) in rec.t_s.iter().zip(&rec.readings).enumerate() {
            for (k, r) in row.iter().enumerate() {
                p.push(k, *t, &r.gyro_rad_s, &r.accel_mps2, r.mag_ut.as_ref());
            }
            if i % 20 == 0 {
                match p.check() {
                    ProcedureStatus::Continue => {}
                    ProcedureStatus::StartTurning => {
                        p.restart_clock();
                        break;
                    }
                    ProcedureStatus::Done(out) => return Ok(out),
                }
            }
        }
    }
    Err(format!(
        "sensor calibration not done: {}",
        p.pending_reasons()
    ))
}
