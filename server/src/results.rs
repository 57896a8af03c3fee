//! Results of a stored session, computed from what storage holds: its ROM with its sets
//! and field report (cached once the session has ended), the plan in force when it
//! started, a set's repetition count. The domain layer between the HTTP handlers
//! (sessions, progress, reports, ingest) and storage; the ingest writer's background merge
//! calls [`session_rom`] through the hook that [`crate::spawn`] hands it, so storage never
//! calls up into this module.

use uuid::Uuid;

use crate::rom::{self, SessionRom};
use crate::store::{Db, Prescription, SessionRow, StoreError};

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
    let measured = rom::field::FieldMeasured::of(s.agent_protocol, cal);
    let side = s.side;
    let ended = s.ended_at_ms.is_some();
    let r = tokio::task::spawn_blocking(move || {
        let mut r = rom::compute(&samples, rate, cal, &targets);
        rom::add_sets(&mut r, &samples, side, &sets, plan.as_ref(), ended);
        let range = samples
            .first()
            .zip(samples.last())
            .map(|(a, b)| (a.t_us as f64 / 1e6, b.t_us as f64 / 1e6));
        rom::field::add_field(&mut r, measured, &field_spans, range);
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

/// The ingest writer's hook after merging an ended session
/// ([`crate::store::writer::OnMerged`]): computes and caches its ROM report, so that the
/// physician's first look at it is immediate. A failure only costs that: the report is
/// computed on demand.
pub async fn after_merge(db: Db, id: Uuid) {
    match db.session(id).await {
        Ok(Some(s)) => {
            if let Err(e) = session_rom(&db, &s).await {
                tracing::warn!(session = %id, error = %e, "ROM not computed after session end");
            }
        }
        Ok(None) => {}
        Err(e) => {
            tracing::warn!(session = %id, error = %e, "ROM not computed after session end")
        }
    }
}
