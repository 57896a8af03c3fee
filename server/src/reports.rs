//! Exports: session stream CSV, ROM summary CSV, FHIR R4 Observation bundle.
//!
//! FHIR coding: every Observation carries a local code from the code system
//! [`LOCAL_CODE_SYSTEM`] (code = the joint name, e.g. `elbow_flexion`: "active range of
//! motion of this signed joint angle over one session, 2nd to 98th percentile"). A LOINC
//! code is added only where one was verified for the movement: LOINC 41387-2 "Shoulder
//! External rotation Active Range of Motion Quantitative" on the external-rotation
//! component of `shoulder_rotation`. Other movements have side-specific or generic LOINC
//! codes that were not verified when this was written; they are left to the local code
//! rather than guessed (see docs/api.md).

use std::fmt::Write as _;

use axum::extract::{Path, State};
use axum::http::{HeaderValue, header};
use axum::response::{IntoResponse, Response};
use serde_json::{Value, json};
use telearm_wire::{Joint, Segment};
use uuid::Uuid;

use crate::AppState;
use crate::auth::CurrentUser;
use crate::error::{Error, Result};
use crate::patients::authorized_patient;
use crate::progress::date_string;
use crate::rom::SessionRom;
use crate::sessions::{authorized_session, session_rom};
use crate::store::SessionRow;

/// Code system of the local ROM codes.
pub const LOCAL_CODE_SYSTEM: &str = "https://telearm.invalid/fhir/CodeSystem/rom";

fn csv_response(body: String, filename: &str) -> Result<Response> {
    let mut resp = body.into_response();
    let h = resp.headers_mut();
    h.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("text/csv; charset=utf-8"),
    );
    let disp = HeaderValue::from_str(&format!("attachment; filename=\"{filename}\""))
        .map_err(|e| Error::Internal(e.to_string()))?;
    h.insert(header::CONTENT_DISPOSITION, disp);
    Ok(resp)
}

/// Header of the stream CSV.
pub fn stream_csv_header() -> String {
    let mut h = String::from("t_s");
    for j in Joint::ALL {
        let _ = write!(h, ",{j}");
    }
    for s in Segment::ALL {
        for c in ["qw", "qx", "qy", "qz"] {
            let _ = write!(h, ",{}_{c}", s.name());
        }
    }
    h
}

/// `GET /api/v1/sessions/{id}/stream.csv`: t in seconds since session start, angles in
/// degrees (0.01 precision, as stored), quaternions with 5 decimals.
pub async fn session_stream_csv(
    State(state): State<AppState>,
    me: CurrentUser,
    Path(id): Path<Uuid>,
) -> Result<Response> {
    let s = authorized_session(&state, &me, id).await?;
    state
        .db
        .audit(
            me.id(),
            "export_stream_csv",
            Some(s.patient_id),
            Some(id),
            "",
        )
        .await?;
    let samples = state.db.samples(id).await?;
    let mut out = String::with_capacity(samples.len() * 160 + 256);
    out.push_str(&stream_csv_header());
    out.push('\n');
    for x in &samples {
        let _ = write!(out, "{:.6}", x.t_us as f64 / 1e6);
        for a in x.angles_deg {
            let _ = write!(out, ",{a:.2}");
        }
        for q in x.orientations {
            for c in q {
                let _ = write!(out, ",{c:.5}");
            }
        }
        out.push('\n');
    }
    csv_response(out, &format!("session-{id}.csv"))
}

/// Header of the ROM CSV.
pub const ROM_CSV_HEADER: &str = "session_id,started_at,exercise,side,joint,min_deg,max_deg,range_deg,repetitions,time_in_target_s,quality";

fn rom_rows(out: &mut String, s: &SessionRow, r: &SessionRom) {
    for j in &r.joints {
        let tit = j
            .time_in_target_s
            .map(|t| format!("{t:.2}"))
            .unwrap_or_default();
        let _ = writeln!(
            out,
            "{},{},{},{},{},{:.2},{:.2},{:.2},{},{},{}",
            s.id,
            date_string(s.started_at_ms),
            csv_field(&s.exercise),
            s.side,
            j.joint,
            j.min_deg,
            j.max_deg,
            j.range_deg,
            j.repetitions,
            tit,
            serde_json::to_value(r.quality.flag)
                .ok()
                .and_then(|v| v.as_str().map(str::to_owned))
                .unwrap_or_default()
        );
    }
}

/// Quotes a CSV field when needed and defuses spreadsheet formulas.
fn csv_field(s: &str) -> String {
    let s = if s.starts_with(['=', '+', '-', '@']) {
        format!("'{s}")
    } else {
        s.to_owned()
    };
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s
    }
}

/// `GET /api/v1/sessions/{id}/rom.csv`.
pub async fn session_rom_csv(
    State(state): State<AppState>,
    me: CurrentUser,
    Path(id): Path<Uuid>,
) -> Result<Response> {
    let s = authorized_session(&state, &me, id).await?;
    state
        .db
        .audit(me.id(), "export_rom_csv", Some(s.patient_id), Some(id), "")
        .await?;
    let r = session_rom(&state.db, &s).await?;
    let mut out = format!("{ROM_CSV_HEADER}\n");
    rom_rows(&mut out, &s, &r);
    csv_response(out, &format!("session-{id}-rom.csv"))
}

