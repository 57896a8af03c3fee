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
//!
//! [`run_procedure`] is the procedure on a board with its progress reported through a
//! callback ([`Notice`]): the command line draws a spinner from it, the patient's app
//! (src/app/) pictures of each sensor's sides and turning.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::RecvTimeoutError;
use std::time::{Duration, Instant};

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
/// [`CalibrationProcedure`](telearm_motion::calibration::CalibrationProcedure); this module
/// adds the serial link, the progress reports and the patient's instructions.
pub use telearm_motion::calibration::{
    CalibrationProcedure as Procedure, ProcedurePhase as Phase, ProcedureStatus as Check,
};

/// Where the readings come from.
#[derive(Debug, Clone)]
pub enum BoardSource {
    /// A real board on this serial port.
    Port(PathBuf),
    /// The simulated board: its patient does the six sides on one run and the turning on
    /// a second (same seed: same sensors and errors; like unplugging and re-plugging).
    Simulated { seed: u64, speed: f64 },
}

/// One sensor's progress, as the app shows it (docs/patient-app-api.md, `SensorCal`).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SensorProgress {
    /// Sides already held still, in the order +X -X +Y -Y +Z -Z.
    pub faces: [bool; 6],
    /// The side facing up now (`"x_up"`, `"x_down"`, ...), None while tilted.
    pub current_face: Option<&'static str>,
    /// Held still long enough on the current side.
    pub still: bool,
    /// Step 2: how much of the turning goal is covered, 0-100.
    pub coverage_pct: f64,
}

/// Progress of every sensor of the board.
#[derive(Debug, Clone, PartialEq)]
pub struct Progress {
    pub phase: Phase,
    pub sensors: Vec<SensorProgress>,
}

/// What the runner reports while it runs.
#[derive(Debug, Clone)]
pub enum Notice {
    /// At once when the sensors are found, a side is ticked or the step changes; about
    /// four times a second otherwise.
    Progress(Progress),
    /// Step 1 is done: the patient now turns the sensors.
    StartTurning,
    /// The board went away (unplugged); the runner keeps waiting for it.
    BoardLost(String),
}

/// The app's names of the six sides, in [`Face::ALL`](telearm_motion::calibration::Face) order.
const FACE_KEYS: [&str; 6] = ["x_up", "x_down", "y_up", "y_down", "z_up", "z_down"];

fn face_key(face: telearm_motion::calibration::Face) -> &'static str {
    telearm_motion::calibration::Face::ALL
        .iter()
        .position(|f| *f == face)
        .map_or("", |i| FACE_KEYS[i])
}

/// The progress of `procedure` now.
pub fn progress(procedure: &Procedure) -> Progress {
    let sensors = (0..procedure.sensor_count())
        .map(|k| {
            let six = procedure.six_face_progress(k);
            let coverage_pct = procedure.mag_progress(k).map_or(0.0, |(p, goal)| {
                (p.coverage / goal * 100.0).clamp(0.0, 100.0)
            });
            SensorProgress {
                faces: six.as_ref().map_or([false; 6], |p| p.covered),
                current_face: six.as_ref().and_then(|p| p.current).map(face_key),
                still: six.as_ref().is_some_and(|p| p.still),
                coverage_pct: if procedure.phase() == Phase::Turning {
                    coverage_pct
                } else {
                    0.0
                },
            }
        })
        .collect();
    Progress {
        phase: procedure.phase(),
        sensors,
    }
}

impl Progress {
    /// The parts a patient sees change step by step: the step, and every sensor's sides.
    fn milestone(&self) -> (Phase, Vec<[bool; 6]>) {
        (self.phase, self.sensors.iter().map(|s| s.faces).collect())
    }

    /// One line for every sensor, for the command line's spinner.
    pub fn line(&self) -> String {
        let parts: Vec<String> = self
            .sensors
            .iter()
            .enumerate()
            .map(|(k, s)| match self.phase {
                Phase::SixFaces => {
                    let faces: String =
                        s.faces.iter().map(|c| if *c { '#' } else { '.' }).collect();
                    let now = match (s.current_face, s.still) {
                        (Some(f), true) => format!(" {} still", face_label(f)),
                        (Some(f), false) => format!(" {} hold still", face_label(f)),
                        (None, _) => " tilted".into(),
                    };
                    format!("S{} [{faces}]{now}", k + 1)
                }
                Phase::Turning => format!("S{} {:.0} %", k + 1, s.coverage_pct),
            })
            .collect();
        parts.join("  ")
    }
}

