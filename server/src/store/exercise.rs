//! Storage of plans (prescription items), sets, pain ratings, clinical context, notes and
//! QuickDASH answers (schema: `migrations/0004_exercises.sql`).

use std::str::FromStr;

use serde::{Deserialize, Serialize};
use sqlx::AnyPool;
use sqlx::any::AnyRow;
use sqlx::{Any, Row, Transaction};
use telearm_exercise::{ExerciseId, Language, catalogue::from_legacy_name};
pub use telearm_wire::PlanItem;
use telearm_wire::{PainPhase, PainReport, SetEnd, SetStart, Side};
use uuid::Uuid;

use super::{Db, Result, StoreError, now_ms, parse_uuid};

/// Where a set's boundaries come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SetSource {
    /// The agent marked its start and end.
    Marked,
    /// A session recorded before sets existed: one set of its exercise, whole session.
    Migrated,
    /// Found by the server in a session without marks (repetitions of a prescribed
    /// exercise's joint; never stored, computed with the session's results).
    Attributed,
}

impl SetSource {
    fn parse(s: &str) -> Result<SetSource> {
        match s {
            "marked" => Ok(SetSource::Marked),
            "migrated" => Ok(SetSource::Migrated),
            _ => Err(StoreError::Corrupt("session_sets.source")),
        }
    }
}

/// A stored set.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SetRow {
    /// 0-based order in the session.
    pub set_index: u32,
    /// Exercise.
    pub exercise: ExerciseId,
    /// Arm.
    pub side: Side,
    /// Marked or migrated.
    pub source: SetSource,
    /// Session time of the start, us.
    pub start_us: i64,
    /// Session time of the end, us; None while the set runs (or if it never ended; for a
    /// migrated set: the session's end).
    pub end_us: Option<i64>,
    /// The plan version followed.
    pub prescription_id: Option<Uuid>,
    /// Item of that plan.
    pub item_index: Option<u32>,
    /// 1-based set number within the item.
    pub set_number: Option<u32>,
    /// Sets of the item.
    pub planned_sets: Option<u32>,
    /// Repetitions asked for.
    pub planned_repetitions: Option<u32>,
    /// Goal of the set, degrees.
    pub goal_deg: Option<f64>,
    /// Its tolerance, degrees.
    pub tolerance_deg: Option<f64>,
    /// The agent's live count at the set's end.
    pub agent_repetitions: Option<u32>,
}

/// What storing a set mark or pain rating did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MarkOutcome {
    /// Stored now.
    Stored,
    /// The same was already stored.
    Duplicate,
    /// A different value is stored under the same key; nothing changed.
    Conflict,
    /// The session is not this device's (or the set was never started).
    NotYours,
}

/// A patient's clinical context.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct ClinicalContext {
    /// Diagnosis in words.
    pub diagnosis: String,
    /// ICD-10 code, if known (e.g. "I63.9").
    pub icd10: Option<String>,
    /// The arm being rehabilitated.
    pub affected_side: Option<Side>,
    /// The patient's dominant arm.
    pub dominant_side: Option<Side>,
    /// Language of the patient's texts.
    pub language: Language,
}

/// A dated note in a patient's record.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Note {
    /// Id.
    pub id: Uuid,
    /// Author (a physician).
    pub author_id: Uuid,
    /// The author's display name at read time.
    pub author_name: String,
    /// When written.
    pub created_at_ms: i64,
    /// Text.
    pub body: String,
}

/// A stored QuickDASH.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct QuickDashRow {
    /// When answered.
    pub answered_at_ms: i64,
    /// Score 0 (no disability) to 100.
    pub score: f64,
    /// The 11 answers (1..=5, None unanswered).
    pub answers: Vec<Option<u8>>,
}

fn side_col(r: &AnyRow, col: &'static str) -> Result<Side> {
    let v: String = r.try_get(col)?;
    Side::from_str(&v).map_err(|_| StoreError::Corrupt(col))
}

fn opt_u32(r: &AnyRow, col: &'static str) -> Result<Option<u32>> {
    let v: Option<i64> = r.try_get(col)?;
    v.map(|v| u32::try_from(v).map_err(|_| StoreError::Corrupt(col)))
        .transpose()
}

