//! What the engine tells its subscribers ([`EngineEvent`]) and what it is doing now
//! ([`Activity`]), serialised as docs/patient-app-api.md describes them: the `angles`,
//! `say` and `problem` events, and the `activity` object of kind `session` and `summary`.

use std::collections::BTreeMap;

use serde::Serialize;
use telearm_exercise::{Direction, ExerciseId, Language};
use uuid::Uuid;

use crate::guide::PlannedSet;

/// How a `say` cue is meant: told, counted, or a warning.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Cue {
    Info,
    Count,
    Warning,
}

/// The problems the app shows in words and a picture.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ProblemKey {
    BoardUnplugged,
    SensorLost,
    SensorBack,
    Offline,
    BackOnline,
    CalibrationMissing,
    CalibrationOld,
    Resumed,
    SpoolNearlyFull,
}

/// One event of the engine (a `tokio::sync::broadcast` message).
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum EngineEvent {
    /// One joint-angle step, during the session and the pose phases (100 Hz).
    Angles {
        /// While a session records: the sample's session time as uploaded (us); before
        /// (pose, raise) and for a step not uploaded (a joint missing): the board's time
        /// since it connected (us).
        t_us: i64,
        /// The seven angles (deg) in `Joint::ALL` order; `null` for a joint whose sensor
        /// is out and for every joint before the calibration (pose, raise).
        angles_deg: [Option<f32>; 7],
        /// Thorax, upper arm, forearm, hand as `[w, x, y, z]` in the room frame: the
        /// segments once calibrated, the sensors themselves before.
        segments: [[f32; 4]; 4],
        /// The board's own clock (us, wrapping at 2^32) of the reading that completed
        /// the step, as in its sample frames: where a sample shown can be traced to the
        /// board (diagnostics, the own-arm latency benchmark).
        board_t_us: u32,
    },
    /// A cue to speak and show (`key`: [`crate::messages::Msg::key`]).
    Say {
        key: &'static str,
        text: String,
        cue: Cue,
    },
    /// A problem to show.
    Problem {
        key: ProblemKey,
        text: String,
        /// 1-4 for the sensor problems.
        #[serde(skip_serializing_if = "Option::is_none")]
        sensor: Option<u8>,
        /// Entries waiting for upload, for `offline`, `back_online` and `spool_nearly_full`.
        #[serde(skip_serializing_if = "Option::is_none")]
        queued: Option<usize>,
    },
    /// The activity, the board or the upload status changed: read them again
    /// ([`super::Engine::activity`] and the others). The app turns this into its `state`
    /// message; it is not part of the app's event stream itself.
    StateChanged,
}

/// One set as the patient's screen shows it (`SetInfo` in the API).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SetInfo {
    pub item_index: u32,
    pub exercise: ExerciseId,
    pub name: String,
    pub instructions: String,
    pub start_position: String,
    /// The counted joint angle.
    pub joint: String,
    pub direction: Direction,
    pub set_number: u32,
    pub sets: u32,
    pub repetitions: u32,
    pub goal_deg: f64,
    pub tolerance_deg: f64,
    pub rest_s: f64,
}

impl SetInfo {
    /// `set` with its texts in `lang`.
    pub fn new(set: &PlannedSet, lang: Language) -> SetInfo {
        let e = set.exercise.exercise();
        let primary = e.primary();
        SetInfo {
            item_index: set.item_index,
            exercise: set.exercise,
            name: e.name.get(lang).to_string(),
            instructions: e.instructions.get(lang).to_string(),
            start_position: e.start_position.text().get(lang).to_string(),
            joint: primary.joint.name().to_string(),
            direction: primary.direction,
            set_number: set.set_number,
            sets: set.sets,
            repetitions: set.repetitions,
            goal_deg: set.goal_deg,
            tolerance_deg: set.tolerance_deg,
            rest_s: set.rest_s,
        }
    }
}

/// The session's phase and its details (`phase` in the API's session activity).
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "phase", rename_all = "snake_case")]
pub enum SessionPhase {
    /// Waiting for the board or for all four sensors (no countdown yet).
    Connecting,
    /// Hold the calibration pose still. `remaining_s`: seconds of stillness still needed
    /// (it starts over when the patient moves); `stillness`: 0 (moving) to 1 (still
    /// enough), from how far the sensors turned over the last 0.8 s against the pose's
    /// 5-degree limit ([`super::pose::StillnessMeter`]).
    Pose { remaining_s: f64, stillness: f64 },
    /// The forward raise: `progress` 0..1 is the raise's peak over 90 degrees;
    /// `remaining_s`, while waiting for the raise to start, the seconds left to start it.
    Raise {
        progress: f64,
        #[serde(skip_serializing_if = "Option::is_none")]
        remaining_s: Option<f64>,
    },
    /// Before the first set.
    GetReady { seconds_left: f64, next: SetInfo },
    /// Between sets.
    Rest { seconds_left: f64, next: SetInfo },
    /// A set runs; `count` of `set.repetitions` so far.
    Set { set: SetInfo, count: usize },
    /// A session without a plan records: repetitions of the counted joint, its angle.
    Recording {
        exercise: String,
        joint: String,
        repetitions: usize,
        angle_deg: Option<f64>,
    },
    /// The plan is done or stopped: waiting for the pain after (`Command::Finish`).
    PainAfter,
    /// The session's end is queued; the upload drains (bounded) before the summary.
    Finishing,
}