/// `GET /api/v1/patients/{id}/rom.csv`: all sessions.
pub async fn patient_rom_csv(
    State(state): State<AppState>,
    me: CurrentUser,
    Path(id): Path<Uuid>,
) -> Result<Response> {
    authorized_patient(&state, &me, id).await?;
    state
        .db
        .audit(me.id(), "export_rom_csv", Some(id), None, "all sessions")
        .await?;
    let mut out = format!("{ROM_CSV_HEADER}\n");
    for s in state.db.sessions_of(id).await? {
        let r = session_rom(&state.db, &s).await?;
        rom_rows(&mut out, &s, &r);
    }
    csv_response(out, &format!("patient-{id}-rom.csv"))
}

fn iso_datetime(ms: i64) -> String {
    let secs = ms.rem_euclid(86_400_000) / 1000;
    format!(
        "{}T{:02}:{:02}:{:02}Z",
        date_string(ms),
        secs / 3600,
        secs / 60 % 60,
        secs % 60
    )
}

fn deg(v: f64) -> Value {
    json!({
        "value": (v * 100.0).round() / 100.0,
        "unit": "deg",
        "system": "http://unitsofmeasure.org",
        "code": "deg"
    })
}

/// FHIR Observations of one session (one per joint).
pub fn fhir_observations(s: &SessionRow, r: &SessionRom) -> Vec<Value> {
    r.joints
        .iter()
        .map(|j| {
            let mut components = vec![
                json!({
                    "code": {"coding": [{"system": LOCAL_CODE_SYSTEM, "code": format!("{}.min", j.joint), "display": "minimum (2nd percentile)"}]},
                    "valueQuantity": deg(j.min_deg)
                }),
                json!({
                    "code": {"coding": [{"system": LOCAL_CODE_SYSTEM, "code": format!("{}.max", j.joint), "display": "maximum (98th percentile)"}]},
                    "valueQuantity": deg(j.max_deg)
                }),
            ];
            if j.joint == Joint::ShoulderRotation {
                components.push(json!({
                    "code": {"coding": [{"system": "http://loinc.org", "code": "41387-2", "display": "Shoulder External rotation Active Range of Motion Quantitative"}]},
                    "valueQuantity": deg((-j.min_deg).max(0.0))
                }));
            }
            json!({
                "resourceType": "Observation",
                "id": format!("{}-{}", s.id, j.joint),
                "status": "final",
                "category": [{"coding": [{"system": "http://terminology.hl7.org/CodeSystem/observation-category", "code": "exam", "display": "Exam"}]}],
                "code": {
                    "coding": [{"system": LOCAL_CODE_SYSTEM, "code": j.joint.name(), "display": format!("{} active range of motion", j.joint)}],
                    "text": format!("{} range of motion ({} side, exercise {})", j.joint, s.side, s.exercise)
                },
                "subject": {"reference": format!("Patient/{}", s.patient_id)},
                "effectivePeriod": {
                    "start": iso_datetime(s.started_at_ms),
                    "end": iso_datetime(s.ended_at_ms.unwrap_or(s.started_at_ms + (r.duration_s * 1000.0) as i64))
                },
                "device": {"reference": format!("Device/{}", s.device_id)},
                "valueQuantity": deg(j.range_deg),
                "component": components,
                "note": [{"text": format!("repetitions: {}; data quality: {:?}", j.repetitions, r.quality.flag)}]
            })
        })
        .collect()
}

/// `GET /api/v1/patients/{id}/fhir`: a `collection` Bundle of all sessions' ROM.
pub async fn patient_fhir_bundle(
    State(state): State<AppState>,
    me: CurrentUser,
    Path(id): Path<Uuid>,
) -> Result<Response> {
    authorized_patient(&state, &me, id).await?;
    state
        .db
        .audit(me.id(), "export_fhir", Some(id), None, "")
        .await?;
    let mut entries = Vec::new();
    for s in state.db.sessions_of(id).await? {
        let r = session_rom(&state.db, &s).await?;
        for o in fhir_observations(&s, &r) {
            let full = format!("urn:uuid:{}", Uuid::new_v4());
            entries.push(json!({"fullUrl": full, "resource": o}));
        }
    }
    let bundle = json!({
        "resourceType": "Bundle",
        "type": "collection",
        "timestamp": iso_datetime(crate::store::now_ms()),
        "entry": entries
    });
    let mut resp = axum::Json(bundle).into_response();
    resp.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/fhir+json"),
    );
    Ok(resp)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_header_has_t_7_angles_16_quaternion_columns() {
        let h = stream_csv_header();
        assert_eq!(h.split(',').count(), 1 + 7 + 16);
        assert!(h.starts_with("t_s,shoulder_flexion,"));
        assert!(h.ends_with(",hand_qx,hand_qy,hand_qz"));
    }

    #[test]
    fn csv_fields_are_quoted_and_defused() {
        assert_eq!(csv_field("plain"), "plain");
        assert_eq!(csv_field("a,b"), "\"a,b\"");
        assert_eq!(csv_field("=HYPERLINK()"), "'=HYPERLINK()");
    }

    #[test]
    fn iso_datetime_known() {
        assert_eq!(iso_datetime(0), "1970-01-01T00:00:00Z");
        assert_eq!(iso_datetime(86_399_000), "1970-01-01T23:59:59Z");
    }
}
