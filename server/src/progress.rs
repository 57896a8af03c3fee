//! Progress of a patient across sessions, per exercise and from completed sets only
//! (docs/server.md, "Sets, goals and progress").
//!
//! - Counted: sets that are `completed` ([`crate::rom::SetResult`]: ended, in a session
//!   that has ended) in sessions not flagged `poor` ([`crate::rom::QualityFlag`]). A live
//!   session is reported as `live_session`, never as latest, and counts nowhere.
//! - Per exercise: each counted session's value is the best peak of its completed sets of
//!   the exercise (a set's peak: the median amplitude of its repetitions,
//!   telearm-exercise `sets`); first, latest, best, change and the Theil-Sen trend in
//!   degrees per week ([`telearm_exercise::progress`]); the share of completed sets that
//!   reached their goal.
//! - Per joint (`joints`): only joint angles that a completed set measured; each counted
//!   session's range is the largest range of that joint in its completed sets. A joint no
//!   completed set measured has no points and no numbers.
//! - Normal values: AAOS, per direction of each signed angle.
//! - Adherence: ISO weeks (Monday 00:00 UTC), from the week of the first prescription to
//!   the current week; a week's sessions are the ended sessions started in it with at least
//!   one completed set, against the sessions per week of the plan in force at its end.
//! - Movement quality per exercise and session (`exercises[].sessions[]`): the medians of
//!   SPARC, LDLJ, movement units and outward peak velocity over the repetitions of its
//!   completed sets, the repetitions flagged for trunk compensation and their share, and
//!   the largest trunk angle (telearm-exercise `quality`).
//! - Pain before/after per ended session and QuickDASH scores over time; QuickDASH is due
//!   when none was answered in the last 28 days.

use crate::error::Json;
use axum::extract::{Path, State};
use serde::Serialize;
use telearm_wire::Joint;
use uuid::Uuid;

use std::collections::BTreeMap;

use telearm_exercise::ExerciseId;
use telearm_exercise::clinical::QUICKDASH_INTERVAL_DAYS;
use telearm_exercise::progress::{SessionValue, Trend, trend};

use crate::AppState;
use crate::auth::CurrentUser;
use crate::error::Result;
use crate::patients::authorized_patient;
use crate::results::{plan_at, session_rom};
use crate::rom::{QualityFlag, SessionRom, SetResult, plan_goal};
use crate::store::{Prescription, QuickDashRow, SessionRow, now_ms};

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
    /// Quality flag of the session (poor sessions are not counted).
    pub quality: QualityFlag,
}

