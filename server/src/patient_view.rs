//! The patient view: a patient watches their own arm live and reads their progress in
//! plain words, without an account.
//!
//! - A physician of the care team creates a **link** for the patient
//!   (`POST /patients/{id}/patient-view-links`): 32 random bytes (hex) in the URL fragment
//!   `/#/me?link=TOKEN` (a fragment never reaches server logs or `Referer`). Only the
//!   token's SHA-256 is stored. A link expires (default [`DEFAULT_LINK_DAYS`], at most
//!   [`MAX_LINK_DAYS`]) and can be revoked; revoking ends its sessions at once.
//! - Opening the link (`POST /patient-view/open {"token"}`) exchanges the token for a
//!   session cookie `telearm_patient_view` (HttpOnly, SameSite=Strict, Path=/, Secure under
//!   HTTPS; lives [`SESSION_TTL`] or until the link expires, whichever is sooner). Like the
//!   link, only its SHA-256 is stored.
//! - That cookie is accepted **only** by the `/patient-view/*` routes below, which take no
//!   patient id: the patient is the link's. The physicians' extractor
//!   ([`crate::auth::CurrentUser`]) reads a different cookie, so a patient-view session
//!   reaches no physician route, no other patient and no write route. Every request
//!   re-checks the link (unrevoked, unexpired); an open live socket re-checks every
//!   [`RECHECK_INTERVAL`] and closes with code [`CLOSE_ACCESS_ENDED`] when it is not.
//! - What the patient sees ([`Summary`]) is built here field by field: their name, the
//!   exercise in force and its target, this week's sessions, per-joint first/latest/best
//!   range. No notes, no physician ids, no session ids, no device data.
//! - Audited: `create_patient_view_link`, `revoke_patient_view_link` (the physician);
//!   `patient_view_open`, `patient_view_summary`, `patient_view_live` (user id = the link id).
//!
//! No rate limit on `open`: a token has 256 bits, guessing is hopeless, and a per-address
//! limit would let one patient lock out a clinic behind one NAT address.

use std::time::Duration;

use crate::error::Json;
use axum::extract::ws::{CloseFrame, WebSocketUpgrade};
use axum::extract::{FromRequestParts, Path, State};
use axum::http::request::Parts;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use telearm_exercise::clinical::QuickDash;
use telearm_exercise::{Direction, ExerciseId, Language};
use telearm_wire::{Joint, PainPhase, PainScore, Side};
use uuid::Uuid;

use crate::AppState;
use crate::auth::{CurrentUser, cookie, random_hex, token_hash};
use crate::error::{Error, Result};
use crate::patients::authorized_patient;
use crate::progress;
use crate::store::{MarkOutcome, PatientViewLink, now_ms};

/// Name of the patient-view session cookie (distinct from the physicians' cookie).
pub const COOKIE_NAME: &str = "telearm_patient_view";
/// Default lifetime of a link.
pub const DEFAULT_LINK_DAYS: i64 = 30;
/// Longest lifetime of a link.
pub const MAX_LINK_DAYS: i64 = 90;
/// Lifetime of a session opened with a link (capped at the link's expiry).
pub const SESSION_TTL: Duration = Duration::from_secs(12 * 3600);
/// How often an open live socket re-checks that its link is still valid.
pub const RECHECK_INTERVAL: Duration = Duration::from_secs(2);
/// WebSocket close code when the link was revoked or expired during the stream.
pub const CLOSE_ACCESS_ENDED: u16 = 4401;
const DAY_MS: i64 = 86_400_000;

/// A request made with a valid patient-view session.
#[derive(Debug, Clone)]
pub struct PatientViewer {
    /// The link the session was opened with (its patient is the only one visible).
    pub link: PatientViewLink,
    /// Session expiry, Unix ms.
    pub expires_at_ms: i64,
    token_hash: String,
}

