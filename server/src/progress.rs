//! Progress of a patient across sessions: per-joint trend, comparison with normal values
//! and prescription targets, and adherence per week.
//!
//! - Sessions flagged `poor` ([`crate::rom::QualityFlag`]) are listed but left out of the
//!   statistics. Baseline = first counted session.
//! - `slope_deg_per_week`: least-squares slope of range against time (weeks), needs two
//!   sessions at different times.
//! - Normal values: AAOS (as given in the issue), per direction of each signed angle.
//! - Weeks are ISO weeks (Monday 00:00 UTC to Monday), from the week of the first
//!   prescription to the current week; each week is compared with the prescription in force
//!   at its end.

use crate::error::Json;
use axum::extract::{Path, State};
use serde::Serialize;
use telearm_wire::Joint;
use uuid::Uuid;

use crate::AppState;
use crate::auth::CurrentUser;
use crate::error::Result;
use crate::patients::authorized_patient;
use crate::rom::{QualityFlag, SessionRom};
use crate::sessions::session_rom;
use crate::store::{Prescription, SessionRow, now_ms};

/// Normal active range of a joint, by direction (AAOS).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Normal {
    /// Normal value in the positive direction, degrees.
    pub positive_deg: f64,
    /// Name of the positive direction.
    pub positive: &'static str,
    /// Normal value in the negative direction (as a positive number), degrees.
    pub negative_deg: f64,
    /// Name of the negative direction.
    pub negative: &'static str,
}

/// AAOS normal values mapped to the signs of BRIEF.md. Shoulder abduction's negative side
/// (adduction across the body) and elbow hyperextension have no AAOS number here: 0.
pub fn normal(joint: Joint) -> Normal {
    let n = |positive_deg, positive, negative_deg, negative| Normal {
        positive_deg,
        positive,
        negative_deg,
        negative,
    };
    match joint {
        Joint::ShoulderFlexion => n(180.0, "flexion", 60.0, "extension"),
        Joint::ShoulderAbduction => n(180.0, "abduction", 0.0, "adduction"),
        Joint::ShoulderRotation => n(70.0, "internal rotation", 90.0, "external rotation"),
        Joint::ElbowFlexion => n(150.0, "flexion", 0.0, "hyperextension"),
        Joint::ForearmPronation => n(80.0, "pronation", 80.0, "supination"),
        Joint::WristFlexion => n(80.0, "flexion", 70.0, "extension"),
        Joint::WristDeviation => n(30.0, "ulnar deviation", 20.0, "radial deviation"),
    }
}

/// One session's value in a trend.
#[derive(Debug, Clone, Serialize)]
pub struct TrendPoint {
    /// Session.
    pub session_id: Uuid,
    /// Start.
    pub started_at_ms: i64,
    /// Robust min.
    pub min_deg: f64,
    /// Robust max.
    pub max_deg: f64,
    /// Range.
    pub range_deg: f64,
    /// Repetitions.
    pub repetitions: usize,
    /// Quality flag (poor points are not counted).
    pub quality: QualityFlag,
}

/// Trend of one joint.
#[derive(Debug, Clone, Serialize)]
pub struct JointTrend {
    /// Joint.
    pub joint: Joint,
    /// All sessions, oldest first.
    pub points: Vec<TrendPoint>,
    /// Range of the baseline (first counted) session.
    pub first_range_deg: Option<f64>,
    /// Range of the latest counted session.
    pub latest_range_deg: Option<f64>,
    /// Largest counted range.
    pub best_range_deg: Option<f64>,
    /// latest - first.
    pub change_since_baseline_deg: Option<f64>,
    /// Least-squares slope.
    pub slope_deg_per_week: Option<f64>,
    /// Normal values.
    pub normal: Normal,
    /// Latest max as percent of the positive normal (None if that normal is 0).
    pub latest_positive_percent_of_normal: Option<f64>,
    /// Latest -min as percent of the negative normal (None if that normal is 0).
    pub latest_negative_percent_of_normal: Option<f64>,
    /// Target of the prescription in force now.
    pub target: Option<(f64, f64)>,
    /// Whether the latest session reached both ends of the target.
    pub target_reached: Option<bool>,
}