/// Trend of one joint.
#[derive(Debug, Clone, Serialize)]
pub struct JointTrend {
    /// Joint.
    pub joint: Joint,
    /// Counted sessions whose completed sets measured the joint, oldest first.
    pub points: Vec<TrendPoint>,
    /// Range of the baseline (first counted) session.
    pub first_range_deg: Option<f64>,
    /// Range of the latest counted session.
    pub latest_range_deg: Option<f64>,
    /// Largest counted range.
    pub best_range_deg: Option<f64>,
    /// latest - first.
    pub change_since_baseline_deg: Option<f64>,
    /// Theil-Sen slope of the range, degrees per week.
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

/// One counted session of an exercise.
#[derive(Debug, Clone, Serialize)]
pub struct ExerciseSession {
    /// Session.
    pub session_id: Uuid,
    /// Its start.
    pub started_at_ms: i64,
    /// Best peak of its completed sets of the exercise (None: no repetition), degrees.
    pub value_deg: Option<f64>,
    /// Completed sets of the exercise in the session.
    pub sets: usize,
    /// Of those, sets that reached their goal.
    pub sets_reaching_goal: usize,
    /// Repetitions in those sets.
    pub repetitions: usize,
    /// Repetitions of each of those sets, in the order done.
    pub set_repetitions: Vec<usize>,
    /// Median SPARC over those repetitions (closer to 0 = smoother; None: none measured).
    pub median_sparc: Option<f64>,
    /// Median log dimensionless jerk over those repetitions.
    pub median_ldlj: Option<f64>,
    /// Median movement units per repetition (2 = one smooth movement out and one back).
    pub median_movement_units: Option<f64>,
    /// Median outward peak angular velocity, deg/s.
    pub median_peak_velocity_deg_s: Option<f64>,
    /// Repetitions flagged for trunk compensation.
    pub compensated_repetitions: usize,
    /// compensated_repetitions / repetitions with thorax data (None: none).
    pub compensation_share: Option<f64>,
    /// Largest trunk angle (any axis, magnitude) over those repetitions, degrees.
    pub peak_trunk_deg: Option<f64>,
}

/// The movement-quality numbers of an exercise's completed sets in one session.
struct SessionQuality {
    sparc: Option<f64>,
    ldlj: Option<f64>,
    units: Option<f64>,
    peak_velocity: Option<f64>,
    flagged: usize,
    share: Option<f64>,
    trunk: Option<f64>,
}

/// [`SessionQuality`] of `sets`.
fn session_quality(sets: &[&SetResult]) -> SessionQuality {
    let reps: Vec<&telearm_exercise::quality::RepetitionQuality> = sets
        .iter()
        .flat_map(|x| x.movement.repetitions.iter())
        .collect();
    let med = |f: &dyn Fn(&telearm_exercise::quality::RepetitionQuality) -> Option<f64>| {
        let v: Vec<f64> = reps.iter().filter_map(|r| f(r)).collect();
        (!v.is_empty()).then(|| telearm_exercise::sets::median(&v))
    };
    let with_trunk: Vec<_> = reps.iter().filter_map(|r| r.trunk).collect();
    let flagged = with_trunk.iter().filter(|t| t.compensation).count();
    SessionQuality {
        sparc: med(&|r| r.sparc),
        ldlj: med(&|r| r.ldlj),
        units: med(&|r| Some(r.movement_units as f64)),
        peak_velocity: med(&|r| r.peak_velocity_deg_s),
        flagged,
        share: (!with_trunk.is_empty()).then(|| flagged as f64 / with_trunk.len() as f64),
        trunk: with_trunk.iter().map(|t| t.max_abs_deg).reduce(f64::max),
    }
}

/// Progress of one exercise.
#[derive(Debug, Clone, Serialize)]
pub struct ExerciseProgress {
    /// Exercise.
    pub exercise: ExerciseId,
    /// In the plan in force now.
    pub prescribed: bool,
    /// Counted sessions with a completed set of it, oldest first.
    pub sessions: Vec<ExerciseSession>,
    /// First / latest / best / change / trend of the sessions' values.
    pub trend: Trend,
    /// The session the latest value is from.
    pub latest_session_id: Option<Uuid>,
    /// Its start.
    pub latest_at_ms: Option<i64>,
    /// Goal of the plan in force now, degrees.
    pub goal_deg: Option<f64>,
    /// Its tolerance.
    pub tolerance_deg: Option<f64>,
    /// Completed sets counted.
    pub sets_completed: usize,
    /// Of those, sets with a goal.
    pub sets_with_goal: usize,
    /// Of those, sets that reached it.
    pub sets_reaching_goal: usize,
    /// sets_reaching_goal / sets_with_goal.
    pub goal_share: Option<f64>,
    /// Whether the latest session's best set reached the goal.
    pub latest_reached_goal: Option<bool>,
}

/// Pain around one ended session.
#[derive(Debug, Clone, Serialize)]
pub struct PainPoint {
    /// Session.
    pub session_id: Uuid,
    /// Its start.
    pub started_at_ms: i64,
    /// Before (0-10).
    pub before: Option<i64>,
    /// After (0-10).
    pub after: Option<i64>,
}

/// The unfinished session, if one is being recorded.
#[derive(Debug, Clone, Serialize)]
pub struct LiveSession {
    /// Session.
    pub session_id: Uuid,
    /// Its start.
    pub started_at_ms: i64,
}

/// `GET /api/v1/patients/{id}/progress` answer.
#[derive(Debug, Clone, Serialize)]
pub struct Progress {
    /// Patient.
    pub patient_id: Uuid,
    /// Ended sessions counted (not poor, with a completed set).
    pub session_count: usize,
    /// The last counted session ("last time"), if any.
    pub latest_session_id: Option<Uuid>,
    /// Its start.
    pub latest_session_at_ms: Option<i64>,
    /// A session being recorded now (never counted).
    pub live_session: Option<LiveSession>,
    /// Per exercise: the prescribed ones first (plan order), then others with data.
    pub exercises: Vec<ExerciseProgress>,
    /// Per joint, from completed sets only.
    pub joints: Vec<JointTrend>,
    /// Per week.
    pub adherence: Adherence,
    /// Pain per ended session, oldest first.
    pub pain: Vec<PainPoint>,
    /// QuickDASH scores, oldest first.
    pub quickdash: Vec<QuickDashRow>,
    /// No QuickDASH in the last 28 days.
    pub quickdash_due: bool,
}

const WEEK_MS: f64 = telearm_exercise::progress::WEEK_MS;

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

/// Whether a session counts: ended and not flagged poor.
fn counted(s: &SessionRow, r: &SessionRom) -> bool {
    !s.is_live() && r.quality.flag != QualityFlag::Poor
}

/// The completed sets of a counted session (none for a live or poor one).
fn completed_sets<'a>(s: &SessionRow, r: &'a SessionRom) -> impl Iterator<Item = &'a SetResult> {
    let ok = counted(s, r);
    r.sets.iter().filter(move |x| ok && x.completed)
}