impl FromRequestParts<AppState> for PatientViewer {
    type Rejection = Error;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self> {
        let token = cookie(&parts.headers, COOKIE_NAME).ok_or(Error::Unauthorized)?;
        let hash = token_hash(&token);
        let (link, expires_at_ms) = state
            .db
            .patient_view_session(&hash)
            .await?
            .ok_or(Error::Unauthorized)?;
        Ok(PatientViewer {
            link,
            expires_at_ms,
            token_hash: hash,
        })
    }
}

// ----- physician side -----

/// Body of `POST /patients/{id}/patient-view-links`.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NewLink {
    /// Lifetime in days, 1..=[`MAX_LINK_DAYS`] (default [`DEFAULT_LINK_DAYS`]).
    #[serde(default)]
    pub valid_days: Option<i64>,
}

/// Answer of `POST /patients/{id}/patient-view-links`: the token is shown this once.
#[derive(Debug, Serialize)]
pub struct CreatedLink {
    /// The stored link (no token).
    #[serde(flatten)]
    pub link: PatientViewLink,
    /// The credential: give it to the patient, it is not shown again.
    pub token: String,
    /// Path to open, relative to the server: `/#/me?link=TOKEN`.
    pub path: String,
    /// `public_url` + `path` when the server knows its public URL.
    pub url: Option<String>,
}

/// `POST /api/v1/patients/{id}/patient-view-links` (physician of the care team).
pub async fn create_link(
    State(state): State<AppState>,
    me: CurrentUser,
    Path(id): Path<Uuid>,
    Json(body): Json<NewLink>,
) -> Result<Json<CreatedLink>> {
    authorized_patient(&state, &me, id).await?;
    let days = body.valid_days.unwrap_or(DEFAULT_LINK_DAYS);
    if !(1..=MAX_LINK_DAYS).contains(&days) {
        return Err(Error::BadRequest(format!(
            "valid_days must be 1..={MAX_LINK_DAYS}"
        )));
    }
    let token = random_hex(32)?;
    let now = now_ms();
    let link = PatientViewLink {
        id: Uuid::new_v4(),
        patient_id: id,
        created_by: me.id(),
        created_at_ms: now,
        expires_at_ms: now + days * DAY_MS,
        revoked_at_ms: None,
        last_used_at_ms: None,
    };
    state
        .db
        .create_patient_view_link(&link, &token_hash(&token))
        .await?;
    state
        .db
        .audit(
            me.id(),
            "create_patient_view_link",
            Some(id),
            None,
            &link.id.to_string(),
        )
        .await?;
    let path = format!("/#/me?link={token}");
    let url = state
        .config
        .public_url
        .as_deref()
        .map(|u| format!("{}{path}", u.trim_end_matches('/')));
    Ok(Json(CreatedLink {
        link,
        token,
        path,
        url,
    }))
}

/// `GET /api/v1/patients/{id}/patient-view-links`: newest first, without tokens.
pub async fn list_links(
    State(state): State<AppState>,
    me: CurrentUser,
    Path(id): Path<Uuid>,
) -> Result<Json<Vec<PatientViewLink>>> {
    authorized_patient(&state, &me, id).await?;
    Ok(Json(state.db.patient_view_links_of(id).await?))
}

/// `POST /api/v1/patients/{id}/patient-view-links/{link_id}/revoke`.
pub async fn revoke_link(
    State(state): State<AppState>,
    me: CurrentUser,
    Path((id, link)): Path<(Uuid, Uuid)>,
) -> Result<Json<serde_json::Value>> {
    authorized_patient(&state, &me, id).await?;
    if !state.db.revoke_patient_view_link(id, link).await? {
        return Err(Error::NotFound);
    }
    state
        .db
        .audit(
            me.id(),
            "revoke_patient_view_link",
            Some(id),
            None,
            &link.to_string(),
        )
        .await?;
    Ok(Json(serde_json::json!({"revoked": link})))
}

// ----- patient side -----

/// Body of `POST /patient-view/open`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OpenLink {
    /// The token from the link.
    pub token: String,
}

