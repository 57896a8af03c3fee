//! The engine's thread, once composed (compose.rs): its event loop (board events ->
//! pipeline -> session recorder and guide -> spool), then the session's end (pain after,
//! end entry, upload drain, summary).
//!
//! Size: over 800 lines because the event loop and the session's end share the loop's
//! state; the next split is the end (pain after, drain, summary) into a module of its own.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use telearm_exercise::Language;
use telearm_motion::joints::{Joint, Side};
use telearm_protocol::StatusEvent;
use telearm_wire::{AgentMessage, DevicePlan, PainPhase, PainReport, PainScore};
use tokio::sync::{broadcast, mpsc, watch};
use uuid::Uuid;

use super::compose::close_unfinished;
use super::events::{
    Activity, Cue, EngineEvent, LastTime, ProblemKey, SessionActivity, SessionPhase, SetInfo,
    Summary, SummarySet,
};
use super::pose::StillnessMeter;
use super::quality::{Correction, pipeline_for_board};
use super::recorder::{BATCH_MAX_AGE, SessionRecorder, unix_ms_now};
use super::{Command, SessionOutcome, Shared};
use crate::board::BoardEvent;
use crate::guide::{Guide, GuideEvent, GuidePhase};
use crate::messages::Msg;
use crate::pipeline::{LivePipeline, PoseStage, Step, StepOutput};
use crate::resume::{self, Journal, Unfinished, Wanted};
use crate::serial::{LinkEvent, SerialLink};
use crate::simulate::SimulatedBoard;
use crate::spool::{Spool, SpooledBatch};
use crate::upload::{self, LinkState, UploadStatus};

/// How often the activity snapshot is rebuilt at most (a phase change rebuilds at once).
const ACTIVITY_EVERY: Duration = Duration::from_millis(100);
/// The forward raise counts as complete at this peak (shoulder height), deg.
const RAISE_FULL_DEG: f64 = 90.0;

/// Where the session stands beyond what the recorder and the guide know.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Stage {
    /// Before the session (board, pose, raise) or recording it.
    Running,
    /// The plan is done or stopped: no more recording, waiting for the pain after.
    PainAfter,
    /// The end is queued; the upload drains.
    Finishing,
}

pub(super) struct Worker {
    pub(super) dir: PathBuf,
    pub(super) side: Side,
    pub(super) language: Language,
    pub(super) pain_before: Option<PainScore>,
    pub(super) pain_after: Option<PainScore>,
    pub(super) wait_for_pain_after: bool,
    pub(super) duration_s: Option<f64>,
    pub(super) live_batch: Duration,
    pub(super) drain_timeout: Duration,
    pub(super) backdate_ms: i64,
    pub(super) local_offset_s: Option<i32>,
    pub(super) json_lines: bool,
    pub(super) exercise: String,
    pub(super) plan: Option<DevicePlan>,

    pub(super) events: broadcast::Sender<EngineEvent>,
    pub(super) messages: broadcast::Sender<EngineEvent>,
    pub(super) commands: Receiver<Command>,
    pub(super) shared: Arc<Mutex<Shared>>,

    pub(super) runtime: tokio::runtime::Runtime,
    pub(super) sim_board: Option<SimulatedBoard>,
    pub(super) port: PathBuf,
    pub(super) link: Option<SerialLink>,
    pub(super) link_events: Receiver<LinkEvent>,
    pub(super) spool: Arc<Mutex<Spool>>,
    pub(super) entry_tx: mpsc::UnboundedSender<SpooledBatch>,
    pub(super) journal: Journal,
    pub(super) unfinished: Vec<Unfinished>,
    pub(super) status_rx: watch::Receiver<UploadStatus>,
    pub(super) stop_upload_tx: watch::Sender<bool>,
    pub(super) uploader: Option<tokio::task::JoinHandle<()>>,