/// A session activity (`kind: "session"`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SessionActivity {
    #[serde(flatten)]
    pub phase: SessionPhase,
    /// `None` until the calibration is done and the session starts.
    pub session_id: Option<Uuid>,
    pub resumed: bool,
    pub done_sets: usize,
    pub planned_sets: usize,
}

/// One set of the summary.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SummarySet {
    pub exercise: ExerciseId,
    pub name: String,
    pub set_number: u32,
    /// Repetitions planned and done.
    pub planned: u32,
    pub done: usize,
    /// The set's amplitude in the exercise's direction (guide.rs, `DoneSet::peak_deg`).
    pub peak_deg: Option<f64>,
}

/// A peak of an earlier session.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
pub struct LastTime {
    pub peak_deg: f64,
}

/// The session's summary (`kind: "summary"`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    pub sets: Vec<SummarySet>,
    pub planned_sets: usize,
    pub done_sets: usize,
    /// The previous session's peaks of the same exercises (by exercise id).
    pub last_time: BTreeMap<String, LastTime>,
    /// Everything reached the server within the drain time.
    pub uploaded: bool,
    /// Entries still queued (sent next time the agent is online).
    pub queued: usize,
}

/// What the engine is doing (`activity` in the app's State).
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Activity {
    Session(SessionActivity),
    Summary(Summary),
}

/// The board as the app's State shows it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BoardStatus {
    pub connected: bool,
    pub port: Option<String>,
    pub simulated: bool,
    /// Per sensor (thorax, upper arm, forearm, hand): delivering.
    pub sensors: [bool; 4],
}

/// The upload as the app's State shows it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct UploadInfo {
    /// `online`, `connecting`, `offline` or `not_paired`.
    pub state: &'static str,
    pub queued: usize,
    pub queued_bytes: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn set() -> SetInfo {
        SetInfo::new(
            &PlannedSet {
                item_index: 0,
                set_number: 1,
                sets: 2,
                exercise: ExerciseId::ShoulderFlexion,
                repetitions: 10,
                goal_deg: 120.0,
                tolerance_deg: 5.0,
                rest_s: 30.0,
                trunk_threshold_deg: 10.0,
            },
            Language::Es,
        )
    }

    /// The JSON is the API's (docs/patient-app-api.md).
    #[test]
    fn events_and_activities_serialise_as_the_api_says() {
        let say = EngineEvent::Say {
            key: "start_now",
            text: "Empiece ahora.".into(),
            cue: Cue::Info,
        };
        assert_eq!(
            serde_json::to_value(&say).unwrap(),
            serde_json::json!({"type":"say","key":"start_now","text":"Empiece ahora.","cue":"info"})
        );
        let problem = EngineEvent::Problem {
            key: ProblemKey::SensorLost,
            text: "x".into(),
            sensor: Some(2),
            queued: None,
        };
        assert_eq!(
            serde_json::to_value(&problem).unwrap(),
            serde_json::json!({"type":"problem","key":"sensor_lost","text":"x","sensor":2})
        );
        let angles = EngineEvent::Angles {
            t_us: 10,
            angles_deg: [Some(1.5), None, None, None, None, None, None],
            segments: [[1.0, 0.0, 0.0, 0.0]; 4],
            board_t_us: 7,
        };
        let v = serde_json::to_value(&angles).unwrap();
        assert_eq!(v["type"], "angles");
        assert_eq!(v["angles_deg"][0], 1.5);
        assert!(v["angles_deg"][1].is_null());
        assert_eq!(v["segments"][3], serde_json::json!([1.0, 0.0, 0.0, 0.0]));
        assert_eq!(v["board_t_us"], 7);

        let a = Activity::Session(SessionActivity {
            phase: SessionPhase::Set {
                set: set(),
                count: 4,
            },
            session_id: None,
            resumed: false,
            done_sets: 0,
            planned_sets: 2,
        });
        let v = serde_json::to_value(&a).unwrap();
        assert_eq!(v["kind"], "session");
        assert_eq!(v["phase"], "set");
        assert_eq!(v["count"], 4);
        assert_eq!(v["set"]["name"], "Flexión de hombro");
        assert_eq!(v["set"]["exercise"], "shoulder_flexion");
        assert_eq!(v["set"]["direction"], "positive");
        assert_eq!(v["set"]["joint"], "shoulder_flexion");
        let pose = SessionPhase::Pose {
            remaining_s: 1.5,
            stillness: 0.25,
        };
        let v = serde_json::to_value(&pose).unwrap();
        assert_eq!(
            v,
            serde_json::json!({"phase":"pose","remaining_s":1.5,"stillness":0.25})
        );
        let s = Activity::Summary(Summary {
            sets: vec![],
            planned_sets: 4,
            done_sets: 4,
            last_time: BTreeMap::from([("shoulder_flexion".into(), LastTime { peak_deg: 105.0 })]),
            uploaded: true,
            queued: 0,
        });
        let v = serde_json::to_value(&s).unwrap();
        assert_eq!(v["kind"], "summary");
        assert_eq!(v["last_time"]["shoulder_flexion"]["peak_deg"], 105.0);
    }
}