/// What `open` and `me` return.
#[derive(Debug, Serialize)]
pub struct ViewerInfo {
    /// The patient's name (their own).
    pub display_name: String,
    /// When this browser session ends, Unix ms.
    pub expires_at_ms: i64,
    /// When the link itself expires, Unix ms.
    pub link_expires_at_ms: i64,
}

async fn viewer_info(state: &AppState, link: &PatientViewLink, expires: i64) -> Result<ViewerInfo> {
    let p = state
        .db
        .patient_by_id(link.patient_id)
        .await?
        .ok_or(Error::Unauthorized)?;
    Ok(ViewerInfo {
        display_name: p.display_name,
        expires_at_ms: expires,
        link_expires_at_ms: link.expires_at_ms,
    })
}

/// Message for a wrong, revoked or expired link token (the same for all three).
pub const LINK_INVALID: &str =
    "this link is not valid (mistyped, withdrawn or expired); ask your clinic for a new one";

fn link_invalid() -> Response {
    (
        StatusCode::UNAUTHORIZED,
        Json(serde_json::json!({ "error": LINK_INVALID })),
    )
        .into_response()
}

/// `POST /api/v1/patient-view/open` (no login: the link token is the credential). Wrong,
/// revoked and expired tokens all get the same 401.
pub async fn open(State(state): State<AppState>, Json(body): Json<OpenLink>) -> Result<Response> {
    let token = body.token.trim();
    if token.len() != 64 || !token.bytes().all(|b| b.is_ascii_hexdigit()) {
        return Ok(link_invalid());
    }
    let session = random_hex(32)?;
    let Some((link, expires)) = state
        .db
        .open_patient_view_session(
            &token_hash(&token.to_ascii_lowercase()),
            &token_hash(&session),
            now_ms() + SESSION_TTL.as_millis() as i64,
        )
        .await?
    else {
        return Ok(link_invalid());
    };
    state
        .db
        .audit(
            link.id,
            "patient_view_open",
            Some(link.patient_id),
            None,
            "",
        )
        .await?;
    let info = viewer_info(&state, &link, expires).await?;
    let max_age_s = ((expires - now_ms()) / 1000).max(1);
    let secure = if state.config.secure_cookies() {
        "; Secure"
    } else {
        ""
    };
    let cookie = format!(
        "{COOKIE_NAME}={session}; HttpOnly; SameSite=Strict; Path=/; Max-Age={max_age_s}{secure}"
    );
    let mut resp = Json(info).into_response();
    let v = HeaderValue::from_str(&cookie).map_err(|e| Error::Internal(e.to_string()))?;
    resp.headers_mut().insert(header::SET_COOKIE, v);
    Ok(resp)
}

/// `GET /api/v1/patient-view/me`.
pub async fn me(State(state): State<AppState>, viewer: PatientViewer) -> Result<Json<ViewerInfo>> {
    Ok(Json(
        viewer_info(&state, &viewer.link, viewer.expires_at_ms).await?,
    ))
}

/// `POST /api/v1/patient-view/logout`: ends this browser's session (the link stays valid).
pub async fn logout(State(state): State<AppState>, viewer: PatientViewer) -> Result<Response> {
    state
        .db
        .delete_patient_view_session(&viewer.token_hash)
        .await?;
    let mut resp = Json(serde_json::json!({"logged_out": true})).into_response();
    resp.headers_mut().insert(
        header::SET_COOKIE,
        HeaderValue::from_static(
            "telearm_patient_view=; HttpOnly; SameSite=Strict; Path=/; Max-Age=0",
        ),
    );
    Ok(resp)
}

/// The first exercise of the plan in force: what the live zone shows.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Exercise {
    /// Exercise.
    pub exercise: ExerciseId,
    /// Joint angle it counts.
    pub joint: Joint,
    /// Direction that counts.
    pub direction: Direction,
    /// Goal: amplitude in that direction, degrees.
    pub goal_deg: f64,
    /// Tolerance: the zone starts at `goal_deg - tolerance_deg`.
    pub tolerance_deg: f64,
}

