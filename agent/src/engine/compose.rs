//! Composing a session engine: the plan, the board (real, found, or simulated), the spool
//! with the unfinished sessions of an earlier run (closed or kept for resuming, resume.rs),
//! the uploader and the serial link, all on the engine's own thread.

use std::path::PathBuf;
use std::sync::mpsc::Receiver;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use tokio::sync::{broadcast, mpsc, watch};
use uuid::Uuid;

use super::events::{Cue, EngineEvent};
use super::pose::StillnessMeter;
use super::quality::CALIBRATION_QUALITY_FRESH;
use super::recorder::unix_ms_now;
use super::worker::{Stage, Worker};
use super::{
    BoardSource, Command, EngineConfig, EngineError, PlanChoice, Shared, SimulatedPatient,
};
use crate::config::Pairing;
use crate::guide::Guide;
use crate::messages::Msg;
use crate::ports::{self, Advice};
use crate::resume::{self, Journal, Unfinished};
use crate::serial::SerialLink;
use crate::spool::{Spool, SpooledBatch};
use crate::upload::{self, LinkState, UploadStatus, UploadTarget};

impl Worker {
    pub(super) fn setup(
        cfg: EngineConfig,
        events: broadcast::Sender<EngineEvent>,
        messages: broadcast::Sender<EngineEvent>,
        commands: Receiver<Command>,
        shared: Arc<Mutex<Shared>>,
    ) -> Result<Worker, EngineError> {
        let dir = cfg.config_dir.clone();
        let language = cfg.language;
        let side = cfg.side;
        let say = |msg: Msg, cue: Cue| {
            let event = EngineEvent::Say {
                key: msg.key(),
                text: msg.text(language),
                cue,
            };
            let _ = messages.send(event.clone());
            let _ = events.send(event);
        };
        let pairing = if cfg.offline {
            None
        } else {
            Pairing::load(&dir)?
        };
        // The plan to follow (plan.rs): a file, the clinic's, or the copy kept offline.
        let plan = match &cfg.plan {
            PlanChoice::Free => None,
            PlanChoice::File(path) => crate::plan::resolve(Some(path), &dir, pairing.as_ref())?,
            PlanChoice::Prescribed => crate::plan::resolve(None, &dir, pairing.as_ref())?,
        };
        let plan = match plan {
            Some((p, source)) => {
                let probe = Guide::new(&p, side, Uuid::nil(), 0);
                if probe.planned_sets() == 0 {
                    say(
                        Msg::PlanNothingForArm {
                            source,
                            side: side.name().into(),
                        },
                        Cue::Info,
                    );
                    None
                } else {
                    say(
                        Msg::PlanToday {
                            source,
                            sets: probe.planned_sets(),
                            items: p
                                .items
                                .iter()
                                .filter(|i| i.side == side)
                                .map(|i| (i.exercise, i.sets, i.repetitions))
                                .collect(),
                        },
                        Cue::Info,
                    );
                    Some(p)
                }
            }
            None => None,
        };

        // The board: simulated (kept alive for the whole run) or real.
        let (sim_board, port, default_exercise) = match &cfg.board {
            BoardSource::Simulated(sim) => {
                let board = match (&sim.patient, &plan) {
                    (SimulatedPatient::Plan, Some(p)) => {
                        crate::simulate::spawn_planned(p, side, sim.seed, sim.speed, sim.rom_scale)?
                    }
                    (SimulatedPatient::Plan, None) => return Err(EngineError::NoPlan),
                    (SimulatedPatient::Exercises(list), _) => crate::simulate::spawn_scaled(
                        list,
                        side,
                        sim.seed,
                        sim.speed,
                        sim.rom_scale,
                    )?,
                };
                let path = PathBuf::from(board.board.port_path());
                say(
                    Msg::SimulatedBoard {
                        port: path.display().to_string(),
                        exercises: board.exercises.clone(),
                    },
                    Cue::Info,
                );
                let first = board.first_exercise.clone();
                (Some(board), path, first)
            }
            BoardSource::Port(path) => {
                ports::check_port(
                    path,
                    std::path::Path::new(ports::SYSFS_TTY),
                    std::path::Path::new("/dev"),
                )?;
                (None, path.clone(), "free".to_string())
            }
            BoardSource::Detect => {
                let found = ports::find_board(
                    std::path::Path::new(ports::SYSFS_TTY),
                    std::path::Path::new("/dev"),
                    Advice::Run,
                )?;
                say(
                    Msg::BoardFound {
                        name: found.board.name.into(),
                        port: found.path.display().to_string(),
                    },
                    Cue::Info,
                );
                (None, found.path, "free".to_string())
            }
        };
        // The session's label (what servers before protocol 3 show): the plan's first
        // exercise.
        let plan_label = plan.as_ref().and_then(|p| {
            p.items
                .iter()
                .find(|i| i.side == side)
                .map(|i| i.exercise.name().to_string())
        });
        let exercise = cfg
            .exercise
            .clone()
            .or(plan_label)
            .unwrap_or(default_exercise);

        let spool_dir = dir.join("spool");
        let (spool, report) = Spool::open(&spool_dir, cfg.spool_limit_bytes)
            .with_context(|| format!("cannot open the upload queue in {}", spool_dir.display()))?;
        if !report.corrupt.is_empty() {
            say(
                Msg::SpoolDamaged {
                    corrupt: report.corrupt.len(),
                    dir: spool_dir.display().to_string(),
                    intact: report.intact,
                },
                Cue::Warning,
            );
        } else if report.intact > 0 {
            say(
                Msg::SpoolQueuedEarlier {
                    entries: report.intact,
                },
                Cue::Info,
            );
        }
        // Unfinished sessions of an earlier run (crash, kill, reboot): close those that
        // can no longer be resumed now; the others wait for the first session start
        // (resume.rs).
        let journal = Journal::new(&spool_dir);
        let pending = spool.pending().map_err(anyhow::Error::from)?;
        let unfinished = resume::unfinished_sessions(&pending, &journal.load_all());
        let spool = Arc::new(Mutex::new(spool));
        let (entry_tx, entry_rx) = mpsc::unbounded_channel();
        let startup = resume::decide(unfinished, unix_ms_now(), None);
        for msg in close_unfinished(&startup.close, &spool, &entry_tx, &journal)? {
            say(msg, Cue::Info);
        }

        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .context("cannot start the async runtime")?;
        let (status_tx, status_rx) = watch::channel(UploadStatus {
            state: LinkState::Connecting,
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
                if !cfg.offline {
                    say(Msg::NotPaired, Cue::Info);
                }
                None
            }
        };

        let (link, link_events) = SerialLink::spawn(port.clone(), Duration::from_millis(500));
        let monotonic_origin = Instant::now();
        let worker = Worker {
            dir,
            side,
            language,
            pain_before: cfg.pain_before,
            pain_after: cfg.pain_after,
            wait_for_pain_after: cfg.wait_for_pain_after,
            duration_s: cfg.duration_s,
            live_batch: cfg.live_batch,
            drain_timeout: cfg.drain_timeout,
            backdate_ms: (cfg.backdate_days * 86_400_000.0) as i64,
            local_offset_s: cfg.local_offset_s,
            json_lines: cfg.json_lines,
            exercise,
            plan,
            events,
            messages,
            commands,
            shared,
            runtime,
            sim_board,
            port,
            link: Some(link),
            link_events,
            spool,
            entry_tx,
            journal,
            unfinished: startup.keep,
            status_rx,
            stop_upload_tx,
            uploader,
            pipeline: None,
            calibration_quality: CALIBRATION_QUALITY_FRESH,
            session: None,
            resumed: false,
            guide: None,
            stage: Stage::Running,
            finish: None,
            sample_rate_hz: 100.0,
            board_samples_lost: 0,
            link_stats: telearm_protocol::DecoderStats::default(),
            warned_full: false,
            board_device_id: None,
            announced_resume: false,
            connected: false,
            told_stage: None,
            pose_stage: None,
            stillness: StillnessMeter::default(),
            last_stillness: 0.0,
            was_offline: false,
            activity_at: Instant::now(),
            activity_due: false,
            paired: pairing.is_some(),
            monotonic_origin,
            wall_clock: resume::WallClockWatch::new(unix_ms_now(), 0),
            read_lag: resume::ReadLag::default(),
        };
        {
            let mut s = worker.lock_shared();
            s.board.port = Some(worker.port.display().to_string());
        }
        Ok(worker)
    }
}

/// Spools the end entries of unfinished sessions that will not be resumed; returns what
/// to tell the patient.
pub(super) fn close_unfinished(
    sessions: &[Unfinished],
    spool: &Mutex<Spool>,
    entry_tx: &mpsc::UnboundedSender<SpooledBatch>,
    journal: &Journal,
) -> anyhow::Result<Vec<Msg>> {
    let now_unix_ms = unix_ms_now();
    let mut said = Vec::new();
    for u in sessions {
        upload::enqueue(spool, entry_tx, &u.end_message())?;
        journal.remove(u.start.session_id)?;
        // A clock set back since the session would make its age negative ("started -180
        // min ago"): say what happened instead (resume.rs, clock jumps).
        said.push(match resume::clock_set_back_ms(u, now_unix_ms) {
            Some(behind_ms) => Msg::UnfinishedClosedClockBack {
                exercise: u.start.exercise.clone(),
                behind_ms,
            },
            None => Msg::UnfinishedClosed {
                exercise: u.start.exercise.clone(),
                minutes_ago: (now_unix_ms - u.start.started_at_unix_ms) / 60_000,
            },
        });
    }
    Ok(said)
}
