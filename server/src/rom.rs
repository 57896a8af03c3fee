//! Range of motion of one session, per joint.
//!
//! - `min_deg` / `max_deg` are the 2nd and 98th percentiles of the joint's samples (linear
//!   interpolation between order statistics), so up to 2 % of the samples at either end
//!   (spikes, a sensor knocked) do not move them; `range_deg = max_deg - min_deg`. The raw
//!   extremes are reported beside them.
//! - Repetitions: a small detector of our own (telearm-motion's repetition module was empty
//!   when this was written). The movement direction is the side of zero with the larger
//!   robust extreme; in that direction, with `lo`/`hi` the robust extremes, a repetition
//!   starts when the angle rises above `lo + 0.6 (hi - lo)` and ends when it falls back below
//!   `lo + 0.3 (hi - lo)` (hysteresis, so noise smaller than 30 % of the range does not
//!   count twice). Its peak is the extreme reached between the two crossings. A joint whose
//!   robust range is below [`MIN_REPETITION_RANGE_DEG`] has no repetitions.
//! - Time in target: sum of the sample intervals (each capped at 2 nominal periods, so
//!   gaps do not count) whose starting sample lies within the prescribed [min, max].
//! - Quality: a gap is an interval longer than 2.5 nominal periods. `good` needs calibration
//!   quality >= 0.8 and gaps <= 1 % of the duration; `fair` needs >= 0.5 and <= 5 %;
//!   otherwise `poor`.

use serde::{Deserialize, Serialize};
use telearm_wire::{JOINT_COUNT, Joint, Sample};

use crate::store::JointTarget;

/// Lower robust percentile.
pub const LOW_PERCENTILE: f64 = 2.0;
/// Upper robust percentile.
pub const HIGH_PERCENTILE: f64 = 98.0;
/// Below this robust range a joint is considered still (no repetitions).
pub const MIN_REPETITION_RANGE_DEG: f64 = 10.0;
/// Repetition start threshold as a fraction of the range.
pub const REP_ENTER: f64 = 0.6;
/// Repetition end threshold as a fraction of the range.
pub const REP_EXIT: f64 = 0.3;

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
    /// Completed repetitions.
    pub repetitions: usize,
    /// Peak angle of each repetition, degrees.
    pub repetition_peaks_deg: Vec<f64>,
    /// Prescribed target, if any.
    pub target: Option<(f64, f64)>,
    /// Seconds within the target.
    pub time_in_target_s: Option<f64>,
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
}

/// Percentile `p` (0..=100) of sorted values, linear interpolation (Hyndman-Fan type 7).
pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let h = (sorted.len() - 1) as f64 * p / 100.0;
    let lo = h.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    sorted[lo] + (h - lo as f64) * (sorted[hi] - sorted[lo])
}

/// Repetition peaks of a signal with robust extremes `lo..hi` (see module doc).
pub fn repetitions(values: &[f64], lo: f64, hi: f64) -> Vec<f64> {
    if hi - lo < MIN_REPETITION_RANGE_DEG {
        return Vec::new();
    }
    // Work in the direction of the larger excursion from zero.
    let dir = if hi.abs() >= lo.abs() { 1.0 } else { -1.0 };
    let (base, top) = if dir > 0.0 { (lo, hi) } else { (-hi, -lo) };
    let enter = base + REP_ENTER * (top - base);
    let exit = base + REP_EXIT * (top - base);
    let mut peaks = Vec::new();
    let mut in_rep = false;
    let mut peak = f64::NEG_INFINITY;
    for &v in values {
        let s = dir * v;
        if in_rep {
            peak = peak.max(s);
            if s < exit {
                peaks.push(dir * peak);
                in_rep = false;
            }
        } else if s > enter {
            in_rep = true;
            peak = s;
        }
    }
    peaks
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
        let peaks = repetitions(&values, min_deg, max_deg);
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
            repetitions: peaks.len(),
            repetition_peaks_deg: peaks,
            target,
            time_in_target_s,
        });
    }
    let gap_fraction = if duration_s > 0.0 {
        gap_total_s / duration_s
    } else {
        0.0
    };
    let mut reasons = Vec::new();
    let mut flag = QualityFlag::Good;
    let mut lower = |f: QualityFlag, why: String| {
        reasons.push(why);
        if matches!(
            (flag, f),
            (QualityFlag::Good, _) | (QualityFlag::Fair, QualityFlag::Poor)
        ) {
            flag = f;
        }
    };
    if n < 2 {
        lower(QualityFlag::Poor, "fewer than 2 samples".into());
    }
    if calibration_quality < 0.5 {
        lower(
            QualityFlag::Poor,
            format!("calibration quality {calibration_quality:.2} < 0.5"),
        );
    } else if calibration_quality < 0.8 {
        lower(
            QualityFlag::Fair,
            format!("calibration quality {calibration_quality:.2} < 0.8"),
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
        quality: Quality {
            flag,
            calibration_quality,
            gap_count,
            gap_total_s,
            longest_gap_s,
            reasons,
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    /// Samples at 100 Hz with elbow = 45 - 45 cos(2 pi f t) (0..90 deg) and shoulder
    /// flexion = -20 * sin (an extension-dominant small movement).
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
        for p in &elbow.repetition_peaks_deg {
            assert!((p - 90.0).abs() < 0.01, "{p}");
        }
        // Half of each cycle is above 45 deg: 25 s of 50, give or take one 10 ms sample
        // per crossing (2 crossings x 10 cycles).
        let tit = elbow.time_in_target_s.unwrap();
        assert!((tit - 25.0).abs() <= 0.2 + 1e-9, "{tit}");
        // Shoulder: extension-only half-sine bumps to -30: repetitions counted downward.
        let sh = &r.joints[Joint::ShoulderFlexion.index()];
        assert_eq!(sh.repetitions, 10);
        assert!(
            sh.repetition_peaks_deg
                .iter()
                .all(|p| (p + 30.0).abs() < 0.01)
        );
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

    #[test]
    fn noise_below_hysteresis_does_not_add_repetitions() {
        let mut s = session(50.0, 0.2);
        for (i, x) in s.iter_mut().enumerate() {
            // +-10 deg alternating noise (< 30 % of a 90 deg range).
            let e = if i % 2 == 0 { 10.0 } else { -10.0 };
            x.angles_deg[Joint::ElbowFlexion.index()] += e;
        }
        let r = compute(&s, 100.0, 0.95, &[]);
        assert_eq!(r.joints[Joint::ElbowFlexion.index()].repetitions, 10);
    }
}