/// One joint's progress, in the numbers the plain-words sentences need.
#[derive(Debug, Clone, Serialize)]
pub struct JointSummary {
    /// Joint.
    pub joint: Joint,
    /// Sessions counted (ended, not poor, with a completed set measuring it).
    pub sessions: usize,
    /// Range of the first counted session.
    pub first_range_deg: Option<f64>,
    /// Range of the latest counted session.
    pub latest_range_deg: Option<f64>,
    /// Largest counted range.
    pub best_range_deg: Option<f64>,
    /// Target of an older prescription in force.
    pub target: Option<(f64, f64)>,
    /// Whether the latest session reached both ends of the target.
    pub target_reached: Option<bool>,
}

/// One exercise of the plan (or with completed sets), for the patient.
#[derive(Debug, Clone, Serialize)]
pub struct ExerciseSummary {
    /// Exercise.
    pub exercise: ExerciseId,
    /// In the plan in force.
    pub prescribed: bool,
    /// Sets per session asked for.
    pub sets: Option<u32>,
    /// Repetitions per set asked for.
    pub repetitions: Option<u32>,
    /// Goal, degrees.
    pub goal_deg: Option<f64>,
    /// Tolerance, degrees.
    pub tolerance_deg: Option<f64>,
    /// Counted sessions with a completed set of it.
    pub sessions: usize,
    /// First value (best set peak of the first such session), degrees.
    pub first_deg: Option<f64>,
    /// Value of the last completed session ("last time").
    pub latest_deg: Option<f64>,
    /// Best value.
    pub best_deg: Option<f64>,
    /// latest - first.
    pub change_deg: Option<f64>,
    /// Whether last time's best set reached the goal.
    pub latest_reached_goal: Option<bool>,
    /// Repetitions in each completed set of it last time, in order.
    pub last_time_repetitions: Vec<usize>,
}

/// `GET /patient-view/summary`: everything the patient page shows, nothing more.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    /// The patient's name.
    pub display_name: String,
    /// Language of the patient's texts.
    pub language: Language,
    /// Arm of the latest session (None before the first).
    pub side: Option<Side>,
    /// First exercise of the plan in force.
    pub exercise: Option<Exercise>,
    /// Repetitions per set of that exercise.
    pub target_repetitions: Option<i64>,
    /// Sessions per week prescribed.
    pub sessions_per_week: Option<i64>,
    /// Ended sessions with a completed set started this ISO week (UTC).
    pub sessions_this_week: i64,
    /// Sessions counted.
    pub session_count: usize,
    /// Start of the last completed session, Unix ms.
    pub last_session_at_ms: Option<i64>,
    /// A session is being recorded now.
    pub live: bool,
    /// Per exercise.
    pub exercises: Vec<ExerciseSummary>,
    /// Joints measured by a completed set, in [`Joint::ALL`] order.
    pub joints: Vec<JointSummary>,
    /// The last ended session has no pain rating after it yet (the patient may give it:
    /// `POST /patient-view/pain`, which rates that session).
    pub pain_after_missing: bool,
    /// QuickDASH is due (none in the last 28 days).
    pub quickdash_due: bool,
    /// The latest QuickDASH score.
    pub quickdash_latest: Option<f64>,
}