    pub(super) pipeline: Option<LivePipeline<Correction>>,
    /// What the board's sensor calibration lets the sessions' angles be worth (sent with
    /// every new session).
    pub(super) calibration_quality: f32,
    pub(super) session: Option<SessionRecorder>,
    pub(super) resumed: bool,
    pub(super) guide: Option<Guide>,
    /// The set being watched for trunk compensation ((item, set number), its watch).
    pub(super) trunk: Option<((u32, u32), super::trunk::TrunkWatch)>,
    pub(super) stage: Stage,
    pub(super) finish: Option<Option<PainScore>>,
    pub(super) sample_rate_hz: f32,
    pub(super) board_samples_lost: u64,
    pub(super) link_stats: telearm_protocol::DecoderStats,
    pub(super) warned_full: bool,
    pub(super) board_device_id: Option<u64>,
    pub(super) announced_resume: bool,
    pub(super) connected: bool,
    /// The pose stage last told (each instruction is said once, not its countdown).
    pub(super) told_stage: Option<std::mem::Discriminant<PoseStage>>,
    pub(super) pose_stage: Option<PoseStage>,
    pub(super) stillness: StillnessMeter,
    pub(super) last_stillness: f64,
    pub(super) was_offline: bool,
    pub(super) activity_at: Instant,
    /// Rebuild the activity at the next refresh (a cue was said, a stage changed).
    pub(super) activity_due: bool,
    pub(super) paired: bool,
    /// Wall-clock jumps are told to the patient; they change nothing in the recording
    /// (sample times are board time; resume.rs, clock jumps).
    pub(super) monotonic_origin: Instant,
    pub(super) wall_clock: resume::WallClockWatch,
    pub(super) read_lag: resume::ReadLag,
}

impl Worker {
    pub(super) fn lock_shared(&self) -> std::sync::MutexGuard<'_, Shared> {
        self.shared.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn emit(&self, event: EngineEvent) {
        // No subscriber is fine: the engine runs on.
        if !matches!(event, EngineEvent::Angles { .. }) {
            let _ = self.messages.send(event.clone());
        }
        let _ = self.events.send(event);
    }

    fn say(&self, msg: Msg, cue: Cue) {
        self.emit(EngineEvent::Say {
            key: msg.key(),
            text: msg.text(self.language),
            cue,
        });
    }

    fn problem(&self, key: ProblemKey, msg: Msg, sensor: Option<u8>, queued: Option<usize>) {
        self.emit(EngineEvent::Problem {
            key,
            text: msg.text(self.language),
            sensor,
            queued,
        });
    }

    fn monotonic_ms(&self) -> i64 {
        self.monotonic_origin.elapsed().as_millis() as i64
    }

    /// Runs the session to its end.
    pub(super) fn run(mut self) -> anyhow::Result<SessionOutcome> {
        self.refresh_activity(true);
        let pain_after = loop {
            while let Ok(command) = self.commands.try_recv() {
                self.command(command)?;
            }
            if let Some(pain_after) = self.finish.take() {
                break pain_after;
            }
            if let Some(step_ms) = self.wall_clock.observe(unix_ms_now(), self.monotonic_ms()) {
                self.say(Msg::ClockJumped { step_ms }, Cue::Warning);
            }
            if let (Some(s), Some(limit)) = (&self.session, self.duration_s)
                && self.stage == Stage::Running
                && s.duration_s() >= limit
            {
                self.stop_plan(false)?;
                continue;
            }
            let event = match self.link_events.recv_timeout(Duration::from_millis(50)) {
                Ok(e) => Some(e),
                Err(RecvTimeoutError::Timeout) => None,
                Err(RecvTimeoutError::Disconnected) => {
                    anyhow::bail!("the serial reader stopped unexpectedly");
                }
            };
            if let Some(event) = event {
                self.link_event(event)?;
            }
            let max_age = if self.status_rx.borrow().state == LinkState::Online {
                self.live_batch.min(BATCH_MAX_AGE)
            } else {
                BATCH_MAX_AGE
            };
            if let Some(s) = &mut self.session
                && let Some(batch) = s.flush_if_old(max_age)
            {
                self.spool_batch(&batch);
            }
            self.refresh_activity(false);
        };
        self.finish_session(pain_after)
    }

    fn command(&mut self, command: Command) -> anyhow::Result<()> {
        match command {
            Command::SkipRest => {
                if let Some(g) = &mut self.guide {
                    g.skip_rest();
                }
            }
            Command::Stop => {
                if self.stage == Stage::Running {
                    self.stop_plan(true)?;
                }
            }
            Command::Finish { pain_after } => {
                if self.stage != Stage::Finishing {
                    if self.stage == Stage::Running {
                        self.end_recording();
                    }
                    self.finish = Some(pain_after);
                }
            }
            Command::SetLanguage(lang) => {
                self.language = lang;
                self.refresh_activity(true);
            }
            Command::SimulatedCable { plugged } => match &self.sim_board {
                Some(b) => {
                    if let Err(e) = b.set_cable(plugged) {
                        tracing::warn!(error = %format!("{e:#}"), plugged, "simulated cable");
                    } else {
                        tracing::info!(plugged, "simulated cable");
                    }
                }
                None => tracing::warn!(plugged, "no simulated board: the cable stays as it is"),
            },
        }
        Ok(())
    }

