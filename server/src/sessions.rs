//! Sessions: lists, metadata, computed ROM and the stored stream.

use crate::error::Json;
use axum::extract::{Path, State};
use serde::Serialize;
use telearm_wire::Sample;
use uuid::Uuid;

use crate::AppState;
use crate::auth::CurrentUser;
use crate::error::{Error, Result};
use crate::patients::authorized_patient;
use crate::rom::{self, SessionRom};
use crate::store::{Db, JointTarget, Prescription, SessionRow, StoreError};

/// The session if the current physician cares for its patient, else 404.
pub async fn authorized_session(
    state: &AppState,
    me: &CurrentUser,
    id: Uuid,
) -> Result<SessionRow> {
    state
        .db
        .session_of(me.id(), id)
        .await?
        .ok_or(Error::NotFound)
}

/// Targets of the prescription in force at `at_ms` (the latest written before it).
pub fn targets_at(prescriptions: &[Prescription], at_ms: i64) -> Vec<JointTarget> {
    plan_at(prescriptions, at_ms)
        .map(|p| p.targets.clone())
        .unwrap_or_default()
}

/// The prescription (plan version) in force at `at_ms`: the latest written whose
/// [`Prescription::in_force_from_ms`] is not after it (a plan entered after the patient
/// began applies from its start date, as progress counts it).
pub fn plan_at(prescriptions: &[Prescription], at_ms: i64) -> Option<&Prescription> {
    prescriptions
        .iter()
        .rev()
        .find(|p| p.in_force_from_ms() <= at_ms)
}

/// ROM of a session, with its sets: cached for ended sessions, computed afresh for live
/// ones. The time in target, the goals of unmarked sets and the exercises an unmarked
/// session's sets are attributed to come from the prescription in force when the session
/// started.
pub async fn session_rom(db: &Db, s: &SessionRow) -> Result<SessionRom, StoreError> {
    if s.ended_at_ms.is_some()
        && let Some(json) = db.session_result(s.id).await?
        && let Ok(r) = serde_json::from_str::<SessionRom>(&json)
    {
        return Ok(r);
    }
    let samples = db.samples(s.id).await?;
    let sets = db.sets_of(s.id).await?;
    let field_spans = db.field_spans_of(s.id).await?;
    let prescriptions = db.prescriptions_of(s.patient_id).await?;
    let plan = plan_at(&prescriptions, s.started_at_ms).cloned();
    let targets = plan.as_ref().map(|p| p.targets.clone()).unwrap_or_default();
    let rate = s.sample_rate_hz;
    let cal = s.calibration_quality;
    let side = s.side;
    let ended = s.ended_at_ms.is_some();
    let r = tokio::task::spawn_blocking(move || {
        let mut r = rom::compute(&samples, rate, cal, &targets);
        rom::add_sets(&mut r, &samples, side, &sets, plan.as_ref(), ended);
        let range = samples
            .first()
            .zip(samples.last())
            .map(|(a, b)| (a.t_us as f64 / 1e6, b.t_us as f64 / 1e6));
        rom::field::add_field(&mut r, &field_spans, range);
        r
    })
    .await
    .map_err(|_| StoreError::Corrupt("rom computation panicked"))?;
    if s.ended_at_ms.is_some()
        && let Ok(json) = serde_json::to_string(&r)
    {
        db.put_session_result(s.id, &json).await?;
    }
    Ok(r)
}

/// `GET /api/v1/patients/{id}/sessions`.
pub async fn list_sessions(
    State(state): State<AppState>,
    me: CurrentUser,
    Path(id): Path<Uuid>,
) -> Result<Json<Vec<SessionRow>>> {
    authorized_patient(&state, &me, id).await?;
    state
        .db
        .audit(me.id(), "list_sessions", Some(id), None, "")
        .await?;
    Ok(Json(state.db.sessions_of(id).await?))
}

/// `GET /api/v1/sessions/{id}`.
pub async fn get_session(
    State(state): State<AppState>,
    me: CurrentUser,
    Path(id): Path<Uuid>,
) -> Result<Json<SessionRow>> {
    let s = authorized_session(&state, &me, id).await?;
    state
        .db
        .audit(me.id(), "view_session", Some(s.patient_id), Some(id), "")
        .await?;
    Ok(Json(s))
}

/// Session metadata with its ROM.
#[derive(Debug, Serialize)]
pub struct SessionWithRom {
    /// Metadata.
    pub session: SessionRow,
    /// Results.
    pub rom: SessionRom,
}

/// `GET /api/v1/sessions/{id}/rom`.
pub async fn get_session_rom(
    State(state): State<AppState>,
    me: CurrentUser,
    Path(id): Path<Uuid>,
) -> Result<Json<SessionWithRom>> {
    let s = authorized_session(&state, &me, id).await?;
    state
        .db
        .audit(
            me.id(),
            "view_session_rom",
            Some(s.patient_id),
            Some(id),
            "",
        )
        .await?;
    let rom = session_rom(&state.db, &s).await?;
    Ok(Json(SessionWithRom { session: s, rom }))
}

/// `GET /api/v1/sessions/{id}/samples`: the whole stream as JSON (for replay).
pub async fn get_samples(
    State(state): State<AppState>,
    me: CurrentUser,
    Path(id): Path<Uuid>,
) -> Result<Json<Vec<Sample>>> {
    let s = authorized_session(&state, &me, id).await?;
    state
        .db
        .audit(
            me.id(),
            "view_session_stream",
            Some(s.patient_id),
            Some(id),
            "",
        )
        .await?;
    Ok(Json(state.db.samples(id).await?))
}

/// The server's repetition count of one set of a session on its stored samples (the
/// count [`rom::add_sets`] stores for it), `None` if there is no such set. Counts only: the
/// ingest path calls it at every set end while someone watches live.
pub async fn set_count(
    db: &Db,
    session: Uuid,
    set_index: u32,
) -> Result<Option<usize>, StoreError> {
    let Some(set) = db
        .sets_of(session)
        .await?
        .into_iter()
        .find(|x| x.set_index == set_index)
    else {
        return Ok(None);
    };
    let samples = db.samples(session).await?;
    let end_us = set.end_us.unwrap_or(i64::MAX);
    let primary = set.exercise.exercise().primary();
    let (t_s, values): (Vec<f64>, Vec<f64>) = samples
        .iter()
        .filter(|s| s.t_us >= set.start_us && s.t_us <= end_us)
        .map(|s| {
            (
                s.t_us as f64 / 1e6,
                f64::from(s.angles_deg[primary.joint.index()]),
            )
        })
        .unzip();
    Ok(Some(
        telearm_exercise::sets::count_repetitions(primary.direction, &t_s, &values).len(),
    ))
}
