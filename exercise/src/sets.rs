//! A set of one exercise: its repetitions, the range of motion of each measured joint
//! angle, and whether it reached its end-range goal. The agent counts live with
//! [`count_repetitions`], the server stores [`analyse_set`]'s result; both run on the same
//! samples (the angles as sent, `f32`) and so give the same count.
//!
//! Rules (docs/server.md, "Sets, goals and progress"):
//! - Repetitions are [`crate::repetitions::detect_repetitions`] on the primary measure's
//!   angle turned so that the exercise's direction is up (negated for
//!   [`Direction::Negative`]: rest -> movement -> rest is one repetition, for shoulder
//!   extension as for flexion). A repetition's *amplitude* is its peak in that direction
//!   (peak angle for positive, minus the trough for negative) or, for a two-sided
//!   exercise ([`Direction::Both`]), its total arc (peak - trough). Repetitions whose
//!   amplitude is below [`MIN_AMPLITUDE_DEG`] are not counted: a movement in the wrong
//!   direction, or a twitch, is not a repetition of this exercise.
//! - The set's *peak* is the median of its repetitions' amplitudes (one lucky swing does
//!   not make a set). The set reaches its goal when the peak is within the tolerance of the
//!   goal or beyond: `peak >= goal - tolerance`. A set without repetitions has no peak and
//!   does not reach its goal.
//! - Range of motion of each measured joint angle within the set: 2nd and 98th
//!   percentiles of its samples ([`percentile`], so spikes do not move them).

use serde::{Deserialize, Serialize};
use telearm_body::Joint;

use crate::catalogue::{Direction, ExerciseId, Measure};
use crate::repetitions::{RepetitionConfig, detect_repetitions};

/// Repetitions smaller than this (in the exercise's direction) are not counted, degrees.
/// The detector's own floor on the range of the whole stream
/// ([`RepetitionConfig::min_range_deg`]).
pub const MIN_AMPLITUDE_DEG: f64 = 15.0;
/// Lower robust percentile of a set's range of motion.
pub const LOW_PERCENTILE: f64 = 2.0;
/// Upper robust percentile.
pub const HIGH_PERCENTILE: f64 = 98.0;

/// One repetition of a set. Times are seconds on the session clock.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SetRepetition {
    /// Start, s.
    pub start_s: f64,
    /// When the angle is furthest in the exercise's direction, s.
    pub peak_s: f64,
    /// End, s.
    pub end_s: f64,
    /// The (smoothed, signed) angle at `peak_s`, degrees.
    pub peak_deg: f64,
    /// Amplitude in the exercise's direction (see the module doc), degrees.
    pub amplitude_deg: f64,
}

/// Repetitions of a set: `t_s` seconds (increasing), `values` the primary measure's
/// angle in degrees (the samples of the set only).
pub fn count_repetitions(direction: Direction, t_s: &[f64], values: &[f64]) -> Vec<SetRepetition> {
    let config = RepetitionConfig::default();
    let oriented: Vec<f64> = match direction {
        Direction::Negative => values.iter().map(|v| -v).collect(),
        Direction::Positive | Direction::Both => values.to_vec(),
    };
    detect_repetitions(t_s, &oriented, &config)
        .into_iter()
        .map(|r| match direction {
            Direction::Positive => SetRepetition {
                start_s: r.start_s,
                peak_s: r.peak_t_s,
                end_s: r.end_s,
                peak_deg: r.peak_deg,
                amplitude_deg: r.peak_deg,
            },
            Direction::Negative => SetRepetition {
                start_s: r.start_s,
                peak_s: r.peak_t_s,
                end_s: r.end_s,
                peak_deg: -r.peak_deg,
                amplitude_deg: r.peak_deg,
            },
            Direction::Both => SetRepetition {
                start_s: r.start_s,
                peak_s: r.peak_t_s,
                end_s: r.end_s,
                peak_deg: r.peak_deg,
                amplitude_deg: r.peak_deg - r.trough_deg,
            },
        })
        .filter(|r| r.amplitude_deg >= MIN_AMPLITUDE_DEG)
        .collect()
}

/// Percentile `p` (0..=100) of sorted values, linear interpolation (Hyndman-Fan type 7);
/// NaN for no values.
pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let h = (sorted.len() - 1) as f64 * p / 100.0;
    let lo = h.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    sorted[lo] + (h - lo as f64) * (sorted[hi] - sorted[lo])
}

