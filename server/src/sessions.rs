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
use crate::results::session_rom;
use crate::rom::SessionRom;
use crate::store::SessionRow;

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
