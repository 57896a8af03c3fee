//! Sets, pain and plans on the wire (protocol version 3): the agent's set marks and pain
//! ratings ([`super::AgentMessage::SetStart`], [`super::AgentMessage::SetEnd`],
//! [`super::AgentMessage::Pain`]) and the plan the server gives a device.

use serde::{Deserialize, Serialize};
use uuid::Uuid;

use super::{ExerciseId, PainScore, Side, WireError, limits};

/// The start of one set: which exercise, and what the plan asked for.
///
/// Sets of a session are numbered 0, 1, 2, ... in the order done (`set_index`); sending
/// the same start again is accepted, a different one for the same index is a
/// conflict answered `malformed` (like [`super::ErrorCode::ConflictingBatch`] for a batch).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SetStart {
    /// Session (must have been started on this device).
    pub session_id: Uuid,
    /// 0-based position of the set in the session, below [`limits::MAX_SETS_PER_SESSION`].
    pub set_index: u32,
    /// The exercise (an id of the catalogue, e.g. `"shoulder_flexion"`).
    pub exercise: ExerciseId,
    /// Arm.
    pub side: Side,
    /// Session time of the start, microseconds (the samples' clock).
    pub t_us: i64,
    /// The plan item this set belongs to; `None` for a set the patient chose freely.
    pub plan: Option<SetPlan>,
}

/// What the plan asked of a set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SetPlan {
    /// The prescription (plan version) followed.
    pub prescription_id: Uuid,
    /// 0-based position of the item in the plan.
    pub item_index: u32,
    /// 1-based number of this set among the item's sets.
    pub set_number: u32,
    /// Sets of the item.
    pub sets: u32,
    /// Repetitions asked for in this set.
    pub repetitions: u32,
    /// End-range goal, degrees (amplitude in the exercise's direction).
    pub goal_deg: f32,
    /// Tolerance of the goal, degrees.
    pub tolerance_deg: f32,
}

/// The end of one set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SetEnd {
    /// Session.
    pub session_id: Uuid,
    /// The set's index (as in its [`SetStart`]).
    pub set_index: u32,
    /// Session time of the end, microseconds.
    pub t_us: i64,
    /// Repetitions the agent counted live (telearm-exercise's detector on the set's
    /// samples as sent; the server counts the stored samples alike).
    pub repetitions: u32,
}

/// One item of a plan: an exercise done in sets.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanItem {
    /// The exercise.
    pub exercise: ExerciseId,
    /// Arm.
    pub side: Side,
    /// Sets (1..=20).
    pub sets: u32,
    /// Repetitions per set (1..=100).
    pub repetitions: u32,
    /// End-range goal, degrees: the amplitude in the exercise's direction (the angle
    /// reached, or the total arc of a two-sided exercise).
    pub goal_deg: f64,
    /// A set reaches its goal when its peak is at least `goal_deg - tolerance_deg`.
    pub tolerance_deg: f64,
    /// Seconds to hold at end range, if asked.
    #[serde(default)]
    pub hold_s: Option<f64>,
    /// Rest between sets, seconds.
    pub rest_s: f64,
    /// Trunk angle (degrees, 3..=45) from which a repetition counts as compensated with
    /// the trunk (telearm-exercise `quality`; None: its default, 10). Sent only when set,
    /// so that a plan without it reads as before for agents that know no such field.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trunk_threshold_deg: Option<f64>,
}