    /// The plan is done (`asked` false) or the patient stops it (`asked` true), or the
    /// time is up: the set that runs ends, recording stops, and the pain after is asked
    /// for (or the session finishes at once, per `wait_for_pain_after`).
    fn stop_plan(&mut self, asked: bool) -> anyhow::Result<()> {
        if self.session.is_none() {
            // Nothing recorded yet: nothing to ask about.
            self.finish = Some(None);
            return Ok(());
        }
        self.end_recording();
        if self.wait_for_pain_after {
            self.stage = Stage::PainAfter;
            if asked {
                self.say(Msg::PlanStopped, Cue::Info);
            }
            self.say(Msg::AskPainAfter, Cue::Info);
            self.refresh_activity(true);
        } else {
            self.finish = Some(self.pain_after);
        }
        Ok(())
    }

    /// No more samples go into the session: the partial batch is spooled, then the end of
    /// a set that runs (after the batch holding its last samples).
    fn end_recording(&mut self) {
        let Some(s) = &mut self.session else {
            return;
        };
        if let Some(batch) = s.flush() {
            self.spool_batch(&batch);
        }
        if let Some(s) = &mut self.session {
            s.finish_field();
        }
        self.spool_field_spans();
        let last_t_us = self.session.as_ref().map_or(0, |s| s.last_t_us.max(0));
        if let Some(g) = self.guide.as_mut() {
            let events = g.finish(last_t_us);
            self.follow_guide(events);
        }
        self.stage = Stage::PainAfter;
    }

    fn link_event(&mut self, event: LinkEvent) -> anyhow::Result<()> {
        match event {
            LinkEvent::Connected { path } => {
                self.connected = true;
                self.say(
                    Msg::BoardConnected {
                        port: path.display().to_string(),
                    },
                    Cue::Info,
                );
                self.publish_board();
            }
            LinkEvent::Disconnected { path, reason } => {
                self.connected = false;
                self.read_lag.reset();
                self.stillness.reset();
                self.problem(
                    ProblemKey::BoardUnplugged,
                    Msg::BoardUnplugged {
                        port: path.display().to_string(),
                        reason,
                    },
                    None,
                    None,
                );
                if let Some(p) = &mut self.pipeline
                    && p.restart_filters()
                {
                    self.say(Msg::PoseAgainAfterReplug, Cue::Warning);
                }
                // The journal says the board clock may restart, before any sample of the
                // new connection is spooled (SessionRecorder::resume).
                let journaled = self.session.as_mut().map(|s| {
                    s.board_reconnected();
                    self.journal.save(&s.journal())
                });
                if let Some(Err(e)) = journaled {
                    self.say(
                        Msg::CannotQueue {
                            error: e.to_string(),
                        },
                        Cue::Warning,
                    );
                }
                self.spool_field_spans();
                self.publish_board();
            }
            LinkEvent::Board(BoardEvent::Hello(hello)) => {
                self.sample_rate_hz = f32::from(hello.sample_rate_hz);
                self.board_device_id = Some(hello.device_id);
                let wanted = Wanted {
                    board_device_id: hello.device_id,
                    side: self.side.name(),
                    exercise: &self.exercise,
                };
                if self.session.is_none()
                    && !self.announced_resume
                    && let Some(u) =
                        resume::decide(self.unfinished.clone(), unix_ms_now(), Some(&wanted)).resume
                {
                    self.announced_resume = true;
                    self.problem(
                        ProblemKey::Resumed,
                        Msg::Resuming {
                            started_at: resume::clock_time(
                                u.start.started_at_unix_ms,
                                self.local_offset_s,
                            ),
                            exercise: u.start.exercise.clone(),
                        },
                        None,
                        None,
                    );
                }
                if self.pipeline.is_none() {
                    let setup = pipeline_for_board(&self.dir, hello.device_id, self.side)?;
                    match setup.notice {
                        Some(m @ Msg::CalibrationOld { .. }) => {
                            self.problem(ProblemKey::CalibrationOld, m, None, None)
                        }
                        Some(m) => self.problem(ProblemKey::CalibrationMissing, m, None, None),
                        None => {}
                    }
                    self.pipeline = Some(setup.pipeline);
                    self.calibration_quality = setup.quality;
                }
                let reported = usize::from(hello.sensor_count);
                if reported < crate::pipeline::SEGMENT_COUNT {
                    self.say(Msg::TooFewSensors { reported }, Cue::Warning);
                }
            }
            LinkEvent::Board(BoardEvent::Status(status)) => {
                let sensor = status.sensor_index.saturating_add(1);
                match status.event {
                    StatusEvent::SensorLost => self.problem(
                        ProblemKey::SensorLost,
                        Msg::SensorLost { sensor },
                        Some(sensor),
                        None,
                    ),
                    StatusEvent::SensorRecovered => self.problem(
                        ProblemKey::SensorBack,
                        Msg::SensorBack { sensor },
                        Some(sensor),
                        None,
                    ),
                    StatusEvent::Periodic => {}
                }
            }
            LinkEvent::Board(BoardEvent::SamplesLost { count }) => self.board_samples_lost += count,
            LinkEvent::Stats(stats) => self.link_stats = stats,
            LinkEvent::Board(BoardEvent::Reading(reading)) => {
                let lag_us = self.read_lag.observe(
                    (reading.t_s * 1e6).round() as i64,
                    self.monotonic_origin.elapsed().as_micros() as i64,
                );
                let Some(pipeline) = &mut self.pipeline else {
                    return Ok(());
                };
                if let Some(step) = pipeline.push(&reading) {
                    let stage = pipeline.pose_stage();
                    self.step(&step, stage, reading.raw.t_us, lag_us)?;
                }
            }
        }
        Ok(())
    }

