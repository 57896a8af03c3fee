//! What the app shows: the **State** object of docs/patient-app-api.md, built from the
//! agent's folder (pairing, calibration, plan, queue) and from what runs now (the
//! activity), and the event stream every open page listens to.

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex, MutexGuard};

use serde::Serialize;
use telearm_exercise::Language;
use tokio::sync::broadcast;

use crate::calibrate::{CalibrationFailure, Phase, SensorProgress};
use crate::config::Pairing;
use crate::sensor_calibration::{BoardCalibration, STALE_AFTER_DAYS};

/// How the app was started (command-line options that matter after start).
#[derive(Debug, Clone)]
pub struct Options {
    /// The agent's folder.
    pub dir: PathBuf,
    /// A simulated board instead of a real one (and its seed and speeds).
    pub simulate: bool,
    pub seed: u64,
    pub speed: f64,
    pub calibration_speed: f64,
    /// `--port`: the board's serial port (default: found by its USB IDs).
    pub port: Option<PathBuf>,
    /// `--simulate-frame-log`: where a session's simulated board writes when its frames
    /// left it (the own-arm latency benchmark).
    pub frame_log: Option<PathBuf>,
    /// The local time zone's offset, read at start ([`crate::engine::local_offset_s`]).
    pub local_offset_s: Option<i32>,
}

/// What runs now, as stored (turned into JSON by [`App::state`], in the language of the
/// moment).
#[derive(Debug, Clone)]
pub enum Activity {
    Calibration(CalibrationActivity),
    /// The last session's summary (the engine's JSON, `kind` added). While a session
    /// runs, the activity is the engine's ([`Inner::engine`]).
    Summary(serde_json::Value),
}

#[derive(Debug, Clone)]
pub enum CalibrationActivity {
    /// Waiting for the board's first readings.
    Starting,
    Running {
        phase: Phase,
        sensors: Vec<SensorProgress>,
    },
    Done,
    Failed(Arc<CalibrationFailure>),
}

/// The plan as the app lists it (one entry per plan item, texts in the current language).
#[derive(Debug, Clone)]
pub struct KnownPlan {
    pub plan: telearm_wire::DevicePlan,
    /// True when it came from the clinic during this run, false for the kept copy.
    pub from_clinic: bool,
}

/// The mutable part of the app.
pub struct Inner {
    pub language: Language,
    pub activity: Option<Activity>,
    /// Set to stop the calibration that runs.
    pub calibration_cancel: Option<Arc<AtomicBool>>,
    /// The board's identity once a calibration or session has seen it.
    pub device_id: Option<u64>,
    /// Sensors seen streaming in the current or last activity.
    pub sensors: Vec<bool>,
    pub plan: Option<KnownPlan>,
    /// The last contact with the server worked (plan fetched); None: not tried yet.
    pub server_reachable: Option<bool>,
    /// The session engine while a session runs (src/app/session.rs).
    pub engine: Option<crate::engine::EngineHandle>,
}

impl Inner {
    /// A calibration or a session runs (only one activity at a time).
    pub fn busy(&self) -> bool {
        self.engine.is_some()
            || matches!(
                self.activity,
                Some(Activity::Calibration(
                    CalibrationActivity::Starting | CalibrationActivity::Running { .. }
                ))
            )
    }
}

/// The app: options, mutable state, the event stream.
pub struct App {
    pub options: Options,
    pub token: String,
    pub port: u16,
    inner: Mutex<Inner>,
    /// Event messages (JSON text) for every open `/api/events`.
    pub events: broadcast::Sender<Arc<str>>,
    /// Set when the app stops: open event streams close, so the server can.
    pub stopping: tokio::sync::watch::Sender<bool>,
}

