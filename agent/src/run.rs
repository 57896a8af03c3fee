//! `telearm-agent run`: the live agent at the command line, for technicians. The session
//! itself is the engine's (engine/: board -> filters -> joint angles -> guide -> spool ->
//! upload); this front end turns the arguments into an [`EngineConfig`], prints what the
//! engine says and a status line, and stops the session on Ctrl-C.
//!
//! The developer-only options (`--seed`, `--live-batch-ms`, `--backdate-days`,
//! `--simulate-rom-scale`) are accepted but hidden from `--help`.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use telearm_exercise::Language;
use telearm_motion::joints::Side;
use telearm_wire::PainScore;
use tokio::sync::broadcast::error::RecvError;

use crate::config::config_dir;
use crate::engine::{
    Activity, BoardSource, Engine, EngineConfig, EngineEvent, EngineHandle, PlanChoice,
    SessionPhase, SimulatedBoardConfig, SimulatedPatient,
};
use crate::messages::Msg;

#[derive(clap::Args)]
pub struct RunArgs {
    /// Serial port of the board (default: found by its USB IDs)
    #[arg(long, conflicts_with = "simulate")]
    pub port: Option<PathBuf>,
    /// Use the simulated board doing these exercises, comma-separated (e.g.
    /// shoulder_flexion,elbow_flexion; `telearm-sim list` shows them all), or `plan`: the
    /// simulated patient does the sets of the plan
    #[arg(long, value_name = "EXERCISES")]
    pub simulate: Option<String>,
    /// Follow this plan file (JSON as GET /api/v1/device/plan sends it) instead of the
    /// plan from the clinic's server
    #[arg(long, value_name = "FILE")]
    pub plan: Option<PathBuf>,
    /// Do not follow a plan: record one free session (no set marks)
    #[arg(long, conflicts_with = "plan")]
    pub no_plan: bool,
    /// Language of the spoken and written guidance: en or es
    #[arg(long, default_value = "en")]
    pub language: String,
    /// Pain before the session, 0 (none) to 10 (worst), sent with the session
    #[arg(long, value_name = "0-10")]
    pub pain_before: Option<i64>,
    /// Pain after the session, 0 to 10
    #[arg(long, value_name = "0-10")]
    pub pain_after: Option<i64>,
    /// Seed of the simulated patient (mounting, sensor errors, facing direction)
    #[arg(long, default_value_t = 1, hide = true)]
    pub seed: u64,
    /// Speed of the simulated board: 1 = real time, 0 = as fast as possible
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    /// Arm that carries the sensors: right or left
    #[arg(long, default_value = "right")]
    pub side: String,
    /// Exercise name stored with the session (default: the first simulated exercise, or
    /// "free")
    #[arg(long)]
    pub exercise: Option<String>,
    /// End the session after this many seconds of joint angles (default: until Ctrl-C)
    #[arg(long)]
    pub duration: Option<f64>,
    /// Do not upload (sessions stay in the spool until the next run that is online)
    #[arg(long)]
    pub offline: bool,
    /// Print every joint-angle sample as a JSON line on standard output
    #[arg(long)]
    pub json: bool,
    /// While online, a partial batch is spooled and sent after this many milliseconds, so
    /// that the physician's live view lags little (agent/benches/latency.rs measures it);
    /// offline, batches collect up to one second
    #[arg(long, default_value_t = 20, hide = true)]
    pub live_batch_ms: u64,
    /// Largest amount of data kept while offline, in MB
    #[arg(long, default_value_t = 512)]
    pub spool_limit_mb: u64,
    /// Seconds to keep trying to upload what is queued after the session ends
    #[arg(long, default_value_t = 30.0)]
    pub drain_timeout: f64,
    /// Directory for the agent's files (default: ~/.config/telearm)
    #[arg(long, env = "TELEARM_CONFIG_DIR")]
    pub config_dir: Option<PathBuf>,
    /// For demos and tests with the simulated board: date the session this many days in
    /// the past (a history of earlier sessions)
    #[arg(long, default_value_t = 0.0, requires = "simulate", hide = true)]
    pub backdate_days: f64,
    /// For demos and tests with the simulated board: the simulated patient reaches this
    /// share of the exercises' full range of motion (0.6 = 60 %; a recovery history)
    #[arg(long, default_value_t = 1.0, requires = "simulate", hide = true)]
    pub simulate_rom_scale: f64,
    /// For demos and tests with the simulated board: the simulated patient leans back by
    /// this many degrees in every repetition (trunk compensation; 0 = upright)
    #[arg(long, default_value_t = 0.0, requires = "simulate", hide = true)]
    pub simulate_trunk_lean: f64,
    /// For demos and tests with the simulated board: a steel table under the forearm and
    /// hand from FROM to TO seconds of the simulated patient's motion (`40-110`): the
    /// field there turned by 40 deg, what the session's Magnetic field section reports
    #[arg(long, value_name = "FROM-TO", value_parser = parse_span_s, requires = "simulate", hide = true)]
    pub simulate_steel_table: Option<(f64, f64)>,
}

