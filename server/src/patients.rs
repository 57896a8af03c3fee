//! Patients, their clinical context and notes, care teams, prescriptions (plans), pairing
//! codes and devices.

use crate::error::Json;
use axum::extract::{Path, State};
use serde::{Deserialize, Serialize};
use telearm_wire::{DevicePlan, PairRequest, PairResponse, PairingCode};
use uuid::Uuid;

use crate::AppState;
use crate::auth::{CurrentUser, bearer_device, random_hex, token_hash};
use crate::error::{Error, Result};
use crate::store::{
    ClinicalContext, Device, JointTarget, Note, Patient, PlanItem, Prescription, now_ms,
};
use telearm_exercise::Language;
use telearm_exercise::catalogue::from_legacy_name;

/// The patient if the current physician cares for them, else 404 (the existence of other
/// physicians' patients is never revealed).
pub async fn authorized_patient(state: &AppState, me: &CurrentUser, id: Uuid) -> Result<Patient> {
    state
        .db
        .patient_of(me.id(), id)
        .await?
        .ok_or(Error::NotFound)
}

/// `GET /api/v1/patients`.
pub async fn list_patients(
    State(state): State<AppState>,
    me: CurrentUser,
) -> Result<Json<Vec<Patient>>> {
    Ok(Json(state.db.patients_of(me.id()).await?))
}

/// Body of `POST /api/v1/patients`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NewPatient {
    /// Name shown to physicians (1..=200 bytes).
    pub display_name: String,
    /// Optional year of birth.
    pub birth_year: Option<i64>,
    /// Optional notes.
    #[serde(default)]
    pub notes: String,
}

/// `POST /api/v1/patients`: the creator joins the care team.
pub async fn create_patient(
    State(state): State<AppState>,
    me: CurrentUser,
    Json(body): Json<NewPatient>,
) -> Result<Json<Patient>> {
    let name = body.display_name.trim();
    if name.is_empty() || name.len() > 200 {
        return Err(Error::BadRequest(
            "display_name must be 1..=200 bytes".into(),
        ));
    }
    if let Some(y) = body.birth_year
        && !(1900..=2100).contains(&y)
    {
        return Err(Error::BadRequest("birth_year must be 1900..=2100".into()));
    }
    let p = state
        .db
        .create_patient(me.id(), name, body.birth_year, &body.notes)
        .await?;
    Ok(Json(p))
}

/// `GET /api/v1/patients/{id}`.
pub async fn get_patient(
    State(state): State<AppState>,
    me: CurrentUser,
    Path(id): Path<Uuid>,
) -> Result<Json<Patient>> {
    let p = authorized_patient(&state, &me, id).await?;
    state
        .db
        .audit(me.id(), "view_patient", Some(id), None, "")
        .await?;
    Ok(Json(p))
}

/// Body of `POST /api/v1/patients/{id}/care-team`.
#[derive(Debug, Deserialize)]
pub struct AddPhysician {
    /// User name of the physician to add.
    pub username: String,
}

/// `POST /api/v1/patients/{id}/care-team`: share a patient with another physician.
pub async fn add_physician(
    State(state): State<AppState>,
    me: CurrentUser,
    Path(id): Path<Uuid>,
    Json(body): Json<AddPhysician>,
) -> Result<Json<serde_json::Value>> {
    authorized_patient(&state, &me, id).await?;
    let other = state
        .db
        .user_by_username(&body.username)
        .await?
        .ok_or_else(|| Error::BadRequest("no such physician".into()))?;
    state.db.add_to_care_team(id, other.id).await?;
    Ok(Json(serde_json::json!({"added": other.username})))
}

/// Answer of `POST /api/v1/patients/{id}/pairing-codes`.
#[derive(Debug, Serialize)]
pub struct PairingCodeResponse {
    /// Show this to the patient (format XXXX-XXXX).
    pub code: String,
    /// Expiry, Unix ms.
    pub expires_at_ms: i64,
}

/// `POST /api/v1/patients/{id}/pairing-codes`: a one-time code for the agent.
pub async fn create_pairing_code(
    State(state): State<AppState>,
    me: CurrentUser,
    Path(id): Path<Uuid>,
) -> Result<Json<PairingCodeResponse>> {
    authorized_patient(&state, &me, id).await?;
    let mut bytes = [0u8; telearm_wire::PAIRING_CODE_LEN];
    getrandom::fill(&mut bytes).map_err(|e| Error::Internal(format!("OS random: {e}")))?;
    let code = PairingCode::from_random(bytes);
    let expires = now_ms() + state.config.pairing_ttl.as_millis() as i64;
    state
        .db
        .create_pairing_code(&token_hash(code.as_canonical()), id, me.id(), expires)
        .await?;
    Ok(Json(PairingCodeResponse {
        code: code.to_string(),
        expires_at_ms: expires,
    }))
}