/// "+X up" for "x_up".
fn face_label(key: &str) -> &'static str {
    FACE_KEYS
        .iter()
        .position(|k| *k == key)
        .map_or("?", |i| telearm_motion::calibration::Face::ALL[i].name())
}

/// A calibration that finished: every sensor passed.
#[derive(Debug, Clone)]
pub struct Finished {
    /// The board's identity (its hello).
    pub device_id: u64,
    pub sensors: Vec<SensorCalibration>,
    /// Samples lost on the serial link (the fits used the rest).
    pub lost: u64,
}

/// Why a calibration did not finish.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationFailure {
    /// Not done in time; `sensor` (0-based) is the first one still missing something.
    #[error("calibration not finished after {timeout_s:.0} s: {pending}")]
    Timeout {
        timeout_s: f64,
        phase: Phase,
        sensor: Option<usize>,
        /// Every sensor's reason, technical (English).
        pending: String,
    },
    #[error(
        "the board never introduced itself (no hello frame): unplug it, plug it in again and retry"
    )]
    NoHello,
    #[error("the calibration was cancelled")]
    Cancelled,
    #[error("the serial reader stopped: unplug the board, plug it in again and retry")]
    LinkStopped,
    #[error("{0}")]
    Board(String),
}

impl CalibrationFailure {
    /// The sensor (1-4) the failure is about, for the app's picture.
    pub fn sensor_number(&self) -> Option<usize> {
        match self {
            CalibrationFailure::Timeout { sensor, .. } => sensor.map(|k| k + 1),
            _ => None,
        }
    }

    /// What the patient reads: what went wrong and what to do.
    pub fn message(&self, lang: telearm_exercise::Language) -> String {
        use telearm_exercise::Language::{En, Es};
        match (self, lang) {
            (
                CalibrationFailure::Timeout {
                    phase: Phase::SixFaces,
                    sensor,
                    ..
                },
                En,
            ) => format!(
                "{} did not lie still on every one of its six sides. Lay it on the table on \
                 each side in turn, hold each one still for about 5 seconds, then start again.",
                sensor.map_or("A sensor".to_string(), |k| format!("Sensor {}", k + 1))
            ),
            (
                CalibrationFailure::Timeout {
                    phase: Phase::SixFaces,
                    sensor,
                    ..
                },
                Es,
            ) => format!(
                "{} no quedó quieto sobre cada uno de sus seis lados. Apóyelo en la mesa sobre \
                 cada lado por turno, manténgalo quieto unos 5 segundos cada vez y vuelva a \
                 empezar.",
                sensor.map_or("Un sensor".to_string(), |k| format!("El sensor {}", k + 1))
            ),
            (
                CalibrationFailure::Timeout {
                    phase: Phase::Turning,
                    sensor,
                    ..
                },
                En,
            ) => format!(
                "{} was not turned through enough directions. Turn it slowly in figure eights, \
                 away from metal and magnets, until it shows 100 %, then start again.",
                sensor.map_or("A sensor".to_string(), |k| format!("Sensor {}", k + 1))
            ),
            (
                CalibrationFailure::Timeout {
                    phase: Phase::Turning,
                    sensor,
                    ..
                },
                Es,
            ) => format!(
                "{} no se giró en suficientes direcciones. Gírelo despacio haciendo ochos, lejos \
                 de metales e imanes, hasta que marque 100 %, y vuelva a empezar.",
                sensor.map_or("Un sensor".to_string(), |k| format!("El sensor {}", k + 1))
            ),
            (CalibrationFailure::NoHello | CalibrationFailure::LinkStopped, En) => {
                "The board did not answer. Unplug it, plug it in again and start again.".into()
            }
            (CalibrationFailure::NoHello | CalibrationFailure::LinkStopped, Es) => {
                "La placa no responde. Desconéctela, vuelva a conectarla y empiece de nuevo.".into()
            }
            (CalibrationFailure::Cancelled, En) => "The calibration was stopped.".into(),
            (CalibrationFailure::Cancelled, Es) => "Se detuvo la calibración.".into(),
            (CalibrationFailure::Board(why), En) => {
                format!("The board cannot be used: {why}")
            }
            (CalibrationFailure::Board(why), Es) => {
                format!("No se puede usar la placa: {why}")
            }
        }
    }
}

