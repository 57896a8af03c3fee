//! The live session engine: one object that runs board -> filters -> joint angles ->
//! guide and set marks -> spool -> upload on its own thread, for the `run` command and the
//! patient's app alike.
//!
//! ```text
//! let engine = Engine::start(EngineConfig::new(dir, BoardSource::Detect))?;
//! let mut events = engine.subscribe();   // EngineEvent: angles, say, problem, state_changed
//! let mut words = engine.subscribe_messages(); // the same without angles
//! engine.activity();                     // what the patient's screen shows now
//! engine.send(Command::Stop);            // or SkipRest, Finish { pain_after }, SetLanguage
//! let outcome = engine.wait()?;          // the summary
//! ```
//!
//! A session runs: waiting for the board, the calibration pose and the forward raise
//! (phases `connecting`, `pose`, `raise`), then the session is started (or an unfinished
//! one of a crashed run resumed, resume.rs) and the plan's sets follow (`get_ready`,
//! `set`, `rest`; guide.rs), or a free session records (`recording`). When the plan is
//! done or [`Command::Stop`] comes, with [`EngineConfig::wait_for_pain_after`] the engine
//! waits in phase `pain_after` for [`Command::Finish`] (the app asks the patient), else it
//! finishes at once with [`EngineConfig::pain_after`] (the command line). Finishing queues
//! the pain after and the session's end, drains the upload for up to
//! [`EngineConfig::drain_timeout`], keeps the session's peaks for the next summary
//! (last_time.rs) and ends with the `summary` activity; the thread then stops and
//! [`Engine::wait`] returns the [`SessionOutcome`].
//!
//! Everything the engine tells the patient is an event ([`EngineEvent::Say`],
//! [`EngineEvent::Problem`]) in the session's language (messages.rs); it prints nothing
//! itself, except the `--json` angle lines on standard output when asked.

mod compose;
pub mod events;
pub mod last_time;
pub mod pose;
pub mod quality;
pub mod recorder;
pub mod trunk;
mod worker;

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use telearm_exercise::Language;
use telearm_motion::joints::Side;
use telearm_wire::PainScore;
use tokio::sync::broadcast;
use uuid::Uuid;

pub use events::{
    Activity, BoardStatus, Cue, EngineEvent, LastTime, ProblemKey, SessionActivity, SessionPhase,
    SetInfo, Summary, SummarySet, UploadInfo,
};

use crate::messages::Msg;
use crate::ports::PortError;

/// Events kept for a subscriber that is behind (about 40 s of angles at 100 Hz); a slower
/// one misses the oldest (`RecvError::Lagged`) and goes on.
const EVENT_CAPACITY: usize = 4096;
/// The same for the stream without angles (a few messages a second at most).
const MESSAGE_CAPACITY: usize = 1024;

/// What the simulated patient does.
#[derive(Debug, Clone, PartialEq)]
pub enum SimulatedPatient {
    /// These exercises, comma-separated (`telearm-sim list`).
    Exercises(String),
    /// The sets of the session's plan.
    Plan,
}

/// The simulated board (telearm-sim behind a pseudo-terminal, simulate.rs).
#[derive(Debug, Clone, PartialEq)]
pub struct SimulatedBoardConfig {
    pub patient: SimulatedPatient,
    /// Seed of the simulated patient (mounting, sensor errors, facing direction).
    pub seed: u64,
    /// 1 = real time, 0 = as fast as the engine reads.
    pub speed: f64,
    /// Share of the exercises' full range of motion the patient reaches.
    pub rom_scale: f64,
    /// The patient leans back by this much (deg) in every repetition (trunk
    /// compensation; 0: upright, only the natural sway).
    pub trunk_lean_deg: f64,
    /// Keep every frame the board writes and, when the session ends, write the hand
    /// sensor's sample frames to this file as `board_t_us wall_unix_us` lines (when each
    /// left the board): the latency benchmark of the app's own arm (`--simulate-frame-log`).
    pub frame_log: Option<PathBuf>,
    /// A steel table under the forearm and hand from the first to the second time (s of
    /// the simulated patient's motion, which begins with the calibration pose): the field
    /// there turned by 40 deg, norm and dip kept (`MagDisturbance::steel_table`). None:
    /// the Earth's field everywhere.
    pub steel_table_s: Option<(f64, f64)>,
}