    fn step(
        &mut self,
        step: &Step,
        stage: Option<PoseStage>,
        board_t_us: u32,
        lag_us: i64,
    ) -> anyhow::Result<()> {
        let board_time_us = (step.t_s * 1e6).round() as i64;
        match &step.output {
            StepOutput::Calibrating(_) => {
                if let Some(stage) = stage {
                    let kind = std::mem::discriminant(&stage);
                    if self.told_stage != Some(kind) {
                        self.told_stage = Some(kind);
                        match stage {
                            PoseStage::WaitingForSensors => {
                                self.say(Msg::WaitingForSensors, Cue::Info)
                            }
                            PoseStage::HoldStill { .. } => self.say(Msg::HoldPose, Cue::Info),
                            PoseStage::RaiseArm { .. } => self.say(Msg::RaiseArm, Cue::Info),
                            PoseStage::Raising { .. } => {}
                        }
                        self.activity_due = true;
                    }
                }
                self.pose_stage = stage;
                self.last_stillness = self.stillness.push(step.t_s, &step.sensors);
                self.emit(EngineEvent::Angles {
                    t_us: board_time_us,
                    angles_deg: [None; 7],
                    segments: step.sensors.each_ref().map(quaternion),
                    board_t_us,
                });
            }
            StepOutput::CalibrationFailed(reason) => {
                self.say(
                    Msg::CalibrationFailed {
                        reason: reason.clone(),
                    },
                    Cue::Warning,
                );
                self.told_stage = None;
                self.pose_stage = None;
            }
            StepOutput::Angles { pose, segments } => {
                self.pose_stage = None;
                if self.session.is_none() && self.stage == Stage::Running {
                    self.start_session()?;
                }
                let mut t_us = board_time_us;
                if self.stage == Stage::Running
                    && let Some(s) = self.session.as_mut()
                {
                    let sent_before = s.samples;
                    let batch = s.push(step, board_t_us, lag_us);
                    let sent = s.samples > sent_before;
                    if sent {
                        t_us = s.last_t_us;
                    }
                    if self.json_lines
                        && let Some(line) = json_line(step, sent.then_some(t_us), board_t_us)
                    {
                        println!("{line}");
                    }
                    if let Some(batch) = batch {
                        self.spool_batch(&batch);
                        self.warn_if_spool_nearly_full();
                    }
                    self.spool_field_spans();
                    if sent
                        && let Some(s) = self.session.as_ref()
                        && let Some(g) = self.guide.as_mut()
                    {
                        let last_t_us = s.last_t_us;
                        let events = g.push(last_t_us, &s.last_angles);
                        self.follow_guide(events);
                        self.watch_trunk(last_t_us, quaternion(&segments[0]).map(f64::from));
                    }
                }
                let angles = pose.angles.to_array();
                self.emit(EngineEvent::Angles {
                    t_us,
                    angles_deg: angles.map(|a| a.is_finite().then_some(a as f32)),
                    segments: segments.each_ref().map(quaternion),
                    board_t_us,
                });
            }
        }
        Ok(())
    }

