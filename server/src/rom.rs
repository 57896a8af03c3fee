//! Range of motion of one session, per joint.
//!
//! - `min_deg` / `max_deg` are the 2nd and 98th percentiles of the joint's samples (linear
//!   interpolation between order statistics), so up to 2 % of the samples at either end
//!   (spikes, a sensor knocked) do not move them; `range_deg = max_deg - min_deg`. The raw
//!   extremes are reported beside them.
//! - Repetitions: telearm-exercise's detector
//!   ([`telearm_exercise::repetitions::detect_repetitions`] with
//!   [`RepetitionConfig::default`]), the one the patient's agent runs for its status line
//!   and its "Session ended: ... N repetitions", on the same samples, so the two counts
//!   agree. In short (its module doc has the details): a 0.2 s centred moving average,
//!   levels at 30 % and 55 % of the smoothed signal's 2nd..98th percentile range, runs above
//!   the high level and below the low one that last at least 0.2 s; one repetition = a high
//!   excursion followed by a low one; no repetitions below a 15 deg range. Each
//!   repetition's peak (`repetition_peaks_deg`, `repetition_list[].peak_deg`) is the extreme
//!   of the *smoothed* angle in the joint's movement direction: the side of zero with the
//!   larger robust extreme (`max_deg` vs `min_deg`). For a joint moved mostly below zero
//!   (shoulder extension, supination) that is the repetition's trough. The detector itself
//!   is not turned round for such joints (the agent's is not either): there the high
//!   excursion is the rest near zero and the low one the movement, so a repetition spans
//!   rest -> movement, and a movement the session ends in counts once it has been below
//!   the low level for 0.2 s.
//!   `repetition_list[]` gives each repetition's span (`start_s`: when the angle last rose
//!   through the low level before the high excursion, or the first sample; `end_s`: the
//!   sample before the next repetition's start, or the last sample) and `peak_s`, all in
//!   seconds on the session clock (the samples' `t_us` / 1e6).
//! - Time in target: sum of the sample intervals (each capped at 2 nominal periods, so
//!   gaps do not count) whose starting sample lies within the prescribed [min, max].
//! - Quality: a gap is an interval longer than 2.5 nominal periods. `good` needs calibration
//!   quality >= 0.8 and gaps <= 1 % of the duration; `fair` needs >= 0.5 and <= 5 %;
//!   otherwise `poor`.
//!
//! - Sets (`sets`): each set of the session ([`crate::store::SetRow`], marked by the agent
//!   or migrated), or for a session without marks the sets that can be attributed with
//!   certainty to an exercise of the plan in force when it started
//!   ([`telearm_exercise::sets::attribute_unmarked`]), analysed with
//!   [`telearm_exercise::sets::analyse_set`] on the samples between the set's start and
//!   end: repetitions of the exercise's primary joint angle, their amplitudes, the set's
//!   peak, the range of each measured joint angle and the goal. A set is `completed` when it
//!   has an end (a migrated or attributed one: when the session has ended) and the session
//!   has ended; only completed sets count for progress (progress.rs).
//!
//! - Movement quality (`sets[].movement`): per repetition of each set, duration, peak and
//!   mean angular velocity, time to peak velocity, end-range hold, SPARC, LDLJ, movement
//!   units and the trunk's peak angles with a compensation flag, and a per-set summary
//!   ([`telearm_exercise::quality::analyse_quality`] on the set's primary joint angle and
//!   thorax orientation; docs/server.md, "Movement quality and compensation").
//!
//! - Magnetic trust (`field`): the spans in which a sensor's field was not trusted and the
//!   angles they touched; a heading that became too uncertain lowers the quality
//!   ([`field`]).
//!
//! Results are cached per ended session (`session_results`); a cached result without
//! `repetition_list` (written by a server before this detector), without
//! `sets[].movement` (before movement quality) or without `field` does not parse and is
//! computed afresh.
//!
//! Size: over 800 lines, of which 300 are the tests (from `mod tests`); the set, field and
//! movement-quality parts are already in `rom/`; what is left is one report's computation.

use serde::{Deserialize, Serialize};

pub mod field;