/// `FROM-TO` in seconds (`40-110`, `12.5-60`): 0 <= FROM < TO.
fn parse_span_s(text: &str) -> Result<(f64, f64), String> {
    let (from, to) = text
        .split_once('-')
        .ok_or_else(|| format!("expected FROM-TO in seconds, like 40-110; got {text:?}"))?;
    let num = |s: &str| {
        s.trim()
            .parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| format!("{s:?} is not a number of seconds (in {text:?})"))
    };
    let (from, to) = (num(from)?, num(to)?);
    if !(0.0 <= from && from < to) {
        return Err(format!(
            "the span must start at 0 s or later and end after it; got {text:?}"
        ));
    }
    Ok((from, to))
}

pub fn run(args: &RunArgs) -> anyhow::Result<()> {
    // Asked while the process has one thread: the time crate refuses (soundly) to read
    // the local time zone once other threads run.
    let local_offset_s = crate::engine::local_offset_s();
    let config = engine_config(args, local_offset_s)?;
    init_log(&config.config_dir, false);
    tracing::info!(
        version = env!("CARGO_PKG_VERSION"),
        "telearm-agent run started"
    );
    let language = config.language;
    // Ctrl-C ends the session cleanly (last batch, session end, upload drain).
    let engine_handle: Arc<OnceLock<EngineHandle>> = Arc::new(OnceLock::new());
    let interrupted = Arc::new(AtomicBool::new(false));
    watch_ctrl_c(Arc::clone(&engine_handle), Arc::clone(&interrupted));
    let engine = Engine::start(config)?;
    let _ = engine_handle.set(engine.handle());
    if interrupted.load(Ordering::Relaxed) {
        engine.send(crate::engine::Command::Stop);
    }
    let mut events = engine.subscribe_messages();
    let mut ui = StatusLine::new(language);
    loop {
        match events.blocking_recv() {
            Ok(EngineEvent::Say { text, .. } | EngineEvent::Problem { text, .. }) => ui.say(&text),
            Ok(EngineEvent::StateChanged) => ui.draw(&engine),
            Ok(EngineEvent::Angles { .. }) => {}
            Err(RecvError::Lagged(_)) => {}
            Err(RecvError::Closed) => break,
        }
    }
    ui.finish();
    engine.wait()?;
    Ok(())
}