fn set_from_row(r: &AnyRow) -> Result<SetRow> {
    let exercise: String = r.try_get("exercise")?;
    let source: String = r.try_get("source")?;
    let pid: Option<String> = r.try_get("prescription_id")?;
    Ok(SetRow {
        set_index: opt_u32(r, "set_index")?.ok_or(StoreError::Corrupt("session_sets.set_index"))?,
        exercise: ExerciseId::from_name(&exercise)
            .ok_or(StoreError::Corrupt("session_sets.exercise"))?,
        side: side_col(r, "side")?,
        source: SetSource::parse(&source)?,
        start_us: r.try_get("start_us")?,
        end_us: r.try_get("end_us")?,
        prescription_id: pid
            .map(|p| parse_uuid(&p, "session_sets.prescription_id"))
            .transpose()?,
        item_index: opt_u32(r, "item_index")?,
        set_number: opt_u32(r, "set_number")?,
        planned_sets: opt_u32(r, "planned_sets")?,
        planned_repetitions: opt_u32(r, "planned_repetitions")?,
        goal_deg: r.try_get("goal_deg")?,
        tolerance_deg: r.try_get("tolerance_deg")?,
        agent_repetitions: opt_u32(r, "agent_repetitions")?,
    })
}

/// Inserts a plan's items (inside the prescription's transaction).
pub(super) async fn insert_items(
    tx: &mut Transaction<'static, Any>,
    prescription: Uuid,
    items: &[PlanItem],
) -> Result<()> {
    for (k, it) in items.iter().enumerate() {
        sqlx::query(
            "INSERT INTO prescription_items (prescription_id, position, exercise, side, sets, repetitions, goal_deg, tolerance_deg, hold_s, rest_s, trunk_threshold_deg)
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11)",
        )
        .bind(prescription.to_string())
        .bind(k as i64)
        .bind(it.exercise.name())
        .bind(it.side.name())
        .bind(i64::from(it.sets))
        .bind(i64::from(it.repetitions))
        .bind(it.goal_deg)
        .bind(it.tolerance_deg)
        .bind(it.hold_s)
        .bind(it.rest_s)
        .bind(it.trunk_threshold_deg)
        .execute(&mut **tx)
        .await?;
    }
    Ok(())
}

/// Gives every prescription written before plans its items: one item per prescribed
/// exercise that is in the catalogue, one set of `target_repetitions` (at least 1), goal
/// the old target's upper end for the exercise's joint when there was one (else the
/// catalogue default), the catalogue's tolerance, 30 s rest, the side of the patient's
/// latest session (else right). Idempotent: prescriptions that have items are left alone.
pub(super) async fn carry_forward_prescriptions(pool: &AnyPool) -> Result<()> {
    let rows = sqlx::query(
        "SELECT p.id, p.patient_id, p.exercises, p.target_repetitions FROM prescriptions p
         WHERE NOT EXISTS (SELECT 1 FROM prescription_items i WHERE i.prescription_id = p.id)",
    )
    .fetch_all(pool)
    .await?;
    for r in rows {
        let id: String = r.try_get("id")?;
        let patient: String = r.try_get("patient_id")?;
        let names: String = r.try_get("exercises")?;
        let reps: i64 = r.try_get("target_repetitions")?;
        let names: Vec<String> = serde_json::from_str(&names)
            .map_err(|_| StoreError::Corrupt("prescriptions.exercises"))?;
        let side: Option<String> = sqlx::query_scalar(
            "SELECT side FROM sessions WHERE patient_id = $1 ORDER BY started_at_ms DESC LIMIT 1",
        )
        .bind(&patient)
        .fetch_optional(pool)
        .await?;
        let side = side
            .and_then(|s| Side::from_str(&s).ok())
            .unwrap_or_default();
        let targets = sqlx::query(
            "SELECT joint, max_deg FROM prescription_targets WHERE prescription_id = $1",
        )
        .bind(&id)
        .fetch_all(pool)
        .await?;
        let mut items = Vec::new();
        for name in &names {
            let Some(ex) = from_legacy_name(name) else {
                continue;
            };
            let def = ex.exercise();
            let primary = def.primary().joint.name();
            let mut goal = def.default_goal_deg;
            for t in &targets {
                let joint: String = t.try_get("joint")?;
                let max: f64 = t.try_get("max_deg")?;
                if joint == primary && max.is_finite() && max >= 1.0 {
                    goal = max.min(360.0);
                }
            }
            items.push(PlanItem {
                exercise: ex,
                side,
                sets: 1,
                repetitions: reps.clamp(1, 100) as u32,
                goal_deg: goal,
                tolerance_deg: def.default_tolerance_deg,
                hold_s: None,
                rest_s: 30.0,
                trunk_threshold_deg: None,
            });
        }
        let pid = parse_uuid(&id, "prescriptions.id")?;
        let mut tx = pool.begin().await?;
        insert_items(&mut tx, pid, &items).await?;
        tx.commit().await?;
    }
    Ok(())
}