/// `POST /api/v1/pair` (no login: the code is the credential). Wrong, used and expired
/// codes all get the same 400.
pub async fn pair_device(
    State(state): State<AppState>,
    Json(req): Json<PairRequest>,
) -> Result<Json<PairResponse>> {
    let name = req.device_name.trim();
    if name.is_empty() || name.len() > 64 {
        return Err(Error::BadRequest("device_name must be 1..=64 bytes".into()));
    }
    let token = random_hex(32)?;
    let dev = state
        .db
        .redeem_pairing_code(&token_hash(req.code.as_canonical()), name, &token_hash(&token))
        .await?
        .ok_or_else(|| {
            Error::BadRequest(
                "pairing code not valid (wrong, already used or expired); ask the physician for a new one"
                    .into(),
            )
        })?;
    tracing::info!(device = %dev.id, patient = %dev.patient_id, "device paired");
    Ok(Json(PairResponse {
        device_id: dev.id,
        patient_id: dev.patient_id,
        device_token: token,
    }))
}

/// `GET /api/v1/device/plan` (the agent, `Authorization: Bearer <device token>`): the plan
/// in force for the device's patient, `null` before the first prescription. 401 for a
/// missing, unknown or revoked token.
pub async fn device_plan(
    State(state): State<AppState>,
    headers: axum::http::HeaderMap,
) -> Result<Json<Option<DevicePlan>>> {
    let device = bearer_device(&state, &headers).await?;
    let plan = state
        .db
        .prescriptions_of(device.patient_id)
        .await?
        .pop()
        .map(|p| DevicePlan {
            prescription_id: p.id,
            created_at_ms: p.created_at_ms,
            sessions_per_week: p.sessions_per_week,
            items: p.items,
        });
    Ok(Json(plan))
}

/// The patient's language, as `GET` and `POST /api/v1/device/language` carry it.
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeviceLanguage {
    /// `"en"` or `"es"`.
    pub language: Language,
}

/// `GET /api/v1/device/language` (the agent, bearer token): the language the patient's
/// texts are in (set by the physician in the clinical context, or by the patient), so the
/// patient's app follows the physician's choice. 401 for a missing or revoked token.
pub async fn device_language(
    State(state): State<AppState>,
    headers: axum::http::HeaderMap,
) -> Result<Json<DeviceLanguage>> {
    let device = bearer_device(&state, &headers).await?;
    let patient = state
        .db
        .patient_by_id(device.patient_id)
        .await?
        .ok_or(Error::DeviceUnauthorized)?;
    Ok(Json(DeviceLanguage {
        language: patient.clinical.language,
    }))
}

/// `POST /api/v1/device/language` `{"language":"en"|"es"}` (the agent, bearer token): the
/// patient chose another language in their app; the patient view and the physician's
/// pages show it from now on. The body is read after the token, so a stranger learns
/// nothing from a 400.
pub async fn set_device_language(
    State(state): State<AppState>,
    headers: axum::http::HeaderMap,
    body: axum::body::Bytes,
) -> Result<Json<DeviceLanguage>> {
    let device = bearer_device(&state, &headers).await?;
    let choice: DeviceLanguage = serde_json::from_slice(&body).map_err(|e| {
        Error::BadRequest(format!(
            "the body must be {{\"language\": \"en\"}} or {{\"language\": \"es\"}}: {e}"
        ))
    })?;
    state
        .db
        .set_language(device.patient_id, choice.language)
        .await?;
    tracing::info!(device = %device.id, language = choice.language.code(), "patient language set by the app");
    Ok(Json(choice))
}

/// `GET /api/v1/patients/{id}/devices`.
pub async fn list_devices(
    State(state): State<AppState>,
    me: CurrentUser,
    Path(id): Path<Uuid>,
) -> Result<Json<Vec<Device>>> {
    authorized_patient(&state, &me, id).await?;
    Ok(Json(state.db.devices_of(id).await?))
}