    /// The calibration is done: a new session starts, or the unfinished one of a crashed
    /// run continues (resume.rs).
    fn start_session(&mut self) -> anyhow::Result<()> {
        let device = self.board_device_id.unwrap_or(0);
        let wanted = Wanted {
            board_device_id: device,
            side: self.side.name(),
            exercise: &self.exercise,
        };
        let decision = resume::decide(
            std::mem::take(&mut self.unfinished),
            unix_ms_now(),
            Some(&wanted),
        );
        for msg in close_unfinished(&decision.close, &self.spool, &self.entry_tx, &self.journal)? {
            self.say(msg, Cue::Info);
        }
        let first_start = decision.resume.is_none();
        let mut s = match decision.resume {
            Some(u) => {
                let s = SessionRecorder::resume(&u, self.side, device);
                self.say(
                    Msg::SessionResumed {
                        exercise: self.exercise.clone(),
                        started_at: resume::clock_time(
                            u.start.started_at_unix_ms,
                            self.local_offset_s,
                        ),
                        batch: s.next_seq,
                    },
                    Cue::Info,
                );
                self.resumed = true;
                s
            }
            None => {
                let s = SessionRecorder::start(
                    self.side,
                    &self.exercise,
                    self.sample_rate_hz,
                    self.backdate_ms,
                    device,
                    self.calibration_quality,
                );
                self.say(
                    Msg::SessionStarted {
                        exercise: self.exercise.clone(),
                    },
                    Cue::Info,
                );
                if let Err(e) = upload::enqueue(&self.spool, &self.entry_tx, &s.start_message()) {
                    self.say(
                        Msg::CannotQueue {
                            error: e.to_string(),
                        },
                        Cue::Warning,
                    );
                }
                s
            }
        };
        if let Err(e) = self.journal.save(&s.journal()) {
            self.say(
                Msg::CannotQueue {
                    error: e.to_string(),
                },
                Cue::Warning,
            );
        }
        s.next_span_index = resume::next_field_span_index(&self.spool, s.id);
        if let Some(p) = &self.plan {
            let first = resume::next_set_index(&self.spool, s.id);
            self.guide = Some(Guide::new(p, self.side, s.id, first));
        }
        if first_start
            && let Some(score) = self.pain_before
            && let Err(e) = upload::enqueue(
                &self.spool,
                &self.entry_tx,
                &AgentMessage::Pain(PainReport {
                    session_id: s.id,
                    phase: PainPhase::Before,
                    score,
                }),
            )
        {
            self.say(
                Msg::CannotQueue {
                    error: e.to_string(),
                },
                Cue::Warning,
            );
        }
        self.session = Some(s);
        self.refresh_activity(true);
        Ok(())
    }

    /// Spools the field spans the session ended (telearm_motion::trust): kept, like set
    /// marks, until the session's end is acknowledged.
    fn spool_field_spans(&mut self) {
        let Some(s) = &mut self.session else {
            return;
        };
        for span in s.take_field_spans() {
            if let Err(e) = upload::enqueue(&self.spool, &self.entry_tx, &span) {
                self.say(
                    Msg::CannotQueue {
                        error: e.to_string(),
                    },
                    Cue::Warning,
                );
            }
        }
    }

    /// Spools a batch, then records in the session journal how far the session got (after
    /// the batch, so that a crash in between leaves the batch ahead of the journal, which
    /// a resume takes into account, and never a journal claiming a batch that is not
    /// stored).
    fn spool_batch(&self, batch: &AgentMessage) {
        if let Err(e) = upload::enqueue(&self.spool, &self.entry_tx, batch) {
            self.say(
                Msg::CannotQueue {
                    error: e.to_string(),
                },
                Cue::Warning,
            );
            return;
        }
        if let Some(s) = &self.session
            && let Err(e) = self.journal.save(&s.journal())
        {
            self.say(
                Msg::CannotQueue {
                    error: e.to_string(),
                },
                Cue::Warning,
            );
        }
    }

    /// The live trunk-compensation cue (engine/trunk.rs): a watch per set, fed with the
    /// thorax segment of every sample sent while the set runs.
    fn watch_trunk(&mut self, t_us: i64, thorax: [f64; 4]) {
        let set = match self.guide.as_ref().map(Guide::phase) {
            Some(GuidePhase::InSet { set, .. }) => set,
            _ => {
                self.trunk = None;
                return;
            }
        };
        let key = (set.item_index, set.set_number);
        let watch = match &mut self.trunk {
            Some((k, w)) if *k == key => w,
            other => {
                *other = Some((
                    key,
                    super::trunk::TrunkWatch::new(self.side, set.trunk_threshold_deg),
                ));
                match other {
                    Some((_, w)) => w,
                    None => return,
                }
            }
        };
        if watch.push(t_us, thorax) {
            self.say(Msg::KeepBackStraight, Cue::Warning);
        }
    }

