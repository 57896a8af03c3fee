//! The live trunk-compensation cue (issue 16): during a set, the thorax's angles relative
//! to its posture at the set's start, as the server's movement-quality analysis measures
//! them afterwards (telearm-exercise `quality::trunk_angles`: flexion, lateral lean, axial
//! rotation; the reference is the mean thorax orientation over the set's first
//! `reference_s`, 0.5 s). When one of them has stayed at or beyond the set's threshold
//! (less the same 1 deg measurement margin as the analysis) for [`PERSIST_S`], the patient
//! is told "Keep your back straight"; not again for [`REPEAT_AFTER_S`] while the lean
//! lasts, so that a patient who keeps leaning is reminded without being nagged.
//!
//! The persistence stands in for the analysis's zero-lag low-pass, which a live signal
//! cannot have: a single noisy sample must not raise the cue. Delay from the lean crossing
//! the threshold to the cue: `PERSIST_S` plus the filter's own lag (measured in
//! tests/engine_session.rs).

use telearm_exercise::quality::{QualityConfig, Quat, quat_mean, trunk_angles};
use telearm_wire::Side;

/// How long a lean must last before the cue, s.
pub const PERSIST_S: f64 = 0.05;
/// Least time between two cues, s.
pub const REPEAT_AFTER_S: f64 = 4.0;

/// The watch of one set.
#[derive(Debug, Clone)]
pub struct TrunkWatch {
    side: Side,
    threshold_deg: f64,
    margin_deg: f64,
    reference_s: f64,
    start_us: Option<i64>,
    collecting: Vec<Quat>,
    reference: Option<Quat>,
    over_since_us: Option<i64>,
    last_cue_us: Option<i64>,
}

impl TrunkWatch {
    /// A watch for a set with this trunk threshold (degrees).
    pub fn new(side: Side, threshold_deg: f64) -> Self {
        let q = QualityConfig::default();
        TrunkWatch {
            side,
            threshold_deg,
            margin_deg: q.trunk_margin_deg,
            reference_s: q.reference_s,
            start_us: None,
            collecting: Vec::new(),
            reference: None,
            over_since_us: None,
            last_cue_us: None,
        }
    }

    /// One sample of the set (session time, the thorax segment's orientation `[w, x, y,
    /// z]`, segment -> world); true when the cue is due now.
    pub fn push(&mut self, t_us: i64, thorax: Quat) -> bool {
        let start = *self.start_us.get_or_insert(t_us);
        let Some(reference) = self.reference else {
            self.collecting.push(thorax);
            if (t_us - start) as f64 * 1e-6 >= self.reference_s {
                self.reference = quat_mean(&self.collecting);
                self.collecting.clear();
            }
            return false;
        };
        let a = trunk_angles(reference, thorax, self.side);
        let beyond = a
            .flexion_deg
            .abs()
            .max(a.lateral_deg.abs())
            .max(a.axial_deg.abs())
            >= self.threshold_deg - self.margin_deg;
        if !beyond {
            self.over_since_us = None;
            return false;
        }
        let since = *self.over_since_us.get_or_insert(t_us);
        let lasted = (t_us - since) as f64 * 1e-6 >= PERSIST_S;
        let quiet = self
            .last_cue_us
            .is_none_or(|last| (t_us - last) as f64 * 1e-6 >= REPEAT_AFTER_S);
        if lasted && quiet {
            self.last_cue_us = Some(t_us);
            return true;
        }
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use telearm_exercise::quality::quat_axis_angle;

    /// A thorax leaning back by a raised cosine to 15 deg from 2 s to 4 s (upright
    /// before): the cue comes once, PERSIST_S after the lean passes 9 deg, not before;
    /// an upright set never cues.
    #[test]
    fn a_lean_beyond_the_threshold_cues_once_and_upright_never() {
        let lean = |t: f64| {
            let u = ((t - 2.0) / 2.0).clamp(0.0, 1.0);
            let deg = 15.0 * (0.5 - 0.5 * (std::f64::consts::PI * u).cos());
            // Leaning back: a positive rotation about the thorax's Z (right) axis.
            quat_axis_angle([0.0, 0.0, 1.0], deg.to_radians())
        };
        let mut w = TrunkWatch::new(Side::Right, 10.0);
        let mut cues = Vec::new();
        let mut crossed = None;
        for k in 0..600 {
            let t = k as f64 * 0.01;
            let q = lean(t);
            if crossed.is_none() && 2.0 * q[3].atan2(q[0]).to_degrees() >= 9.0 {
                crossed = Some(t);
            }
            if w.push((t * 1e6) as i64, q) {
                cues.push(t);
            }
        }
        let crossed = crossed.expect("the lean passes 9 deg");
        assert_eq!(cues.len(), 1, "{cues:?}");
        let delay = cues[0] - crossed;
        assert!(
            (PERSIST_S - 0.011..=PERSIST_S + 0.011).contains(&delay),
            "{delay}"
        );

        let mut still = TrunkWatch::new(Side::Right, 10.0);
        for k in 0..600 {
            let wobble = 1.5 * (k as f64 * 0.05).sin();
            let q = quat_axis_angle([1.0, 0.0, 0.0], wobble.to_radians());
            assert!(!still.push(k * 10_000, q));
        }
    }
}