/// The first sensor that still misses something in the current phase.
fn first_pending_sensor(procedure: &Procedure) -> Option<usize> {
    (0..procedure.sensor_count()).find(|&k| match procedure.phase() {
        Phase::SixFaces => procedure
            .six_face_progress(k)
            .is_some_and(|p| !p.covered.iter().all(|c| *c)),
        Phase::Turning => procedure
            .mag_progress(k)
            .is_some_and(|(p, goal)| p.coverage < goal),
    })
}

fn simulated_board(
    exercise: &str,
    seed: u64,
    speed: f64,
) -> Result<crate::simulate::SimulatedBoard, CalibrationFailure> {
    crate::simulate::spawn(exercise, telearm_motion::joints::Side::Right, seed, speed)
        .map_err(|e| CalibrationFailure::Board(format!("{e:#}")))
}

/// Runs the two-step procedure on `source` until every sensor passes, `timeout_s` of board
/// time pass, or `cancel` is set; reports through `on`. Blocking: the command line calls it
/// directly, the app on a thread of its own.
pub fn run_procedure(
    source: &BoardSource,
    timeout_s: f64,
    cancel: &AtomicBool,
    on: &mut dyn FnMut(Notice),
) -> Result<Finished, CalibrationFailure> {
    let (mut sim, port) = match source {
        BoardSource::Simulated { seed, speed } => {
            let board = simulated_board("sensor_six_face", *seed, *speed)?;
            let path = PathBuf::from(board.board.port_path());
            (Some(board), path)
        }
        BoardSource::Port(path) => (None, path.clone()),
    };
    let (mut link, mut events) = SerialLink::spawn(port, Duration::from_millis(500));
    let mut device_id = None;
    let mut procedure = Procedure::new(0);
    let mut last_report = Instant::now();
    let mut last_milestone = None;
    let mut since_check = 0u32;
    let mut lost = 0u64;
    let outcome = loop {
        if cancel.load(Ordering::Relaxed) {
            break Err(CalibrationFailure::Cancelled);
        }
        let event = match events.recv_timeout(Duration::from_millis(200)) {
            Ok(e) => Some(e),
            Err(RecvTimeoutError::Timeout) => None,
            Err(RecvTimeoutError::Disconnected) => break Err(CalibrationFailure::LinkStopped),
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
            Some(LinkEvent::Disconnected { reason, .. }) => on(Notice::BoardLost(reason)),
            Some(_) | None => {}
        }
        if procedure.latest_t_s() > timeout_s {
            break Err(CalibrationFailure::Timeout {
                timeout_s,
                phase: procedure.phase(),
                sensor: first_pending_sensor(&procedure),
                pending: procedure.pending_reasons(),
            });
        }
        // The checks cost O(samples) in step 2: every 50 readings, and whenever the
        // stream pauses.
        if since_check >= 50 || !was_reading {
            since_check = 0;
            match procedure.check() {
                Check::Continue => {}
                Check::StartTurning => {
                    on(Notice::StartTurning);
                    if let Some(board) = sim.take() {
                        drop(link);
                        board.board.stop();
                        let (seed, speed) = match source {
                            BoardSource::Simulated { seed, speed } => (*seed, *speed),
                            BoardSource::Port(_) => (0, 1.0),
                        };
                        let next = simulated_board("sensor_tumble", seed, speed)?;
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
        // What the patient sees move (the sensors found, a side ticked, the step) is shown
        // at once, however fast the board runs; the rest (the stillness meter, the
        // turning's coverage) about four times a second.
        let checked = since_check == 0 && procedure.sensor_count() > 0;
        if checked || last_report.elapsed() > Duration::from_millis(250) {
            let now = progress(&procedure);
            let milestone = now.milestone();
            if last_milestone.as_ref() != Some(&milestone)
                || last_report.elapsed() > Duration::from_millis(250)
            {
                last_report = Instant::now();
                last_milestone = Some(milestone);
                on(Notice::Progress(now));
            }
        }
    };
    drop(link);
    if let Some(board) = sim {
        board.board.stop();
    }
    let sensors = outcome?;
    let device_id = device_id.ok_or(CalibrationFailure::NoHello)?;
    Ok(Finished {
        device_id,
        sensors,
        lost,
    })
}

impl Finished {
    /// Stores the calibration for the board (sensor_calibration.rs): what `run` and the
    /// app's sessions use.
    pub fn save(&self, dir: &std::path::Path) -> anyhow::Result<PathBuf> {
        let created_unix_s = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        let cal = BoardCalibration {
            device_id: format!("{:016x}", self.device_id),
            created_unix_s,
            sensors: self.sensors.clone(),
        };
        cal.save(dir, self.device_id)
    }
}

/// `telearm-agent calibrate`.
pub fn run(args: &CalibrateArgs) -> anyhow::Result<()> {
    let dir = config_dir(args.config_dir.as_deref())?;
    let source = if args.simulate {
        BoardSource::Simulated {
            seed: args.seed,
            speed: args.speed,
        }
    } else {
        BoardSource::Port(match &args.port {
            Some(p) => p.clone(),
            None => crate::ports::detect_port(crate::ports::Advice::Calibrate)?,
        })
    };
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
    let never = AtomicBool::new(false);
    let outcome = run_procedure(&source, args.timeout, &never, &mut |notice| match notice {
        Notice::Progress(p) => {
            bar.set_message(p.line());
            bar.tick();
        }
        Notice::StartTurning => say(
            "Step 1 done. Step 2 of 2: pick up the sensors and turn each one slowly through every direction (figure eights) until it shows 100 %.",
        ),
        Notice::BoardLost(reason) => say(&format!("Board not connected ({reason}); retrying...")),
    });
    bar.finish_and_clear();
    let finished = outcome?;
    if finished.lost > 0 {
        eprintln!(
            "({} samples were lost on the serial link; the calibration used the rest)",
            finished.lost
        );
    }
    for s in &finished.sensors {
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
    let path = finished.save(&dir)?;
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

    /// The progress the app shows follows the simulated patient: no side at first, all
    /// six of every sensor when step 2 starts, the turning's coverage at 100 % at the end.
    #[test]
    fn progress_reports_follow_the_simulated_patient() {
        let mut p = Procedure::new(4);
        let start = progress(&p);
        assert_eq!(start.phase, Phase::SixFaces);
        assert!(start.sensors.iter().all(|s| s.faces == [false; 6]));
        let mut turning_at = None;
        let mut coverage = Vec::new();
        'outer: for exercise in [Exercise::SensorSixFace, Exercise::SensorTumble] {
            let rec = record(&RecordConfig::new(exercise, Side::Right, 7));
            for (i, (t, row)) in rec.t_s.iter().zip(&rec.readings).enumerate() {
                for (k, r) in row.iter().enumerate() {
                    p.push(k, *t, &r.gyro_rad_s, &r.accel_mps2, r.mag_ut.as_ref());
                }
                if i % 20 != 0 {
                    continue;
                }
                let before = progress(&p);
                match p.check() {
                    Check::Continue => {
                        if before.phase == Phase::Turning {
                            coverage.push(before.sensors[0].coverage_pct);
                        }
                    }
                    Check::StartTurning => {
                        turning_at = Some(before);
                        p.restart_clock();
                        continue 'outer;
                    }
                    Check::Done(_) => break 'outer,
                }
            }
        }
        let at = turning_at.unwrap();
        assert!(at.sensors.iter().all(|s| s.faces == [true; 6]), "{at:?}");
        assert!(at.sensors.iter().all(|s| s.coverage_pct == 0.0));
        assert!(at.line().starts_with("S1 [######]"), "{}", at.line());
        // (Not monotonic: telearm-motion's coverage is taken around the bounding box's
        // centre, which is far off in the first seconds of turning, so the first reports
        // overshoot, up to 100 %, before they settle.)
        assert!(
            coverage.iter().all(|c| (0.0..=100.0).contains(c)),
            "{coverage:?}"
        );
        assert_eq!(coverage.last().copied(), Some(100.0), "{coverage:?}");
        assert_eq!(face_label("z_down"), "-Z up");
    }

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