    /// Does what the guide asks: says its words; spools its marks, a set's end after the
    /// batch that holds the set's last samples (so the server counts all of them when it
    /// tells the live viewers); the plan done, stops it.
    fn follow_guide(&mut self, events: Vec<GuideEvent>) {
        let mut done = false;
        for e in events {
            match e {
                GuideEvent::Say(msg) => {
                    let cue = if matches!(msg, Msg::Count { .. }) {
                        Cue::Count
                    } else {
                        Cue::Info
                    };
                    self.say(msg, cue);
                    self.activity_due = true;
                }
                GuideEvent::Mark(m) => {
                    if matches!(m, AgentMessage::SetEnd(_))
                        && let Some(batch) = self.session.as_mut().and_then(|s| s.flush())
                    {
                        self.spool_batch(&batch);
                    }
                    if let Err(e) = upload::enqueue(&self.spool, &self.entry_tx, &m) {
                        self.say(
                            Msg::CannotQueue {
                                error: e.to_string(),
                            },
                            Cue::Warning,
                        );
                    }
                }
                GuideEvent::Finished => done = true,
            }
        }
        if done && self.stage == Stage::Running && self.finish.is_none() {
            // Cannot fail: the session exists (the guide runs inside it).
            let _ = self.stop_plan(false);
        }
    }

    /// Tells the patient once when the offline queue passes 80 % of its limit.
    fn warn_if_spool_nearly_full(&mut self) {
        let (nearly_full, megabytes, queued) = {
            let spool = self.spool.lock().unwrap_or_else(|e| e.into_inner());
            (spool.nearly_full(), spool.used_bytes() >> 20, spool.len())
        };
        if nearly_full && !self.warned_full {
            self.warned_full = true;
            self.problem(
                ProblemKey::SpoolNearlyFull,
                Msg::SpoolNearlyFull { megabytes },
                None,
                Some(queued),
            );
        } else if !nearly_full {
            self.warned_full = false;
        }
    }

    /// Offline and back online, told once per change; the upload snapshot.
    fn watch_upload(&mut self) {
        if self.uploader.is_none() {
            let queued = {
                let spool = self.spool.lock().unwrap_or_else(|e| e.into_inner());
                (spool.len(), spool.used_bytes())
            };
            let mut s = self.lock_shared();
            s.upload.state = "not_paired";
            (s.upload.queued, s.upload.queued_bytes) = queued;
            return;
        }
        let status = self.status_rx.borrow().clone();
        let state = match status.state {
            LinkState::Online => "online",
            LinkState::Connecting => "connecting",
            LinkState::Offline { .. } => "offline",
        };
        // The shared state first, then the problem: a State built from it while the problem
        // event is on its way says the same thing (offline), and a page never drops the
        // box for a stale "online".
        let changed = {
            let mut s = self.lock_shared();
            let before = (s.upload.state, s.upload.queued);
            s.upload.state = state;
            s.upload.queued = status.queued;
            s.upload.queued_bytes = status.queued_bytes;
            before != (state, status.queued)
        };
        match status.state {
            LinkState::Offline { .. } if !self.was_offline => {
                self.was_offline = true;
                self.problem(
                    ProblemKey::Offline,
                    Msg::Offline {
                        queued: status.queued,
                    },
                    None,
                    Some(status.queued),
                );
            }
            LinkState::Online if self.was_offline => {
                self.was_offline = false;
                self.problem(
                    ProblemKey::BackOnline,
                    Msg::BackOnline {
                        queued: status.queued,
                    },
                    None,
                    Some(status.queued),
                );
            }
            _ => {}
        }
        if changed {
            self.emit(EngineEvent::StateChanged);
        }
    }

    fn publish_board(&self) {
        let sensors = match &self.pipeline {
            Some(p) if self.connected => {
                let out = p.sensors_out(p.last_time_s());
                out.map(|o| !o)
            }
            _ => [false; 4],
        };
        let changed = {
            let mut s = self.lock_shared();
            let before = (s.board.connected, s.board.sensors);
            s.board.connected = self.connected;
            s.board.sensors = sensors;
            before != (self.connected, sensors)
        };
        if changed {
            self.emit(EngineEvent::StateChanged);
        }
    }

    /// Rebuilds the activity, board and upload snapshots (at most every
    /// [`ACTIVITY_EVERY`] unless `force`: the loop runs for every reading, 400 a second)
    /// and tells the subscribers when they changed.
    fn refresh_activity(&mut self, force: bool) {
        if !force && !self.activity_due && self.activity_at.elapsed() < ACTIVITY_EVERY {
            return;
        }
        self.activity_at = Instant::now();
        self.activity_due = false;
        self.watch_upload();
        self.publish_board();
        let activity = Activity::Session(self.session_activity());
        let changed = {
            let mut s = self.lock_shared();
            let changed = s.activity.as_ref() != Some(&activity);
            s.activity = Some(activity);
            changed
        };
        if changed {
            self.emit(EngineEvent::StateChanged);
        }
    }