use field::FieldReport;
use telearm_exercise::ExerciseId;
use telearm_exercise::quality::{QualityConfig, Quat, SetQuality, analyse_quality};
use telearm_exercise::repetitions::{RepetitionConfig, detect_repetitions};
use telearm_exercise::sets::{SetAnalysis, analyse_set, attribute_unmarked};
use telearm_wire::{
    CALIBRATION_FAIR_BELOW, CALIBRATION_POOR_BELOW, JOINT_COUNT, Joint, Sample, Side,
};
use uuid::Uuid;

use crate::store::{JointTarget, Prescription, SetRow, SetSource};

/// Robust percentiles of a range (the set analysis' own).
pub use telearm_exercise::sets::{HIGH_PERCENTILE, LOW_PERCENTILE};

/// Results of one joint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JointRom {
    /// Joint.
    pub joint: Joint,
    /// 2nd percentile, degrees.
    pub min_deg: f64,
    /// 98th percentile, degrees.
    pub max_deg: f64,
    /// max - min.
    pub range_deg: f64,
    /// Smallest sample.
    pub raw_min_deg: f64,
    /// Largest sample.
    pub raw_max_deg: f64,
    /// Repetitions (telearm-motion's detector, see the module doc).
    pub repetitions: usize,
    /// Peak angle of each repetition in the movement direction (smoothed), degrees.
    pub repetition_peaks_deg: Vec<f64>,
    /// Each repetition's span and peak, in order; `repetition_peaks_deg[k]` is
    /// `repetition_list[k].peak_deg`.
    pub repetition_list: Vec<RepetitionSpan>,
    /// Prescribed target, if any.
    pub target: Option<(f64, f64)>,
    /// Seconds within the target.
    pub time_in_target_s: Option<f64>,
}

/// One repetition of a joint. Times are seconds on the session clock (the samples'
/// `t_us` / 1e6, 0 = the session's start).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RepetitionSpan {
    /// When the repetition starts, s.
    pub start_s: f64,
    /// When the angle reaches `peak_deg`, s.
    pub peak_s: f64,
    /// Its last sample (the one before the next repetition starts, or the session's last), s.
    pub end_s: f64,
    /// Extreme of the smoothed angle in the movement direction, degrees.
    pub peak_deg: f64,
}

/// Data-quality flag.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QualityFlag {
    /// Trustworthy.
    Good,
    /// Usable with care.
    Fair,
    /// Do not trust the numbers.
    Poor,
}

/// Data quality of a session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Quality {
    /// Summary flag.
    pub flag: QualityFlag,
    /// Calibration quality reported by the agent (0..1).
    pub calibration_quality: f64,
    /// Number of gaps.
    pub gap_count: usize,
    /// Total missing time, seconds.
    pub gap_total_s: f64,
    /// Longest gap, seconds.
    pub longest_gap_s: f64,
    /// Human-readable reasons for a flag other than good.
    pub reasons: Vec<String>,
}

impl Quality {
    /// Lowers the flag to `flag` (never raises it) and records why.
    pub fn lower(&mut self, flag: QualityFlag, why: String) {
        self.reasons.push(why);
        if matches!(
            (self.flag, flag),
            (QualityFlag::Good, _) | (QualityFlag::Fair, QualityFlag::Poor)
        ) {
            self.flag = flag;
        }
    }
}

/// Results of one session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionRom {
    /// Samples analysed.
    pub sample_count: usize,
    /// First to last sample, seconds.
    pub duration_s: f64,
    /// One entry per joint in [`Joint::ALL`] order.
    pub joints: Vec<JointRom>,
    /// Data quality.
    pub quality: Quality,
    /// The session's sets, in order ([`add_sets`]).
    pub sets: Vec<SetResult>,
    /// Where and when the magnetic field was not trusted, and which angles that touched
    /// ([`field::add_field`]).
    pub field: FieldReport,
}

