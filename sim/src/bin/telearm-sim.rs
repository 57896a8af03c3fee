//! `telearm-sim`: simulated recordings and a simulated sensor board on a pseudo-terminal.

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand, ValueEnum};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;
use std::time::Duration;
use telearm_sim::{
    BoardConfig, ErrorModel, Exercise, Fault, MagDisturbance, Pace, RecordConfig, Segment, Side,
    SimBoard, record,
};

#[derive(Parser)]
#[command(
    name = "telearm-sim",
    version,
    about = "Simulated telearm arm, sensors and board"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, ValueEnum)]
enum ErrorsArg {
    /// Datasheet-level MPU-9250 errors (default).
    Mpu9250,
    /// MPU-9250 errors without magnetometer hard/soft iron.
    NoMagIron,
    /// No errors and no noise (quantisation only).
    Ideal,
}

#[derive(Clone, Copy, ValueEnum)]
enum SideArg {
    Right,
    Left,
}

impl From<SideArg> for Side {
    fn from(s: SideArg) -> Side {
        match s {
            SideArg::Right => Side::Right,
            SideArg::Left => Side::Left,
        }
    }
}

#[derive(clap::Args)]
struct MotionArgs {
    /// Exercise name (see `telearm-sim list`), or a comma-separated list for a session
    /// (with --duration the list repeats while whole exercise blocks fit).
    #[arg(long, default_value = "shoulder_flexion")]
    exercise: String,
    #[arg(long, value_enum, default_value = "right")]
    side: SideArg,
    /// Seeds the facing direction, mounts, sensor errors and noise.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Repetitions (default: as many as fit in --duration, or 5).
    #[arg(long)]
    reps: Option<u32>,
    /// Total duration in seconds (default: calibration + repetitions + 1 s).
    #[arg(long)]
    duration: Option<f64>,
    #[arg(long, value_enum, default_value = "mpu9250")]
    errors: ErrorsArg,
    /// Number of magnetic disturbance episodes (2-6 s, 15-40 uT) during the exercise.
    #[arg(long, default_value_t = 0)]
    disturbances: usize,
}

impl MotionArgs {
    fn side_name(&self) -> &'static str {
        Side::from(self.side).name()
    }
}

#[derive(Subcommand)]
enum Command {
    /// List the exercises.
    List,
    /// Write a recording (`angles` input CSV, or `fuse` input with --single) and its truth.
    Record {
        #[command(flatten)]
        motion: MotionArgs,
        /// Accelerometer/gyro sample rate, Hz.
        #[arg(long, default_value_t = 100.0)]
        rate: f64,
        /// Output CSV.
        #[arg(long)]
        output: PathBuf,
        /// Ground-truth CSV (angles and orientations; `t,qw,qx,qy,qz` with --single).
        #[arg(long)]
        truth: Option<PathBuf>,
        /// Only this segment's sensor, in the `fuse` input format.
        #[arg(long)]
        single: Option<String>,
    },
    /// Run the simulated board on a pseudo-terminal (prints its path) until Ctrl-C.
    Board {
        #[command(flatten)]
        motion: MotionArgs,
        /// Sensors on the bus (1..=64); sensor k sits on segment k % 4.
        #[arg(long, default_value_t = 4)]
        sensors: usize,
        /// Real time (the default).
        #[arg(long, conflicts_with_all = ["fast", "speed"])]
        realtime: bool,
        /// Virtual time runs N times faster than real time.
        #[arg(long, conflicts_with = "fast")]
        speed: Option<f64>,
        /// As fast as the reader takes the data.
        #[arg(long)]
        fast: bool,
        /// Stop after this much virtual time (s).
        #[arg(long)]
        stop_after: Option<f64>,
        /// Stand still in the calibration pose this long (s) before the motion starts.
        #[arg(long, default_value_t = 0.0)]
        motion_delay: f64,
        /// Also make this symlink to the pty (replaced if it exists).
        #[arg(long)]
        link: Option<PathBuf>,
        /// Serial link rate (baud) with a small TX buffer, as the Nano's UART (default: USB).
        #[arg(long)]
        link_baud: Option<u32>,
        /// Unplug sensor K at T s: `K@T` (repeatable).
        #[arg(long, value_parser = parse_at)]
        unplug: Vec<(usize, f64)>,
        /// Plug sensor K back in at T s: `K@T` (repeatable).
        #[arg(long, value_parser = parse_at)]
        replug: Vec<(usize, f64)>,
        /// Make sensor K flap (100 ms period) for 2 s from T s: `K@T` (repeatable).
        #[arg(long, value_parser = parse_at)]
        flap: Vec<(usize, f64)>,
        /// Write N garbage bytes into the stream at T s: `N@T` (repeatable).
        #[arg(long, value_parser = parse_at)]
        garbage: Vec<(usize, f64)>,
        /// No periodic progress line on stderr.
        #[arg(long)]
        quiet: bool,
    },
}