/// Where the board is.
#[derive(Debug, Clone, PartialEq)]
pub enum BoardSource {
    /// This serial port (it must exist when the engine starts; then an unplugged board
    /// is waited for).
    Port(PathBuf),
    /// The one telearm board found by its USB IDs (ports.rs).
    Detect,
    /// The simulated board.
    Simulated(SimulatedBoardConfig),
}

/// Which plan the session follows.
#[derive(Debug, Clone, PartialEq)]
pub enum PlanChoice {
    /// None: one free session, no set marks.
    Free,
    /// This plan file (JSON as `GET /api/v1/device/plan` sends it).
    File(PathBuf),
    /// The clinic's (fetched, or the copy kept offline); a free session without one.
    Prescribed,
}

/// How to run a session.
#[derive(Debug, Clone)]
pub struct EngineConfig {
    /// The agent's folder (pairing, calibrations, spool, plan copy).
    pub config_dir: PathBuf,
    pub board: BoardSource,
    pub side: Side,
    pub language: Language,
    pub plan: PlanChoice,
    /// The session's label (default: the plan's first exercise, the simulated one, or
    /// "free").
    pub exercise: Option<String>,
    pub pain_before: Option<PainScore>,
    /// Used when the engine finishes by itself (`wait_for_pain_after` false).
    pub pain_after: Option<PainScore>,
    /// When the plan is done or stopped, wait for [`Command::Finish`] (the app) instead of
    /// finishing at once (the command line).
    pub wait_for_pain_after: bool,
    /// Do not upload (the session stays queued for the next run online).
    pub offline: bool,
    /// End the session after this many seconds of joint angles.
    pub duration_s: Option<f64>,
    /// While online, a partial batch is spooled and sent after this long.
    pub live_batch: Duration,
    /// Largest amount of data kept while offline, bytes.
    pub spool_limit_bytes: u64,
    /// Longest wait for the queue to drain at the end.
    pub drain_timeout: Duration,
    /// Date the session this many days in the past (demos with the simulated board).
    pub backdate_days: f64,
    /// The local time zone's offset (s), for "started at HH:MM"; read it with
    /// [`local_offset_s`] before other threads start.
    pub local_offset_s: Option<i32>,
    /// Print every joint-angle step as a JSON line on standard output (`run --json`).
    pub json_lines: bool,
}

impl EngineConfig {
    /// The defaults: right arm, English, the prescribed plan, the app's behaviour
    /// (waits for the pain after, drains for 10 s), 20 ms live batches, 512 MB of spool.
    pub fn new(config_dir: PathBuf, board: BoardSource) -> EngineConfig {
        EngineConfig {
            config_dir,
            board,
            side: Side::Right,
            language: Language::En,
            plan: PlanChoice::Prescribed,
            exercise: None,
            pain_before: None,
            pain_after: None,
            wait_for_pain_after: true,
            offline: false,
            duration_s: None,
            live_batch: Duration::from_millis(20),
            spool_limit_bytes: 512 << 20,
            drain_timeout: Duration::from_secs(10),
            backdate_days: 0.0,
            local_offset_s: None,
            json_lines: false,
        }
    }
}

/// The local time zone's offset from UTC in seconds, if known. Call it while the process
/// has one thread: the `time` crate refuses (soundly) to read it once others run.
pub fn local_offset_s() -> Option<i32> {
    time::UtcOffset::current_local_offset()
        .ok()
        .map(|o| o.whole_seconds())
}

/// An unfinished session of an earlier run (a crash, a kill) that a session started now
/// would continue (`resumable` in the app's State).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Resumable {
    pub started_at_unix_ms: i64,
    pub exercise: String,
}

/// The most recent unfinished session in the agent's folder that can still be resumed
/// (resume.rs: its last sample at most 10 minutes ago), if any. Reads the spool and the
/// journals; call it while no engine runs (a running one owns the spool).
pub fn resumable(config_dir: &std::path::Path) -> Option<Resumable> {
    let spool_dir = config_dir.join("spool");
    if !spool_dir.exists() {
        return None;
    }
    let (spool, _) = crate::spool::Spool::open(&spool_dir, u64::MAX).ok()?;
    let journals = crate::resume::Journal::new(&spool_dir).load_all();
    let unfinished = crate::resume::unfinished_sessions(&spool.pending().ok()?, &journals);
    crate::resume::decide(unfinished, recorder::unix_ms_now(), None)
        .keep
        .into_iter()
        .max_by_key(|u| u.start.started_at_unix_ms)
        .map(|u| Resumable {
            started_at_unix_ms: u.start.started_at_unix_ms,
            exercise: u.start.exercise,
        })
}

