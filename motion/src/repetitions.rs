//! Repetitions: telearm-exercise's detector (the one definition, re-exported here for the
//! motion tests and tools), and finding the exercised joint of a recording of unknown
//! exercise from the full joint-angle stream.

pub use telearm_exercise::repetitions::{
    Repetition, RepetitionConfig, detect_repetitions, robust_range_deg,
};

use crate::joints::{Joint, JointAngles};

/// Which joint a recording of unknown exercise exercises: the joint whose repetitions
/// move it most (sum over its detected repetitions of peak - trough). A plain "largest
/// range" would pick the elbow in a wrist exercise done with the elbow at 90 (the one-off
/// move into the starting posture is larger than each wrist repetition); repeated motion
/// is what an exercise is. None if no joint has a repetition.
pub fn exercised_joint(
    t_s: &[f64],
    angles: &[JointAngles],
    config: &RepetitionConfig,
) -> Option<Joint> {
    let mut best: Option<(Joint, f64)> = None;
    for joint in Joint::ALL {
        let series: Vec<f64> = angles.iter().map(|a| a.get(joint)).collect();
        let score: f64 = detect_repetitions(t_s, &series, config)
            .iter()
            .map(Repetition::range_deg)
            .sum();
        if score > 0.0 && best.is_none_or(|(_, b)| score > b) {
            best = Some((joint, score));
        }
    }
    best.map(|(j, _)| j)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Raised-cosine 0 -> 1 over [t0, t1].
    fn ramp(t: f64, t0: f64, t1: f64) -> f64 {
        let u = ((t - t0) / (t1 - t0)).clamp(0.0, 1.0);
        0.5 - 0.5 * (std::f64::consts::PI * u).cos()
    }

    /// A wrist-deviation exercise done with the elbow moved to 90 first: the elbow has
    /// the largest range, the wrist the repetitions; shoulder co-moves at 8 %. Noise is
    /// a fixed pseudo-random +-1 deg.
    #[test]
    fn exercised_joint_is_the_repeated_one() {
        let n = 3000;
        let t: Vec<f64> = (0..n).map(|k| k as f64 / 100.0).collect();
        let noise = |k: usize| ((k * 7919 % 200) as f64 / 100.0) - 1.0;
        let angles: Vec<JointAngles> = t
            .iter()
            .enumerate()
            .map(|(k, &t)| {
                let setup = ramp(t, 0.5, 2.0) - ramp(t, 28.0, 29.5);
                let dev = if (2.0..28.0).contains(&t) {
                    22.0 * (std::f64::consts::TAU * (t - 2.0) / 2.6).sin() + 7.0
                } else {
                    7.0 * setup
                };
                JointAngles {
                    elbow_flexion_deg: 90.0 * setup + noise(k),
                    forearm_pronation_deg: 80.0 * setup + noise(k + 1),
                    wrist_deviation_deg: dev + noise(k + 2),
                    wrist_flexion_deg: 0.08 * dev + noise(k + 3),
                    ..JointAngles::default()
                }
            })
            .collect();
        assert_eq!(
            exercised_joint(&t, &angles, &RepetitionConfig::default()),
            Some(Joint::WristDeviation)
        );
        let still = vec![JointAngles::default(); n];
        assert_eq!(
            exercised_joint(&t, &still, &RepetitionConfig::default()),
            None
        );
    }
}