/// The engine's configuration from the command line.
fn engine_config(args: &RunArgs, local_offset_s: Option<i32>) -> anyhow::Result<EngineConfig> {
    let side: Side = args
        .side
        .parse()
        .map_err(|e| anyhow::anyhow!("--side: {e}"))?;
    let language: Language = args
        .language
        .parse()
        .map_err(|_| anyhow::anyhow!("--language must be en or es, got {:?}", args.language))?;
    let pain = |flag: &str, v: Option<i64>| -> anyhow::Result<Option<PainScore>> {
        v.map(|v| PainScore::new(v).map_err(|e| anyhow::anyhow!("{flag}: {e}")))
            .transpose()
    };
    let board = match (&args.simulate, &args.port) {
        (Some(list), _) => BoardSource::Simulated(SimulatedBoardConfig {
            patient: if list == "plan" {
                SimulatedPatient::Plan
            } else {
                SimulatedPatient::Exercises(list.clone())
            },
            seed: args.seed,
            speed: args.speed,
            rom_scale: args.simulate_rom_scale,
            trunk_lean_deg: args.simulate_trunk_lean,
            frame_log: None,
            steel_table_s: args.simulate_steel_table,
        }),
        (None, Some(port)) => BoardSource::Port(port.clone()),
        (None, None) => BoardSource::Detect,
    };
    let mut config = EngineConfig::new(config_dir(args.config_dir.as_deref())?, board);
    config.side = side;
    config.language = language;
    config.plan = match (&args.plan, args.no_plan) {
        (_, true) => PlanChoice::Free,
        (Some(file), false) => PlanChoice::File(file.clone()),
        (None, false) => PlanChoice::Prescribed,
    };
    config.exercise = args.exercise.clone();
    config.pain_before = pain("--pain-before", args.pain_before)?;
    config.pain_after = pain("--pain-after", args.pain_after)?;
    // The command line has no one to ask: it finishes with --pain-after at once.
    config.wait_for_pain_after = false;
    config.offline = args.offline;
    config.duration_s = args.duration;
    config.live_batch = Duration::from_millis(args.live_batch_ms);
    config.spool_limit_bytes = args.spool_limit_mb.saturating_mul(1 << 20);
    config.drain_timeout = Duration::from_secs_f64(args.drain_timeout.max(0.0));
    config.backdate_days = args.backdate_days;
    config.local_offset_s = local_offset_s;
    config.json_lines = args.json;
    Ok(config)
}

/// On Ctrl-C, stops the engine (once it exists; else `interrupted` tells the caller).
fn watch_ctrl_c(engine: Arc<OnceLock<EngineHandle>>, interrupted: Arc<AtomicBool>) {
    let spawned = std::thread::Builder::new()
        .name("ctrl-c".into())
        .spawn(move || {
            let Ok(runtime) = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
            else {
                return;
            };
            if runtime.block_on(tokio::signal::ctrl_c()).is_ok() {
                interrupted.store(true, Ordering::Relaxed);
                if let Some(e) = engine.get() {
                    e.send(crate::engine::Command::Stop);
                }
            }
        });
    if let Err(e) = spawned {
        tracing::warn!(error = %e, "Ctrl-C will not end the session cleanly");
    }
}