impl Db {
    /// The items of a prescription in order.
    pub(super) async fn items_of(&self, prescription: &str) -> Result<Vec<PlanItem>> {
        let rows = sqlx::query(
            "SELECT * FROM prescription_items WHERE prescription_id = $1 ORDER BY position",
        )
        .bind(prescription)
        .fetch_all(&self.read)
        .await?;
        rows.iter()
            .map(|r| {
                let exercise: String = r.try_get("exercise")?;
                Ok(PlanItem {
                    exercise: ExerciseId::from_name(&exercise)
                        .ok_or(StoreError::Corrupt("prescription_items.exercise"))?,
                    side: side_col(r, "side")?,
                    sets: opt_u32(r, "sets")?.unwrap_or(1),
                    repetitions: opt_u32(r, "repetitions")?.unwrap_or(1),
                    goal_deg: r.try_get("goal_deg")?,
                    tolerance_deg: r.try_get("tolerance_deg")?,
                    hold_s: r.try_get("hold_s")?,
                    rest_s: r.try_get("rest_s")?,
                    trunk_threshold_deg: r.try_get("trunk_threshold_deg")?,
                })
            })
            .collect()
    }

    /// The sets of a session in order.
    pub async fn sets_of(&self, session: Uuid) -> Result<Vec<SetRow>> {
        let rows =
            sqlx::query("SELECT * FROM session_sets WHERE session_id = $1 ORDER BY set_index")
                .bind(session.to_string())
                .fetch_all(&self.read)
                .await?;
        rows.iter().map(set_from_row).collect()
    }

    /// Whether `device` recorded `session`, and whether the session has ended.
    pub(super) async fn session_of_device(
        &self,
        device: Uuid,
        session: Uuid,
    ) -> Result<Option<bool>> {
        let row: Option<(String, Option<i64>)> =
            sqlx::query_as("SELECT device_id, ended_at_ms FROM sessions WHERE id = $1")
                .bind(session.to_string())
                .fetch_optional(&self.write)
                .await?;
        Ok(row
            .filter(|(d, _)| *d == device.to_string())
            .map(|(_, ended)| ended.is_some()))
    }

    /// Forgets a session's cached results (a mark arrived after they were computed).
    pub(super) async fn invalidate_results(&self, session: Uuid) -> Result<()> {
        sqlx::query("DELETE FROM session_results WHERE session_id = $1")
            .bind(session.to_string())
            .execute(&self.write)
            .await?;
        Ok(())
    }