fn parse_at(s: &str) -> Result<(usize, f64), String> {
    let (k, t) = s
        .split_once('@')
        .ok_or_else(|| format!("{s:?}: expected K@SECONDS, e.g. 2@20"))?;
    let k = k
        .parse()
        .map_err(|_| format!("{s:?}: {k:?} is not a whole number"))?;
    let t: f64 = t
        .parse()
        .map_err(|_| format!("{s:?}: {t:?} is not a time in seconds"))?;
    if !(t >= 0.0 && t.is_finite()) {
        return Err(format!("{s:?}: time must be >= 0"));
    }
    Ok((k, t))
}

/// `a,b,c` -> the first exercise and the rest.
fn parse_exercises(list: &str) -> Result<(Exercise, Vec<Exercise>)> {
    let mut all = Vec::new();
    for name in list.split(',').map(str::trim).filter(|n| !n.is_empty()) {
        all.push(parse_exercise(name)?);
    }
    match all.split_first() {
        Some((first, rest)) => Ok((*first, rest.to_vec())),
        None => bail!("--exercise is empty: name one or more exercises (telearm-sim list)"),
    }
}

fn parse_exercise(name: &str) -> Result<Exercise> {
    match Exercise::from_name(name) {
        Some(e) => Ok(e),
        None => {
            let names: Vec<&str> = Exercise::ALL.iter().map(|e| e.name()).collect();
            bail!("unknown exercise {name:?}: use one of {}", names.join(", "))
        }
    }
}

fn create(path: &PathBuf) -> Result<BufWriter<File>> {
    let f = File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    Ok(BufWriter::new(f))
}

fn record_config(m: &MotionArgs, rate: f64) -> Result<RecordConfig> {
    let (exercise, more) = parse_exercises(&m.exercise)?;
    if !(rate > 0.0 && rate <= 8000.0) {
        bail!("--rate {rate} out of range: use a rate in (0, 8000] Hz");
    }
    let mut cfg = RecordConfig::new(exercise, m.side.into(), m.seed);
    cfg.more_exercises = more.clone();
    cfg.rate_hz = rate;
    cfg.repetitions = m.reps;
    cfg.duration_s = m.duration;
    cfg.errors = match m.errors {
        ErrorsArg::Mpu9250 => ErrorModel::mpu9250(),
        ErrorsArg::NoMagIron => ErrorModel::mpu9250().without_mag_iron(),
        ErrorsArg::Ideal => ErrorModel::ideal(),
    };
    if m.disturbances > 0 {
        let mut list = vec![exercise];
        list.extend(more);
        let end = telearm_sim::Trajectory::session(&list, m.seed, m.reps, m.duration).duration_s();
        cfg.environment.disturbances = MagDisturbance::random_episodes(
            m.seed,
            m.disturbances,
            telearm_sim::exercise::EXERCISE_START_S,
            end,
        );
    }
    Ok(cfg)
}

