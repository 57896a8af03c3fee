//! Exports: session stream CSV, ROM summary CSV, FHIR R4 Observation bundle.
//!
//! Exports speak of sets: the ROM CSV has one row per set and measured joint angle; the
//! FHIR Bundle holds the Patient, their Devices, one Observation per completed set and
//! measured joint angle (a set of a live session: `preliminary`; a session without samples:
//! nothing), pain before/after (LOINC 72514-3, "Pain severity - 0-10 verbal numeric rating
//! \[Score\] - Reported"), one movement-quality Observation per such set (SPARC, log
//! dimensionless jerk, movement units, peak speed, trunk peaks and compensated repetitions as
//! components, local codes of [`QUALITY_CODE_SYSTEM`]) and QuickDASH scores. A joint angle no set measured is exported
//! nowhere.
//!
//! FHIR coding: every ROM Observation carries a local code from [`LOCAL_CODE_SYSTEM`]
//! (code = the joint name, e.g. `elbow_flexion`: "active range of motion of this signed
//! joint angle within one set, 2nd to 98th percentile"). A LOINC code is added only where
//! one was verified: 41387-2 "Shoulder External rotation Active Range of Motion
//! Quantitative" on the external-rotation component of `shoulder_rotation`, 41299-9
//! "Shoulder - left Abduction Active Range of Motion Quantitative" on left-arm shoulder
//! abduction. Other movements and sides, and QuickDASH, are left to the local code rather
//! than guessed (docs/api.md). Ids match FHIR's `[A-Za-z0-9\-.]{1,64}`.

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
use crate::results::session_rom;
use crate::rom::SessionRom;
use crate::sessions::authorized_session;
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

/// Header of the ROM CSV: one row per set and measured joint angle.
/// The movement-quality columns (the set's summary, telearm-exercise `quality`: medians over
/// its repetitions, the trunk's largest-magnitude angles, the repetitions flagged for trunk
/// compensation and the threshold) come last, so that readers of the older columns keep
/// their positions; they are empty for a set without repetitions (or without thorax data,
/// for the trunk ones).
pub const ROM_CSV_HEADER: &str = "session_id,started_at,session_status,set_index,exercise,side,set_number,planned_sets,set_status,repetitions,planned_repetitions,peak_deg,goal_deg,tolerance_deg,goal_reached,joint,direction,min_deg,max_deg,range_deg,quality,median_sparc,median_ldlj,median_movement_units,median_peak_velocity_deg_s,peak_trunk_flexion_deg,peak_trunk_lateral_deg,peak_trunk_axial_deg,compensated_repetitions,trunk_threshold_deg";

fn opt<T: std::fmt::Display>(v: Option<T>) -> String {
    v.map(|v| v.to_string()).unwrap_or_default()
}

/// A fixed-point column, empty when absent.
fn fixed(v: Option<f64>, decimals: usize) -> String {
    v.map(|v| format!("{v:.decimals$}")).unwrap_or_default()
}

/// The movement-quality columns of a set (after `quality` in [`ROM_CSV_HEADER`]).
fn movement_columns(set: &crate::rom::SetResult) -> String {
    let q = &set.movement.summary;
    let has_trunk = set.movement.repetitions.iter().any(|r| r.trunk.is_some());
    format!(
        "{},{},{},{},{},{},{},{},{}",
        fixed(q.median_sparc, 3),
        fixed(q.median_ldlj, 3),
        fixed(q.median_movement_units, 1),
        fixed(q.median_peak_velocity_deg_s, 1),
        fixed(q.peak_trunk_flexion_deg, 1),
        fixed(q.peak_trunk_lateral_deg, 1),
        fixed(q.peak_trunk_axial_deg, 1),
        if has_trunk {
            q.compensation_count.to_string()
        } else {
            String::new()
        },
        format_args!("{:.1}", q.trunk_threshold_deg),
    )
}