/// Computes the progress report from sessions (with ROM), prescriptions and QuickDASH
/// answers.
pub fn compute(
    patient_id: Uuid,
    sessions: &[(SessionRow, SessionRom)],
    prescriptions: &[Prescription],
    quickdash: Vec<QuickDashRow>,
    now_ms: i64,
) -> Progress {
    let current = prescriptions.last();
    // Sessions that count, oldest first.
    let counted_sessions: Vec<&(SessionRow, SessionRom)> = sessions
        .iter()
        .filter(|(s, r)| counted(s, r) && completed_sets(s, r).next().is_some())
        .collect();

    // Per exercise.
    // The plan's exercises first (once each: an exercise may be prescribed for both arms),
    // then the others with data, in the order they first appear.
    let mut order: Vec<ExerciseId> = Vec::new();
    for e in current
        .iter()
        .flat_map(|p| p.items.iter().map(|i| i.exercise))
    {
        if !order.contains(&e) {
            order.push(e);
        }
    }
    let mut per: BTreeMap<ExerciseId, Vec<ExerciseSession>> = BTreeMap::new();
    let mut goals: BTreeMap<ExerciseId, (usize, usize, usize)> = BTreeMap::new();
    let mut latest_goal: BTreeMap<ExerciseId, Option<bool>> = BTreeMap::new();
    for (s, r) in &counted_sessions {
        let mut by_ex: BTreeMap<ExerciseId, Vec<&SetResult>> = BTreeMap::new();
        for set in completed_sets(s, r) {
            by_ex.entry(set.exercise).or_default().push(set);
        }
        for (ex, sets) in by_ex {
            let best = sets
                .iter()
                .filter_map(|x| x.analysis.peak_deg.map(|p| (p, *x)))
                .max_by(|a, b| a.0.total_cmp(&b.0));
            let with_goal = sets.iter().filter(|x| x.analysis.goal.is_some()).count();
            let reaching = sets
                .iter()
                .filter(|x| x.analysis.goal.is_some_and(|g| g.reached))
                .count();
            let g = goals.entry(ex).or_default();
            g.0 += sets.len();
            g.1 += with_goal;
            g.2 += reaching;
            latest_goal.insert(
                ex,
                best.and_then(|(_, x)| x.analysis.goal.map(|g| g.reached)),
            );
            let q = session_quality(&sets);
            per.entry(ex).or_default().push(ExerciseSession {
                session_id: s.id,
                started_at_ms: s.started_at_ms,
                value_deg: best.map(|(p, _)| p),
                sets: sets.len(),
                sets_reaching_goal: reaching,
                repetitions: sets.iter().map(|x| x.repetition_count).sum(),
                set_repetitions: sets.iter().map(|x| x.repetition_count).collect(),
                median_sparc: q.sparc,
                median_ldlj: q.ldlj,
                median_movement_units: q.units,
                median_peak_velocity_deg_s: q.peak_velocity,
                compensated_repetitions: q.flagged,
                compensation_share: q.share,
                peak_trunk_deg: q.trunk,
            });
            if !order.contains(&ex) {
                order.push(ex);
            }
        }
    }
    let exercises = order
        .into_iter()
        .map(|ex| {
            let sessions = per.remove(&ex).unwrap_or_default();
            let values: Vec<SessionValue> = sessions
                .iter()
                .filter_map(|x| {
                    x.value_deg.map(|v| SessionValue {
                        started_at_ms: x.started_at_ms,
                        value_deg: v,
                    })
                })
                .collect();
            let latest = sessions.iter().rev().find(|x| x.value_deg.is_some());
            let (done, with_goal, reaching) = goals.get(&ex).copied().unwrap_or_default();
            let side = current
                .and_then(|p| p.items.iter().find(|i| i.exercise == ex))
                .map(|i| i.side)
                .unwrap_or_default();
            let goal = plan_goal(current, ex, side);
            ExerciseProgress {
                exercise: ex,
                prescribed: current.is_some_and(|p| p.items.iter().any(|i| i.exercise == ex)),
                trend: trend(&values),
                latest_session_id: latest.map(|x| x.session_id),
                latest_at_ms: latest.map(|x| x.started_at_ms),
                goal_deg: goal.map(|g| g.0),
                tolerance_deg: goal.map(|g| g.1),
                sets_completed: done,
                sets_with_goal: with_goal,
                sets_reaching_goal: reaching,
                goal_share: (with_goal > 0).then(|| reaching as f64 / with_goal as f64),
                latest_reached_goal: latest_goal.get(&ex).copied().flatten(),
                sessions,
            }
        })
        .collect();

    // Per joint, from the joints completed sets measured.
    let mut joints = Vec::new();
    for joint in Joint::ALL {
        let points: Vec<TrendPoint> = counted_sessions
            .iter()
            .filter_map(|(s, r)| {
                let mut best: Option<&telearm_exercise::sets::MeasureRom> = None;
                let mut reps = 0;
                for set in completed_sets(s, r) {
                    for m in &set.analysis.measures {
                        if m.joint == joint && best.is_none_or(|b| m.range_deg > b.range_deg) {
                            best = Some(m);
                        }
                    }
                    if set.exercise.exercise().primary().joint == joint {
                        reps += set.repetition_count;
                    }
                }
                let m = best?;
                Some(TrendPoint {
                    session_id: s.id,
                    started_at_ms: s.started_at_ms,
                    min_deg: m.min_deg,
                    max_deg: m.max_deg,
                    range_deg: m.range_deg,
                    repetitions: reps,
                    quality: r.quality.flag,
                })
            })
            .collect();
        let first = points.first().map(|p| p.range_deg);
        let latest = points.last();
        let best = points.iter().map(|p| p.range_deg).reduce(f64::max);
        let t0 = points.first().map(|p| p.started_at_ms).unwrap_or(0);
        let xy: Vec<(f64, f64)> = points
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
            slope_deg_per_week: telearm_exercise::progress::theil_sen_slope(&xy),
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
    // Adherence: ended sessions with a completed set.
    let mut weeks = Vec::new();
    if let Some(first) = prescriptions.first() {
        let begin = prescriptions
            .iter()
            .map(Prescription::in_force_from_ms)
            .min()
            .unwrap_or(first.created_at_ms);
        let mut w = week_start_ms(begin);
        let last = week_start_ms(now_ms);
        let mut guard = 0;
        while w <= last && guard < 520 {
            let end = w + 7 * 86_400_000;
            let prescribed = plan_at(prescriptions, end - 1).map_or(0, |p| p.sessions_per_week);
            let done = sessions
                .iter()
                .filter(|(s, r)| {
                    s.started_at_ms >= w
                        && s.started_at_ms < end
                        && !s.is_live()
                        && r.sets.iter().any(|x| x.completed)
                })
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
    let pain = sessions
        .iter()
        .filter(|(s, _)| !s.is_live() && (s.pain_before.is_some() || s.pain_after.is_some()))
        .map(|(s, _)| PainPoint {
            session_id: s.id,
            started_at_ms: s.started_at_ms,
            before: s.pain_before,
            after: s.pain_after,
        })
        .collect();
    let quickdash_due = quickdash
        .last()
        .is_none_or(|q| now_ms - q.answered_at_ms >= QUICKDASH_INTERVAL_DAYS * 86_400_000);
    let latest_session = counted_sessions.last().map(|(s, _)| s);
    Progress {
        patient_id,
        session_count: counted_sessions.len(),
        latest_session_id: latest_session.map(|s| s.id),
        latest_session_at_ms: latest_session.map(|s| s.started_at_ms),
        live_session: sessions
            .iter()
            .rev()
            .find(|(s, _)| s.is_live())
            .map(|(s, _)| LiveSession {
                session_id: s.id,
                started_at_ms: s.started_at_ms,
            }),
        exercises,
        joints,
        adherence: Adherence {
            ratio: (prescribed > 0).then(|| done as f64 / prescribed as f64),
            weeks,
        },
        pain,
        quickdash,
        quickdash_due,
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
    let quickdash = state.db.quickdash_of(patient).await?;
    Ok(compute(
        patient,
        &with_rom,
        &prescriptions,
        quickdash,
        now_ms(),
    ))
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
    fn dates_round_trip() {
        for ms in [0, 951_782_400_000, 1_797_120_000_000, -86_400_000] {
            let d = date_string(ms);
            assert_eq!(crate::store::date_ms(&d), Some(ms), "{d}");
        }
        assert_eq!(crate::store::date_ms("2026-13-01"), None);
        assert_eq!(crate::store::date_ms("x"), None);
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