/// Median of values (NaN for none).
pub fn median(values: &[f64]) -> f64 {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    v.sort_by(f64::total_cmp);
    percentile(&v, 50.0)
}

/// Range of motion of one measured joint angle within a set.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MeasureRom {
    /// Joint angle.
    pub joint: Joint,
    /// Direction that counts.
    pub direction: Direction,
    /// 2nd percentile, degrees.
    pub min_deg: f64,
    /// 98th percentile, degrees.
    pub max_deg: f64,
    /// `max_deg - min_deg`.
    pub range_deg: f64,
    /// How far the set went in the exercise's direction: `max_deg` (positive), `-min_deg`
    /// (negative) or `range_deg` (both), degrees.
    pub extent_deg: f64,
}

/// The end-range goal of a set and whether it was reached.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GoalOutcome {
    /// Goal amplitude, degrees.
    pub goal_deg: f64,
    /// Tolerance, degrees.
    pub tolerance_deg: f64,
    /// `peak >= goal - tolerance`.
    pub reached: bool,
    /// Repetitions whose own amplitude reached it.
    pub repetitions_reaching: usize,
}

/// Whether an amplitude reaches a goal: within the tolerance of it, or beyond.
pub fn reaches(amplitude_deg: f64, goal_deg: f64, tolerance_deg: f64) -> bool {
    amplitude_deg.is_finite() && amplitude_deg >= goal_deg - tolerance_deg.abs()
}

/// Everything the server stores about a set's motion.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SetAnalysis {
    /// Samples in the set.
    pub sample_count: usize,
    /// Repetitions of the primary measure.
    pub repetitions: Vec<SetRepetition>,
    /// Median amplitude of the repetitions (None without repetitions), degrees.
    pub peak_deg: Option<f64>,
    /// Range of motion per measured joint angle, primary first.
    pub measures: Vec<MeasureRom>,
    /// The goal, when the set had one.
    pub goal: Option<GoalOutcome>,
}

/// Analyses a set of `exercise`: `t_s` the set's sample times, `angle_of(joint)` the
/// samples of that joint angle (same length), and the goal if one was set.
pub fn analyse_set(
    exercise: ExerciseId,
    t_s: &[f64],
    angle_of: impl Fn(Joint) -> Vec<f64>,
    goal: Option<(f64, f64)>,
) -> SetAnalysis {
    let def = exercise.exercise();
    let primary: Measure = def.primary();
    let primary_values = angle_of(primary.joint);
    let repetitions = count_repetitions(primary.direction, t_s, &primary_values);
    let amplitudes: Vec<f64> = repetitions.iter().map(|r| r.amplitude_deg).collect();
    let peak_deg = (!amplitudes.is_empty()).then(|| median(&amplitudes));
    let measures = def
        .measures
        .iter()
        .map(|m| {
            let mut v: Vec<f64> = angle_of(m.joint)
                .into_iter()
                .filter(|x| x.is_finite())
                .collect();
            v.sort_by(f64::total_cmp);
            let (min_deg, max_deg) = if v.is_empty() {
                (0.0, 0.0)
            } else {
                (
                    percentile(&v, LOW_PERCENTILE),
                    percentile(&v, HIGH_PERCENTILE),
                )
            };
            let range_deg = max_deg - min_deg;
            MeasureRom {
                joint: m.joint,
                direction: m.direction,
                min_deg,
                max_deg,
                range_deg,
                extent_deg: match m.direction {
                    Direction::Positive => max_deg,
                    Direction::Negative => -min_deg,
                    Direction::Both => range_deg,
                },
            }
        })
        .collect();
    let goal = goal.map(|(goal_deg, tolerance_deg)| GoalOutcome {
        goal_deg,
        tolerance_deg,
        reached: peak_deg.is_some_and(|p| reaches(p, goal_deg, tolerance_deg)),
        repetitions_reaching: amplitudes
            .iter()
            .filter(|a| reaches(**a, goal_deg, tolerance_deg))
            .count(),
    });
    SetAnalysis {
        sample_count: t_s.len(),
        repetitions,
        peak_deg,
        measures,
        goal,
    }
}