    /// Stores a set start of `device`'s session (idempotent).
    pub async fn put_set_start(&self, device: Uuid, m: &SetStart) -> Result<MarkOutcome> {
        let Some(ended) = self.session_of_device(device, m.session_id).await? else {
            return Ok(MarkOutcome::NotYours);
        };
        let plan = m.plan.as_ref();
        let done = sqlx::query(
            "INSERT INTO session_sets (session_id, set_index, exercise, side, source, start_us, prescription_id, item_index, set_number, planned_sets, planned_repetitions, goal_deg, tolerance_deg)
             VALUES ($1, $2, $3, $4, 'marked', $5, $6, $7, $8, $9, $10, $11, $12) ON CONFLICT DO NOTHING",
        )
        .bind(m.session_id.to_string())
        .bind(i64::from(m.set_index))
        .bind(m.exercise.name())
        .bind(m.side.name())
        .bind(m.t_us)
        .bind(plan.map(|p| p.prescription_id.to_string()))
        .bind(plan.map(|p| i64::from(p.item_index)))
        .bind(plan.map(|p| i64::from(p.set_number)))
        .bind(plan.map(|p| i64::from(p.sets)))
        .bind(plan.map(|p| i64::from(p.repetitions)))
        .bind(plan.map(|p| f64::from(p.goal_deg)))
        .bind(plan.map(|p| f64::from(p.tolerance_deg)))
        .execute(&self.write)
        .await?;
        if done.rows_affected() == 1 {
            if ended {
                self.invalidate_results(m.session_id).await?;
            }
            return Ok(MarkOutcome::Stored);
        }
        let same = self.sets_of(m.session_id).await?.into_iter().any(|s| {
            s.set_index == m.set_index
                && s.exercise == m.exercise
                && s.side == m.side
                && s.start_us == m.t_us
        });
        Ok(if same {
            MarkOutcome::Duplicate
        } else {
            MarkOutcome::Conflict
        })
    }

    /// Stores a set end (idempotent; the set must have been started).
    pub async fn put_set_end(&self, device: Uuid, m: &SetEnd) -> Result<MarkOutcome> {
        let Some(ended) = self.session_of_device(device, m.session_id).await? else {
            return Ok(MarkOutcome::NotYours);
        };
        let done = sqlx::query(
            "UPDATE session_sets SET end_us = $1, agent_repetitions = $2
             WHERE session_id = $3 AND set_index = $4 AND end_us IS NULL AND start_us <= $5",
        )
        .bind(m.t_us)
        .bind(i64::from(m.repetitions))
        .bind(m.session_id.to_string())
        .bind(i64::from(m.set_index))
        .bind(m.t_us)
        .execute(&self.write)
        .await?;
        if done.rows_affected() == 1 {
            if ended {
                self.invalidate_results(m.session_id).await?;
            }
            return Ok(MarkOutcome::Stored);
        }
        let stored = self
            .sets_of(m.session_id)
            .await?
            .into_iter()
            .find(|s| s.set_index == m.set_index);
        Ok(match stored {
            None => MarkOutcome::NotYours,
            Some(s) if s.end_us == Some(m.t_us) => MarkOutcome::Duplicate,
            Some(_) => MarkOutcome::Conflict,
        })
    }

    /// Stores a pain rating of `device`'s session (idempotent).
    pub async fn put_pain(&self, device: Uuid, p: &PainReport) -> Result<MarkOutcome> {
        if self
            .session_of_device(device, p.session_id)
            .await?
            .is_none()
        {
            return Ok(MarkOutcome::NotYours);
        }
        self.set_pain(p.session_id, p.phase, i64::from(p.score.value()))
            .await
    }

    /// Stores a pain rating of a session (from the agent, or from the patient view when the
    /// agent did not ask); a different rating already stored is a conflict.
    pub async fn set_pain(
        &self,
        session: Uuid,
        phase: PainPhase,
        score: i64,
    ) -> Result<MarkOutcome> {
        let col = match phase {
            PainPhase::Before => "pain_before",
            PainPhase::After => "pain_after",
        };
        let sql = format!("UPDATE sessions SET {col} = $1 WHERE id = $2 AND {col} IS NULL");
        let done = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(score)
            .bind(session.to_string())
            .execute(&self.write)
            .await?;
        if done.rows_affected() == 1 {
            return Ok(MarkOutcome::Stored);
        }
        let sql = format!("SELECT {col} FROM sessions WHERE id = $1");
        let stored: Option<Option<i64>> = sqlx::query_scalar(sqlx::AssertSqlSafe(sql))
            .bind(session.to_string())
            .fetch_optional(&self.write)
            .await?;
        Ok(match stored {
            None => MarkOutcome::NotYours,
            Some(v) if v == Some(score) => MarkOutcome::Duplicate,
            Some(_) => MarkOutcome::Conflict,
        })
    }

