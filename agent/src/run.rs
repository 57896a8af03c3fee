//! `telearm-agent run`: the live agent. Board (real or simulated) -> filters -> joint
//! angles -> session batches -> durable spool -> upload, with a status line for the
//! patient.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::RecvTimeoutError;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use telearm_motion::ekf::FilterSettings;
use telearm_motion::joints::{Joint, Side};
use telearm_motion::repetitions::{RepetitionConfig, detect_repetitions};
use telearm_protocol::StatusEvent;
use telearm_wire::{AgentMessage, Batch, SessionStart};
use tokio::sync::{mpsc, watch};
use uuid::Uuid;

use crate::board::BoardEvent;
use crate::config::{Pairing, config_dir};
use crate::guide::{Guide, GuideEvent};
use crate::pipeline::{LivePipeline, SensorCorrection, Step, StepOutput, Uncorrected};
use crate::resume;
use crate::resume::{Anchor, Journal, OpenSession, Unfinished, Wanted};
use crate::sensor_calibration::{BoardCalibration, Calibrated, STALE_AFTER_DAYS};
use crate::serial::{LinkEvent, SerialLink};
use crate::spool::Spool;
use crate::upload::{self, LinkState, UploadStatus, UploadTarget};
use telearm_exercise::Language;
use telearm_wire::{PainPhase, PainReport, PainScore};

/// Samples per upload batch: one second at 100 Hz.
const BATCH_SAMPLES: usize = 100;
/// Longest a partial batch waits before it is spooled anyway while offline: few, large
/// spool files for a queue that may grow for days.
const BATCH_MAX_AGE: Duration = Duration::from_secs(1);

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
    #[arg(long, default_value_t = 1)]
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
    #[arg(long, default_value_t = 20)]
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
    #[arg(long, default_value_t = 0.0, requires = "simulate")]
    pub backdate_days: f64,
    /// For demos and tests with the simulated board: the simulated patient reaches this
    /// share of the exercises' full range of motion (0.6 = 60 %; a recovery history)
    #[arg(long, default_value_t = 1.0, requires = "simulate")]
    pub simulate_rom_scale: f64,
}

