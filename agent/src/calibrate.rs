//! `telearm-agent calibrate`: guides the patient through the sensor calibration and stores
//! the result for the board (docs/calibration.md, "For the patient").
//!
//! 1. Accelerometer and gyroscope: the sensors lie on the table and are turned so that
//!    each of their six sides faces up in turn, held still ~5 s each (thesis 3.2.2.1);
//!    the still periods also give the gyroscope bias.
//! 2. Magnetometer: each sensor is turned slowly through every direction (figure eights)
//!    until the live coverage reaches the goal; an ellipsoid fit gives hard and soft iron.
//!
//! Each sensor's fits refuse with a reason (faces missing, poor coverage, poor fit); the
//! file is written only when every sensor passes.

use std::path::PathBuf;
use std::sync::mpsc::RecvTimeoutError;
use std::time::{Duration, Instant};

use anyhow::Context;

use crate::board::BoardEvent;
use crate::config::config_dir;
use crate::sensor_calibration::{BoardCalibration, SensorCalibration};
use crate::serial::{LinkEvent, SerialLink};

#[derive(clap::Args)]
pub struct CalibrateArgs {
    /// Serial port of the board (default: found by its USB IDs)
    #[arg(long, conflicts_with = "simulate")]
    pub port: Option<PathBuf>,
    /// Calibrate the simulated board (its sensors do the six sides, then the turning)
    #[arg(long)]
    pub simulate: bool,
    /// Seed of the simulated board (its sensor errors; use the same seed with `run`)
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Speed of the simulated board: 1 = real time, 0 = as fast as possible
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    /// Give up after this many seconds (board time)
    #[arg(long, default_value_t = 600.0)]
    pub timeout: f64,
    /// Directory for the agent's files (default: ~/.config/telearm)
    #[arg(long, env = "TELEARM_CONFIG_DIR")]
    pub config_dir: Option<PathBuf>,
}

/// The procedure itself (phases, fits, when it is done) is telearm-motion's
/// [`CalibrationProcedure`](telearm_motion::calibration::CalibrationProcedure); this module adds the patient's instructions, the progress
/// line and the serial link.
pub use telearm_motion::calibration::{
    CalibrationProcedure as Procedure, ProcedurePhase as Phase, ProcedureStatus as Check,
};

/// One-line progress of every sensor, for the spinner.
trait ProgressLine {
    fn progress_line(&self) -> String;
}

impl ProgressLine for Procedure {
    fn progress_line(&self) -> String {
        let parts: Vec<String> = (0..self.sensor_count())
            .map(|k| match self.phase() {
                Phase::SixFaces => {
                    let Some(p) = self.six_face_progress(k) else {
                        return String::new();
                    };
                    let faces: String = p
                        .covered
                        .iter()
                        .map(|c| if *c { '#' } else { '.' })
                        .collect();
                    let now = match (p.current, p.still) {
                        (Some(f), true) => format!(" {} still", f.name()),
                        (Some(f), false) => format!(" {} hold still", f.name()),
                        (None, _) => " tilted".into(),
                    };
                    format!("S{} [{faces}]{now}", k + 1)
                }
                Phase::Turning => {
                    let Some((p, goal)) = self.mag_progress(k) else {
                        return String::new();
                    };
                    format!("S{} {:.0} %", k + 1, (p.coverage / goal * 100.0).min(100.0))
                }
            })
            .collect();
        parts.join("  ")
    }
}