/// What the patient (or the command line) asks of a running session.
#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    /// End the rest before the next set early ("I'm ready").
    SkipRest,
    /// End the set that runs and the plan; then wait for the pain after (or finish, per
    /// [`EngineConfig::wait_for_pain_after`]). Before the session started: stop.
    Stop,
    /// Queue the pain after and the session's end, drain the upload, summarise.
    Finish { pain_after: Option<PainScore> },
    /// Say everything from now on in this language.
    SetLanguage(Language),
    /// The simulated board only: pull its USB cable (`plugged` false) or plug it back in
    /// (the app's `POST /api/simulate/cable`, for the demo and the end-to-end test).
    SimulatedCable { plugged: bool },
}

/// Why the engine did not start or stopped early.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    /// No board, several, or a `--port` that does not exist.
    #[error(transparent)]
    Port(#[from] PortError),
    /// A simulated patient following the plan, without a plan.
    #[error("{}", Msg::SimulatePlanNeedsPlan)]
    NoPlan,
    /// Anything else, with what to do in its message (the spool's folder not writable,
    /// a plan file not readable, the serial reader gone, ...).
    #[error(transparent)]
    Failed(#[from] anyhow::Error),
}

/// How a session ended.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionOutcome {
    /// The session recorded, if the calibration was done.
    pub session_id: Option<Uuid>,
    pub summary: Summary,
    /// Samples recorded in this run.
    pub samples: u64,
    /// The session's duration on its clock, s.
    pub duration_s: f64,
}

/// What the engine's thread publishes for the snapshots.
#[derive(Debug)]
struct Shared {
    activity: Option<Activity>,
    board: BoardStatus,
    upload: UploadInfo,
}

/// A handle on a running engine that other threads can keep (cloneable): commands and
/// snapshots.
#[derive(Clone)]
pub struct EngineHandle {
    commands: std::sync::mpsc::Sender<Command>,
    shared: Arc<Mutex<Shared>>,
    events: broadcast::WeakSender<EngineEvent>,
    messages: broadcast::WeakSender<EngineEvent>,
}

impl EngineHandle {
    /// Sends a command; ignored once the engine has ended.
    pub fn send(&self, command: Command) {
        let _ = self.commands.send(command);
    }

    /// The current activity (what a browser reload shows).
    pub fn activity(&self) -> Option<Activity> {
        self.lock().activity.clone()
    }

    /// The board: connected, port, simulated, the sensors delivering.
    pub fn board_status(&self) -> BoardStatus {
        self.lock().board.clone()
    }

    /// The upload: state and what is queued.
    pub fn upload_status(&self) -> UploadInfo {
        self.lock().upload.clone()
    }

    /// A new subscriber, receiving the events from now on. Once the engine has ended it
    /// receives nothing (`RecvError::Closed`).
    pub fn subscribe(&self) -> broadcast::Receiver<EngineEvent> {
        match self.events.upgrade() {
            Some(tx) => tx.subscribe(),
            None => broadcast::channel(1).1,
        }
    }