/// One set of a session with its analysis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SetResult {
    /// 0-based order in the session.
    pub set_index: u32,
    /// Exercise.
    pub exercise: ExerciseId,
    /// Arm.
    pub side: Side,
    /// Marked by the agent, migrated from an older session, or attributed by the server.
    pub source: SetSource,
    /// Start on the session clock, s.
    pub start_s: f64,
    /// End, s (None: not ended).
    pub end_s: Option<f64>,
    /// Ended, in a session that has ended: the sets progress is computed from.
    pub completed: bool,
    /// Plan version followed, if any.
    pub prescription_id: Option<Uuid>,
    /// Item of the plan.
    pub item_index: Option<u32>,
    /// 1-based set number within the item.
    pub set_number: Option<u32>,
    /// Sets of the item.
    pub planned_sets: Option<u32>,
    /// Repetitions asked for.
    pub planned_repetitions: Option<u32>,
    /// The agent's live count at the set's end.
    pub agent_repetitions: Option<u32>,
    /// Repetitions counted on the stored samples (`analysis.repetitions.len()`).
    pub repetition_count: usize,
    /// Repetitions, peak, range of motion and goal.
    pub analysis: SetAnalysis,
    /// Movement quality per repetition (same order as `analysis.repetitions`) and its
    /// summary: kinematics, smoothness, trunk compensation (telearm-exercise `quality`).
    pub movement: SetQuality,
}

/// The movement quality of a set: its primary joint angle and the thorax orientation
/// (`orientations[0]`, segment -> world) of its samples, with the set's repetitions.
pub fn movement_quality(
    exercise: ExerciseId,
    side: Side,
    t_s: &[f64],
    samples: &[Sample],
    analysis: &SetAnalysis,
    trunk_threshold_deg: Option<f64>,
) -> SetQuality {
    let primary = exercise.exercise().primary();
    let values: Vec<f64> = samples
        .iter()
        .map(|s| f64::from(s.angles_deg[primary.joint.index()]))
        .collect();
    let thorax: Vec<Quat> = samples
        .iter()
        .map(|s| s.orientations[0].map(f64::from))
        .collect();
    analyse_quality(
        primary.direction,
        side,
        t_s,
        &values,
        &thorax,
        &analysis.repetitions,
        &QualityConfig {
            trunk_threshold_deg: trunk_threshold_deg
                .unwrap_or(QualityConfig::default().trunk_threshold_deg),
            ..QualityConfig::default()
        },
    )
}

/// The physician's trunk-compensation threshold for sets of `exercise` on `side` under a
/// plan (the first item of that exercise and side, as [`plan_goal`]), if set.
pub fn plan_trunk_threshold(
    plan: Option<&Prescription>,
    exercise: ExerciseId,
    side: Side,
) -> Option<f64> {
    plan?
        .items
        .iter()
        .find(|i| i.exercise == exercise && i.side == side)
        .or_else(|| plan?.items.iter().find(|i| i.exercise == exercise))
        .and_then(|i| i.trunk_threshold_deg)
}

/// The goal of a set of `exercise` on `side` under a plan: the first item of that exercise
/// and side.
pub fn plan_goal(
    plan: Option<&Prescription>,
    exercise: ExerciseId,
    side: Side,
) -> Option<(f64, f64)> {
    plan?
        .items
        .iter()
        .find(|i| i.exercise == exercise && i.side == side)
        .or_else(|| plan?.items.iter().find(|i| i.exercise == exercise))
        .map(|i| (i.goal_deg, i.tolerance_deg))
}