/// `GET /api/v1/patient-view/summary`.
pub async fn summary(
    State(state): State<AppState>,
    viewer: PatientViewer,
) -> Result<Json<Summary>> {
    let pid = viewer.link.patient_id;
    let patient = state
        .db
        .patient_by_id(pid)
        .await?
        .ok_or(Error::Unauthorized)?;
    let sessions = state.db.sessions_of(pid).await?;
    let prescriptions = state.db.prescriptions_of(pid).await?;
    let prog = progress::load(&state, pid).await?;
    state
        .db
        .audit(viewer.link.id, "patient_view_summary", Some(pid), None, "")
        .await?;
    let current = prescriptions.last();
    let latest = sessions.iter().max_by_key(|s| s.started_at_ms);
    let week = progress::week_start_ms(now_ms());
    let joints = prog
        .joints
        .iter()
        .filter(|j| !j.points.is_empty())
        .map(|j| JointSummary {
            joint: j.joint,
            sessions: j.points.len(),
            first_range_deg: j.first_range_deg,
            latest_range_deg: j.latest_range_deg,
            best_range_deg: j.best_range_deg,
            target: j.target,
            target_reached: j.target_reached,
        })
        .collect();
    let exercises = prog
        .exercises
        .iter()
        .map(|e| {
            let item = current.and_then(|p| p.items.iter().find(|i| i.exercise == e.exercise));
            let last = e
                .sessions
                .last()
                .filter(|x| Some(x.session_id) == prog.latest_session_id);
            ExerciseSummary {
                exercise: e.exercise,
                prescribed: e.prescribed,
                sets: item.map(|i| i.sets),
                repetitions: item.map(|i| i.repetitions),
                goal_deg: e.goal_deg,
                tolerance_deg: e.tolerance_deg,
                sessions: e.sessions.len(),
                first_deg: e.trend.first_deg,
                latest_deg: e.trend.latest_deg,
                best_deg: e.trend.best_deg,
                change_deg: e.trend.change_deg,
                latest_reached_goal: e.latest_reached_goal,
                last_time_repetitions: last.map(|x| x.set_repetitions.clone()).unwrap_or_default(),
            }
        })
        .collect();
    let first_item = current.and_then(|p| p.items.first());
    let last_ended = sessions.iter().rev().find(|s| !s.is_live());
    Ok(Json(Summary {
        display_name: patient.display_name,
        language: patient.clinical.language,
        side: latest.map(|s| s.side),
        exercise: first_item.map(|i| {
            let p = i.exercise.exercise().primary();
            Exercise {
                exercise: i.exercise,
                joint: p.joint,
                direction: p.direction,
                goal_deg: i.goal_deg,
                tolerance_deg: i.tolerance_deg,
            }
        }),
        target_repetitions: first_item.map(|i| i64::from(i.repetitions)),
        sessions_per_week: current.map(|p| p.sessions_per_week),
        // The adherence weeks end with the current one.
        sessions_this_week: prog
            .adherence
            .weeks
            .last()
            .filter(|w| w.week_start == progress::date_string(week))
            .map_or(0, |w| w.done),
        session_count: prog.session_count,
        last_session_at_ms: prog.latest_session_at_ms,
        live: prog.live_session.is_some(),
        exercises,
        joints,
        pain_after_missing: last_ended.is_some_and(|s| s.pain_after.is_none()),
        quickdash_due: prog.quickdash_due,
        quickdash_latest: prog.quickdash.last().map(|q| q.score),
    }))
}

/// Body of `POST /api/v1/patient-view/quickdash`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct QuickDashAnswers {
    /// The 11 answers, 1 (no difficulty) to 5 (unable), `null` for an unanswered item.
    pub answers: Vec<Option<i64>>,
}

/// `POST /api/v1/patient-view/quickdash`: the patient's QuickDASH, scored by its manual.
pub async fn answer_quickdash(
    State(state): State<AppState>,
    viewer: PatientViewer,
    Json(body): Json<QuickDashAnswers>,
) -> Result<Json<serde_json::Value>> {
    let q = QuickDash::score(&body.answers).map_err(|e| Error::BadRequest(e.to_string()))?;
    let pid = viewer.link.patient_id;
    state.db.add_quickdash(pid, &q, now_ms()).await?;
    state
        .db
        .audit(
            viewer.link.id,
            "patient_view_quickdash",
            Some(pid),
            None,
            "",
        )
        .await?;
    Ok(Json(serde_json::json!({"score": q.value()})))
}