    /// Replaces a patient's clinical context.
    pub async fn set_clinical_context(&self, patient: Uuid, c: &ClinicalContext) -> Result<()> {
        sqlx::query(
            "UPDATE patients SET diagnosis = $1, icd10 = $2, affected_side = $3, dominant_side = $4, language = $5 WHERE id = $6",
        )
        .bind(&c.diagnosis)
        .bind(&c.icd10)
        .bind(c.affected_side.map(|s| s.name()))
        .bind(c.dominant_side.map(|s| s.name()))
        .bind(c.language.code())
        .bind(patient.to_string())
        .execute(&self.write)
        .await?;
        Ok(())
    }

    /// Sets only the patient's language (the patient may change it).
    pub async fn set_language(&self, patient: Uuid, language: Language) -> Result<()> {
        sqlx::query("UPDATE patients SET language = $1 WHERE id = $2")
            .bind(language.code())
            .bind(patient.to_string())
            .execute(&self.write)
            .await?;
        Ok(())
    }

    /// Adds a note by `author`.
    pub async fn add_note(&self, patient: Uuid, author: Uuid, body: &str) -> Result<Uuid> {
        let id = Uuid::new_v4();
        sqlx::query(
            "INSERT INTO patient_notes (id, patient_id, author_id, created_at_ms, body) VALUES ($1, $2, $3, $4, $5)",
        )
        .bind(id.to_string())
        .bind(patient.to_string())
        .bind(author.to_string())
        .bind(now_ms())
        .bind(body)
        .execute(&self.write)
        .await?;
        Ok(id)
    }

    /// A patient's notes, newest first.
    pub async fn notes_of(&self, patient: Uuid) -> Result<Vec<Note>> {
        let rows = sqlx::query(
            "SELECT n.id, n.author_id, u.display_name, n.created_at_ms, n.body FROM patient_notes n
             JOIN users u ON u.id = n.author_id WHERE n.patient_id = $1 ORDER BY n.created_at_ms DESC, n.id",
        )
        .bind(patient.to_string())
        .fetch_all(&self.read)
        .await?;
        rows.iter()
            .map(|r| {
                Ok(Note {
                    id: parse_uuid(r.try_get("id")?, "patient_notes.id")?,
                    author_id: parse_uuid(r.try_get("author_id")?, "patient_notes.author_id")?,
                    author_name: r.try_get("display_name")?,
                    created_at_ms: r.try_get("created_at_ms")?,
                    body: r.try_get("body")?,
                })
            })
            .collect()
    }

    /// Stores a scored QuickDASH.
    pub async fn add_quickdash(
        &self,
        patient: Uuid,
        q: &telearm_exercise::clinical::QuickDash,
        at_ms: i64,
    ) -> Result<()> {
        let answers = serde_json::to_string(q.answers())
            .map_err(|_| StoreError::Corrupt("quickdash answers"))?;
        sqlx::query(
            "INSERT INTO quickdash_responses (id, patient_id, answered_at_ms, answers, score) VALUES ($1, $2, $3, $4, $5)",
        )
        .bind(Uuid::new_v4().to_string())
        .bind(patient.to_string())
        .bind(at_ms)
        .bind(answers)
        .bind(q.value())
        .execute(&self.write)
        .await?;
        Ok(())
    }

    /// A patient's QuickDASH scores, oldest first.
    pub async fn quickdash_of(&self, patient: Uuid) -> Result<Vec<QuickDashRow>> {
        let rows = sqlx::query(
            "SELECT answered_at_ms, answers, score FROM quickdash_responses WHERE patient_id = $1 ORDER BY answered_at_ms",
        )
        .bind(patient.to_string())
        .fetch_all(&self.read)
        .await?;
        rows.iter()
            .map(|r| {
                let answers: String = r.try_get("answers")?;
                Ok(QuickDashRow {
                    answered_at_ms: r.try_get("answered_at_ms")?,
                    score: r.try_get("score")?,
                    answers: serde_json::from_str(&answers)
                        .map_err(|_| StoreError::Corrupt("quickdash_responses.answers"))?,
                })
            })
            .collect()
    }
}
