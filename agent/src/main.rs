//! `telearm-agent`: the patient-side program.
//!
//! Each subcommand lives in its own module of the library (lib.rs); this file only parses
//! the command line.

use clap::{Parser, Subcommand};

use telearm_agent::{angles, calibrate, fuse, pair, run};

#[derive(Parser)]
#[command(
    name = "telearm-agent",
    version,
    about = "telearm patient-side agent: reads the sensor board, computes joint angles and uploads sessions"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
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
        Command::Fuse(args) => fuse::run(&args),
        Command::Angles(args) => angles::run(&args),
        Command::Calibrate(args) => calibrate::run(&args),
        Command::Pair(args) => pair::run(&args),
        Command::Run(args) => run::run(&args),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("telearm-agent: error: {err:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