impl PlanItem {
    /// What is wrong with the item, in words, if anything.
    pub fn problem(&self) -> Option<String> {
        let e = self.exercise;
        if !(1..=20).contains(&self.sets) {
            return Some(format!("{e}: sets must be 1..=20"));
        }
        if !(1..=100).contains(&self.repetitions) {
            return Some(format!("{e}: repetitions must be 1..=100"));
        }
        if !(self.goal_deg.is_finite() && (1.0..=360.0).contains(&self.goal_deg)) {
            return Some(format!("{e}: goal_deg must be 1..=360 degrees"));
        }
        if !(self.tolerance_deg.is_finite() && (0.0..=90.0).contains(&self.tolerance_deg)) {
            return Some(format!("{e}: tolerance_deg must be 0..=90 degrees"));
        }
        if self
            .hold_s
            .is_some_and(|h| !(h.is_finite() && (0.0..=120.0).contains(&h)))
        {
            return Some(format!("{e}: hold_s must be 0..=120 seconds"));
        }
        if !(self.rest_s.is_finite() && (0.0..=600.0).contains(&self.rest_s)) {
            return Some(format!("{e}: rest_s must be 0..=600 seconds"));
        }
        if self
            .trunk_threshold_deg
            .is_some_and(|t| !(t.is_finite() && (3.0..=45.0).contains(&t)))
        {
            return Some(format!("{e}: trunk_threshold_deg must be 3..=45 degrees"));
        }
        None
    }
}

/// The plan a device's patient follows (`GET /api/v1/device/plan`, bearer token): the
/// prescription in force.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DevicePlan {
    /// The prescription (plan version); set marks name it.
    pub prescription_id: Uuid,
    /// When it was written, Unix ms.
    pub created_at_ms: i64,
    /// Sessions per week.
    pub sessions_per_week: i64,
    /// The items, in order.
    pub items: Vec<PlanItem>,
}

/// When a pain rating was given.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PainPhase {
    /// Before the exercises.
    Before,
    /// After them.
    After,
}

impl PainPhase {
    /// `"before"` or `"after"`.
    pub fn name(self) -> &'static str {
        match self {
            PainPhase::Before => "before",
            PainPhase::After => "after",
        }
    }
}

/// The patient's pain (numeric rating scale 0-10) before or after a session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PainReport {
    /// Session.
    pub session_id: Uuid,
    /// Before or after.
    pub phase: PainPhase,
    /// 0 (no pain) to 10 (worst pain imaginable); anything else is malformed.
    pub score: PainScore,
}

impl SetStart {
    /// Checks the index, the time and the plan's numbers.
    pub fn validate(&self) -> Result<(), WireError> {
        let bad = |what: String| WireError::BadSetMark {
            set_index: self.set_index,
            what,
        };
        if self.set_index >= limits::MAX_SETS_PER_SESSION {
            return Err(bad(format!(
                "set_index must be below {}",
                limits::MAX_SETS_PER_SESSION
            )));
        }
        if self.t_us < 0 {
            return Err(bad("t_us must not be negative".into()));
        }
        if let Some(p) = &self.plan {
            if p.set_number == 0 || p.set_number > p.sets || p.sets > 100 {
                return Err(bad(format!(
                    "set_number {} of {} sets: needs 1 <= set_number <= sets <= 100",
                    p.set_number, p.sets
                )));
            }
            if p.repetitions > 1000 {
                return Err(bad("repetitions must be 0..=1000".into()));
            }
            if !(p.goal_deg.is_finite() && (0.0..=360.0).contains(&p.goal_deg)) {
                return Err(bad(format!("goal_deg {} outside 0..=360", p.goal_deg)));
            }
            if !(p.tolerance_deg.is_finite() && (0.0..=90.0).contains(&p.tolerance_deg)) {
                return Err(bad(format!(
                    "tolerance_deg {} outside 0..=90",
                    p.tolerance_deg
                )));
            }
        }
        Ok(())
    }
}

impl SetEnd {
    /// Checks the index and the time.
    pub fn validate(&self) -> Result<(), WireError> {
        if self.set_index >= limits::MAX_SETS_PER_SESSION || self.t_us < 0 {
            return Err(WireError::BadSetMark {
                set_index: self.set_index,
                what: format!(
                    "set_index must be below {} and t_us not negative",
                    limits::MAX_SETS_PER_SESSION
                ),
            });
        }
        Ok(())
    }
}