/// Body of `POST /api/v1/patient-view/pain`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PainRating {
    /// Which session (the patient's); default: their last ended session. The patient view
    /// never shows session ids, so it rates the last one.
    #[serde(default)]
    pub session_id: Option<Uuid>,
    /// Before or after.
    pub phase: PainPhase,
    /// 0 to 10.
    pub score: PainScore,
}

/// `POST /api/v1/patient-view/pain`: a pain rating the agent did not ask for (400 when
/// there is no ended session to rate).
pub async fn rate_pain(
    State(state): State<AppState>,
    viewer: PatientViewer,
    Json(body): Json<PainRating>,
) -> Result<Json<serde_json::Value>> {
    let pid = viewer.link.patient_id;
    let session = match body.session_id {
        Some(id) => state.db.session(id).await?.filter(|s| s.patient_id == pid),
        None => state
            .db
            .sessions_of(pid)
            .await?
            .into_iter()
            .rev()
            .find(|s| !s.is_live()),
    }
    .ok_or_else(|| Error::BadRequest("there is no finished session to rate yet".into()))?;
    match state
        .db
        .set_pain(session.id, body.phase, i64::from(body.score.value()))
        .await?
    {
        MarkOutcome::Stored | MarkOutcome::Duplicate => {}
        MarkOutcome::Conflict => {
            return Err(Error::BadRequest(format!(
                "pain {} this session is already recorded",
                body.phase.name()
            )));
        }
        MarkOutcome::NotYours => return Err(Error::NotFound),
    }
    Ok(Json(serde_json::json!({"stored": true})))
}

/// Body of `POST /api/v1/patient-view/language`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LanguageChoice {
    /// `"en"` or `"es"`.
    pub language: Language,
}

/// `POST /api/v1/patient-view/language`: the patient changes their language.
pub async fn set_language(
    State(state): State<AppState>,
    viewer: PatientViewer,
    Json(body): Json<LanguageChoice>,
) -> Result<Json<serde_json::Value>> {
    state
        .db
        .set_language(viewer.link.patient_id, body.language)
        .await?;
    Ok(Json(serde_json::json!({"language": body.language})))
}

/// `GET /api/v1/patient-view/live` (WebSocket): the link's patient's live stream, the same
/// messages as the physicians' `/patients/{id}/live`. Cross-origin upgrades are refused.
pub async fn live_ws(
    State(state): State<AppState>,
    viewer: PatientViewer,
    headers: HeaderMap,
    ws: WebSocketUpgrade,
) -> Result<Response> {
    crate::live::refuse_cross_origin(&headers)?;
    let pid = viewer.link.patient_id;
    state
        .db
        .audit(viewer.link.id, "patient_view_live", Some(pid), None, "")
        .await?;
    let mut live = state.live.subscribe(pid);
    live.ready(crate::live::READY_WAIT).await;
    let first = crate::live::catch_up(&state.db, pid).await;
    let token = state.connections.clone();
    let shutdown = state.shutdown.clone();
    let db = state.db.clone();
    let session_hash = viewer.token_hash;
    // A revoked or expired link stops the stream within RECHECK_INTERVAL.
    let recheck = crate::live::Recheck {
        every: RECHECK_INTERVAL,
        check: Box::new(move || {
            let db = db.clone();
            let hash = session_hash.clone();
            Box::pin(async move {
                if matches!(db.patient_view_session(&hash).await, Ok(Some(_))) {
                    None
                } else {
                    Some(CloseFrame {
                        code: CLOSE_ACCESS_ENDED,
                        reason:
                            "patient-view link revoked or expired; ask the clinic for a new link"
                                .into(),
                    })
                }
            })
        }),
    };
    Ok(ws.on_upgrade(move |socket| async move {
        crate::live::forward(socket, first, live, shutdown, Some(recheck)).await;
        drop(token);
    }))
}