/// Analyses the sets of a session into `rom.sets`: the stored `sets`, or when there are
/// none the sets attributed to the exercises of `plan` (the plan in force when the session
/// started). `ended`: whether the session has ended.
pub fn add_sets(
    rom: &mut SessionRom,
    samples: &[Sample],
    side: Side,
    sets: &[SetRow],
    plan: Option<&Prescription>,
    ended: bool,
) {
    let t_s: Vec<f64> = samples.iter().map(|s| s.t_us as f64 / 1e6).collect();
    let angles = |a: usize, b: usize| {
        move |j: Joint| -> Vec<f64> {
            samples[a..b]
                .iter()
                .map(|s| f64::from(s.angles_deg[j.index()]))
                .collect()
        }
    };
    // One set over the samples a..b (its span on the session clock), analysed alike
    // whether marked, migrated or attributed.
    let analysed = |set: &SetRow, a: usize, b: usize, end_s: Option<f64>, completed: bool| {
        let goal = match (set.goal_deg, set.tolerance_deg) {
            (Some(g), Some(t)) => Some((g, t)),
            _ => plan_goal(plan, set.exercise, set.side),
        };
        let analysis = analyse_set(set.exercise, &t_s[a..b], angles(a, b), goal);
        let movement = movement_quality(
            set.exercise,
            set.side,
            &t_s[a..b],
            &samples[a..b],
            &analysis,
            plan_trunk_threshold(plan, set.exercise, set.side),
        );
        SetResult {
            set_index: set.set_index,
            exercise: set.exercise,
            side: set.side,
            source: set.source,
            start_s: set.start_us as f64 / 1e6,
            end_s,
            completed,
            prescription_id: set.prescription_id,
            item_index: set.item_index,
            set_number: set.set_number,
            planned_sets: set.planned_sets,
            planned_repetitions: set.planned_repetitions,
            agent_repetitions: set.agent_repetitions,
            repetition_count: analysis.repetitions.len(),
            analysis,
            movement,
        }
    };
    let last_t_s = |b: usize| b.checked_sub(1).and_then(|i| t_s.get(i).copied());
    if sets.is_empty() {
        let prescribed: Vec<ExerciseId> = plan
            .map(|p| p.items.iter().map(|i| i.exercise).collect())
            .unwrap_or_default();
        let found = attribute_unmarked(&prescribed, &t_s, angles(0, samples.len()));
        for (k, f) in found.into_iter().enumerate() {
            let (a, b) = f.samples;
            let row = SetRow {
                set_index: k as u32,
                exercise: f.exercise,
                side,
                source: SetSource::Attributed,
                start_us: samples.get(a).map_or(0, |s| s.t_us),
                end_us: None,
                prescription_id: None,
                item_index: None,
                set_number: None,
                planned_sets: None,
                planned_repetitions: None,
                goal_deg: None,
                tolerance_deg: None,
                agent_repetitions: None,
            };
            rom.sets.push(analysed(&row, a, b, last_t_s(b), ended));
        }
        return;
    }
    for set in sets {
        let a = samples.partition_point(|s| s.t_us < set.start_us);
        // A migrated set spans the whole session; a marked one without an end is not
        // finished and runs to the last sample so far.
        let (b, end_s, has_end) = match (set.end_us, set.source) {
            (Some(e), _) => (
                samples.partition_point(|s| s.t_us <= e),
                Some(e as f64 / 1e6),
                true,
            ),
            (None, SetSource::Migrated) if ended => (samples.len(), last_t_s(samples.len()), true),
            _ => (samples.len(), None, false),
        };
        let b = b.max(a);
        rom.sets.push(analysed(set, a, b, end_s, ended && has_end));
    }
}

/// Percentile of sorted values (Hyndman-Fan type 7): the set analysis' own, so a session's
/// and a set's ranges are computed alike.
pub use telearm_exercise::sets::percentile;

/// The repetitions of one joint's samples (`t_s` seconds, `values` degrees), with each
/// peak taken in the movement direction given by the robust extremes `lo`/`hi` (see the
/// module doc).
pub fn repetitions(t_s: &[f64], values: &[f64], lo: f64, hi: f64) -> Vec<RepetitionSpan> {
    let positive = hi.abs() >= lo.abs();
    detect_repetitions(t_s, values, &RepetitionConfig::default())
        .into_iter()
        .map(|r| {
            let (peak_s, peak_deg) = if positive {
                (r.peak_t_s, r.peak_deg)
            } else {
                (r.trough_t_s, r.trough_deg)
            };
            RepetitionSpan {
                start_s: r.start_s,
                peak_s,
                end_s: r.end_s,
                peak_deg,
            }
        })
        .collect()
}