fn main() -> std::process::ExitCode {
    match run(Cli::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("telearm-sim: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::List => {
            let mut out = std::io::stdout().lock();
            for e in Exercise::ALL {
                writeln!(out, "{:<20} {}", e.name(), e.description())?;
            }
        }
        Command::Board {
            motion,
            sensors,
            realtime: _,
            speed,
            fast,
            stop_after,
            motion_delay,
            link,
            link_baud,
            unplug,
            replug,
            flap,
            garbage,
            quiet,
        } => {
            let pace = match (speed, fast) {
                (_, true) => Pace::AsFastAsPossible,
                (Some(s), _) if s > 0.0 && s.is_finite() => Pace::Speed(s),
                (Some(s), _) => bail!("--speed {s}: use a factor > 0"),
                (None, false) => Pace::RealTime,
            };
            if !(1..=64).contains(&sensors) {
                bail!("--sensors {sensors}: use 1..=64");
            }
            let mut faults = Vec::new();
            for (k, t) in unplug {
                faults.push((t, Fault::Unplug { sensor: k }));
            }
            for (k, t) in replug {
                faults.push((t, Fault::Replug { sensor: k }));
            }
            for (k, t) in flap {
                faults.push((
                    t,
                    Fault::Flap {
                        sensor: k,
                        period_us: 100_000,
                        duration_us: 2_000_000,
                    },
                ));
            }
            if !(motion_delay >= 0.0 && motion_delay.is_finite()) {
                bail!("--motion-delay {motion_delay}: use a time >= 0 s");
            }
            run_board(
                &motion,
                sensors,
                pace,
                (stop_after, motion_delay),
                link,
                link_baud,
                faults,
                garbage,
                quiet,
            )?;
        }
        Command::Record {
            motion,
            rate,
            output,
            truth,
            single,
        } => {
            let cfg = record_config(&motion, rate)?;
            let rec = record(&cfg);
            match single {
                Some(name) => {
                    let Some(seg) = Segment::from_name(&name) else {
                        bail!("unknown segment {name:?}: use thorax, upper_arm, forearm or hand");
                    };
                    let s = rec.single(seg);
                    let mut w = create(&output)?;
                    s.write_csv(&mut w)
                        .and_then(|_| w.flush())
                        .with_context(|| format!("cannot write {}", output.display()))?;
                    if let Some(path) = truth {
                        let mut w = create(&path)?;
                        s.write_truth_csv(&mut w)
                            .and_then(|_| w.flush())
                            .with_context(|| format!("cannot write {}", path.display()))?;
                    }
                }
                None => {
                    let mut w = create(&output)?;
                    rec.write_csv(&mut w)
                        .and_then(|_| w.flush())
                        .with_context(|| format!("cannot write {}", output.display()))?;
                    if let Some(path) = truth {
                        let mut w = create(&path)?;
                        rec.write_truth_csv(&mut w)
                            .and_then(|_| w.flush())
                            .with_context(|| format!("cannot write {}", path.display()))?;
                    }
                }
            }
            eprintln!(
                "{}: {} rows x 4 sensors, {:.1} s, {} repetitions",
                output.display(),
                rec.t_s.len(),
                rec.arm.trajectory.duration_s(),
                rec.exercises.iter().map(|e| e.repetitions).sum::<u32>()
            );
        }
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn run_board(
    motion: &MotionArgs,
    sensors: usize,
    pace: Pace,
    (stop_after, motion_delay): (Option<f64>, f64),
    link: Option<PathBuf>,
    link_baud: Option<u32>,
    faults: Vec<(f64, Fault)>,
    mut garbage: Vec<(usize, f64)>,
    quiet: bool,
) -> Result<()> {
    let base = record_config(motion, 100.0)?;
    let exercise = base.exercise;
    let mut cfg = BoardConfig::new(exercise, motion.side.into(), motion.seed);
    cfg.more_exercises = base.more_exercises.clone();
    cfg.sensors = sensors;
    cfg.repetitions = motion.reps;
    if let Some(d) = motion.duration {
        cfg.motion_s = d;
    }
    cfg.errors = base.errors;
    cfg.environment = base.environment;
    cfg.pace = pace;
    cfg.stop_after_s = stop_after;
    cfg.motion_delay_s = motion_delay;
    cfg.link_baud = link_baud;
    cfg.faults = faults;
    let board = SimBoard::spawn(cfg).context("cannot start the simulated board")?;
    if let Some(l) = &link {
        let _ = std::fs::remove_file(l);
        std::os::unix::fs::symlink(board.port_path(), l)
            .with_context(|| format!("cannot create the symlink {}", l.display()))?;
    }
    let mut out = std::io::stdout().lock();
    writeln!(out, "{}", board.port_path())?;
    out.flush()?;
    drop(out);
    if !quiet {
        eprintln!(
            "telearm-sim board: {} sensors, exercises {}, side {}, seed {}, device id {:#018x}",
            sensors,
            motion.exercise,
            motion.side_name(),
            motion.seed,
            telearm_sim::board::device_id(motion.seed)
        );
    }
    garbage.sort_by(|a, b| a.1.total_cmp(&b.1));
    let mut next_report = 5.0;
    while !board.finished() {
        std::thread::sleep(Duration::from_millis(20));
        let now = board.now_s();
        while garbage.first().is_some_and(|g| g.1 <= now) {
            let (n, _) = garbage.remove(0);
            board.inject_garbage(n);
        }
        if !quiet && now >= next_report {
            let c = board.firmware_counters();
            eprintln!(
                "t = {now:.1} s: {} samples sent, {} dropped, {} I2C errors",
                c.samples_sent, c.dropped_samples, c.i2c_errors
            );
            next_report += 5.0;
        }
    }
    let summary = board.stop();
    if let Some(l) = &link {
        let _ = std::fs::remove_file(l);
    }
    if let Some(e) = summary.error {
        bail!("{e}");
    }
    if !quiet {
        eprintln!(
            "stopped at t = {:.1} s: {} frames, {} bytes",
            summary.virtual_s, summary.frames_sent, summary.bytes_written
        );
    }
    Ok(())
}
