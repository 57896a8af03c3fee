//! `--simulate`: the simulated board (telearm-sim running the real firmware core behind a
//! pseudo-terminal), started inside the agent for the demo and the tests.

use telearm_motion::joints::Side;
use telearm_sim::{BoardConfig, Exercise, Pace, RunningBoard, SimBoard};

pub struct SimulatedBoard {
    pub board: RunningBoard,
    /// The exercises, for messages.
    pub exercises: String,
    pub first_exercise: String,
    /// Holds the board's port link (`BoardConfig::port_link`): the agent reads the board
    /// through it, so its cable can be pulled and plugged back ([`SimulatedBoard::set_cable`]).
    /// Declared after `board`: the board is dropped (and removes the link) first.
    _link_dir: tempfile::TempDir,
    /// [`crate::engine::SimulatedBoardConfig::frame_log`].
    frame_log: Option<std::path::PathBuf>,
}

impl SimulatedBoard {
    /// Pulls the simulated board's USB cable (`plugged` false) or plugs it back in: the
    /// agent's serial reader sees what an unplugged real board does (an I/O error, then
    /// a port that does not open) and, once plugged, the same port again.
    pub fn set_cable(&self, plugged: bool) -> anyhow::Result<()> {
        let r = if plugged {
            self.board.plug_cable()
        } else {
            self.board.pull_cable()
        };
        r.map_err(|e| anyhow::anyhow!("the simulated cable: {e}"))
    }

    /// Writes when each sample of the burst's last sensor (the reading that completes a
    /// step of the agent's pipeline) left the board: `board_t_us wall_unix_us` lines, to
    /// [`crate::engine::SimulatedBoardConfig::frame_log`] (nothing without one). The wall
    /// time is the frame's `Instant` moved onto the system clock by one reading of both.
    pub fn write_frame_log(&self) -> anyhow::Result<()> {
        use std::io::Write as _;
        let Some(path) = &self.frame_log else {
            return Ok(());
        };
        let frames = self.board.written_frames();
        let (now, wall_now) = (std::time::Instant::now(), std::time::SystemTime::now());
        let wall_now_us = wall_now
            .duration_since(std::time::UNIX_EPOCH)
            .map_err(|e| anyhow::anyhow!("the system clock is before 1970: {e}"))?
            .as_micros() as i64;
        let mut samples = Vec::new();
        let mut decoder = telearm_protocol::Decoder::new();
        for f in &frames {
            decoder.push(&f.bytes, |r| {
                if let Ok(telearm_protocol::Frame::Sample(s)) = r {
                    samples.push((s.sensor_index, s.t_us, f.at));
                }
            });
        }
        let last_sensor = samples.iter().map(|s| s.0).max().unwrap_or(0);
        let mut out =
            std::io::BufWriter::new(std::fs::File::create(path).map_err(|e| {
                anyhow::anyhow!("cannot write the frame log {}: {e}", path.display())
            })?);
        for (_, t_us, at) in samples.iter().filter(|s| s.0 == last_sensor) {
            let wall_us = wall_now_us - now.duration_since(*at).as_micros() as i64;
            writeln!(out, "{t_us} {wall_us}")?;
        }
        out.flush()
            .map_err(|e| anyhow::anyhow!("cannot write the frame log {}: {e}", path.display()))
    }
}

/// A folder for the board's port link, and the link's path in it.
fn link_dir() -> anyhow::Result<(tempfile::TempDir, std::path::PathBuf)> {
    let dir = tempfile::Builder::new()
        .prefix("telearm-simulated-board-")
        .tempdir()
        .map_err(|e| anyhow::anyhow!("cannot make a folder for the simulated board: {e}"))?;
    let link = dir.path().join("board");
    Ok((dir, link))
}

/// Starts the simulated board doing `list` (comma-separated exercise names) at `speed`
/// times real time (0: as fast as the agent reads).
pub fn spawn(list: &str, side: Side, seed: u64, speed: f64) -> anyhow::Result<SimulatedBoard> {
    spawn_scaled(
        list,
        side,
        &crate::engine::SimulatedBoardConfig {
            patient: crate::engine::SimulatedPatient::Exercises(list.to_string()),
            seed,
            speed,
            rom_scale: 1.0,
            trunk_lean_deg: 0.0,
            frame_log: None,
            steel_table_s: None,
        },
    )
}