pub fn run(args: &RunArgs) -> anyhow::Result<()> {
    // Asked while the process has one thread: the time crate refuses (soundly) to read
    // the local time zone once other threads run.
    let local_offset_s = time::UtcOffset::current_local_offset()
        .ok()
        .map(|o| o.whole_seconds());
    let side: Side = args
        .side
        .parse()
        .map_err(|e| anyhow::anyhow!("--side: {e}"))?;
    let side_name = side.name();
    let dir = config_dir(args.config_dir.as_deref())?;
    init_log(&dir);
    tracing::info!(
        version = env!("CARGO_PKG_VERSION"),
        "telearm-agent run started"
    );
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;

    // Ctrl-C ends the session cleanly (last batch, session end, upload drain).
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = Arc::clone(&stop);
        runtime.spawn(async move {
            if tokio::signal::ctrl_c().await.is_ok() {
                stop.store(true, Ordering::Relaxed);
            }
        });
    }

    let language: Language = args
        .language
        .parse()
        .map_err(|_| anyhow::anyhow!("--language must be en or es, got {:?}", args.language))?;
    let pain = |flag: &str, v: Option<i64>| -> anyhow::Result<Option<PainScore>> {
        v.map(|v| PainScore::new(v).map_err(|e| anyhow::anyhow!("{flag}: {e}")))
            .transpose()
    };
    let pain_before = pain("--pain-before", args.pain_before)?;
    let pain_after = pain("--pain-after", args.pain_after)?;
    let pairing = if args.offline {
        None
    } else {
        Pairing::load(&dir)?
    };
    // The plan to follow (plan.rs): --plan FILE, the clinic's, or the copy kept offline.
    let plan = if args.no_plan {
        None
    } else {
        crate::plan::resolve(args.plan.as_deref(), &dir, pairing.as_ref())?
    };
    let plan = match plan {
        Some((p, source)) => {
            let probe = Guide::new(&p, side, language, Uuid::nil(), 0);
            if probe.planned_sets() == 0 {
                eprintln!(
                    "The plan ({source}) has no exercise for the {side_name} arm: recording a free session."
                );
                None
            } else {
                eprintln!(
                    "Today's plan ({source}): {} sets: {}.",
                    probe.planned_sets(),
                    p.items
                        .iter()
                        .filter(|i| i.side == side)
                        .map(|i| format!(
                            "{} {}x{}",
                            i.exercise.exercise().name.get(language),
                            i.sets,
                            i.repetitions
                        ))
                        .collect::<Vec<_>>()
                        .join(", ")
                );
                Some(p)
            }
        }
        None => None,
    };
    if args.simulate.as_deref() == Some("plan") && plan.is_none() {
        anyhow::bail!(
            "--simulate plan needs a plan: pair with a clinic that prescribed one, or give --plan FILE"
        );
    }

    // The board: simulated (kept alive for the whole run) or real.
    let (sim_board, port, default_exercise) = match &args.simulate {
        Some(list) => {
            let board = match plan.as_ref().filter(|_| list == "plan") {
                Some(p) => crate::simulate::spawn_planned(
                    p,
                    side,
                    args.seed,
                    args.speed,
                    args.simulate_rom_scale,
                )?,
                None => crate::simulate::spawn_scaled(
                    list,
                    side,
                    args.seed,
                    args.speed,
                    args.simulate_rom_scale,
                )?,
            };
            let path = PathBuf::from(board.board.port_path());
            eprintln!(
                "Simulated board on {} ({})",
                path.display(),
                board.exercises
            );
            let first = board.first_exercise.clone();
            (Some(board), path, first)
        }
        None => {
            let path = match &args.port {
                Some(p) => p.clone(),
                None => detect_port()?,
            };
            (None, path, "free".to_string())
        }
    };
    // The session's label (what servers before protocol 3 show): the plan's first exercise.
    let plan_label = plan.as_ref().and_then(|p| {
        p.items
            .iter()
            .find(|i| i.side == side)
            .map(|i| i.exercise.name().to_string())
    });
    let exercise = args
        .exercise
        .clone()
        .or(plan_label)
        .unwrap_or(default_exercise);

    let spool_dir = dir.join("spool");
    let (spool, report) = Spool::open(&spool_dir, args.spool_limit_mb.saturating_mul(1 << 20))
        .with_context(|| format!("cannot open the upload queue in {}", spool_dir.display()))?;
    if !report.corrupt.is_empty() {
        eprintln!(
            "Warning: {} damaged queued batches were set aside in {}/corrupt (not uploaded); \
             {} intact ones will be sent.",
            report.corrupt.len(),
            spool_dir.display(),
            report.intact
        );
    } else if report.intact > 0 {
        eprintln!(
            "{} batches from earlier sessions are queued and will be sent.",
            report.intact
        );
    }
    // Unfinished sessions of an earlier run (crash, kill, reboot): close those that can no
    // longer be resumed now; the others wait for the first session start (resume.rs).
    let journal = Journal::new(&spool_dir);
    let unfinished = resume::unfinished_sessions(&spool.pending()?, &journal.load_all());
    let spool = Arc::new(Mutex::new(spool));
    let (entry_tx, entry_rx) = mpsc::unbounded_channel();
    let startup = resume::decide(unfinished, unix_ms_now(), None);
    close_unfinished(&startup.close, &spool, &entry_tx, &journal)?;
    let mut unfinished = startup.keep;
    let (status_tx, status_rx) = watch::channel(UploadStatus {
        state: LinkState::Offline {
            reason: "not started".into(),
        },
        queued: 0,
        queued_bytes: 0,
        acked_batches: 0,
    });
    let (stop_upload_tx, stop_upload_rx) = watch::channel(false);
    let uploader = match &pairing {
        Some(p) => {
            let target = UploadTarget {
                ingest_url: p.ingest_url()?,
                device_token: p.device_token.clone(),
                ca_cert_pem: p.ca_cert_pem.clone(),
            };
            Some(runtime.spawn(upload::run(
                target,
                Arc::clone(&spool),
                entry_rx,
                status_tx,
                stop_upload_rx,
            )))
        }
        None => {
            if !args.offline {
                eprintln!(
                    "Not paired with a server yet: sessions are kept on this computer. \
                     Pair with `telearm-agent pair --server URL --code CODE`."
                );
            }
            None
        }
    };

    let (link, events) = SerialLink::spawn(port.clone(), Duration::from_millis(500));
    let mut pipeline: Option<LivePipeline<Correction>> = None;
    // What the board's sensor calibration lets the sessions' angles be worth (sent with
    // every new session).
    let mut calibration_quality = CALIBRATION_QUALITY_FRESH;
    let mut session: Option<SessionRecorder> = None;
    let mut guide: Option<Guide> = None;
    let mut plan_done = false;
    let mut ui = StatusLine::new();
    let mut sample_rate_hz = 100.0f32;
    let mut last_message = String::new();
    let mut board_samples_lost = 0u64;
    let mut link_stats = telearm_protocol::DecoderStats::default();
    let mut warned_full = false;
    let mut board_device_id: Option<u64> = None;
    let mut announced_resume = false;
    // Wall-clock jumps are told to the patient; they change nothing in the recording
    // (sample times are board time; resume.rs, clock jumps).
    let monotonic_origin = Instant::now();
    let monotonic_ms = || monotonic_origin.elapsed().as_millis() as i64;
    let mut wall_clock = resume::WallClockWatch::new(unix_ms_now(), monotonic_ms());
    let mut read_lag = resume::ReadLag::default();

    loop {
        if stop.load(Ordering::Relaxed) || plan_done {
            break;
        }
        if let Some(step_ms) = wall_clock.observe(unix_ms_now(), monotonic_ms()) {
            ui.say(&resume::clock_jump_message(step_ms));
        }
        if let (Some(s), Some(limit)) = (&session, args.duration)
            && s.duration_s() >= limit
        {
            break;
        }
        let event = match events.recv_timeout(Duration::from_millis(100)) {
            Ok(e) => Some(e),
            Err(RecvTimeoutError::Timeout) => None,
            Err(RecvTimeoutError::Disconnected) => {
                anyhow::bail!("the serial reader stopped unexpectedly");
            }
        };
        match event {
            Some(LinkEvent::Connected { path }) => {
                ui.say(&format!("Board connected on {}", path.display()))
            }
            Some(LinkEvent::Disconnected { path, reason }) => {
                read_lag.reset();
                ui.say(&format!(
                    "Board not connected on {} ({reason}); plug it in, retrying...",
                    path.display()
                ));
                if let Some(p) = &mut pipeline
                    && p.restart_filters()
                {
                    ui.say(
                        "Without a sensor calibration the sensors lose their common direction when \
                         the board is unplugged: once it is back, take the calibration pose again \
                         and raise the arm forward.",
                    );
                }
                if let Some(s) = &mut session {
                    s.board_reconnected();
                }
            }
            Some(LinkEvent::Board(BoardEvent::Hello(hello))) => {
                sample_rate_hz = f32::from(hello.sample_rate_hz);
                board_device_id = Some(hello.device_id);
                let wanted = Wanted {
                    board_device_id: hello.device_id,
                    side: side_name,
                    exercise: &exercise,
                };
                if session.is_none()
                    && !announced_resume
                    && let Some(u) =
                        resume::decide(unfinished.clone(), unix_ms_now(), Some(&wanted)).resume
                {
                    announced_resume = true;
                    ui.say(&format!(
                        "Resuming your session started at {} ({}): take the calibration pose \
                         again, then go on exercising.",
                        resume::clock_time(u.start.started_at_unix_ms, local_offset_s),
                        u.start.exercise
                    ));
                }
                if pipeline.is_none() {
                    let (p, quality) = pipeline_for_board(&dir, hello.device_id, side, &ui)?;
                    pipeline = Some(p);
                    calibration_quality = quality;
                }
                let sensors_reported = usize::from(hello.sensor_count);
                if sensors_reported < crate::pipeline::SEGMENT_COUNT {
                    ui.say(&format!(
                        "The board reports {sensors_reported} sensors; 4 are needed (thorax, upper arm, \
                         forearm, hand): check that every sensor is plugged in"
                    ));
                }
            }
            Some(LinkEvent::Board(BoardEvent::Status(status))) => match status.event {
                StatusEvent::SensorLost => {
                    ui.say(&format!(
                        "Sensor {} stopped answering: check its cable",
                        status.sensor_index + 1
                    ));
                }
                StatusEvent::SensorRecovered => {
                    ui.say(&format!("Sensor {} is back", status.sensor_index + 1));
                }
                StatusEvent::Periodic => {}
            },
            Some(LinkEvent::Board(BoardEvent::SamplesLost { count })) => {
                board_samples_lost += count
            }
            Some(LinkEvent::Stats(stats)) => link_stats = stats,
            Some(LinkEvent::Board(BoardEvent::Reading(reading))) => {
                let lag_us = read_lag.observe(
                    (reading.t_s * 1e6).round() as i64,
                    monotonic_origin.elapsed().as_micros() as i64,
                );
                let Some(pipeline) = &mut pipeline else {
                    continue;
                };
                if let Some(step) = pipeline.push(&reading) {
                    match &step.output {
                        StepOutput::Calibrating(msg) => {
                            // Say each instruction once (its kind, not its countdown).
                            let kind = msg
                                .split(':')
                                .next()
                                .unwrap_or("")
                                .split('(')
                                .next()
                                .unwrap_or("");
                            if !last_message.starts_with(kind) {
                                ui.say(kind.trim());
                            }
                            last_message = msg.clone();
                            ui.set_calibration(msg);
                        }
                        StepOutput::CalibrationFailed(msg) => {
                            ui.say(&format!("Calibration failed: {msg}. Starting again."));
                            last_message.clear();
                        }
                        StepOutput::Angles { .. } => {
                            if session.is_none() {
                                let device = board_device_id.unwrap_or(0);
                                let wanted = Wanted {
                                    board_device_id: device,
                                    side: side_name,
                                    exercise: &exercise,
                                };
                                let decision = resume::decide(
                                    std::mem::take(&mut unfinished),
                                    unix_ms_now(),
                                    Some(&wanted),
                                );
                                close_unfinished(&decision.close, &spool, &entry_tx, &journal)?;
                                let first_start = decision.resume.is_none();
                                let s = match decision.resume {
                                    Some(u) => {
                                        let s = SessionRecorder::resume(&u, side, device);
                                        ui.say(&format!(
                                            "Calibrated. Session resumed: {exercise} (started at {}, batch {} on)",
                                            resume::clock_time(
                                                u.start.started_at_unix_ms,
                                                local_offset_s
                                            ),
                                            s.next_seq
                                        ));
                                        s
                                    }
                                    None => {
                                        let s = SessionRecorder::start(
                                            side,
                                            &exercise,
                                            sample_rate_hz,
                                            (args.backdate_days * 86_400_000.0) as i64,
                                            device,
                                            calibration_quality,
                                        );
                                        ui.say(&format!("Calibrated. Session started: {exercise}"));
                                        if let Err(e) =
                                            upload::enqueue(&spool, &entry_tx, &s.start_message())
                                        {
                                            ui.say(&format!("Cannot queue the session start: {e}"));
                                        }
                                        s
                                    }
                                };
                                if let Err(e) = journal.save(&s.journal()) {
                                    ui.say(&e.to_string());
                                }
                                if let Some(p) = &plan {
                                    let first = resume::next_set_index(&spool, s.id);
                                    guide = Some(Guide::new(p, side, language, s.id, first));
                                }
                                if first_start
                                    && let Some(score) = pain_before
                                    && let Err(e) = upload::enqueue(
                                        &spool,
                                        &entry_tx,
                                        &AgentMessage::Pain(PainReport {
                                            session_id: s.id,
                                            phase: PainPhase::Before,
                                            score,
                                        }),
                                    )
                                {
                                    ui.say(&format!("Cannot queue the pain rating: {e}"));
                                }
                                session = Some(s);
                            }
                            let Some(s) = session.as_mut() else {
                                continue;
                            };
                            let sent_before = s.samples;
                            let batch = s.push(&step, reading.raw.t_us, lag_us);
                            if args.json {
                                let t_us = (s.samples > sent_before).then_some(s.last_t_us);
                                if let Some(line) = json_line(&step, t_us, reading.raw.t_us) {
                                    println!("{line}");
                                }
                            }
                            if let Some(batch) = batch {
                                spool_batch(&spool, &entry_tx, &journal, s, &batch, &ui);
                                warn_if_spool_nearly_full(&spool, &mut warned_full, &ui);
                            }
                            if s.samples > sent_before
                                && let Some(g) = guide.as_mut()
                            {
                                let events = g.push(s.last_t_us, &s.last_angles);
                                plan_done |=
                                    follow_guide(events, &spool, &entry_tx, &journal, s, &ui);
                            }
                        }
                    }
                }
            }
            None => {}
        }
        let max_age = if status_rx.borrow().state == LinkState::Online {
            Duration::from_millis(args.live_batch_ms).min(BATCH_MAX_AGE)
        } else {
            BATCH_MAX_AGE
        };
        if let Some(s) = &mut session
            && let Some(batch) = s.flush_if_old(max_age)
        {
            spool_batch(&spool, &entry_tx, &journal, s, &batch, &ui);
        }
        let sensors_ok = pipeline.as_ref().map_or(0, |p| {
            p.sensors_out(p.last_time_s())
                .iter()
                .filter(|o| !**o)
                .count()
        });
        ui.draw(
            &status_rx.borrow(),
            pairing.is_some(),
            sensors_ok,
            session.as_mut(),
            &exercise,
            guide.as_ref().map(Guide::status),
        );
    }

    // End of the session: last partial batch, then the end marker, then drain.
    if let Some(mut s) = session {
        if let Some(batch) = s.flush() {
            upload::enqueue(&spool, &entry_tx, &batch)?;
        }
        if let Some(g) = guide.as_mut() {
            for e in g.finish(s.last_t_us.max(0)) {
                if let GuideEvent::Mark(m) = e {
                    upload::enqueue(&spool, &entry_tx, &m)?;
                }
            }
        }
        if let Some(score) = pain_after {
            upload::enqueue(
                &spool,
                &entry_tx,
                &AgentMessage::Pain(PainReport {
                    session_id: s.id,
                    phase: PainPhase::After,
                    score,
                }),
            )?;
        }
        upload::enqueue(&spool, &entry_tx, &s.end_message())?;
        journal.remove(s.id)?;
        match &guide {
            Some(g) => ui.say(&format!(
                "Session ended: {:.0} s, {} samples; {}.",
                s.duration_s(),
                s.samples,
                g.summary()
            )),
            None => {
                let reps = s.repetitions();
                ui.say(&format!(
                    "Session ended: {:.0} s, {} samples, {reps} repetitions of {}.",
                    s.duration_s(),
                    s.samples,
                    s.joint.name()
                ));
            }
        }
    } else {
        ui.say("Stopped before the calibration finished: no session recorded.");
    }
    drop(link);
    let summary = sim_board.map(|b| b.board.stop());
    let _ = stop_upload_tx.send(true);
    if let Some(handle) = uploader {
        let drained = runtime.block_on(async {
            tokio::time::timeout(Duration::from_secs_f64(args.drain_timeout.max(0.0)), handle).await
        });
        let status = status_rx.borrow().clone();
        if drained.is_err() || status.queued > 0 {
            ui.say(&format!(
                "{} entries are still queued ({} kB); they will be sent next time the agent runs online.",
                status.queued,
                status.queued_bytes / 1024
            ));
        } else {
            ui.say("Everything is uploaded.");
        }
    }
    if board_samples_lost > 0 || link_stats.rejected() > 0 {
        ui.say(&format!(
            "{board_samples_lost} samples were lost on the serial link ({} damaged frames).",
            link_stats.rejected()
        ));
    }
    if let Some(summary) = summary
        && let Some(err) = summary.error
    {
        ui.say(&format!("simulated board: {err}"));
    }
    runtime.shutdown_timeout(Duration::from_secs(1));
    Ok(())
}