/// `app.json`: the app's own settings in the agent's folder.
#[derive(Debug, Clone, Default, PartialEq, serde::Deserialize, Serialize)]
pub struct AppSettings {
    #[serde(default)]
    pub language: Language,
    /// The patient chose `language` here and the clinic has not been told yet (offline,
    /// or the server refused): the next start sends it instead of taking the clinic's.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub language_unsent: bool,
}

impl AppSettings {
    pub const FILE: &'static str = "app.json";

    /// The saved settings (defaults when there is no file or it is damaged: the language
    /// is chosen again in one click).
    pub fn load(dir: &Path) -> AppSettings {
        let path = dir.join(Self::FILE);
        match std::fs::read_to_string(&path) {
            Ok(text) => serde_json::from_str(&text).unwrap_or_else(|e| {
                tracing::warn!(error = %e, "{} is damaged; using the defaults", path.display());
                AppSettings::default()
            }),
            Err(_) => AppSettings::default(),
        }
    }

    /// The clinic has `language` now: clears [`Self::language_unsent`] unless the
    /// patient chose another language meanwhile.
    pub fn language_sent(dir: &Path, language: Language) -> anyhow::Result<()> {
        let mut settings = AppSettings::load(dir);
        if settings.language == language && settings.language_unsent {
            settings.language_unsent = false;
            settings.save(dir)?;
        }
        Ok(())
    }