/// Computes the ROM report of a session.
pub fn compute(
    samples: &[Sample],
    sample_rate_hz: f64,
    calibration_quality: f64,
    targets: &[JointTarget],
) -> SessionRom {
    let n = samples.len();
    let period_s = 1.0 / sample_rate_hz.max(1e-3);
    let duration_s = match (samples.first(), samples.last()) {
        (Some(a), Some(b)) => (b.t_us - a.t_us) as f64 / 1e6,
        _ => 0.0,
    };
    // Gaps.
    let mut gap_count = 0;
    let mut gap_total_s = 0.0;
    let mut longest_gap_s: f64 = 0.0;
    let mut dts = Vec::with_capacity(n);
    for w in samples.windows(2) {
        let dt = (w[1].t_us - w[0].t_us) as f64 / 1e6;
        if dt > 2.5 * period_s {
            gap_count += 1;
            gap_total_s += dt - period_s;
            longest_gap_s = longest_gap_s.max(dt);
        }
        dts.push(dt.min(2.0 * period_s));
    }
    let t_s: Vec<f64> = samples.iter().map(|s| s.t_us as f64 / 1e6).collect();
    let mut joints = Vec::with_capacity(JOINT_COUNT);
    for joint in Joint::ALL {
        let values: Vec<f64> = samples
            .iter()
            .map(|s| f64::from(s.angles_deg[joint.index()]))
            .collect();
        let mut sorted = values.clone();
        sorted.sort_by(f64::total_cmp);
        let (min_deg, max_deg) = if n == 0 {
            (0.0, 0.0)
        } else {
            (
                percentile(&sorted, LOW_PERCENTILE),
                percentile(&sorted, HIGH_PERCENTILE),
            )
        };
        let repetition_list = repetitions(&t_s, &values, min_deg, max_deg);
        let target = targets
            .iter()
            .find(|t| t.joint == joint)
            .map(|t| (t.min_deg, t.max_deg));
        let time_in_target_s = target.map(|(a, b)| {
            values
                .iter()
                .zip(&dts)
                .filter(|(v, _)| (a..=b).contains(*v))
                .map(|(_, dt)| dt)
                .sum()
        });
        joints.push(JointRom {
            joint,
            min_deg,
            max_deg,
            range_deg: max_deg - min_deg,
            raw_min_deg: sorted.first().copied().unwrap_or(0.0),
            raw_max_deg: sorted.last().copied().unwrap_or(0.0),
            repetitions: repetition_list.len(),
            repetition_peaks_deg: repetition_list.iter().map(|r| r.peak_deg).collect(),
            repetition_list,
            target,
            time_in_target_s,
        });
    }
    let gap_fraction = if duration_s > 0.0 {
        gap_total_s / duration_s
    } else {
        0.0
    };
    let mut quality = Quality {
        flag: QualityFlag::Good,
        calibration_quality,
        gap_count,
        gap_total_s,
        longest_gap_s,
        reasons: Vec::new(),
    };
    let mut lower = |f: QualityFlag, why: String| quality.lower(f, why);
    if n < 2 {
        lower(QualityFlag::Poor, "fewer than 2 samples".into());
    }
    if calibration_quality < CALIBRATION_POOR_BELOW {
        lower(
            QualityFlag::Poor,
            format!("calibration quality {calibration_quality:.2} < {CALIBRATION_POOR_BELOW}"),
        );
    } else if calibration_quality < CALIBRATION_FAIR_BELOW {
        lower(
            QualityFlag::Fair,
            format!("calibration quality {calibration_quality:.2} < {CALIBRATION_FAIR_BELOW}"),
        );
    }
    if gap_fraction > 0.05 {
        lower(
            QualityFlag::Poor,
            format!(
                "{:.1} % of the session missing in {gap_count} gaps",
                gap_fraction * 100.0
            ),
        );
    } else if gap_fraction > 0.01 {
        lower(
            QualityFlag::Fair,
            format!(
                "{:.1} % of the session missing in {gap_count} gaps",
                gap_fraction * 100.0
            ),
        );
    }
    SessionRom {
        sample_count: n,
        duration_s,
        joints,
        quality,
        sets: Vec::new(),
        field: FieldReport::default(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    /// Samples at 100 Hz with elbow = 45 - 45 cos(2 pi f t) (0..90 deg) and shoulder
    /// flexion = -30 max(sin, 0) (extension-only bumps to -30 deg, rest in between).
    fn session(seconds: f64, freq_hz: f64) -> Vec<Sample> {
        let n = (seconds * 100.0) as usize;
        (0..n)
            .map(|i| {
                let t = i as f64 / 100.0;
                let ph = 2.0 * PI * freq_hz * t;
                let mut a = [0.0f32; 7];
                a[Joint::ElbowFlexion.index()] = (45.0 - 45.0 * ph.cos()) as f32;
                a[Joint::ShoulderFlexion.index()] = (-30.0 * ph.sin().max(0.0)) as f32;
                Sample {
                    t_us: i as i64 * 10_000,
                    angles_deg: a,
                    orientations: [[1.0, 0.0, 0.0, 0.0]; 4],
                }
            })
            .collect()
    }

    #[test]
    fn percentile_known_values() {
        let v: Vec<f64> = (0..=100).map(f64::from).collect();
        assert_eq!(percentile(&v, 2.0), 2.0);
        assert_eq!(percentile(&v, 98.0), 98.0);
        assert_eq!(percentile(&[1.0, 3.0], 50.0), 2.0);
    }

    #[test]
    fn sine_session_known_answers() {
        // 10 full cycles of 0..90 deg at 0.2 Hz over 50 s.
        let s = session(50.0, 0.2);
        let targets = [JointTarget {
            joint: Joint::ElbowFlexion,
            min_deg: 45.0,
            max_deg: 200.0,
        }];
        let r = compute(&s, 100.0, 0.95, &targets);
        let elbow = &r.joints[Joint::ElbowFlexion.index()];
        // For x = 45 (1 - cos phi) with phi uniform, the p-th percentile is
        // 45 (1 - cos(pi p / 100)): p98 = 45 (1 + cos(0.02 pi)) = 89.911, p2 = 0.0888.
        let p98 = 45.0 * (1.0 - (PI * 0.98).cos());
        let p2 = 45.0 * (1.0 - (PI * 0.02).cos());
        assert!((elbow.max_deg - p98).abs() < 0.05, "{}", elbow.max_deg);
        assert!((elbow.min_deg - p2).abs() < 0.05, "{}", elbow.min_deg);
        assert_eq!(elbow.repetitions, 10);
        // The peak is of the 0.2 s moving average: the mean of the 21 samples within
        // +-0.1 s of the top, 45 + 45 mean(cos(2 pi 0.2 k / 100)), k = -10..10 = 89.870
        // (where t +- 0.1 s rounds past an edge sample the window has 20 samples: 89.881).
        let smoothed_top = |amp: f64| {
            amp * (-10..=10)
                .map(|k| (2.0 * PI * 0.2 * f64::from(k) / 100.0).cos())
                .sum::<f64>()
                / 21.0
        };
        let elbow_top = 45.0 + smoothed_top(45.0);
        assert!((elbow_top - 89.870).abs() < 1e-3, "{elbow_top}");
        assert_eq!(elbow.repetition_peaks_deg.len(), 10);
        assert_eq!(elbow.repetition_list.len(), 10);
        for (k, (p, rep)) in elbow
            .repetition_peaks_deg
            .iter()
            .zip(&elbow.repetition_list)
            .enumerate()
        {
            assert!((p - elbow_top).abs() < 0.015, "{p}");
            assert_eq!(*p, rep.peak_deg);
            // Tops at t = 2.5 + 5k; the angle rises through the low level (27 % of the
            // range, 45 - 45 cos = 27 at 2 pi 0.2 t = acos(0.4)) 0.922 s into each cycle.
            let k = k as f64;
            assert!((rep.peak_s - (2.5 + 5.0 * k)).abs() < 0.015, "{rep:?}");
            let rise = (0.4f64).acos() / (2.0 * PI * 0.2);
            assert!((rep.start_s - (5.0 * k + rise)).abs() < 0.05, "{rep:?}");
            let end = if k < 9.0 {
                5.0 * (k + 1.0) + rise
            } else {
                50.0
            };
            assert!((rep.end_s - end).abs() < 0.06, "{rep:?}");
        }
        // Half of each cycle is above 45 deg: 25 s of 50, give or take one 10 ms sample
        // per crossing (2 crossings x 10 cycles).
        let tit = elbow.time_in_target_s.unwrap();
        assert!((tit - 25.0).abs() <= 0.2 + 1e-9, "{tit}");
        // Shoulder: ten extension-only half-sine bumps to -30, the movement direction is
        // negative, so each peak is the bump's (smoothed) bottom, at t = 1.25 + 5k.
        let sh = &r.joints[Joint::ShoulderFlexion.index()];
        assert_eq!(sh.repetitions, 10);
        let sh_bottom = -smoothed_top(30.0);
        for (k, rep) in sh.repetition_list.iter().enumerate() {
            assert!((rep.peak_deg - sh_bottom).abs() < 0.015, "{rep:?}");
            assert!(
                (rep.peak_s - (1.25 + 5.0 * k as f64)).abs() < 0.015,
                "{rep:?}"
            );
        }
        // Still joints.
        let wrist = &r.joints[Joint::WristFlexion.index()];
        assert_eq!((wrist.range_deg, wrist.repetitions), (0.0, 0));
        assert_eq!(r.quality.flag, QualityFlag::Good);
        assert_eq!(r.quality.gap_count, 0);
    }

    #[test]
    fn spikes_do_not_move_robust_extremes() {
        let mut s = session(50.0, 0.2);
        // 1 % of samples spiked to 300 deg.
        for i in (0..s.len()).step_by(100) {
            s[i].angles_deg[Joint::ElbowFlexion.index()] = 300.0;
        }
        let r = compute(&s, 100.0, 0.95, &[]);
        let elbow = &r.joints[Joint::ElbowFlexion.index()];
        assert!(elbow.max_deg < 91.0, "{}", elbow.max_deg);
        assert_eq!(elbow.raw_max_deg, 300.0);
    }

    #[test]
    fn gaps_and_calibration_lower_quality() {
        let mut s = session(50.0, 0.2);
        // Remove 4 s (8 % of the session) in one gap.
        s.drain(1000..1400);
        let r = compute(&s, 100.0, 0.95, &[]);
        assert_eq!(r.quality.gap_count, 1);
        assert!((r.quality.gap_total_s - 4.0).abs() < 0.02);
        assert_eq!(r.quality.flag, QualityFlag::Poor);
        let r = compute(&session(10.0, 0.2), 100.0, 0.7, &[]);
        assert_eq!(r.quality.flag, QualityFlag::Fair);
        assert_eq!(
            compute(&[], 100.0, 1.0, &[]).quality.flag,
            QualityFlag::Poor
        );
    }

    /// Standard normal numbers from a fixed xorshift seed (Box-Muller).
    struct Rng(u64);
    impl Rng {
        fn uniform(&mut self) -> f64 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
        }
        fn normal(&mut self) -> f64 {
            let u1 = self.uniform().max(1e-300);
            (-2.0 * u1.ln()).sqrt() * (2.0 * PI * self.uniform()).cos()
        }
    }

    #[test]
    fn noise_does_not_add_repetitions() {
        let mut s = session(50.0, 0.2);
        let mut rng = Rng(7);
        for (i, x) in s.iter_mut().enumerate() {
            // +-10 deg alternating noise plus 4 deg rms random noise on a 90 deg range.
            let e = if i % 2 == 0 { 10.0 } else { -10.0 };
            x.angles_deg[Joint::ElbowFlexion.index()] += (e + 4.0 * rng.normal()) as f32;
        }
        let r = compute(&s, 100.0, 0.95, &[]);
        assert_eq!(r.joints[Joint::ElbowFlexion.index()].repetitions, 10);
    }

    /// Samples of one joint at 100 Hz from a function of time.
    fn one_joint(joint: Joint, seconds: f64, f: impl Fn(f64) -> f64) -> Vec<Sample> {
        (0..(seconds * 100.0) as usize)
            .map(|i| {
                let mut a = [0.0f32; 7];
                a[joint.index()] = f(i as f64 / 100.0) as f32;
                Sample {
                    t_us: i as i64 * 10_000,
                    angles_deg: a,
                    orientations: [[1.0, 0.0, 0.0, 0.0]; 4],
                }
            })
            .collect()
    }

    #[test]
    fn two_sided_exercise_counts_once_per_cycle() {
        // Forearm from the neutral posture: +80 pronation, back, -60 supination, back; 4 s
        // per cycle, 6 cycles between 1 s of rest at either end. Pronation is the larger
        // side, so the peaks are the +80 tops.
        let s = one_joint(Joint::ForearmPronation, 26.0, |t| {
            if !(1.0..25.0).contains(&t) {
                return 0.0;
            }
            let v = (2.0 * PI * (t - 1.0) / 4.0).sin();
            if v > 0.0 { 80.0 * v } else { 60.0 * v }
        });
        let r = compute(&s, 100.0, 0.95, &[]);
        let j = &r.joints[Joint::ForearmPronation.index()];
        assert_eq!(j.repetitions, 6);
        for (k, rep) in j.repetition_list.iter().enumerate() {
            assert!((rep.peak_deg - 80.0).abs() < 0.5, "{rep:?}");
            assert!(
                (rep.peak_s - (2.0 + 4.0 * k as f64)).abs() < 0.02,
                "{rep:?}"
            );
        }
        // The same started on the negative side (-80 first): a repetition is a high
        // excursion followed by a low one, so the last +80 (nothing low after it) is not
        // one: 5. The web app's live counter counts 6 there (web/test/reps.test.js).
        let s = one_joint(Joint::ForearmPronation, 26.0, |t| {
            if !(1.0..25.0).contains(&t) {
                return 0.0;
            }
            let v = -(2.0 * PI * (t - 1.0) / 4.0).sin();
            if v > 0.0 { 80.0 * v } else { 60.0 * v }
        });
        let r = compute(&s, 100.0, 0.95, &[]);
        assert_eq!(r.joints[Joint::ForearmPronation.index()].repetitions, 5);
    }

    #[test]
    fn extension_exercise_counts_downward_from_rest() {
        // Shoulder extension from rest: 0 -> -40 -> 0 in 2 s, then 1 s at rest, 8 times.
        let s = one_joint(Joint::ShoulderFlexion, 26.0, |t| {
            let k = ((t - 1.0) / 3.0).floor();
            if !(0.0..8.0).contains(&k) {
                return 0.0;
            }
            let u = t - 1.0 - 3.0 * k;
            if u < 2.0 {
                -20.0 + 20.0 * (PI * u).cos()
            } else {
                0.0
            }
        });
        let r = compute(&s, 100.0, 0.95, &[]);
        let j = &r.joints[Joint::ShoulderFlexion.index()];
        assert_eq!(j.repetitions, 8);
        for (k, rep) in j.repetition_list.iter().enumerate() {
            assert!(rep.peak_deg < -39.0, "{rep:?}");
            assert!(
                (rep.peak_s - (2.0 + 3.0 * k as f64)).abs() < 0.02,
                "{rep:?}"
            );
            assert!(
                rep.start_s < rep.peak_s && rep.peak_s < rep.end_s,
                "{rep:?}"
            );
        }
    }

    /// A report cached by a server before `repetition_list` (old detector, old counts)
    /// must not parse, so that `results::session_rom` computes it afresh.
    #[test]
    fn cached_report_without_repetition_list_is_refused() {
        let r = compute(&session(20.0, 0.2), 100.0, 0.95, &[]);
        let mut json = serde_json::to_value(&r).unwrap();
        let back: SessionRom = serde_json::from_value(json.clone()).unwrap();
        assert_eq!(back, r);
        for j in json["joints"].as_array_mut().unwrap() {
            j.as_object_mut().unwrap().remove("repetition_list");
        }
        assert!(serde_json::from_value::<SessionRom>(json).is_err());
    }

    /// The stream of `web/test/fixtures/reps-agreement.csv` (its generator and what it
    /// holds are described in `web/test/reps.test.js`): 11 real repetitions among noise, a
    /// half-hearted attempt, a pause, a twitch and a spike. The web app's live counter
    /// counts 11 on the same file (web/test/reps.test.js).
    #[test]
    fn fixture_shared_with_the_web_app() {
        let csv = include_str!("../../web/test/fixtures/reps-agreement.csv");
        let samples: Vec<Sample> = csv
            .lines()
            .skip(1)
            .map(|line| {
                let (t, x) = line.split_once(',').unwrap();
                let mut a = [0.0f32; 7];
                a[Joint::ElbowFlexion.index()] = x.parse().unwrap();
                Sample {
                    t_us: t.parse().unwrap(),
                    angles_deg: a,
                    orientations: [[1.0, 0.0, 0.0, 0.0]; 4],
                }
            })
            .collect();
        assert!(samples.len() > 2000);
        let r = compute(&samples, 50.0, 0.95, &[]);
        let elbow = &r.joints[Joint::ElbowFlexion.index()];
        assert_eq!(elbow.repetitions, 11);
        // The generator's amplitudes above the 5 deg rest, without the 22 deg attempt.
        let amplitudes = [
            88.0, 72.0, 95.0, 64.0, 80.0, 91.0, 70.0, 85.0, 77.0, 93.0, 68.0,
        ];
        for (rep, amp) in elbow.repetition_list.iter().zip(amplitudes) {
            // rest 5 +- 4 deg wander, noise 2.5 deg rms (0.8 after smoothing)
            assert!((rep.peak_deg - 5.0 - amp).abs() < 7.0, "{rep:?} vs {amp}");
        }
    }
}
