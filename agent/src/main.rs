//! `telearm-agent`: the patient-side program.
//!
//! Each subcommand lives in its own module of the library (lib.rs); this file only parses
//! the command line.

use clap::{Parser, Subcommand};

use telearm_agent::{angles, app, calibrate, fuse, pair, run};

#[derive(Parser)]
#[command(
    name = "telearm-agent",
    version,
    about = "telearm patient-side agent: reads the sensor board, computes joint angles and uploads sessions"
)]
struct Cli {
    /// Without a command: the patient's app (`app`).
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// The patient's app: opens a guided session in the web browser (the default).
    App(app::AppArgs),
    /// Offline orientation of one sensor from an IMU CSV (the live agent's filter).
    Fuse(fuse::FuseArgs),
    /// Offline joint angles from a four-sensor recording CSV (the live agent's code).
    Angles(angles::AnglesArgs),
    /// Calibrate the sensors (six sides on the table, then turning) and store the result.
    Calibrate(calibrate::CalibrateArgs),
    /// Pair this computer with the clinic's server using a one-time code.
    Pair(pair::PairArgs),
    /// Run the live agent: read the board, compute joint angles, upload the session.
    Run(run::RunArgs),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        None => app::run(&app::default_args()),
        Some(Command::App(args)) => app::run(&args),
        Some(Command::Fuse(args)) => fuse::run(&args),
        Some(Command::Angles(args)) => angles::run(&args),
        Some(Command::Calibrate(args)) => calibrate::run(&args),
        Some(Command::Pair(args)) => pair::run(&args),
        Some(Command::Run(args)) => run::run(&args),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("telearm-agent: error: {err:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