fn rom_rows(out: &mut String, s: &SessionRow, r: &SessionRom) {
    let quality = serde_json::to_value(r.quality.flag)
        .ok()
        .and_then(|v| v.as_str().map(str::to_owned))
        .unwrap_or_default();
    for set in &r.sets {
        let a = &set.analysis;
        for m in &a.measures {
            let _ = writeln!(
                out,
                "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{:.2},{:.2},{:.2},{},{}",
                s.id,
                date_string(s.started_at_ms),
                if s.is_live() { "live" } else { "ended" },
                set.set_index,
                set.exercise,
                set.side,
                opt(set.set_number),
                opt(set.planned_sets),
                if set.completed {
                    "completed"
                } else {
                    "not_completed"
                },
                set.repetition_count,
                opt(set.planned_repetitions),
                opt(a.peak_deg.map(|p| format!("{p:.2}"))),
                opt(a.goal.map(|g| format!("{:.2}", g.goal_deg))),
                opt(a.goal.map(|g| format!("{:.2}", g.tolerance_deg))),
                opt(a.goal.map(|g| g.reached)),
                m.joint,
                serde_json::to_value(m.direction)
                    .ok()
                    .and_then(|v| v.as_str().map(str::to_owned))
                    .unwrap_or_default(),
                m.min_deg,
                m.max_deg,
                m.range_deg,
                quality,
                movement_columns(set)
            );
        }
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

/// A FHIR id from parts: every character outside `[A-Za-z0-9-.]` becomes `-`, at most 64.
pub fn fhir_id(parts: &[&str]) -> String {
    let joined = parts.join("-");
    joined
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '.' {
                c
            } else {
                '-'
            }
        })
        .take(64)
        .collect()
}

/// The verified LOINC code of a joint angle's movement on a side, if any (module doc).
fn loinc_rom(joint: Joint, side: telearm_wire::Side) -> Option<(&'static str, &'static str)> {
    match (joint, side) {
        (Joint::ShoulderAbduction, telearm_wire::Side::Left) => Some((
            "41299-9",
            "Shoulder - left Abduction Active Range of Motion Quantitative",
        )),
        _ => None,
    }
}

/// FHIR Observations of one session: one per set that counts (completed in an ended
/// session; every set of a live one, `preliminary`) and measured joint angle, and the
/// pain ratings. Nothing for a session without samples.
pub fn fhir_observations(s: &SessionRow, r: &SessionRom) -> Vec<Value> {
    if r.sample_count == 0 {
        return Vec::new();
    }
    let status = if s.is_live() { "preliminary" } else { "final" };
    let sid = s.id.to_string();
    let subject = json!({"reference": format!("urn:uuid:{}", s.patient_id)});
    let device = json!({"reference": format!("urn:uuid:{}", s.device_id)});
    let mut out = Vec::new();
    for set in &r.sets {
        if !(set.completed || s.is_live()) {
            continue;
        }
        let start_ms = s.started_at_ms + (set.start_s * 1000.0) as i64;
        let end_ms = s.started_at_ms + (set.end_s.unwrap_or(r.duration_s) * 1000.0) as i64;
        for m in &set.analysis.measures {
            let j = m.joint;
            let mut coding = vec![
                json!({"system": LOCAL_CODE_SYSTEM, "code": j.name(), "display": format!("{j} active range of motion")}),
            ];
            if let Some((code, display)) = loinc_rom(j, set.side) {
                coding
                    .push(json!({"system": "http://loinc.org", "code": code, "display": display}));
            }
            let mut components = vec![
                json!({
                    "code": {"coding": [{"system": LOCAL_CODE_SYSTEM, "code": format!("{j}.min"), "display": "minimum (2nd percentile)"}]},
                    "valueQuantity": deg(m.min_deg)
                }),
                json!({
                    "code": {"coding": [{"system": LOCAL_CODE_SYSTEM, "code": format!("{j}.max"), "display": "maximum (98th percentile)"}]},
                    "valueQuantity": deg(m.max_deg)
                }),
            ];
            if j == Joint::ShoulderRotation {
                components.push(json!({
                    "code": {"coding": [{"system": "http://loinc.org", "code": "41387-2", "display": "Shoulder External rotation Active Range of Motion Quantitative"}]},
                    "valueQuantity": deg((-m.min_deg).max(0.0))
                }));
            }
            let goal = set
                .analysis
                .goal
                .map(|g| {
                    format!(
                        "; goal {:.0} deg, {}",
                        g.goal_deg,
                        if g.reached { "reached" } else { "not reached" }
                    )
                })
                .unwrap_or_default();
            out.push(json!({
                "resourceType": "Observation",
                "id": fhir_id(&[&sid, &format!("s{}", set.set_index), j.name()]),
                "status": status,
                "category": [{"coding": [{"system": "http://terminology.hl7.org/CodeSystem/observation-category", "code": "exam", "display": "Exam"}]}],
                "code": {
                    "coding": coding,
                    "text": format!("{j} range of motion ({} side, {} set {})", set.side, set.exercise, set.set_index + 1)
                },
                "subject": subject,
                "effectivePeriod": {"start": iso_datetime(start_ms), "end": iso_datetime(end_ms.max(start_ms))},
                "device": device,
                "valueQuantity": deg(m.range_deg),
                "component": components,
                "note": [{"text": format!("repetitions: {}{goal}; data quality: {:?}", set.repetition_count, r.quality.flag)}]
            }));
        }
    }
    for set in &r.sets {
        if set.completed || s.is_live() {
            out.extend(movement_observation(s, r, set, status, &subject, &device));
        }
    }
    for (phase, value) in [("before", s.pain_before), ("after", s.pain_after)] {
        let Some(v) = value else { continue };
        out.push(json!({
            "resourceType": "Observation",
            "id": fhir_id(&[&sid, "pain", phase]),
            "status": status,
            "category": [{"coding": [{"system": "http://terminology.hl7.org/CodeSystem/observation-category", "code": "survey", "display": "Survey"}]}],
            "code": {
                "coding": [{"system": "http://loinc.org", "code": "72514-3", "display": "Pain severity - 0-10 verbal numeric rating [Score] - Reported"}],
                "text": format!("pain {phase} the session")
            },
            "subject": subject,
            "effectiveDateTime": iso_datetime(if phase == "before" { s.started_at_ms } else { s.ended_at_ms.unwrap_or(s.started_at_ms) }),
            "valueInteger": v
        }));
    }
    out
}

