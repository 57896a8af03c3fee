//! `telearm-sim`: simulated recordings and a simulated sensor board on a pseudo-terminal.

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand, ValueEnum};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;
use telearm_sim::{ErrorModel, Exercise, MagDisturbance, RecordConfig, Segment, Side, record};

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
    /// Exercise name (see `telearm-sim list`).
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
    let exercise = parse_exercise(&m.exercise)?;
    if !(rate > 0.0 && rate <= 8000.0) {
        bail!("--rate {rate} out of range: use a rate in (0, 8000] Hz");
    }
    let mut cfg = RecordConfig::new(exercise, m.side.into(), m.seed);
    cfg.rate_hz = rate;
    cfg.repetitions = m.reps;
    cfg.duration_s = m.duration;
    cfg.errors = match m.errors {
        ErrorsArg::Mpu9250 => ErrorModel::mpu9250(),
        ErrorsArg::NoMagIron => ErrorModel::mpu9250().without_mag_iron(),
        ErrorsArg::Ideal => ErrorModel::ideal(),
    };
    if m.disturbances > 0 {
        let end = telearm_sim::Trajectory::new(exercise, m.seed, m.reps, m.duration).duration_s();
        cfg.environment.disturbances = MagDisturbance::random_episodes(
            m.seed,
            m.disturbances,
            telearm_sim::exercise::EXERCISE_START_S,
            end,
        );
    }
    Ok(cfg)
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::List => {
            let mut out = std::io::stdout().lock();
            for e in Exercise::ALL {
                writeln!(out, "{:<20} {}", e.name(), e.description())?;
            }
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
                rec.exercise.repetitions
            );
        }
    }
    Ok(())
}