    fn session_activity(&mut self) -> SessionActivity {
        let lang = self.language;
        let tenth = |v: f64| (v * 10.0).round() / 10.0;
        let phase = match (self.stage, &mut self.session) {
            (Stage::Finishing, _) => SessionPhase::Finishing,
            (Stage::PainAfter, _) => SessionPhase::PainAfter,
            (Stage::Running, None) => match self.pose_stage {
                None | Some(PoseStage::WaitingForSensors) => SessionPhase::Connecting,
                Some(PoseStage::HoldStill { remaining_s }) => SessionPhase::Pose {
                    remaining_s: tenth(remaining_s),
                    stillness: (self.last_stillness * 20.0).round() / 20.0,
                },
                Some(PoseStage::RaiseArm { remaining_s }) => SessionPhase::Raise {
                    progress: 0.0,
                    remaining_s: Some(tenth(remaining_s)),
                },
                Some(PoseStage::Raising { peak_deg }) => SessionPhase::Raise {
                    progress: tenth((peak_deg / RAISE_FULL_DEG).clamp(0.0, 1.0)),
                    remaining_s: None,
                },
            },
            (Stage::Running, Some(s)) => match &self.guide {
                Some(g) => match g.phase() {
                    GuidePhase::NotStarted => match g.sets().first() {
                        Some(first) => SessionPhase::GetReady {
                            seconds_left: crate::guide::GET_READY_S,
                            next: SetInfo::new(first, lang),
                        },
                        None => SessionPhase::PainAfter,
                    },
                    GuidePhase::Waiting {
                        rest,
                        seconds_left,
                        next,
                    } => {
                        let seconds_left = seconds_left.ceil();
                        let next = SetInfo::new(&next, lang);
                        if rest {
                            SessionPhase::Rest { seconds_left, next }
                        } else {
                            SessionPhase::GetReady { seconds_left, next }
                        }
                    }
                    GuidePhase::InSet { set, count } => SessionPhase::Set {
                        set: SetInfo::new(&set, lang),
                        count,
                    },
                    GuidePhase::Done => SessionPhase::PainAfter,
                },
                None => {
                    let repetitions = s.repetitions();
                    SessionPhase::Recording {
                        exercise: self.exercise.clone(),
                        joint: s.joint.name().to_string(),
                        repetitions,
                        angle_deg: s
                            .series_deg
                            .last()
                            .copied()
                            .filter(|a| a.is_finite())
                            .map(|a| a.round()),
                    }
                }
            },
        };
        SessionActivity {
            phase,
            session_id: self.session.as_ref().map(|s| s.id),
            resumed: self.resumed,
            done_sets: self.guide.as_ref().map_or(0, |g| g.done_sets().len()),
            planned_sets: self.guide.as_ref().map_or_else(
                || {
                    self.plan.as_ref().map_or(0, |p| {
                        Guide::new(p, self.side, Uuid::nil(), 0).planned_sets()
                    })
                },
                Guide::planned_sets,
            ),
        }
    }