    pub fn save(&self, dir: &Path) -> anyhow::Result<()> {
        std::fs::create_dir_all(dir)?;
        let path = dir.join(Self::FILE);
        let tmp = dir.join(format!("{}.tmp", Self::FILE));
        std::fs::write(&tmp, serde_json::to_string_pretty(self)?)?;
        std::fs::rename(&tmp, &path)?;
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------
// The State JSON

#[derive(Debug, Serialize)]
pub struct State {
    pub version: &'static str,
    pub language: &'static str,
    pub paired: Option<PairedJson>,
    pub board: serde_json::Value,
    pub calibration: CalibrationJson,
    pub plan: Option<PlanJson>,
    pub upload: UploadJson,
    pub resumable: Option<serde_json::Value>,
    pub activity: Option<serde_json::Value>,
}

#[derive(Debug, Serialize)]
pub struct PairedJson {
    pub server: String,
}

#[derive(Debug, Serialize)]
pub struct BoardJson {
    pub connected: bool,
    pub port: Option<String>,
    pub simulated: bool,
    pub sensors: Vec<bool>,
}

#[derive(Debug, Serialize)]
pub struct CalibrationJson {
    pub status: &'static str,
    pub age_days: Option<f64>,
}

#[derive(Debug, Serialize)]
pub struct PlanJson {
    pub source: &'static str,
    pub items: Vec<PlanItemJson>,
}

#[derive(Debug, Serialize)]
pub struct PlanItemJson {
    pub exercise: String,
    pub name: &'static str,
    pub instructions: &'static str,
    pub start_position: &'static str,
    pub joint: &'static str,
    pub direction: String,
    pub side: &'static str,
    pub sets: u32,
    pub repetitions: u32,
    pub goal_deg: f64,
    pub tolerance_deg: f64,
    pub rest_s: f64,
}

#[derive(Debug, Serialize)]
pub struct UploadJson {
    pub state: &'static str,
    pub queued: usize,
    pub queued_bytes: u64,
}

/// A plan item in the app's words (exercise texts from the catalogue).
pub fn plan_item_json(item: &telearm_wire::PlanItem, lang: Language) -> PlanItemJson {
    let e = item.exercise.exercise();
    let primary = e.primary();
    PlanItemJson {
        exercise: item.exercise.to_string(),
        name: e.name.get(lang),
        instructions: e.instructions.get(lang),
        start_position: e.start_position.text().get(lang),
        joint: primary.joint.name(),
        direction: json_name(&primary.direction),
        side: item.side.name(),
        sets: item.sets,
        repetitions: item.repetitions,
        goal_deg: item.goal_deg,
        tolerance_deg: item.tolerance_deg,
        rest_s: item.rest_s,
    }
}

/// The serde name of a unit enum value (`"shoulder_flexion"`), as the server's JSON has it.
fn json_name<T: Serialize>(value: &T) -> String {
    match serde_json::to_value(value) {
        Ok(serde_json::Value::String(s)) => s,
        Ok(other) => other.to_string(),
        Err(_) => String::new(),
    }
}

/// The newest calibration file in the agent's folder, for a board not seen yet.
fn newest_calibration(dir: &Path) -> Option<BoardCalibration> {
    let entries = std::fs::read_dir(dir.join("calibration")).ok()?;
    entries
        .filter_map(Result::ok)
        .filter(|e| e.path().extension().is_some_and(|x| x == "json"))
        .filter_map(|e| {
            let text = std::fs::read_to_string(e.path()).ok()?;
            serde_json::from_str::<BoardCalibration>(&text).ok()
        })
        .max_by_key(|c| c.created_unix_s)
}

/// Entries waiting in the spool and their size (the uploader is not running while idle).
fn spool_queue(dir: &Path) -> (usize, u64) {
    let Ok(entries) = std::fs::read_dir(dir.join("spool")) else {
        return (0, 0);
    };
    entries
        .filter_map(Result::ok)
        .filter(|e| e.path().extension().is_some_and(|x| x == "batch"))
        .fold((0, 0), |(n, bytes), e| {
            (n + 1, bytes + e.metadata().map_or(0, |m| m.len()))
        })
}

impl App {
    pub fn new(options: Options, token: String, port: u16) -> App {
        let settings = AppSettings::load(&options.dir);
        let plan = crate::plan::load_file(&crate::plan::cache_path(&options.dir))
            .ok()
            .map(|plan| KnownPlan {
                plan,
                from_clinic: false,
            });
        // About 10 s of angles at 100 Hz for a page that is behind.
        let (events, _) = broadcast::channel(1024);
        App {
            options,
            token,
            port,
            inner: Mutex::new(Inner {
                language: settings.language,
                activity: None,
                calibration_cancel: None,
                device_id: None,
                sensors: Vec::new(),
                plan,
                server_reachable: None,
                engine: None,
            }),
            events,
            stopping: tokio::sync::watch::Sender::new(false),
        }
    }

    /// The mutable state (never poisoned for long: a panic while holding it is a bug, and
    /// the data stay usable).
    pub fn lock(&self) -> MutexGuard<'_, Inner> {
        self.inner
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    pub fn language(&self) -> Language {
        self.lock().language
    }

    /// Speaks `language` from now on: the pages' texts and the cues of a running session
    /// (whoever chose it: the patient here or the clinic).
    pub fn use_language(&self, language: Language) {
        let engine = {
            let mut inner = self.lock();
            inner.language = language;
            inner.engine.clone()
        };
        if let Some(engine) = engine {
            engine.send(crate::engine::Command::SetLanguage(language));
        }
    }

    /// The State object now.
    pub fn state(&self) -> State {
        let dir = &self.options.dir;
        let inner = self.lock();
        let lang = inner.language;
        let pairing = Pairing::load(dir).ok().flatten();
        let (connected, port) = if self.options.simulate {
            (true, Some("simulated".to_string()))
        } else if let Some(p) = &self.options.port {
            (p.exists(), Some(p.display().to_string()))
        } else {
            let found = crate::ports::detect_boards(Path::new("/sys/class/tty"), Path::new("/dev"));
            match found.first() {
                Some(b) => (true, Some(b.path.display().to_string())),
                None => (false, None),
            }
        };
        let calibration = inner
            .device_id
            .and_then(|id| BoardCalibration::load(dir, id).ok().flatten())
            .or_else(|| newest_calibration(dir));
        let calibration = match calibration {
            None => CalibrationJson {
                status: "missing",
                age_days: None,
            },
            Some(c) => {
                let age = c.age_days();
                CalibrationJson {
                    status: if age > STALE_AFTER_DAYS {
                        "old"
                    } else {
                        "fresh"
                    },
                    age_days: Some((age * 10.0).round() / 10.0),
                }
            }
        };
        let plan = inner.plan.as_ref().map(|p| PlanJson {
            source: if p.from_clinic {
                "the clinic"
            } else {
                "the copy kept offline"
            },
            items: p
                .plan
                .items
                .iter()
                .map(|i| plan_item_json(i, lang))
                .collect(),
        });
        let (queued, queued_bytes) = spool_queue(dir);
        let upload_state = match (&pairing, inner.server_reachable) {
            (None, _) => "not_paired",
            (Some(_), Some(true)) => "online",
            (Some(_), Some(false)) => "offline",
            (Some(_), None) => "connecting",
        };
        let mut activity = inner.activity.as_ref().map(|a| activity_json(a, lang));
        let mut board = serde_json::to_value(BoardJson {
            connected,
            port,
            simulated: self.options.simulate,
            sensors: inner.sensors.clone(),
        })
        .unwrap_or_default();
        let mut upload = UploadJson {
            state: upload_state,
            queued,
            queued_bytes,
        };
        let mut resumable = None;
        match &inner.engine {
            Some(engine) => {
                activity = engine.activity().and_then(|a| serde_json::to_value(a).ok());
                board = serde_json::to_value(engine.board_status()).unwrap_or_default();
                let u = engine.upload_status();
                upload = UploadJson {
                    state: u.state,
                    queued: u.queued,
                    queued_bytes: u.queued_bytes,
                };
            }
            // The spool is the engine's while it runs: read only when idle.
            None => {
                resumable =
                    crate::engine::resumable(dir).and_then(|r| serde_json::to_value(r).ok());
            }
        }
        State {
            version: env!("CARGO_PKG_VERSION"),
            language: lang.code(),
            paired: pairing.map(|p| PairedJson {
                server: p.server_url,
            }),
            board,
            calibration,
            plan,
            upload,
            resumable,
            activity,
        }
    }

    /// `{"type":"state","state":...}` as text.
    pub fn state_event(&self) -> Arc<str> {
        let event = serde_json::json!({"type": "state", "state": self.state()});
        Arc::from(event.to_string())
    }

    /// Tells every open page that State changed.
    pub fn changed(&self) {
        // No receiver (no page open) is not an error.
        let _ = self.events.send(self.state_event());
    }

    /// Sends an event other than `state` (already JSON).
    pub fn send_event(&self, event: &serde_json::Value) {
        let _ = self.events.send(Arc::from(event.to_string()));
    }
}

fn activity_json(activity: &Activity, lang: Language) -> serde_json::Value {
    use serde_json::json;
    match activity {
        Activity::Calibration(c) => match c {
            CalibrationActivity::Starting => json!({
                "kind": "calibration", "phase": "six_faces", "sensors": [],
            }),
            CalibrationActivity::Running { phase, sensors } => json!({
                "kind": "calibration",
                "phase": match phase { Phase::SixFaces => "six_faces", Phase::Turning => "turning" },
                "sensors": sensors,
            }),
            CalibrationActivity::Done => json!({"kind": "calibration", "phase": "done"}),
            CalibrationActivity::Failed(failure) => json!({
                "kind": "calibration",
                "phase": "failed",
                "sensor": failure.sensor_number(),
                "reason": failure.message(lang),
            }),
        },
        Activity::Summary(v) => with_kind(v, "summary"),
    }
}

fn with_kind(value: &serde_json::Value, kind: &str) -> serde_json::Value {
    let mut out = match value {
        serde_json::Value::Object(map) => serde_json::Value::Object(map.clone()),
        other => serde_json::json!({ "value": other }),
    };
    out["kind"] = serde_json::Value::from(kind);
    out
}
