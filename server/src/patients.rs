//! Patients, care teams, prescriptions, pairing codes and devices.

use crate::error::Json;
use axum::extract::{Path, State};
use serde::{Deserialize, Serialize};
use telearm_wire::{PairRequest, PairResponse, PairingCode};
use uuid::Uuid;

use crate::AppState;
use crate::auth::{CurrentUser, random_hex, token_hash};
use crate::error::{Error, Result};
use crate::store::{Device, JointTarget, Patient, Prescription, now_ms};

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

/// Body of `POST /api/v1/patients/{id}/prescriptions`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NewPrescription {
    /// Exercise names.
    pub exercises: Vec<String>,
    /// Repetitions per session.
    pub target_repetitions: i64,
    /// Sessions per week (1..=21).
    pub sessions_per_week: i64,
    /// Target range per joint.
    #[serde(default)]
    pub targets: Vec<JointTarget>,
}

/// `POST /api/v1/patients/{id}/prescriptions`: replaces the prescription from now on.
pub async fn create_prescription(
    State(state): State<AppState>,
    me: CurrentUser,
    Path(id): Path<Uuid>,
    Json(body): Json<NewPrescription>,
) -> Result<Json<Prescription>> {
    authorized_patient(&state, &me, id).await?;
    if !(1..=21).contains(&body.sessions_per_week) {
        return Err(Error::BadRequest("sessions_per_week must be 1..=21".into()));
    }
    if !(0..=1000).contains(&body.target_repetitions) {
        return Err(Error::BadRequest(
            "target_repetitions must be 0..=1000".into(),
        ));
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
    let p = Prescription {
        id: Uuid::new_v4(),
        patient_id: id,
        created_by: me.id(),
        created_at_ms: now_ms(),
        exercises: body.exercises,
        target_repetitions: body.target_repetitions,
        sessions_per_week: body.sessions_per_week,
        targets: body.targets,
    };
    state.db.create_prescription(&p).await?;
    Ok(Json(p))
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