/// A set found in a session recorded without set marks (an older agent, or a session
/// the patient did not run from a plan), attributed to a prescribed exercise.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Attribution {
    /// The exercise.
    pub exercise: ExerciseId,
    /// Index of the first and one past the last sample of the set.
    pub samples: (usize, usize),
}

/// Fewest repetitions that make an unmarked stretch of a session a set.
pub const MIN_ATTRIBUTED_REPETITIONS: usize = 3;

/// The sets of an unmarked session that can be attributed with certainty to one of the
/// `prescribed` exercises: an exercise whose primary measure has at least
/// [`MIN_ATTRIBUTED_REPETITIONS`] repetitions over the whole session, and no other
/// prescribed exercise on the same joint angle qualifies too (shoulder flexion and
/// reaching forward both raise the arm: such a session is left unattributed). One set per
/// exercise, from its first repetition's start to its last one's end. Never by joint
/// alone: only prescribed exercises are looked for.
pub fn attribute_unmarked(
    prescribed: &[ExerciseId],
    t_s: &[f64],
    angle_of: impl Fn(Joint) -> Vec<f64>,
) -> Vec<Attribution> {
    let mut unique: Vec<ExerciseId> = prescribed.to_vec();
    unique.sort();
    unique.dedup();
    let mut found: Vec<(ExerciseId, Joint, usize, usize)> = Vec::new();
    for id in unique {
        let p = id.exercise().primary();
        let reps = count_repetitions(p.direction, t_s, &angle_of(p.joint));
        if reps.len() < MIN_ATTRIBUTED_REPETITIONS {
            continue;
        }
        let (Some(first), Some(last)) = (reps.first(), reps.last()) else {
            continue;
        };
        let start = t_s.partition_point(|t| *t < first.start_s);
        let end = t_s.partition_point(|t| *t <= last.end_s);
        found.push((id, p.joint, start, end));
    }
    found
        .iter()
        .filter(|(id, joint, _, _)| {
            !found
                .iter()
                .any(|(other, j, _, _)| other != id && j == joint)
        })
        .map(|&(exercise, _, a, b)| Attribution {
            exercise,
            samples: (a, b),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    /// 100 Hz; one-sided bumps 0 -> amp -> 0 of 2 s every 3 s after 1 s of rest.
    fn bumps(amps: &[f64]) -> (Vec<f64>, Vec<f64>) {
        let n = ((2.0 + 3.0 * amps.len() as f64) * 100.0) as usize;
        let t: Vec<f64> = (0..n).map(|i| i as f64 / 100.0).collect();
        let x = t
            .iter()
            .map(|&t| {
                let k = ((t - 1.0) / 3.0).floor();
                if k < 0.0 || k as usize >= amps.len() {
                    return 0.0;
                }
                let u = t - 1.0 - 3.0 * k;
                if u < 2.0 {
                    amps[k as usize] * 0.5 * (1.0 - (PI * u).cos())
                } else {
                    0.0
                }
            })
            .collect();
        (t, x)
    }

    #[test]
    fn extension_counts_rest_movement_rest_with_positive_amplitude() {
        let (t, x) = bumps(&[40.0, 42.0, 38.0, 41.0]);
        let neg: Vec<f64> = x.iter().map(|v| -v).collect();
        let reps = count_repetitions(Direction::Negative, &t, &neg);
        assert_eq!(reps.len(), 4);
        for (k, r) in reps.iter().enumerate() {
            assert!(r.amplitude_deg > 35.0 && r.peak_deg < -35.0, "{r:?}");
            // The bump's bottom is at 1 + 3k + 1 s.
            assert!((r.peak_s - (2.0 + 3.0 * k as f64)).abs() < 0.02, "{r:?}");
            assert!(r.start_s < r.peak_s && r.peak_s < r.end_s);
        }
        // The same flexion movement is no extension: nothing counted.
        assert!(count_repetitions(Direction::Negative, &t, &x).is_empty());
        assert_eq!(count_repetitions(Direction::Positive, &t, &x).len(), 4);
    }

    #[test]
    fn goal_is_reached_within_tolerance_or_beyond_never_at_rest() {
        // Peaks 86..89 deg, goal 90 +- 5: reached; goal 100 +- 5: not.
        let (t, x) = bumps(&[86.0, 89.0, 87.0, 88.0, 88.5]);
        let a = analyse_set(
            ExerciseId::ShoulderFlexion,
            &t,
            |_| x.clone(),
            Some((90.0, 5.0)),
        );
        assert_eq!(a.repetitions.len(), 5);
        let peak = a.peak_deg.unwrap();
        // Median of the smoothed peaks: the 0.2 s average of 88 (1 - cos(pi u)) / 2 around
        // its top is 88 (1 + mean cos(pi dt)) / 2 over dt in +-0.1 s = 88 x 0.9918 = 87.28,
        // sampled at 100 Hz.
        assert!((peak - 87.28).abs() < 0.1, "{peak}");
        let g = a.goal.unwrap();
        assert!(g.reached);
        assert_eq!(g.repetitions_reaching, 5);
        let b = analyse_set(
            ExerciseId::ShoulderFlexion,
            &t,
            |_| x.clone(),
            Some((100.0, 5.0)),
        );
        assert!(!b.goal.unwrap().reached);
        // Standing still at 0 deg: no repetitions, no peak, goal not reached.
        let still = vec![0.0; t.len()];
        let c = analyse_set(
            ExerciseId::ShoulderFlexion,
            &t,
            |_| still.clone(),
            Some((0.0, 5.0)),
        );
        assert_eq!((c.repetitions.len(), c.peak_deg), (0, None));
        assert!(!c.goal.unwrap().reached);
        assert!(reaches(89.0, 90.0, 5.0) && reaches(120.0, 90.0, 5.0) && !reaches(84.9, 90.0, 5.0));
    }

    #[test]
    fn two_sided_amplitude_is_the_total_arc() {
        // Pronation +80 / supination -60, 4 s per cycle, 6 cycles.
        let t: Vec<f64> = (0..2600).map(|i| i as f64 / 100.0).collect();
        let x: Vec<f64> = t
            .iter()
            .map(|&t| {
                if !(1.0..25.0).contains(&t) {
                    return 0.0;
                }
                let v = (2.0 * PI * (t - 1.0) / 4.0).sin();
                if v > 0.0 { 80.0 * v } else { 60.0 * v }
            })
            .collect();
        let a = analyse_set(ExerciseId::ForearmPronation, &t, |_| x.clone(), None);
        assert_eq!(a.repetitions.len(), 6);
        for r in &a.repetitions {
            assert!((r.amplitude_deg - 140.0).abs() < 1.0, "{r:?}");
        }
        let m = a.measures[0];
        assert_eq!(m.joint, Joint::ForearmPronation);
        assert!((m.extent_deg - m.range_deg).abs() < 1e-12 && m.range_deg > 135.0);
    }

    #[test]
    fn unmarked_sessions_are_attributed_only_with_certainty() {
        let (t, x) = bumps(&[80.0, 85.0, 82.0, 84.0]);
        let zero = vec![0.0; t.len()];
        let shoulder = |j: Joint| {
            if j == Joint::ShoulderFlexion {
                x.clone()
            } else {
                zero.clone()
            }
        };
        // Prescribed shoulder flexion and elbow flexion: the shoulder set is found.
        let found = attribute_unmarked(
            &[ExerciseId::ShoulderFlexion, ExerciseId::ElbowFlexion],
            &t,
            shoulder,
        );
        assert_eq!(found.len(), 1);
        assert_eq!(found[0].exercise, ExerciseId::ShoulderFlexion);
        let (a, b) = found[0].samples;
        assert!(a > 0 && b <= t.len() && b - a > 1000, "{a}..{b}");
        // Not prescribed: nothing, even though the shoulder clearly moved.
        assert!(attribute_unmarked(&[ExerciseId::ElbowFlexion], &t, shoulder).is_empty());
        // Two prescribed exercises on the same joint angle: ambiguous, nothing.
        assert!(
            attribute_unmarked(
                &[ExerciseId::ShoulderFlexion, ExerciseId::ReachForward],
                &t,
                shoulder
            )
            .is_empty()
        );
        // Extension is prescribed, the patient did flexion: not an extension set.
        assert!(attribute_unmarked(&[ExerciseId::ShoulderExtension], &t, shoulder).is_empty());
    }
}