/// Code system of the local movement-quality codes.
pub const QUALITY_CODE_SYSTEM: &str = "https://telearm.invalid/fhir/CodeSystem/movement-quality";

/// The movement quality of one set as an Observation (local codes, [`QUALITY_CODE_SYSTEM`]):
/// one component per summary value the set has, a dimensionless number (`{score}`, UCUM's
/// annotation for a unitless score) for SPARC and log dimensionless jerk, `{count}` for the
/// movement units and the compensated repetitions, `deg/s` and `deg` for speeds and angles.
/// None for a set without a measured repetition (nothing to say).
fn movement_observation(
    s: &SessionRow,
    r: &SessionRom,
    set: &crate::rom::SetResult,
    status: &str,
    subject: &Value,
    device: &Value,
) -> Option<Value> {
    let q = &set.movement.summary;
    let quantity = |v: f64, unit: &str, code: &str| json!({"value": (v * 1000.0).round() / 1000.0, "unit": unit, "system": "http://unitsofmeasure.org", "code": code});
    let component = |code: &str, display: &str, value: Value| {
        json!({
            "code": {"coding": [{"system": QUALITY_CODE_SYSTEM, "code": code, "display": display}]},
            "valueQuantity": value
        })
    };
    let mut components = Vec::new();
    let scored = [
        (
            "sparc",
            "spectral arc length of the angular speed (median over repetitions)",
            q.median_sparc,
        ),
        (
            "ldlj",
            "log dimensionless jerk (median over repetitions)",
            q.median_ldlj,
        ),
    ];
    for (code, display, v) in scored {
        if let Some(v) = v {
            components.push(component(code, display, quantity(v, "score", "{score}")));
        }
    }
    if let Some(v) = q.median_movement_units {
        components.push(component(
            "movement_units",
            "movement units per repetition (median)",
            quantity(v, "count", "{count}"),
        ));
    }
    if let Some(v) = q.median_peak_velocity_deg_s {
        components.push(component(
            "peak_velocity",
            "peak angular speed of the outward phase (median)",
            quantity(v, "deg/s", "deg/s"),
        ));
    }
    let trunk = [
        (
            "trunk_flexion",
            "largest trunk flexion (+ forward) in the set",
            q.peak_trunk_flexion_deg,
        ),
        (
            "trunk_lateral",
            "largest lateral trunk lean (+ towards the arm) in the set",
            q.peak_trunk_lateral_deg,
        ),
        (
            "trunk_axial",
            "largest axial trunk rotation in the set",
            q.peak_trunk_axial_deg,
        ),
    ];
    let mut has_trunk = false;
    for (code, display, v) in trunk {
        if let Some(v) = v {
            has_trunk = true;
            components.push(component(code, display, deg(v)));
        }
    }
    if has_trunk {
        components.push(component(
            "compensated_repetitions",
            &format!(
                "repetitions with a trunk angle beyond {:.0} deg",
                q.trunk_threshold_deg
            ),
            quantity(q.compensation_count as f64, "count", "{count}"),
        ));
    }
    if components.is_empty() {
        return None;
    }
    let start_ms = s.started_at_ms + (set.start_s * 1000.0) as i64;
    let end_ms = s.started_at_ms + (set.end_s.unwrap_or(r.duration_s) * 1000.0) as i64;
    let sid = s.id.to_string();
    Some(json!({
        "resourceType": "Observation",
        "id": fhir_id(&[&sid, &format!("s{}", set.set_index), "quality"]),
        "status": status,
        "category": [{"coding": [{"system": "http://terminology.hl7.org/CodeSystem/observation-category", "code": "exam", "display": "Exam"}]}],
        "code": {
            "coding": [{"system": QUALITY_CODE_SYSTEM, "code": "movement_quality", "display": "movement quality of one exercise set"}],
            "text": format!("movement quality ({} side, {} set {})", set.side, set.exercise, set.set_index + 1)
        },
        "subject": subject,
        "effectivePeriod": {"start": iso_datetime(start_ms), "end": iso_datetime(end_ms.max(start_ms))},
        "device": device,
        "component": components,
        "note": [{"text": format!("{} repetitions analysed", set.movement.repetitions.len())}]
    }))
}