/// Sessions in one week.
#[derive(Debug, Clone, Serialize)]
pub struct WeekAdherence {
    /// Monday of the week (YYYY-MM-DD, UTC).
    pub week_start: String,
    /// Sessions started in the week.
    pub done: i64,
    /// Sessions prescribed.
    pub prescribed: i64,
}

/// Adherence summary.
#[derive(Debug, Clone, Serialize)]
pub struct Adherence {
    /// Per week, oldest first.
    pub weeks: Vec<WeekAdherence>,
    /// Sum done / sum prescribed (capped per week at the prescribed number).
    pub ratio: Option<f64>,
}

/// `GET /api/v1/patients/{id}/progress` answer.
#[derive(Debug, Clone, Serialize)]
pub struct Progress {
    /// Patient.
    pub patient_id: Uuid,
    /// Sessions analysed.
    pub session_count: usize,
    /// Per joint.
    pub joints: Vec<JointTrend>,
    /// Per week.
    pub adherence: Adherence,
}

const WEEK_MS: f64 = 7.0 * 86_400_000.0;

/// Least-squares slope of y on x; None with fewer than 2 distinct x.
pub fn slope(points: &[(f64, f64)]) -> Option<f64> {
    let n = points.len() as f64;
    if points.len() < 2 {
        return None;
    }
    let mx = points.iter().map(|p| p.0).sum::<f64>() / n;
    let my = points.iter().map(|p| p.1).sum::<f64>() / n;
    let sxx: f64 = points.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let sxy: f64 = points.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    (sxx > 1e-12).then(|| sxy / sxx)
}

/// Monday 00:00 UTC of the week containing `ms`, as Unix ms. 1970-01-01 was a Thursday.
pub fn week_start_ms(ms: i64) -> i64 {
    let day = ms.div_euclid(86_400_000);
    let monday = day - (day + 3).rem_euclid(7);
    monday * 86_400_000
}

/// Civil date of a Unix day number (H. Hinnant's `civil_from_days`).
pub fn date_string(ms: i64) -> String {
    let z = ms.div_euclid(86_400_000) + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let y = yoe + era * 400;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = if m <= 2 { y + 1 } else { y };
    format!("{y:04}-{m:02}-{d:02}")
}

/// Computes the progress report from sessions (with ROM) and prescriptions.
pub fn compute(
    patient_id: Uuid,
    sessions: &[(SessionRow, SessionRom)],
    prescriptions: &[Prescription],
    now_ms: i64,
) -> Progress {
    let current = prescriptions.last();
    let mut joints = Vec::new();
    for joint in Joint::ALL {
        let points: Vec<TrendPoint> = sessions
            .iter()
            .filter_map(|(s, r)| {
                let j = r.joints.get(joint.index())?;
                Some(TrendPoint {
                    session_id: s.id,
                    started_at_ms: s.started_at_ms,
                    min_deg: j.min_deg,
                    max_deg: j.max_deg,
                    range_deg: j.range_deg,
                    repetitions: j.repetitions,
                    quality: r.quality.flag,
                })
            })
            .collect();
        let counted: Vec<&TrendPoint> = points
            .iter()
            .filter(|p| p.quality != QualityFlag::Poor)
            .collect();
        let first = counted.first().map(|p| p.range_deg);
        let latest = counted.last().copied();
        let best = counted.iter().map(|p| p.range_deg).reduce(f64::max);
        let t0 = counted.first().map(|p| p.started_at_ms).unwrap_or(0);
        let xy: Vec<(f64, f64)> = counted
            .iter()
            .map(|p| ((p.started_at_ms - t0) as f64 / WEEK_MS, p.range_deg))
            .collect();
        let nrm = normal(joint);
        let pct = |v: f64, n: f64| (n > 0.0).then(|| 100.0 * v / n);
        let target = current.and_then(|p| {
            p.targets
                .iter()
                .find(|t| t.joint == joint)
                .map(|t| (t.min_deg, t.max_deg))
        });
        joints.push(JointTrend {
            joint,
            first_range_deg: first,
            latest_range_deg: latest.map(|p| p.range_deg),
            best_range_deg: best,
            change_since_baseline_deg: first.zip(latest).map(|(f, l)| l.range_deg - f),
            slope_deg_per_week: slope(&xy),
            normal: nrm,
            latest_positive_percent_of_normal: latest
                .and_then(|p| pct(p.max_deg.max(0.0), nrm.positive_deg)),
            latest_negative_percent_of_normal: latest
                .and_then(|p| pct((-p.min_deg).max(0.0), nrm.negative_deg)),
            target,
            target_reached: target
                .zip(latest)
                .map(|((lo, hi), p)| p.min_deg <= lo && p.max_deg >= hi),
            points,
        });
    }
    // Adherence.
    let mut weeks = Vec::new();
    if let Some(first) = prescriptions.first() {
        let mut w = week_start_ms(first.created_at_ms);
        let last = week_start_ms(now_ms);
        let mut guard = 0;
        while w <= last && guard < 520 {
            let end = w + 7 * 86_400_000;
            let prescribed = prescriptions
                .iter()
                .rev()
                .find(|p| p.created_at_ms < end)
                .map_or(0, |p| p.sessions_per_week);
            let done = sessions
                .iter()
                .filter(|(s, _)| s.started_at_ms >= w && s.started_at_ms < end)
                .count() as i64;
            weeks.push(WeekAdherence {
                week_start: date_string(w),
                done,
                prescribed,
            });
            w = end;
            guard += 1;
        }
    }
    let prescribed: i64 = weeks.iter().map(|w| w.prescribed).sum();
    let done: i64 = weeks.iter().map(|w| w.done.min(w.prescribed)).sum();
    Progress {
        patient_id,
        session_count: sessions.len(),
        joints,
        adherence: Adherence {
            ratio: (prescribed > 0).then(|| done as f64 / prescribed as f64),
            weeks,
        },
    }
}