    /// A new subscriber to the events without `angles` (`say`, `problem`,
    /// `state_changed`): a slow reader (a terminal) cannot lose a message to the 100 Hz
    /// angles.
    pub fn subscribe_messages(&self) -> broadcast::Receiver<EngineEvent> {
        match self.messages.upgrade() {
            Some(tx) => tx.subscribe(),
            None => broadcast::channel(1).1,
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Shared> {
        // A panic on the engine's thread leaves the last snapshot, which is still true.
        self.shared.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// A running session engine.
pub struct Engine {
    handle: EngineHandle,
    /// Subscribed before the thread started, so that the first subscriber also gets what
    /// was said while starting (the plan, the queue, the board).
    first_events: Mutex<Option<broadcast::Receiver<EngineEvent>>>,
    first_messages: Mutex<Option<broadcast::Receiver<EngineEvent>>>,
    thread: JoinHandle<Result<SessionOutcome, EngineError>>,
}

impl Engine {
    /// Starts the engine's thread: the plan, the spool (closing or keeping unfinished
    /// sessions of a crashed run), the uploader, the board. Returns once that is done, with
    /// its error if it failed; the session then runs on the thread.
    pub fn start(config: EngineConfig) -> Result<Engine, EngineError> {
        let (events_tx, first_rx) = broadcast::channel(EVENT_CAPACITY);
        let (messages_tx, first_messages_rx) = broadcast::channel(MESSAGE_CAPACITY);
        let (commands_tx, commands_rx) = std::sync::mpsc::channel();
        let shared = Arc::new(Mutex::new(Shared {
            activity: Some(Activity::Session(SessionActivity {
                phase: SessionPhase::Connecting,
                session_id: None,
                resumed: false,
                done_sets: 0,
                planned_sets: 0,
            })),
            board: BoardStatus {
                connected: false,
                port: None,
                simulated: matches!(config.board, BoardSource::Simulated(_)),
                sensors: [false; 4],
            },
            upload: UploadInfo {
                state: if config.offline {
                    "offline"
                } else {
                    "connecting"
                },
                queued: 0,
                queued_bytes: 0,
            },
        }));
        let handle = EngineHandle {
            commands: commands_tx,
            shared: Arc::clone(&shared),
            events: events_tx.downgrade(),
            messages: messages_tx.downgrade(),
        };
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let thread = std::thread::Builder::new()
            .name("session-engine".into())
            .spawn(move || {
                // Everything, the async runtime included, is made and dropped on this
                // thread: an app calling `start` from async code never drops a runtime
                // inside its own.
                let worker = match worker::Worker::setup(
                    config,
                    events_tx,
                    messages_tx,
                    commands_rx,
                    shared,
                ) {
                    Ok(w) => {
                        let _ = ready_tx.send(Ok(()));
                        w
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        return Err(EngineError::Failed(anyhow::anyhow!(
                            "the engine did not start"
                        )));
                    }
                };
                worker.run().map_err(EngineError::Failed)
            })
            .map_err(|e| anyhow::anyhow!("cannot start the session engine's thread: {e}"))?;
        match ready_rx.recv() {
            Ok(Ok(())) => Ok(Engine {
                handle,
                first_events: Mutex::new(Some(first_rx)),
                first_messages: Mutex::new(Some(first_messages_rx)),
                thread,
            }),
            Ok(Err(e)) => {
                let _ = thread.join();
                Err(e)
            }
            Err(_) => {
                let _ = thread.join();
                Err(EngineError::Failed(anyhow::anyhow!(
                    "the session engine stopped while starting"
                )))
            }
        }
    }

    /// A subscriber to the events: the first one gets everything since the start, later
    /// ones from now on.
    pub fn subscribe(&self) -> broadcast::Receiver<EngineEvent> {
        let first = self
            .first_events
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .take();
        first.unwrap_or_else(|| self.handle.subscribe())
    }

    /// A subscriber to the events without `angles` ([`EngineHandle::subscribe_messages`]);
    /// the first one gets everything since the start.
    pub fn subscribe_messages(&self) -> broadcast::Receiver<EngineEvent> {
        let first = self
            .first_messages
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .take();
        first.unwrap_or_else(|| self.handle.subscribe_messages())
    }

    /// Sends a command; ignored once the engine has ended.
    pub fn send(&self, command: Command) {
        self.handle.send(command);
    }

    /// The current activity.
    pub fn activity(&self) -> Option<Activity> {
        self.handle.activity()
    }

    /// The board.
    pub fn board_status(&self) -> BoardStatus {
        self.handle.board_status()
    }

    /// The upload.
    pub fn upload_status(&self) -> UploadInfo {
        self.handle.upload_status()
    }

    /// A handle for other threads.
    pub fn handle(&self) -> EngineHandle {
        self.handle.clone()
    }

    /// True once the session is over (the summary is the activity) and the thread ended.
    pub fn is_finished(&self) -> bool {
        self.thread.is_finished()
    }

    /// Waits for the end of the session and returns its outcome.
    pub fn wait(self) -> Result<SessionOutcome, EngineError> {
        match self.thread.join() {
            Ok(result) => result,
            Err(_) => Err(EngineError::Failed(anyhow::anyhow!(
                "the session engine failed unexpectedly (see agent.log)"
            ))),
        }
    }
}