/// `GET /api/v1/patients/{id}/fhir`: a `collection` Bundle: the Patient, their Devices,
/// the sets' ROM, pain and QuickDASH Observations.
pub async fn patient_fhir_bundle(
    State(state): State<AppState>,
    me: CurrentUser,
    Path(id): Path<Uuid>,
) -> Result<Response> {
    let patient = authorized_patient(&state, &me, id).await?;
    state
        .db
        .audit(me.id(), "export_fhir", Some(id), None, "")
        .await?;
    let entry = |full: String, resource: Value| json!({"fullUrl": full, "resource": resource});
    let mut p = json!({
        "resourceType": "Patient",
        "id": id.to_string(),
        "name": [{"text": patient.display_name}],
        "communication": [{"language": {"coding": [{"system": "urn:ietf:bcp:47", "code": patient.clinical.language.code()}]}}]
    });
    if let Some(y) = patient.birth_year
        && (1900..=2100).contains(&y)
    {
        p["birthDate"] = json!(format!("{y:04}"));
    }
    let mut entries = vec![entry(format!("urn:uuid:{id}"), p)];
    for d in state.db.devices_of(id).await? {
        entries.push(entry(
            format!("urn:uuid:{}", d.id),
            json!({
                "resourceType": "Device",
                "id": d.id.to_string(),
                "status": if d.revoked_at_ms.is_some() { "inactive" } else { "active" },
                "deviceName": [{"name": d.name, "type": "user-friendly-name"}],
                "patient": {"reference": format!("urn:uuid:{id}")}
            }),
        ));
    }
    for s in state.db.sessions_of(id).await? {
        let r = session_rom(&state.db, &s).await?;
        for o in fhir_observations(&s, &r) {
            entries.push(entry(format!("urn:uuid:{}", Uuid::new_v4()), o));
        }
    }
    for q in state.db.quickdash_of(id).await? {
        entries.push(entry(
            format!("urn:uuid:{}", Uuid::new_v4()),
            json!({
                "resourceType": "Observation",
                "id": fhir_id(&[&id.to_string(), "quickdash", &q.answered_at_ms.to_string()]),
                "status": "final",
                "category": [{"coding": [{"system": "http://terminology.hl7.org/CodeSystem/observation-category", "code": "survey", "display": "Survey"}]}],
                "code": {
                    "coding": [{"system": LOCAL_CODE_SYSTEM, "code": "quickdash", "display": "QuickDASH disability/symptom score (0-100)"}],
                    "text": "QuickDASH score"
                },
                "subject": {"reference": format!("urn:uuid:{id}")},
                "effectiveDateTime": iso_datetime(q.answered_at_ms),
                "valueQuantity": {"value": (q.score * 100.0).round() / 100.0, "unit": "score", "system": "http://unitsofmeasure.org", "code": "{score}"}
            }),
        ));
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
    fn fhir_ids_match_the_pattern() {
        let id = fhir_id(&[
            "0b7c6a3e-1f0e-4b1a-9d2f-5a6b7c8d9e0f",
            "s12",
            "shoulder_flexion",
        ]);
        assert_eq!(
            id,
            "0b7c6a3e-1f0e-4b1a-9d2f-5a6b7c8d9e0f-s12-shoulder-flexion"
        );
        assert!(id.len() <= 64);
        assert!(
            id.chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '.')
        );
        assert_eq!(fhir_id(&[&"x".repeat(100)]).len(), 64);
    }

    #[test]
    fn iso_datetime_known() {
        assert_eq!(iso_datetime(0), "1970-01-01T00:00:00Z");
        assert_eq!(iso_datetime(86_399_000), "1970-01-01T23:59:59Z");
    }
}