/// Loads everything and computes the progress of a patient.
pub async fn load(state: &AppState, patient: Uuid) -> Result<Progress> {
    let sessions = state.db.sessions_of(patient).await?;
    let mut with_rom = Vec::with_capacity(sessions.len());
    for s in sessions {
        let r = session_rom(&state.db, &s).await?;
        with_rom.push((s, r));
    }
    let prescriptions = state.db.prescriptions_of(patient).await?;
    Ok(compute(patient, &with_rom, &prescriptions, now_ms()))
}

/// `GET /api/v1/patients/{id}/progress`.
pub async fn get_progress(
    State(state): State<AppState>,
    me: CurrentUser,
    Path(id): Path<Uuid>,
) -> Result<Json<Progress>> {
    authorized_patient(&state, &me, id).await?;
    state
        .db
        .audit(me.id(), "view_progress", Some(id), None, "")
        .await?;
    Ok(Json(load(&state, id).await?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dates_and_weeks() {
        assert_eq!(date_string(0), "1970-01-01");
        // 2026-12-13 is a Sunday: its ISO week starts Monday 2026-12-07.
        let ms = 1_797_120_000_000; // 2026-12-13T00:00:00Z
        assert_eq!(date_string(ms), "2026-12-13");
        assert_eq!(date_string(week_start_ms(ms)), "2026-12-07");
        assert_eq!(date_string(week_start_ms(ms + 86_400_000)), "2026-12-14");
        assert_eq!(date_string(951_782_400_000), "2000-02-29");
    }

    #[test]
    fn slope_of_a_line() {
        let pts = [(0.0, 10.0), (1.0, 15.0), (2.0, 20.0), (3.0, 25.0)];
        assert!((slope(&pts).unwrap() - 5.0).abs() < 1e-12);
        assert_eq!(slope(&[(1.0, 2.0)]), None);
        assert_eq!(slope(&[(1.0, 2.0), (1.0, 3.0)]), None);
    }

    #[test]
    fn normals_match_aaos_list() {
        let total: f64 = Joint::ALL
            .iter()
            .map(|j| normal(*j).positive_deg + normal(*j).negative_deg)
            .sum();
        // 180+60 + 180 + 70+90 + 150 + 80+80 + 80+70 + 30+20
        assert_eq!(total, 1090.0);
    }
}