/// The simulated board with a patient who follows `plan` on `side`: each set of each item
/// in order, after a pause that lets the guide (guide.rs) start the set before the first
/// repetition: 8 s after the calibration (the guide waits 5 s after the session starts),
/// then the finished set's rest plus 3 s (the guide ends a set within about 0.5 s of its
/// last repetition and then rests).
pub fn spawn_planned(
    plan: &telearm_wire::DevicePlan,
    side: Side,
    patient: &crate::engine::SimulatedBoardConfig,
) -> anyhow::Result<SimulatedBoard> {
    let mut blocks = Vec::new();
    let mut pause = 8.0;
    let mut names = Vec::new();
    for item in plan.items.iter().filter(|i| i.side == side) {
        let exercise = Exercise::from_name(item.exercise.name())
            .ok_or_else(|| anyhow::anyhow!("the simulator cannot perform {}", item.exercise))?;
        names.push(format!(
            "{} {}x{}",
            item.exercise, item.sets, item.repetitions
        ));
        for _ in 0..item.sets {
            blocks.push(telearm_sim::PlannedBlock {
                exercise,
                repetitions: item.repetitions,
                pause_before_s: pause,
            });
            pause = item.rest_s + 3.0;
        }
    }
    let Some(first) = blocks.first().map(|b| b.exercise) else {
        anyhow::bail!("the plan has nothing for the {} arm", side.name());
    };
    let (mut config, link_dir) = board_config(first, side, patient)?;
    config.planned = Some(blocks);
    let board = SimBoard::spawn(config)
        .map_err(|e| anyhow::anyhow!("cannot start the simulated board: {e}"))?;
    Ok(SimulatedBoard {
        board,
        exercises: format!(
            "the simulated patient follows the plan: {}",
            names.join(", ")
        ),
        first_exercise: first.name().to_string(),
        _link_dir: link_dir,
        frame_log: patient.frame_log.clone(),
    })
}

/// The board's configuration for a patient starting with `first`, and the folder of its
/// port link.
fn board_config(
    first: Exercise,
    side: Side,
    patient: &crate::engine::SimulatedBoardConfig,
) -> anyhow::Result<(BoardConfig, tempfile::TempDir)> {
    let (seed, speed, rom_scale) = (patient.seed, patient.speed, patient.rom_scale);
    let lean = patient.trunk_lean_deg;
    if !(lean.is_finite() && (0.0..=45.0).contains(&lean)) {
        anyhow::bail!("--simulate-trunk-lean must be 0..=45 degrees, got {lean}");
    }
    if !(speed.is_finite() && speed >= 0.0) {
        anyhow::bail!("--speed must be 0 (as fast as possible) or a positive number, got {speed}");
    }
    if !(rom_scale.is_finite() && rom_scale > 0.0 && rom_scale <= 1.5) {
        anyhow::bail!("--simulate-rom-scale must be in (0, 1.5], got {rom_scale}");
    }
    let mut config = BoardConfig::new(first, side, seed);
    config.amplitude_scale = rom_scale;
    if lean > 0.0 {
        config.trunk_lean = Some(telearm_sim::TrunkLean {
            flexion_deg: -lean,
            ..Default::default()
        });
    }
    // 0: as fast as the agent reads, with the pty's back-pressure (`Pace::Speed(0)` would
    // run free and drop what a slow reader has not taken: a loaded machine lost a whole
    // face of the sensor calibration's six that way).
    config.pace = if speed == 0.0 {
        Pace::AsFastAsPossible
    } else if (speed - 1.0).abs() < 1e-9 {
        Pace::RealTime
    } else {
        Pace::Speed(speed)
    };
    if let Some((from, to)) = patient.steel_table_s {
        if !(from.is_finite() && to.is_finite() && 0.0 <= from && from < to) {
            anyhow::bail!("the steel table needs 0 <= start < end seconds, got {from}..{to}");
        }
        let earth = config.environment.earth_field_ut();
        config
            .environment
            .disturbances
            .push(telearm_sim::MagDisturbance::steel_table(
                earth,
                from,
                to - from,
            ));
    }
    config.log_frames = patient.frame_log.is_some();
    let (dir, link) = link_dir()?;
    config.port_link = Some(link);
    Ok((config, dir))
}

/// [`spawn`] with a simulated patient reaching `rom_scale` of the exercises' full range
/// of motion (1: all of it).
pub fn spawn_scaled(
    list: &str,
    side: Side,
    patient: &crate::engine::SimulatedBoardConfig,
) -> anyhow::Result<SimulatedBoard> {
    let mut exercises = Vec::new();
    for name in list.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let exercise = Exercise::from_name(name).ok_or_else(|| {
            anyhow::anyhow!("--simulate: unknown exercise {name:?} (`telearm-sim list` shows them)")
        })?;
        exercises.push(exercise);
    }
    let Some((&first, rest)) = exercises.split_first() else {
        anyhow::bail!("--simulate needs at least one exercise, e.g. --simulate shoulder_flexion");
    };
    let (mut config, link_dir) = board_config(first, side, patient)?;
    config.more_exercises = rest.to_vec();
    let board = SimBoard::spawn(config)
        .map_err(|e| anyhow::anyhow!("cannot start the simulated board: {e}"))?;
    Ok(SimulatedBoard {
        board,
        exercises: exercises
            .iter()
            .map(|e| e.name())
            .collect::<Vec<_>>()
            .join(", "),
        first_exercise: first.name().to_string(),
        _link_dir: link_dir,
        frame_log: patient.frame_log.clone(),
    })
}