pub fn detect_port() -> anyhow::Result<PathBuf> {
    let found = crate::ports::detect_boards(
        std::path::Path::new("/sys/class/tty"),
        std::path::Path::new("/dev"),
    );
    match found.as_slice() {
        [] => anyhow::bail!(
            "no telearm board found: plug the board into a USB port (or pass --port /dev/ttyACM0, \
             or --simulate shoulder_flexion to try without hardware)"
        ),
        [one] => {
            eprintln!("Found {} on {}", one.board.name, one.path.display());
            Ok(one.path.clone())
        }
        many => {
            let list: Vec<String> = many.iter().map(|p| p.path.display().to_string()).collect();
            anyhow::bail!(
                "several boards found ({}): choose one with --port",
                list.join(", ")
            )
        }
    }
}

fn unix_ms_now() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

/// Spools the end entries of unfinished sessions that will not be resumed.
fn close_unfinished(
    sessions: &[Unfinished],
    spool: &Mutex<Spool>,
    entry_tx: &mpsc::UnboundedSender<crate::spool::SpooledBatch>,
    journal: &Journal,
) -> anyhow::Result<()> {
    let now_unix_ms = unix_ms_now();
    for u in sessions {
        upload::enqueue(spool, entry_tx, &u.end_message())?;
        journal.remove(u.start.session_id)?;
        // A clock set back since the session would make its age negative ("started -180
        // min ago"): say what happened instead (resume.rs, clock jumps).
        match resume::clock_set_back_ms(u, now_unix_ms) {
            Some(behind_ms) => eprintln!(
                "An unfinished earlier session ({}) was closed; it will be uploaded. This \
                 computer's clock is now {} behind that session's last recorded time: it was set \
                 back, so the session cannot be continued and a new one starts. Check the \
                 computer's date and time.",
                u.start.exercise,
                resume::hours_minutes(behind_ms)
            ),
            None => eprintln!(
                "An unfinished earlier session ({}, started {} min ago) was closed; it will be uploaded.",
                u.start.exercise,
                (now_unix_ms - u.start.started_at_unix_ms) / 60_000
            ),
        }
    }
    Ok(())
}