/// `POST /api/v1/patients/{id}/devices/{device}/revoke`.
pub async fn revoke_device(
    State(state): State<AppState>,
    me: CurrentUser,
    Path((id, device)): Path<(Uuid, Uuid)>,
) -> Result<Json<serde_json::Value>> {
    authorized_patient(&state, &me, id).await?;
    if !state.db.revoke_device(id, device).await? {
        return Err(Error::NotFound);
    }
    Ok(Json(serde_json::json!({"revoked": device})))
}

/// Body of `POST /api/v1/patients/{id}/prescriptions`: a plan (`items`), or the older
/// form (`exercises`, `target_repetitions`, `targets`), which becomes a plan of one set per
/// exercise.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NewPrescription {
    /// The plan, in order.
    #[serde(default)]
    pub items: Option<Vec<PlanItem>>,
    /// First day (YYYY-MM-DD); default today.
    #[serde(default)]
    pub start_date: Option<String>,
    /// Sessions per week (1..=21).
    pub sessions_per_week: i64,
    /// Older form: exercise names.
    #[serde(default)]
    pub exercises: Option<Vec<String>>,
    /// Older form: repetitions per session.
    #[serde(default)]
    pub target_repetitions: Option<i64>,
    /// Older form: target range per joint.
    #[serde(default)]
    pub targets: Vec<JointTarget>,
}

/// Whether `s` is a calendar date written YYYY-MM-DD.
fn is_date(s: &str) -> bool {
    let b = s.as_bytes();
    let digits = |r: std::ops::Range<usize>| b[r].iter().all(u8::is_ascii_digit);
    if b.len() != 10
        || b[4] != b'-'
        || b[7] != b'-'
        || !digits(0..4)
        || !digits(5..7)
        || !digits(8..10)
    {
        return false;
    }
    let m: u32 = s[5..7].parse().unwrap_or(0);
    let d: u32 = s[8..10].parse().unwrap_or(0);
    (1..=12).contains(&m) && (1..=31).contains(&d)
}

/// `POST /api/v1/patients/{id}/prescriptions`: a new version of the plan, in force from now.
pub async fn create_prescription(
    State(state): State<AppState>,
    me: CurrentUser,
    Path(id): Path<Uuid>,
    Json(body): Json<NewPrescription>,
) -> Result<Json<Prescription>> {
    let patient = authorized_patient(&state, &me, id).await?;
    if !(1..=21).contains(&body.sessions_per_week) {
        return Err(Error::BadRequest("sessions_per_week must be 1..=21".into()));
    }
    if let Some(d) = &body.start_date
        && !is_date(d)
    {
        return Err(Error::BadRequest(format!(
            "start_date {d:?} is not a date written YYYY-MM-DD"
        )));
    }
    for t in &body.targets {
        if !(t.min_deg.is_finite() && t.max_deg.is_finite() && t.min_deg < t.max_deg) {
            return Err(Error::BadRequest(format!(
                "target for {} needs finite min_deg < max_deg",
                t.joint
            )));
        }
    }
    let mut joints: Vec<_> = body.targets.iter().map(|t| t.joint).collect();
    joints.sort();
    joints.dedup();
    if joints.len() != body.targets.len() {
        return Err(Error::BadRequest("one target per joint".into()));
    }
    let items = match (body.items, &body.exercises) {
        (Some(_), Some(_)) => {
            return Err(Error::BadRequest(
                "give either items (a plan) or exercises (the older form), not both".into(),
            ));
        }
        (Some(items), None) => items,
        (None, Some(names)) => {
            let reps = body.target_repetitions.unwrap_or(10);
            if !(0..=1000).contains(&reps) {
                return Err(Error::BadRequest(
                    "target_repetitions must be 0..=1000".into(),
                ));
            }
            let side = patient.clinical.affected_side.unwrap_or_default();
            names
                .iter()
                .map(|name| {
                    let ex = from_legacy_name(name).ok_or_else(|| {
                        Error::BadRequest(format!(
                            "unknown exercise {name:?}; GET /api/v1/exercises lists them"
                        ))
                    })?;
                    let def = ex.exercise();
                    let goal = body
                        .targets
                        .iter()
                        .find(|t| t.joint == def.primary().joint)
                        .map_or(def.default_goal_deg, |t| t.max_deg.clamp(1.0, 360.0));
                    Ok(PlanItem {
                        exercise: ex,
                        side,
                        sets: 1,
                        repetitions: reps.clamp(1, 100) as u32,
                        goal_deg: goal,
                        tolerance_deg: def.default_tolerance_deg,
                        hold_s: None,
                        rest_s: 30.0,
                        trunk_threshold_deg: None,
                    })
                })
                .collect::<Result<Vec<_>>>()?
        }
        (None, None) => {
            return Err(Error::BadRequest(
                "a prescription needs items: [{exercise, side, sets, repetitions, goal_deg, tolerance_deg, rest_s}]".into(),
            ));
        }
    };
    if items.is_empty() || items.len() > 30 {
        return Err(Error::BadRequest("a plan has 1 to 30 items".into()));
    }
    if let Some(problem) = items.iter().find_map(PlanItem::problem) {
        return Err(Error::BadRequest(problem));
    }
    let p = Prescription {
        id: Uuid::new_v4(),
        patient_id: id,
        created_by: me.id(),
        created_at_ms: now_ms(),
        start_date: body.start_date,
        exercises: items.iter().map(|i| i.exercise.name().to_owned()).collect(),
        target_repetitions: items.first().map_or(0, |i| i64::from(i.repetitions)),
        sessions_per_week: body.sessions_per_week,
        targets: body.targets,
        items,
    };
    state.db.create_prescription(&p).await?;
    Ok(Json(p))
}