pub fn run(args: &CalibrateArgs) -> anyhow::Result<()> {
    let dir = config_dir(args.config_dir.as_deref())?;
    // The simulated patient does step 1 on one simulated board run and step 2 on a
    // second (same seed: same sensors and errors; like unplugging and re-plugging).
    let simulated = |exercise: &str| {
        crate::simulate::spawn(
            exercise,
            telearm_motion::joints::Side::Right,
            args.seed,
            args.speed,
        )
    };
    let (mut sim, port) = if args.simulate {
        let board = simulated("sensor_six_face")?;
        let path = PathBuf::from(board.board.port_path());
        (Some(board), path)
    } else {
        let path = match &args.port {
            Some(p) => p.clone(),
            None => crate::ports::detect_port(crate::ports::Advice::Calibrate)?,
        };
        (None, path)
    };
    let (mut link, mut events) = SerialLink::spawn(port, Duration::from_millis(500));
    let bar = indicatif::ProgressBar::new_spinner();
    bar.set_style(
        indicatif::ProgressStyle::with_template("{spinner} {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_spinner()),
    );
    let say = |m: &str| bar.suspend(|| eprintln!("{m}"));

    say("Sensor calibration, step 1 of 2: take the four sensors off and lay them on the table.");
    say(
        "Turn them so that each of their six sides faces up in turn; hold each side still for about 5 seconds.",
    );

    let mut device_id = None;
    let mut procedure = Procedure::new(0);
    let mut last_draw = Instant::now();
    let mut since_check = 0u32;
    let mut lost = 0u64;
    let outcome: anyhow::Result<Vec<SensorCalibration>> = loop {
        let event = match events.recv_timeout(Duration::from_millis(200)) {
            Ok(e) => Some(e),
            Err(RecvTimeoutError::Timeout) => None,
            Err(RecvTimeoutError::Disconnected) => {
                break Err(anyhow::anyhow!("serial reader stopped"));
            }
        };
        let was_reading = matches!(event, Some(LinkEvent::Board(BoardEvent::Reading(_))));
        match event {
            Some(LinkEvent::Board(BoardEvent::Hello(hello))) => {
                device_id = Some(hello.device_id);
                let n = usize::from(hello.sensor_count);
                if procedure.sensor_count() != n {
                    procedure = Procedure::new(n);
                }
            }
            Some(LinkEvent::Board(BoardEvent::Reading(r))) => {
                procedure.push(
                    usize::from(r.sensor_index),
                    r.t_s,
                    &r.gyro_rad_s,
                    &r.accel_m_s2,
                    r.mag_ut.as_ref(),
                );
                since_check += 1;
            }
            Some(LinkEvent::Board(BoardEvent::SamplesLost { count })) => lost += count,
            Some(LinkEvent::Disconnected { reason, .. }) => {
                say(&format!("Board not connected ({reason}); retrying..."))
            }
            Some(_) | None => {}
        }
        if procedure.latest_t_s() > args.timeout {
            break Err(anyhow::anyhow!(
                "calibration not finished after {:.0} s: {}",
                args.timeout,
                procedure.pending_reasons()
            ));
        }
        // The checks cost O(samples) in step 2: every 50 readings, and whenever the
        // stream pauses.
        if since_check >= 50 || !was_reading {
            since_check = 0;
            match procedure.check() {
                Check::Continue => {}
                Check::StartTurning => {
                    say(
                        "Step 1 done. Step 2 of 2: pick up the sensors and turn each one slowly through every direction (figure eights) until it shows 100 %.",
                    );
                    if let Some(board) = sim.take() {
                        drop(link);
                        board.board.stop();
                        let next = simulated("sensor_tumble")?;
                        (link, events) = SerialLink::spawn(
                            PathBuf::from(next.board.port_path()),
                            Duration::from_millis(500),
                        );
                        sim = Some(next);
                        procedure.restart_clock();
                    }
                }
                Check::Done(out) => break Ok(out),
            }
        }
        if last_draw.elapsed() > Duration::from_millis(250) {
            last_draw = Instant::now();
            bar.set_message(procedure.progress_line());
            bar.tick();
        }
    };
    bar.finish_and_clear();
    drop(link);
    if let Some(board) = sim {
        board.board.stop();
    }
    if lost > 0 {
        eprintln!("({lost} samples were lost on the serial link; the calibration used the rest)");
    }
    let sensors = outcome?;
    let device_id = device_id.context("the board never introduced itself (no hello frame)")?;
    for s in &sensors {
        eprintln!(
            "sensor {}: gyro bias {:.2} {:.2} {:.2} dps; accel offsets {:.3} {:.3} {:.3} m/s^2, scales {:.4} {:.4} {:.4}; magnetometer field {:.1} uT, coverage {:.0} %, residual {:.3}",
            s.sensor_index + 1,
            s.gyro.bias_rad_s[0].to_degrees(),
            s.gyro.bias_rad_s[1].to_degrees(),
            s.gyro.bias_rad_s[2].to_degrees(),
            s.accel.offset_m_s2[0],
            s.accel.offset_m_s2[1],
            s.accel.offset_m_s2[2],
            s.accel.scale[0],
            s.accel.scale[1],
            s.accel.scale[2],
            s.mag.quality.field_strength,
            s.mag.quality.coverage * 100.0,
            s.mag.quality.residual_rms
        );
    }
    let created_unix_s = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    let cal = BoardCalibration {
        device_id: format!("{device_id:016x}"),
        created_unix_s,
        sensors,
    };
    let path = cal.save(&dir, device_id)?;
    println!("Calibration saved: {}", path.display());
    println!(
        "Strap the sensors on again (thorax, upper arm, forearm, hand) and start `telearm-agent run`."
    );
    Ok(())
}

/// The procedure on in-memory simulator recordings, as the CLI runs it on the simulated
/// board: step 1 on the six-face motion, step 2 on the tumble (same seed, same sensors).
/// Returns the calibration, or why it did not finish.
#[cfg(test)]
pub fn calibrate_simulated(seed: u64) -> Result<Vec<SensorCalibration>, String> {
    use telearm_sim::{Exercise, RecordConfig, Side, record};
    let mut p = Procedure::new(4);
    let mut turning = false;
    for exercise in [Exercise::SensorSixFace, Exercise::SensorTumble] {
        let rec = record(&RecordConfig::new(exercise, Side::Right, seed));
        for (i, (t, row)) in rec.t_s.iter().zip(&rec.readings).enumerate() {
            for (k, r) in row.iter().enumerate() {
                p.push(k, *t, &r.gyro_rad_s, &r.accel_mps2, r.mag_ut.as_ref());
            }
            if i % 20 == 0 {
                match p.check() {
                    Check::Continue => {}
                    Check::StartTurning => {
                        turning = true;
                        p.restart_clock();
                        break;
                    }
                    Check::Done(out) => return Ok(out),
                }
            }
        }
    }
    Err(format!(
        "not done (six faces covered: {turning}): {}",
        p.pending_reasons()
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;
    use telearm_sim::{Exercise, RecordConfig, Side, record};

    /// The procedure on the simulator's calibration motions recovers the distortions the
    /// simulator drew for each sensor.
    #[test]
    fn recovers_the_simulated_distortions() {
        let result = calibrate_simulated(7).unwrap_or_else(|e| panic!("{e}"));
        let six = record(&RecordConfig::new(Exercise::SensorSixFace, Side::Right, 7));
        let tumble = record(&RecordConfig::new(Exercise::SensorTumble, Side::Right, 7));
        assert_eq!(six.sensor_errors, tumble.sensor_errors);
        let rec = &six;
        for (cal, truth) in result.iter().zip(&rec.sensor_errors) {
            let k = cal.sensor_index;
            // Gyro bias: the simulator's bias random-walks, so within 0.1 dps.
            let bias = Vector3::from(cal.gyro.bias_rad_s).map(f64::to_degrees);
            assert!(
                (bias - truth.gyro_bias_dps).amax() < 0.1,
                "sensor {k} gyro {bias} vs {}",
                truth.gyro_bias_dps
            );
            // Accelerometer: offsets within 0.02 m/s^2 (2 mg), scales within 0.2 %.
            let off = Vector3::from(cal.accel.offset_m_s2);
            assert!(
                (off - truth.accel_offset_mps2).amax() < 0.02,
                "sensor {k} offset {off} vs {}",
                truth.accel_offset_mps2
            );
            let scale = Vector3::from(cal.accel.scale);
            assert!(
                (scale - truth.accel_scale).amax() < 0.002,
                "sensor {k} scale {scale} vs {}",
                truth.accel_scale
            );
            // Magnetometer: hard iron within 1 uT (it is up to 75 uT).
            let hi = Vector3::from(cal.mag.hard_iron);
            assert!(
                (hi - truth.mag_hard_iron_ut).amax() < 1.0,
                "sensor {k} hard iron {hi} vs {}",
                truth.mag_hard_iron_ut
            );
        }
    }
}