    /// End of the session: last partial batch, pain after, the end marker, then the
    /// upload drain and the summary.
    fn finish_session(mut self, pain_after: Option<PainScore>) -> anyhow::Result<SessionOutcome> {
        self.stage = Stage::Finishing;
        self.refresh_activity(true);
        let (mut session_id, mut samples, mut duration_s) = (None, 0, 0.0);
        if let Some(mut s) = self.session.take() {
            if let Some(batch) = s.flush() {
                upload::enqueue(&self.spool, &self.entry_tx, &batch)?;
            }
            s.finish_field();
            for span in s.take_field_spans() {
                upload::enqueue(&self.spool, &self.entry_tx, &span)?;
            }
            if let Some(g) = self.guide.as_mut() {
                for e in g.finish(s.last_t_us.max(0)) {
                    if let GuideEvent::Mark(m) = e {
                        upload::enqueue(&self.spool, &self.entry_tx, &m)?;
                    }
                }
            }
            if let Some(score) = pain_after {
                upload::enqueue(
                    &self.spool,
                    &self.entry_tx,
                    &AgentMessage::Pain(PainReport {
                        session_id: s.id,
                        phase: PainPhase::After,
                        score,
                    }),
                )?;
            }
            upload::enqueue(&self.spool, &self.entry_tx, &s.end_message())?;
            self.journal.remove(s.id)?;
            match &self.guide {
                Some(g) => self.say(
                    Msg::SessionEndedGuided {
                        seconds: s.duration_s(),
                        samples: s.samples,
                        summary: Box::new(g.summary()),
                    },
                    Cue::Info,
                ),
                None => {
                    let repetitions = s.repetitions();
                    self.say(
                        Msg::SessionEndedFree {
                            seconds: s.duration_s(),
                            samples: s.samples,
                            repetitions,
                            joint: s.joint.name().to_string(),
                        },
                        Cue::Info,
                    );
                }
            }
            (session_id, samples, duration_s) = (Some(s.id), s.samples, s.duration_s());
        } else {
            self.say(Msg::StoppedBeforeCalibration, Cue::Info);
        }
        drop(self.link.take());
        if let Some(Err(e)) = self.sim_board.as_ref().map(|b| b.write_frame_log()) {
            tracing::warn!(error = %format!("{e:#}"), "simulated board's frame log");
        }
        let board_summary = self.sim_board.take().map(|b| b.board.stop());
        let _ = self.stop_upload_tx.send(true);
        if let Some(handle) = self.uploader.take() {
            let timeout = self.drain_timeout;
            let drained = self
                .runtime
                .block_on(async { tokio::time::timeout(timeout, handle).await });
            let status = self.status_rx.borrow().clone();
            if drained.is_err() || status.queued > 0 {
                self.say(
                    Msg::StillQueued {
                        entries: status.queued,
                        kilobytes: status.queued_bytes / 1024,
                    },
                    Cue::Info,
                );
            } else {
                self.say(Msg::AllUploaded, Cue::Info);
            }
        }
        if self.board_samples_lost > 0 || self.link_stats.rejected() > 0 {
            self.say(
                Msg::SamplesLost {
                    samples: self.board_samples_lost,
                    frames: self.link_stats.rejected(),
                },
                Cue::Info,
            );
        }
        if let Some(summary) = board_summary
            && let Some(error) = summary.error
        {
            self.say(Msg::SimulatedBoardError { error }, Cue::Warning);
        }
        let summary = self.summary();
        {
            let mut s = self.lock_shared();
            s.activity = Some(Activity::Summary(summary.clone()));
            s.board.connected = false;
            s.board.sensors = [false; 4];
        }
        self.emit(EngineEvent::StateChanged);
        let Worker { runtime, .. } = self;
        runtime.shutdown_timeout(Duration::from_secs(1));
        Ok(SessionOutcome {
            session_id,
            summary,
            samples,
            duration_s,
        })
    }

    /// The summary, against the peaks kept from the last session; keeps this session's.
    fn summary(&self) -> Summary {
        let lang = self.language;
        let done = self.guide.as_ref().map_or(&[][..], |g| g.done_sets());
        let sets: Vec<SummarySet> = done
            .iter()
            .map(|d| SummarySet {
                exercise: d.set.exercise,
                name: d.set.exercise.exercise().name.get(lang).to_string(),
                set_number: d.set.set_number,
                planned: d.set.repetitions,
                done: d.count,
                peak_deg: d.peak_deg,
            })
            .collect();
        let mut peaks: BTreeMap<String, LastTime> = BTreeMap::new();
        for d in done {
            if let Some(p) = d.peak_deg {
                let e = peaks
                    .entry(d.set.exercise.name().to_string())
                    .or_insert(LastTime { peak_deg: p });
                e.peak_deg = e.peak_deg.max(p);
            }
        }
        let mut last_time = super::last_time::load(&self.dir);
        last_time.retain(|k, _| peaks.contains_key(k));
        if !peaks.is_empty()
            && let Err(e) = super::last_time::save(&self.dir, &peaks)
        {
            tracing::warn!(error = %e, "cannot keep the session's peaks for the next summary");
        }
        // What is still on disk after the drain is what the server has not acknowledged.
        let queued = self.spool.lock().unwrap_or_else(|e| e.into_inner()).len();
        Summary {
            planned_sets: self.guide.as_ref().map_or(0, Guide::planned_sets),
            done_sets: sets.len(),
            sets,
            last_time,
            uploaded: self.paired && queued == 0,
            queued,
        }
    }
}

/// `[w, x, y, z]` as `f32`.
fn quaternion(q: &nalgebra::UnitQuaternion<f64>) -> [f32; 4] {
    [q.w as f32, q.i as f32, q.j as f32, q.k as f32]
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