/// Spools a batch, then records in the session journal how far the session got (after
/// the batch, so that a crash in between leaves the batch ahead of the journal, which a
/// resume takes into account, and never a journal claiming a batch that is not stored).
fn spool_batch(
    spool: &Mutex<Spool>,
    entry_tx: &mpsc::UnboundedSender<crate::spool::SpooledBatch>,
    journal: &Journal,
    session: &SessionRecorder,
    batch: &AgentMessage,
    ui: &StatusLine,
) {
    if let Err(e) = upload::enqueue(spool, entry_tx, batch) {
        ui.say(&e.to_string());
        return;
    }
    if let Err(e) = journal.save(&session.journal()) {
        ui.say(&e.to_string());
    }
}

/// Does what the guide asks: says its words; spools its marks, a set's end after the batch
/// that holds the set's last samples (so the server counts all of them when it tells the
/// live viewers). Returns whether the plan is done.
fn follow_guide(
    events: Vec<GuideEvent>,
    spool: &Mutex<Spool>,
    entry_tx: &mpsc::UnboundedSender<crate::spool::SpooledBatch>,
    journal: &Journal,
    session: &mut SessionRecorder,
    ui: &StatusLine,
) -> bool {
    let mut done = false;
    for e in events {
        match e {
            GuideEvent::Say(words) => ui.say(&words),
            GuideEvent::Mark(m) => {
                if matches!(m, AgentMessage::SetEnd(_))
                    && let Some(batch) = session.flush()
                {
                    spool_batch(spool, entry_tx, journal, session, &batch, ui);
                }
                if let Err(e) = upload::enqueue(spool, entry_tx, &m) {
                    ui.say(&format!("Cannot queue the set mark: {e}"));
                }
            }
            GuideEvent::Finished => done = true,
        }
    }
    done
}

