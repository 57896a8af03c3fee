//! The pose phases' meters: how still the patient holds the calibration pose.

use std::collections::VecDeque;

use nalgebra::UnitQuaternion;

/// Window over which stillness is judged, s: the segment calibration's reference window
/// (telearm_motion::segment::SegmentCalibrationConfig, `reference_window_s`).
pub const WINDOW_S: f64 = 0.8;
/// Rotation of a sensor within the window that counts as moving, deg: the calibration's
/// `still_max_deg` (the pose is refused beyond it).
pub const STILL_MAX_DEG: f64 = 5.0;

/// Stillness 0..1 from the sensors' orientations: 1 minus the largest rotation of any
/// sensor over the last [`WINDOW_S`] (from the window's oldest orientation), as a share
/// of [`STILL_MAX_DEG`]; 0 at or beyond it. A patient the calibration accepts as still
/// reads close to 1.
#[derive(Debug, Default)]
pub struct StillnessMeter {
    window: VecDeque<(f64, [UnitQuaternion<f64>; 4])>,
}

impl StillnessMeter {
    /// Forgets the window (a new pose, a re-plug).
    pub fn reset(&mut self) {
        self.window.clear();
    }

    /// Adds a step's sensor orientations at `t_s`; returns the stillness.
    pub fn push(&mut self, t_s: f64, sensors: &[UnitQuaternion<f64>; 4]) -> f64 {
        if self.window.back().is_some_and(|(t, _)| t_s < *t) {
            self.window.clear();
        }
        self.window.push_back((t_s, *sensors));
        while self
            .window
            .front()
            .is_some_and(|(t, _)| t_s - *t > WINDOW_S)
        {
            self.window.pop_front();
        }
        let Some((_, oldest)) = self.window.front() else {
            return 0.0;
        };
        let mut worst_deg: f64 = 0.0;
        for (_, q) in &self.window {
            for k in 0..4 {
                worst_deg = worst_deg.max(oldest[k].angle_to(&q[k]).to_degrees());
            }
        }
        (1.0 - worst_deg / STILL_MAX_DEG).clamp(0.0, 1.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn still_reads_one_and_turning_reads_zero() {
        let mut m = StillnessMeter::default();
        let q = UnitQuaternion::identity();
        let mut s = 0.0;
        for i in 0..100 {
            s = m.push(f64::from(i) * 0.01, &[q; 4]);
        }
        assert_eq!(s, 1.0);
        // The hand turns 2.5 deg within the window: half way to the limit.
        let turned = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 2.5f64.to_radians());
        s = m.push(1.0, &[q, q, q, turned]);
        assert!((s - 0.5).abs() < 1e-9, "{s}");
        // Turning 20 deg a second: moving.
        for i in 0..100 {
            let a = (f64::from(i) * 0.2).to_radians();
            let r = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), a);
            s = m.push(1.01 + f64::from(i) * 0.01, &[r; 4]);
        }
        assert_eq!(s, 0.0);
    }
}