/// `POST /api/v1/patients/{id}/clinical`: diagnosis, ICD-10 code, affected and dominant
/// side, language.
pub async fn set_clinical(
    State(state): State<AppState>,
    me: CurrentUser,
    Path(id): Path<Uuid>,
    Json(body): Json<ClinicalContext>,
) -> Result<Json<Patient>> {
    authorized_patient(&state, &me, id).await?;
    if body.diagnosis.len() > 500 {
        return Err(Error::BadRequest(
            "diagnosis: at most 500 characters".into(),
        ));
    }
    if let Some(code) = &body.icd10 {
        // ICD-10: a letter, two digits, optionally a dot and 1-4 more characters (I63.9).
        let b = code.as_bytes();
        let ok = b.len() >= 3
            && b.len() <= 8
            && b[0].is_ascii_uppercase()
            && b[1].is_ascii_digit()
            && b[2].is_ascii_alphanumeric()
            && (b.len() == 3
                || (b[3] == b'.' && b.len() > 4 && b[4..].iter().all(u8::is_ascii_alphanumeric)));
        if !ok {
            return Err(Error::BadRequest(format!(
                "icd10 {code:?} is not an ICD-10 code like I63.9 or S42.2"
            )));
        }
    }
    state.db.set_clinical_context(id, &body).await?;
    state
        .db
        .audit(me.id(), "edit_clinical_context", Some(id), None, "")
        .await?;
    let p = state
        .db
        .patient_of(me.id(), id)
        .await?
        .ok_or(Error::NotFound)?;
    Ok(Json(p))
}

/// Body of `POST /api/v1/patients/{id}/notes`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NewNote {
    /// The note (1..=5000 characters).
    pub body: String,
}

/// `GET /api/v1/patients/{id}/notes`: newest first.
pub async fn list_notes(
    State(state): State<AppState>,
    me: CurrentUser,
    Path(id): Path<Uuid>,
) -> Result<Json<Vec<Note>>> {
    authorized_patient(&state, &me, id).await?;
    Ok(Json(state.db.notes_of(id).await?))
}

/// `POST /api/v1/patients/{id}/notes`: a dated note signed by the current physician.
pub async fn add_note(
    State(state): State<AppState>,
    me: CurrentUser,
    Path(id): Path<Uuid>,
    Json(body): Json<NewNote>,
) -> Result<Json<Vec<Note>>> {
    authorized_patient(&state, &me, id).await?;
    let text = body.body.trim();
    if text.is_empty() || text.chars().count() > 5000 {
        return Err(Error::BadRequest("a note has 1 to 5000 characters".into()));
    }
    state.db.add_note(id, me.id(), text).await?;
    state
        .db
        .audit(me.id(), "add_note", Some(id), None, "")
        .await?;
    Ok(Json(state.db.notes_of(id).await?))
}

/// `GET /api/v1/patients/{id}/prescriptions` (oldest first; the last is in force).
pub async fn list_prescriptions(
    State(state): State<AppState>,
    me: CurrentUser,
    Path(id): Path<Uuid>,
) -> Result<Json<Vec<Prescription>>> {
    authorized_patient(&state, &me, id).await?;
    Ok(Json(state.db.prescriptions_of(id).await?))
}