/// Tells the patient once when the offline queue passes 80 % of its limit.
fn warn_if_spool_nearly_full(spool: &Mutex<Spool>, warned: &mut bool, ui: &StatusLine) {
    let spool = spool.lock().unwrap_or_else(|e| e.into_inner());
    if spool.nearly_full() && !*warned {
        *warned = true;
        ui.say(&format!(
            "Warning: {} MB of sessions are waiting to be uploaded, close to the limit; \
             connect to the internet soon or new data will not be kept.",
            spool.used_bytes() >> 20
        ));
    } else if !spool.nearly_full() {
        *warned = false;
    }
}

/// Stored sensor calibration when there is one, else nothing.
enum Correction {
    Calibrated(Calibrated),
    None(Uncorrected),
}

impl SensorCorrection for Correction {
    fn correct(&self, k: usize, r: &crate::board::Reading) -> telearm_motion::ekf::ImuSample {
        match self {
            Correction::Calibrated(c) => c.correct(k, r),
            Correction::None(u) => u.correct(k, r),
        }
    }
}

/// The agent's log: `agent.log` in its folder, appended to (the terminal belongs to the
/// patient's status line), filtered by `TELEARM_LOG` (tracing env-filter syntax, default
/// `info`). What it records: connection losses and retries, server errors, queue entries
/// set aside. Without a writable file the log goes to the terminal.
fn init_log(dir: &std::path::Path) {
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

/// A session's `calibration_quality` (0..1) from the board's sensor calibration; the
/// server flags a session "fair" below 0.8 and "poor" below 0.5 (docs/server.md, ROM).
/// With a calibration of at most [`STALE_AFTER_DAYS`]: the accuracy measured on the
/// simulator (docs/joint-angles.md, within 1-2.5 deg).
pub const CALIBRATION_QUALITY_FRESH: f32 = 1.0;
/// An older calibration: offsets and the magnetometer fit drift with time and temperature.
pub const CALIBRATION_QUALITY_STALE: f32 = 0.7;
/// No calibration: the filters run 6D, each sensor with its own heading. Even with
/// ideal sensors that leaves several angles off by up to 10-18 deg RMSE in motion
/// (shoulder rotation, pronation, wrist flexion; pipeline.rs, re-plug test), and the
/// gyroscope offsets are learned on the way.
pub const CALIBRATION_QUALITY_NONE: f32 = 0.4;
// The server's flags (server/src/rom.rs): fresh "good", stale "fair", none "poor".
const _: () = assert!(
    CALIBRATION_QUALITY_FRESH >= 0.8
        && CALIBRATION_QUALITY_STALE >= 0.5
        && CALIBRATION_QUALITY_STALE < 0.8
        && CALIBRATION_QUALITY_NONE < 0.5
);

/// The board's calibration decides the filter mode: with a magnetometer calibration the
/// filters use the magnetometer (9D, common heading); without one the raw field is
/// dominated by hard iron (up to +-75 uT against the Earth's ~50 uT) and would mislead
/// the heading, so the filters run 6D: the segment calibration makes every angle 0 in
/// the pose, but the sensors share no heading, and in motion several angles are off
/// (docs/joint-angles.md). Returns the pipeline and the sessions' calibration quality.
fn pipeline_for_board(
    dir: &std::path::Path,
    device_id: u64,
    side: Side,
    ui: &StatusLine,
) -> anyhow::Result<(LivePipeline<Correction>, f32)> {
    let calibration = BoardCalibration::load(dir, device_id)?;
    let (correction, use_magnetometer, quality) = match calibration {
        Some(cal) => {
            let quality = if cal.age_days() > STALE_AFTER_DAYS {
                ui.say(&format!(
                    "The sensor calibration is {:.0} days old: please run `telearm-agent calibrate` again soon.",
                    cal.age_days()
                ));
                CALIBRATION_QUALITY_STALE
            } else {
                CALIBRATION_QUALITY_FRESH
            };
            (Correction::Calibrated(Calibrated(cal)), true, quality)
        }
        None => {
            ui.say(&format!(
                "This board ({device_id:016x}) has no sensor calibration yet: run `telearm-agent calibrate`. \
                 Until then the magnetometers are not used and several angles are much less accurate; \
                 your sessions are marked \"poor calibration\" for your physiotherapist."
            ));
            (
                Correction::None(Uncorrected),
                false,
                CALIBRATION_QUALITY_NONE,
            )
        }
    };
    // Calibrated readings have their gyro bias removed: the filter starts from the
    // calibration's bias uncertainty (FilterSettings::calibrated, docs/joint-angles.md
    // accuracy section); uncalibrated ones from the part's.
    let base = if use_magnetometer {
        FilterSettings::calibrated()
    } else {
        FilterSettings::default()
    };
    let settings = FilterSettings {
        use_magnetometer,
        ..base
    };
    Ok((LivePipeline::new(side, settings, correction), quality))
}

/// One JSON line per joint-angle step: `t` (board time since the first sample, s),
/// `board_t_us` (the board's own counter), `t_us` (session time as uploaded, null when the
/// sample is not uploaded because a joint is missing), then the seven angles.
fn json_line(step: &Step, t_us: Option<i64>, board_t_us: u32) -> Option<String> {
    let StepOutput::Angles { pose, .. } = &step.output else {
        return None;
    };
    let mut obj = serde_json::Map::new();
    obj.insert("t".into(), serde_json::json!(step.t_s));
    obj.insert("board_t_us".into(), serde_json::json!(board_t_us));
    obj.insert("t_us".into(), serde_json::json!(t_us));
    for (joint, value) in Joint::ALL.iter().zip(pose.angles.to_array()) {
        let v = if value.is_finite() {
            serde_json::json!(value)
        } else {
            serde_json::Value::Null
        };
        obj.insert(joint.name().into(), v);
    }
    Some(serde_json::Value::Object(obj).to_string())
}

/// The joint whose repetitions are counted for an exercise name.
pub fn counted_joint(exercise: &str) -> Joint {
    match exercise {
        "shoulder_extension" => Joint::ShoulderFlexion,
        "reach" => Joint::ShoulderFlexion,
        "drink" => Joint::ElbowFlexion,
        "comb_hair" => Joint::ShoulderAbduction,
        name => Joint::from_name(name).unwrap_or(Joint::ShoulderFlexion),
    }
}

/// One session being recorded: batches of wire samples with session-relative times.
struct SessionRecorder {
    id: Uuid,
    side: Side,
    /// Sent in the session start ([`CALIBRATION_QUALITY_FRESH`] and the others).
    calibration_quality: f32,
    exercise: String,
    sample_rate_hz: f32,
    started_at_unix_ms: i64,
    board_device_id: u64,
    /// The session clock (wall time since the session's time zero, us) is
    /// `clock_offset_us + clock_origin.elapsed()`: it measures pauses in the stream.
    clock_origin: Instant,
    clock_offset_us: i64,
    /// Board time of the first step since the board (re)connected, and the session time
    /// (us) it corresponds to: the board clock restarts when it is re-plugged.
    board_t0_s: Option<f64>,
    session_t0_us: i64,
    /// Where the stream stopped, for placing the first sample after a pause
    /// (re-plug, resume); `None` for a new session (its first sample is at 0).
    pending_anchor: Option<Anchor>,
    last_t_us: i64,
    /// The angles of the last sample sent (as sent, f32).
    last_angles: [f32; 7],
    last_board_t_us: Option<u32>,
    last_clock_us: i64,
    next_seq: u64,
    batch: Vec<telearm_wire::Sample>,
    batch_started: Instant,
    samples: u64,
    joint: Joint,
    series_t: Vec<f64>,
    series_deg: Vec<f64>,
    reps_cache: (usize, usize),
}

impl SessionRecorder {
    fn start(
        side: Side,
        exercise: &str,
        sample_rate_hz: f32,
        backdate_ms: i64,
        board_device_id: u64,
        calibration_quality: f32,
    ) -> Self {
        SessionRecorder {
            id: Uuid::new_v4(),
            side,
            calibration_quality,
            exercise: exercise.to_string(),
            sample_rate_hz,
            started_at_unix_ms: unix_ms_now() - backdate_ms,
            board_device_id,
            clock_origin: Instant::now(),
            clock_offset_us: 0,
            board_t0_s: None,
            session_t0_us: 0,
            pending_anchor: None,
            last_t_us: -1,
            last_angles: [0.0; 7],
            last_board_t_us: None,
            last_clock_us: 0,
            next_seq: 0,
            batch: Vec::new(),
            batch_started: Instant::now(),
            samples: 0,
            joint: counted_joint(exercise),
            series_t: Vec::new(),
            series_deg: Vec::new(),
            reps_cache: (0, 0),
        }
    }

    /// Continues an unfinished session of an earlier run: same id and start, seq after
    /// the last spooled batch, time after its last sample (resume.rs).
    fn resume(u: &Unfinished, side: Side, board_device_id: u64) -> Self {
        let mut s = Self::start(
            side,
            &u.start.exercise,
            u.start.sample_rate_hz,
            0,
            board_device_id,
            // As first sent: a session start is re-sent with the same fields.
            u.start.calibration_quality,
        );
        s.id = u.start.session_id;
        s.started_at_unix_ms = u.start.started_at_unix_ms;
        s.next_seq = u.next_seq();
        s.last_t_us = u.last_t_us();
        let journal = u.journal.as_ref();
        // The board counter of the journal belongs to its last sample only if no later
        // batch was spooled after it (a crash between the two writes).
        let board_anchor = journal
            .filter(|j| j.last_t_us >= s.last_t_us)
            .and_then(|j| j.last_board_t_us);
        let paused_ms = journal.map_or(0, |j| (unix_ms_now() - j.last_sample_unix_ms).max(0));
        s.last_clock_us = s.last_t_us.max(0);
        s.clock_offset_us = s.last_clock_us + paused_ms * 1000;
        s.pending_anchor = Some(Anchor {
            last_t_us: s.last_t_us,
            last_board_t_us: board_anchor,
            clock_us: s.last_clock_us,
        });
        s
    }

    fn clock_us(&self) -> i64 {
        self.clock_offset_us + self.clock_origin.elapsed().as_micros() as i64
    }

    /// What a restarted agent needs to continue this session.
    fn journal(&self) -> OpenSession {
        OpenSession {
            session_id: self.id,
            board_device_id: self.board_device_id,
            side: self.side.name().into(),
            exercise: self.exercise.clone(),
            started_at_unix_ms: self.started_at_unix_ms,
            sample_rate_hz: self.sample_rate_hz,
            next_seq: self.next_seq,
            last_t_us: self.last_t_us,
            last_board_t_us: self.last_board_t_us,
            // The last sample's emit time on the wall clock (it was spooled just now, but
            // may have been read late).
            last_sample_unix_ms: unix_ms_now() - (self.clock_us() - self.last_clock_us) / 1000,
        }
    }

    fn start_message(&self) -> AgentMessage {
        AgentMessage::SessionStart(SessionStart {
            session_id: self.id,
            side: self.side,
            exercise: self.exercise.clone(),
            started_at_unix_ms: self.started_at_unix_ms,
            sample_rate_hz: self.sample_rate_hz,
            calibration_quality: self.calibration_quality,
        })
    }

    fn end_message(&self) -> AgentMessage {
        AgentMessage::SessionEnd {
            session_id: self.id,
            ended_at_unix_ms: self.started_at_unix_ms + (self.last_t_us.max(0) / 1000),
            last_seq: self.next_seq.checked_sub(1),
        }
    }

    fn duration_s(&self) -> f64 {
        self.last_t_us.max(0) as f64 * 1e-6
    }

    fn board_reconnected(&mut self) {
        self.board_t0_s = None;
        if self.last_t_us >= 0 {
            self.pending_anchor = Some(Anchor {
                last_t_us: self.last_t_us,
                last_board_t_us: self.last_board_t_us,
                clock_us: self.last_clock_us,
            });
        }
    }

    /// Adds a step (`board_t_us`: the board's counter of the reading that completed it,
    /// `lag_us`: how late that reading was read, [`resume::ReadLag`]); returns a full
    /// batch to spool.
    fn push(&mut self, step: &Step, board_t_us: u32, lag_us: i64) -> Option<AgentMessage> {
        let StepOutput::Angles { pose, segments } = &step.output else {
            return None;
        };
        let angles = pose.angles.to_array();
        let t0 = match self.board_t0_s {
            Some(t0) => t0,
            None => {
                self.session_t0_us = match self.pending_anchor.take() {
                    Some(anchor) => {
                        resume::continuation_t_us(&anchor, board_t_us, self.clock_us() - lag_us)
                    }
                    None => (self.last_t_us + 1).max(0),
                };
                self.board_t0_s = Some(step.t_s);
                step.t_s
            }
        };
        let t_us = self.session_t0_us + ((step.t_s - t0) * 1e6).round() as i64;
        self.series_t.push(t_us as f64 * 1e-6);
        self.series_deg.push(angles[self.joint.index()]);
        // Samples with a joint missing (a sensor out) are not sent: the gap in time marks
        // them, and the server flags the session's data quality.
        if t_us <= self.last_t_us || angles.iter().any(|a| !a.is_finite()) {
            return None;
        }
        self.last_t_us = t_us;
        self.last_angles = angles.map(|a| a as f32);
        self.last_board_t_us = Some(board_t_us);
        // When the board sent it, on the session clock.
        self.last_clock_us = self.clock_us() - lag_us;
        if self.batch.is_empty() {
            self.batch_started = Instant::now();
        }
        let q =
            |q: &nalgebra::UnitQuaternion<f64>| [q.w as f32, q.i as f32, q.j as f32, q.k as f32];
        self.batch.push(telearm_wire::Sample {
            t_us,
            angles_deg: angles.map(|a| a as f32),
            orientations: [
                q(&segments[0]),
                q(&segments[1]),
                q(&segments[2]),
                q(&segments[3]),
            ],
        });
        self.samples += 1;
        if self.batch.len() >= BATCH_SAMPLES {
            self.flush()
        } else {
            None
        }
    }

    fn flush_if_old(&mut self, max_age: Duration) -> Option<AgentMessage> {
        if !self.batch.is_empty() && self.batch_started.elapsed() >= max_age {
            self.flush()
        } else {
            None
        }
    }

    fn flush(&mut self) -> Option<AgentMessage> {
        if self.batch.is_empty() {
            return None;
        }
        let samples = std::mem::take(&mut self.batch);
        let seq = self.next_seq;
        self.next_seq += 1;
        Some(AgentMessage::Batch(Batch {
            session_id: self.id,
            seq,
            samples,
        }))
    }

    /// Repetitions of the counted joint so far (recomputed at most every second).
    fn repetitions(&mut self) -> usize {
        let n = self.series_t.len();
        if n >= self.reps_cache.0 + 100 || (n > 0 && self.reps_cache.0 == 0) {
            let reps = detect_repetitions(
                &self.series_t,
                &self.series_deg,
                &RepetitionConfig::default(),
            );
            self.reps_cache = (n, reps.len());
        }
        self.reps_cache.1
    }
}

/// The patient's status line (a spinner line on a terminal) plus plain messages.
struct StatusLine {
    bar: indicatif::ProgressBar,
    calibration: String,
    last_draw: Instant,
}

impl StatusLine {
    fn new() -> Self {
        let bar = indicatif::ProgressBar::new_spinner();
        bar.set_style(
            indicatif::ProgressStyle::with_template("{spinner} {msg}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_spinner()),
        );
        StatusLine {
            bar,
            calibration: String::new(),
            last_draw: Instant::now(),
        }
    }

    fn say(&self, msg: &str) {
        self.bar.suspend(|| eprintln!("{msg}"));
    }

    fn set_calibration(&mut self, msg: &str) {
        self.calibration = msg.to_string();
    }

    fn draw(
        &mut self,
        upload: &UploadStatus,
        paired: bool,
        sensors_ok: usize,
        session: Option<&mut SessionRecorder>,
        exercise: &str,
        guided: Option<String>,
    ) {
        if self.last_draw.elapsed() < Duration::from_millis(200) {
            return;
        }
        self.last_draw = Instant::now();
        let link = match (&upload.state, paired) {
            (_, false) => "not paired (saving locally)".to_string(),
            (LinkState::Online, _) => format!("online, {} queued", upload.queued),
            (LinkState::Connecting, _) => format!("connecting, {} queued", upload.queued),
            (LinkState::Offline { .. }, _) => {
                format!(
                    "OFFLINE, {} queued ({} kB)",
                    upload.queued,
                    upload.queued_bytes / 1024
                )
            }
        };
        let activity = match (session, guided) {
            (Some(_), Some(g)) => g,
            (Some(s), None) => {
                let reps = s.repetitions();
                let current = s.series_deg.last().copied().unwrap_or(f64::NAN);
                format!(
                    "{exercise}: {reps} repetitions, {} {current:.0} deg",
                    s.joint.name()
                )
            }
            (None, _) => format!("calibration: {}", self.calibration),
        };
        self.bar
            .set_message(format!("{link} | sensors {sensors_ok}/4 | {activity}"));
        self.bar.tick();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The calibration quality a session is sent with follows the board's calibration
    /// file: none, fresh, older than STALE_AFTER_DAYS (a file written as `calibrate`
    /// writes it); and the filters run 9D only with a calibration.
    #[test]
    fn calibration_quality_follows_the_boards_calibration() {
        let dir = tempfile::tempdir().unwrap();
        let device: u64 = 0x5349_4D00_0000_0007;
        let ui = StatusLine::new();
        let (p, q) = pipeline_for_board(dir.path(), device, Side::Right, &ui).unwrap();
        assert_eq!(
            (q, p.uses_magnetometer()),
            (CALIBRATION_QUALITY_NONE, false)
        );

        let now_s = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .as_secs();
        let mut cal = BoardCalibration {
            device_id: format!("{device:016x}"),
            created_unix_s: now_s - 86_400,
            sensors: crate::calibrate::calibrate_simulated(7).unwrap(),
        };
        cal.save(dir.path(), device).unwrap();
        let (p, q) = pipeline_for_board(dir.path(), device, Side::Right, &ui).unwrap();
        assert_eq!(
            (q, p.uses_magnetometer()),
            (CALIBRATION_QUALITY_FRESH, true)
        );

        cal.created_unix_s = now_s - 91 * 86_400;
        cal.save(dir.path(), device).unwrap();
        let (_, q) = pipeline_for_board(dir.path(), device, Side::Right, &ui).unwrap();
        assert_eq!(q, CALIBRATION_QUALITY_STALE);
    }
}