/// The agent's log: `agent.log` in its folder, appended to (the terminal belongs to the
/// patient's status line), filtered by `TELEARM_LOG` (tracing env-filter syntax, default
/// `info`). What it records: connection losses and retries, server errors, queue entries
/// set aside. Without a writable file the log goes to the terminal. `also_stderr`: to
/// standard error as well (the app, whose terminal, if any, has no status line).
pub fn init_log(dir: &std::path::Path, also_stderr: bool) {
    use tracing_subscriber::fmt::writer::MakeWriterExt as _;
    let filter = tracing_subscriber::EnvFilter::try_from_env("TELEARM_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let path = dir.join("agent.log");
    let file = std::fs::create_dir_all(dir).and_then(|()| {
        std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
    });
    let builder = tracing_subscriber::fmt().with_env_filter(filter);
    match file {
        Ok(f) if also_stderr => {
            let _ = builder
                .with_ansi(false)
                .with_writer(std::sync::Mutex::new(f).and(std::io::stderr))
                .try_init();
        }
        Ok(f) => {
            let _ = builder
                .with_ansi(false)
                .with_writer(std::sync::Mutex::new(f))
                .try_init();
        }
        Err(e) => {
            eprintln!(
                "cannot write the log file {} ({e}); logging to the terminal",
                path.display()
            );
            let _ = builder.with_writer(std::io::stderr).try_init();
        }
    }
}

/// The patient's status line (a spinner line on a terminal) plus plain messages.
struct StatusLine {
    bar: indicatif::ProgressBar,
    language: Language,
    last_draw: Instant,
}

impl StatusLine {
    fn new(language: Language) -> Self {
        let bar = indicatif::ProgressBar::new_spinner();
        bar.set_style(
            indicatif::ProgressStyle::with_template("{spinner} {msg}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_spinner()),
        );
        StatusLine {
            bar,
            language,
            last_draw: Instant::now(),
        }
    }

    fn say(&self, msg: &str) {
        self.bar.suspend(|| eprintln!("{msg}"));
    }

    fn finish(&self) {
        self.bar.finish_and_clear();
    }

    fn draw(&mut self, engine: &Engine) {
        if self.last_draw.elapsed() < Duration::from_millis(200) {
            return;
        }
        self.last_draw = Instant::now();
        let upload = engine.upload_status();
        let link = match upload.state {
            "not_paired" => Msg::StatusNotPaired,
            "online" => Msg::StatusOnline {
                queued: upload.queued,
            },
            "connecting" => Msg::StatusConnecting {
                queued: upload.queued,
            },
            _ => Msg::StatusOffline {
                queued: upload.queued,
                kilobytes: upload.queued_bytes / 1024,
            },
        };
        let sensors_ok = engine.board_status().sensors.iter().filter(|s| **s).count();
        let activity = match engine.activity() {
            Some(Activity::Session(s)) => activity_msg(&s.phase),
            _ => None,
        };
        let lang = self.language;
        let mut line = format!("{} | sensors {sensors_ok}/4", link.text(lang));
        if let Some(a) = activity {
            line.push_str(" | ");
            line.push_str(&a.text(lang));
        }
        self.bar.set_message(line);
        self.bar.tick();
    }
}

/// The status line's words for a session phase.
fn activity_msg(phase: &SessionPhase) -> Option<Msg> {
    let detail = |m: Msg, extra: String| Msg::StatusCalibration {
        detail: format!("{}{extra}", m.text(Language::En)),
    };
    Some(match phase {
        SessionPhase::Connecting => detail(Msg::WaitingForSensors, String::new()),
        SessionPhase::Pose { remaining_s, .. } => {
            detail(Msg::HoldPose, format!(" ({remaining_s:.1} s)"))
        }
        SessionPhase::Raise { remaining_s, .. } => detail(
            Msg::RaiseArm,
            remaining_s.map_or(String::new(), |r| format!(" ({r:.1} s left)")),
        ),
        SessionPhase::GetReady { seconds_left, next }
        | SessionPhase::Rest { seconds_left, next } => Msg::StatusNextSet {
            exercise: next.exercise,
            set_number: next.set_number,
            sets: next.sets,
            seconds_left: *seconds_left,
        },
        SessionPhase::Set { set, count } => Msg::StatusSet {
            exercise: set.exercise,
            set_number: set.set_number,
            sets: set.sets,
            count: *count,
            of: set.repetitions,
        },
        SessionPhase::Recording {
            exercise,
            joint,
            repetitions,
            angle_deg,
        } => Msg::StatusFree {
            exercise: exercise.clone(),
            repetitions: *repetitions,
            joint: joint.clone(),
            deg: angle_deg.unwrap_or(f64::NAN),
        },
        SessionPhase::PainAfter => Msg::StatusPainAfter,
        SessionPhase::Finishing => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::parse_span_s;

    #[test]
    fn a_steel_table_span_parses_and_bad_ones_say_why() {
        assert_eq!(parse_span_s("40-110"), Ok((40.0, 110.0)));
        assert_eq!(parse_span_s(" 12.5 - 60 "), Ok((12.5, 60.0)));
        for (bad, says) in [
            ("40", "expected FROM-TO"),
            ("a-110", "not a number"),
            ("40-inf", "not a number"),
            ("110-40", "end after it"),
            ("40-40", "end after it"),
        ] {
            let e = parse_span_s(bad).unwrap_err();
            assert!(e.contains(says), "{bad}: {e}");
        }
    }
}
