//! Sensor-to-segment calibration from the calibration pose and the forward raise, and the
//! streaming pipeline (four sensor orientations in, joint angles out) the agent runs.
//!
//! A sensor sits on its segment at an unknown constant orientation, `q_W,seg = q_W,S q_S,seg`
//! (docs/joint-angles.md, "Frames"). Calibration finds each `q_S,seg` from the start of
//! every recording (BRIEF.md, `angles`):
//!
//! 1. Calibration pose (at least `static_duration_s`, 2 s, until the raise starts): every
//!    segment frame equals the body frame B, whose Y axis is up. Each sensor's own
//!    inclination gives Y_B in its frame: `y_S = q_W,S^-1 z_W`, averaged over the
//!    reference window: the `reference_window_s` (0.8 s) that end just before the raise
//!    starts (the raise is detected when the upper arm passes `onset_deg` against a rolling
//!    average, then traced back to where it left the pose). Using the end of the pose,
//!    and never its first `settle_s` (1 s), lets the orientation filters converge first
//!    (their gyro-bias estimate settles once they detect rest, about 1.5 s in). Everybody
//!    must be still in that window: each arm sensor relative to the thorax sensor, and the
//!    thorax sensor in the world.
//! 2. Forward raise (within the next `raise_window_s`, 5 s): the straight arm swings
//!    about Z_B (shoulder flexion is the swing `exp([(0, 0, flexion)]x)` in the thorax
//!    frame, the elbow's flexion axis is the same Z, docs/joint-angles.md). Each arm
//!    segment's long axis is known in its sensor's frame (the vertical of the pose); its
//!    direction relative to the thorax sensor, `q_T,S(t) y_S`, moves from the pose
//!    direction d0 to d(t), and the swing axis d0 x d(t) is Z_B in the thorax sensor's
//!    frame, whatever the trunk does. The swing, unlike the full rotation axis, ignores
//!    any twist about the long axis during the raise (a little internal rotation is
//!    natural). The upper-arm and forearm axes over the upper half of the raise are
//!    averaged into one Z_B, which is mapped into every sensor's frame and made
//!    perpendicular to that sensor's vertical; X = Y x Z completes the frame.
//!
//! Mapping one common Z_B into every sensor makes all segment frames coincide in the pose
//! (every angle exactly 0 there) and absorbs constant heading offsets between sensors into
//! the mounting.
//!
//! Without a common heading (6D, `shared_heading: false`) a heading offset between two
//! sensors' world frames is a turn about the vertical, which no constant mounting absorbs
//! once the segments move (and which makes the raise axes disagree, so the raise would be
//! refused as a bent arm). The raise gives the forearm's and hand's turn relative to the
//! upper arm's ([`SegmentMounting::heading_alignment_rad`]); the pose and the raise are
//! read again through it before the steps above.
//!
//! What cannot be detected: the pose and the raise are the only anatomical references, so
//! a straight raise in any vertical plane (sideways, or backward) is indistinguishable from
//! a forward raise by a patient facing another way. Detected: movement during the pose, a
//! missing, too small or too large raise, a raise that leaves its plane (the swing axis
//! wanders: e.g. forward then sideways, or diagonally across the body), and a bent elbow
//! or wrist. A twist of the arm during the raise is harmless and accepted.
//!
//! Layout: the segment calibration is here; the streaming pipeline built on it (and its
//! offline form) is `pipeline.rs`; the tests of both are `tests.rs`.

use crate::heading::{HeadingSettings, JointHeading};
use crate::joints::{ArmPose, SegmentOrientations, Side, arm_pose};
use nalgebra::{Matrix3, Quaternion, Rotation3, UnitQuaternion, Vector3};

pub use telearm_body::Segment;

mod pipeline;
#[cfg(test)]
mod tests;

pub use pipeline::{AnglePipeline, OfflineAngles, PipelineOutput, offline_arm_poses};

/// Thresholds of the calibration protocol. Defaults follow BRIEF.md (>= 2 s pose, raise
/// to about 90 deg within the next 5 s).
#[derive(Debug, Clone, PartialEq)]
pub struct SegmentCalibrationConfig {
    /// Shortest calibration pose, from the first sample, s.
    pub static_duration_s: f64,
    /// Start of the pose never used: the orientation filter's initial transient, s.
    pub settle_s: f64,
    /// Length of the reference window averaged for the pose, s.
    pub reference_window_s: f64,
    /// Gap between the end of the reference window and the detected raise onset, s
    /// (the raise has started before it passes `onset_deg`).
    pub onset_margin_s: f64,
    /// Largest orientation excursion from the average in the reference window, deg.
    pub still_max_deg: f64,
    /// The raise must start within this time after `static_duration_s` and end within
    /// this time after it starts, s.
    pub raise_window_s: f64,
    /// Upper-arm rotation (relative to the thorax, from the reference window's average)
    /// that marks the start of the raise, deg.
    pub onset_deg: f64,
    /// Smallest and largest accepted peak of the raise, deg.
    pub min_raise_deg: f64,
    pub max_raise_deg: f64,
    /// Below this upper-arm rotation after the peak the arm counts as lowered, deg.
    pub lowered_deg: f64,
    /// Largest wander of the upper arm's rotation axis during the raise (planarity), deg.
    pub max_axis_wander_deg: f64,
    /// Largest disagreement of forearm and hand with the upper arm (rotation angle; for
    /// the forearm also the axis), deg: elbow and wrist straight.
    pub max_bend_deg: f64,
    /// Whether the orientation filters share one heading. True in 9D (the magnetic north:
    /// every sensor's world frame is the same). False in 6D: each filter starts from its
    /// own arbitrary heading, so each sensor's world frame is turned about the vertical
    /// by its own unknown angle; the raise then gives the forearm's and hand's turn
    /// relative to the upper arm's ([`SegmentMounting::heading_alignment_rad`]). Default true.
    pub shared_heading: bool,
}

impl Default for SegmentCalibrationConfig {
    fn default() -> Self {
        SegmentCalibrationConfig {
            static_duration_s: 2.0,
            settle_s: 1.0,
            reference_window_s: 0.8,
            onset_margin_s: 0.5,
            still_max_deg: 5.0,
            raise_window_s: 5.0,
            onset_deg: 10.0,
            min_raise_deg: 45.0,
            max_raise_deg: 150.0,
            lowered_deg: 20.0,
            max_axis_wander_deg: 15.0,
            max_bend_deg: 25.0,
            shared_heading: true,
        }
    }
}

/// Why a calibration failed, with what the patient should do. Times are seconds from the
/// first sample.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibrationError {
    #[error(
        "the {segment} moved {moved_deg:.1} deg during the calibration pose (t = {from_s:.1}..{to_s:.1} s): stand still with the arms hanging for 3 s, then raise the arm"
    )]
    MovedDuringPose {
        segment: Segment,
        moved_deg: f64,
        from_s: f64,
        to_s: f64,
    },
    #[error(
        "the arm started moving {moved_at_s:.1} s after the start, before the calibration pose was complete: hold the pose (arms hanging, palms to the thighs) for at least {min_s:.0} s, then raise the arm"
    )]
    PoseTooShort { moved_at_s: f64, min_s: f64 },
    #[error(
        "the recording ended {duration_s:.1} s after its start, inside the calibration (pose and forward raise need about 7 s)"
    )]
    EndedDuringCalibration { duration_s: f64 },
    #[error(
        "no forward raise of the arm between t = {from_s:.1} and {to_s:.1} s: after the pose, raise the straight arm forward to shoulder height and lower it"
    )]
    RaiseMissing { from_s: f64, to_s: f64 },
    #[error(
        "the forward raise reached only {peak_deg:.0} deg (at least {min_deg:.0} needed): raise the straight arm forward to shoulder height"
    )]
    RaiseTooSmall { peak_deg: f64, min_deg: f64 },
    #[error(
        "the forward raise went to {peak_deg:.0} deg (at most {max_deg:.0}): raise the arm to shoulder height only"
    )]
    RaiseTooLarge { peak_deg: f64, max_deg: f64 },
    #[error(
        "the raise did not stay in one plane (its swing axis wandered {wander_deg:.0} deg): raise the straight arm forward, not across the body, and lower it the same way"
    )]
    RaiseNotPlanar { wander_deg: f64 },
    #[error(
        "the {segment} did not move with the upper arm during the raise ({bend_deg:.0} deg apart): keep the elbow and wrist straight"
    )]
    ArmNotStraight { segment: Segment, bend_deg: f64 },
    #[error("time does not increase at t = {t_s} s (previous {previous_s} s)")]
    TimeNotIncreasing { t_s: f64, previous_s: f64 },
}

/// The calibration result: each sensor's constant mounting `q_S,seg` (segment frame to
/// sensor frame), in [`Segment::ALL`] order.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SegmentMounting {
    pub sensor_to_segment: [UnitQuaternion<f64>; 4],
    /// Each sensor's world frame turned into the upper arm's: a rotation `A = Rz(psi)`
    /// about the vertical, `q_W,S = A q_W',S`; `psi` in rad (0 with `shared_heading`, and
    /// always for the thorax and upper arm). Without a common heading (6D) the forward
    /// raise gives it for the forearm and hand: the straight arm swings all three about
    /// one horizontal axis, and each sensor sees that axis in its own world frame turned
    /// by its own heading.
    pub heading_alignment_rad: [f64; 4],
    /// Peak upper-arm rotation of the forward raise, deg (for the calibration report).
    pub raise_peak_deg: f64,
}

impl SegmentMounting {
    /// Segment orientations `q_W,seg = A q_W',S q_S,seg` from the four sensor
    /// orientations (`A`: [`SegmentMounting::heading_alignment_rad`]).
    pub fn segments(&self, sensors: &[UnitQuaternion<f64>; 4]) -> SegmentOrientations {
        let m = &self.sensor_to_segment;
        let a = self.heading_alignment_rad.map(yaw);
        SegmentOrientations {
            thorax: a[0] * sensors[0] * m[0],
            upper_arm: a[1] * sensors[1] * m[1],
            forearm: a[2] * sensors[2] * m[2],
            hand: a[3] * sensors[3] * m[3],
        }
    }
}

/// A rotation about the world's vertical by `rad`.
fn yaw(rad: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), rad)
}

/// Where the calibration stands after a sample.
#[derive(Debug, Clone, PartialEq)]
pub enum CalibrationProgress {
    /// Hold the calibration pose for this many more seconds.
    HoldStill {
        remaining_s: f64,
    },
    /// Pose accepted; waiting for the forward raise (this many seconds left).
    RaiseArm {
        remaining_s: f64,
    },
    /// Raise under way; its largest rotation so far.
    Raising {
        peak_deg: f64,
    },
    Done(SegmentMounting),
    Failed(CalibrationError),
}

/// How far before the rolling reference window a raise is traced back to its start, s.
const RAISE_TRACE_BACK_S: f64 = 2.0;
/// The raise starts where the upper arm leaves the pose by this much, deg (above the
/// filter's noise, well below `onset_deg`).
const RAISE_START_DEG: f64 = 0.75;
/// Gap between the end of the final reference window and the traced raise start, s.
const RAISE_START_GUARD_S: f64 = 0.2;

/// Per arm sensor (upper arm, forearm, hand), relative to the thorax sensor at time t
/// since the pose: rotation angle (rad) and axis in the thorax sensor's pose frame.
#[derive(Debug, Clone, Copy)]
struct RaiseSample {
    angle_rad: [f64; 3],
    axis_t: [Vector3<f64>; 3],
    /// Change since the pose of the elbow (forearm relative to upper arm) and of the
    /// wrist (hand relative to forearm), rad.
    bend_rad: [f64; 2],
}

#[derive(Debug, Clone)]
enum State {
    Pose {
        samples: std::collections::VecDeque<(f64, [UnitQuaternion<f64>; 4])>,
    },
    Raise {
        reference: PoseReference,
        /// The pose's reference window (raw `q_W,S`) and its time span, s: the reference
        /// is computed again from it once the raise has given the headings (6D).
        pose_window: Vec<[UnitQuaternion<f64>; 4]>,
        pose_span_s: (f64, f64),
        onset_s: f64,
        peak_rad: f64,
        samples: Vec<RaiseSample>,
        /// The raise's raw `q_W,S`, one per entry of `samples`.
        raw: Vec<[UnitQuaternion<f64>; 4]>,
    },
    Finished(Result<SegmentMounting, CalibrationError>),
}

/// Averages over the calibration pose.
#[derive(Debug, Clone)]
struct PoseReference {
    /// Each sensor's vertical (Y_B) in its own frame.
    vertical_s: [Vector3<f64>; 4],
    /// Orientation of each arm sensor relative to the thorax sensor, `q_T,S` (index 0
    /// unused: identity).
    relative: [UnitQuaternion<f64>; 4],
}

/// The calibration state machine: feed it the four sensor orientations `q_W,S` of each
/// time step (from the first sample of the recording) until it reports `Done` or `Failed`.
#[derive(Debug, Clone)]
pub struct SegmentCalibrator {
    config: SegmentCalibrationConfig,
    t0_s: Option<f64>,
    last_t_s: Option<f64>,
    state: State,
}

/// Sign-aligned normalised mean: adequate for the tightly clustered orientations of a
/// still pose (the chordal L2 mean).
fn mean_quaternion<'a>(
    qs: impl Iterator<Item = &'a UnitQuaternion<f64>>,
) -> Option<UnitQuaternion<f64>> {
    let mut sum = Quaternion::new(0.0, 0.0, 0.0, 0.0);
    let mut first: Option<Quaternion<f64>> = None;
    for q in qs {
        let q = q.into_inner();
        let reference = *first.get_or_insert(q);
        sum += if q.dot(&reference) < 0.0 { -q } else { q };
    }
    (sum.norm() > 1e-12).then(|| UnitQuaternion::new_normalize(sum))
}

fn angle_between(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    a.cross(b).norm().atan2(a.dot(b))
}

/// A segment frame in a sensor frame from its Y (vertical in the pose) and an approximate
/// Z: Z is made perpendicular to Y, X = Y x Z. The columns of R_S,seg are the segment
/// axes written in the sensor frame.
fn frame_from_y_z(y: &Vector3<f64>, z_approx: &Vector3<f64>) -> Option<UnitQuaternion<f64>> {
    let y = y.try_normalize(1e-9)?;
    let z = (z_approx - y * y.dot(z_approx)).try_normalize(1e-6)?;
    let x = y.cross(&z);
    let m = Matrix3::from_columns(&[x, y, z]);
    Some(UnitQuaternion::from_rotation_matrix(
        &Rotation3::from_matrix_unchecked(m),
    ))
}

impl SegmentCalibrator {
    pub fn new(config: SegmentCalibrationConfig) -> Self {
        SegmentCalibrator {
            config,
            t0_s: None,
            last_t_s: None,
            state: State::Pose {
                samples: std::collections::VecDeque::new(),
            },
        }
    }

    pub fn config(&self) -> &SegmentCalibrationConfig {
        &self.config
    }

    /// The result, once the calibration has finished.
    pub fn result(&self) -> Option<&Result<SegmentMounting, CalibrationError>> {
        match &self.state {
            State::Finished(r) => Some(r),
            _ => None,
        }
    }

    fn progress_of_result(
        result: &Result<SegmentMounting, CalibrationError>,
    ) -> CalibrationProgress {
        match result {
            Ok(m) => CalibrationProgress::Done(*m),
            Err(e) => CalibrationProgress::Failed(e.clone()),
        }
    }

    fn finish(&mut self, result: Result<SegmentMounting, CalibrationError>) -> CalibrationProgress {
        let progress = Self::progress_of_result(&result);
        self.state = State::Finished(result);
        progress
    }

    /// One time step: `t_s` seconds (increasing) and the sensor orientations `q_W,S` in
    /// [`Segment::ALL`] order. After `Done`/`Failed` it keeps returning that result.
    pub fn push(&mut self, t_s: f64, sensors: &[UnitQuaternion<f64>; 4]) -> CalibrationProgress {
        if let State::Finished(result) = &self.state {
            return Self::progress_of_result(result);
        }
        if let Some(previous_s) = self.last_t_s
            && t_s.partial_cmp(&previous_s) != Some(std::cmp::Ordering::Greater)
        {
            return self.finish(Err(CalibrationError::TimeNotIncreasing { t_s, previous_s }));
        }
        self.last_t_s = Some(t_s);
        let t0 = *self.t0_s.get_or_insert(t_s);
        let t = t_s - t0;
        let cfg = self.config.clone();

        match &mut self.state {
            State::Pose { samples } => {
                samples.push_back((t, *sensors));
                // Keep the rolling window, the onset margin and room to trace a slow raise
                // back to its start.
                let window_end = t - cfg.onset_margin_s;
                let window_start = window_end - cfg.reference_window_s;
                let keep_from = (window_start - RAISE_TRACE_BACK_S).max(cfg.settle_s);
                while samples.front().is_some_and(|(ts, _)| *ts < keep_from) {
                    samples.pop_front();
                }
                let ready_s = cfg
                    .static_duration_s
                    .max(cfg.settle_s + cfg.reference_window_s + cfg.onset_margin_s);
                if t < ready_s {
                    return CalibrationProgress::HoldStill {
                        remaining_s: ready_s - t,
                    };
                }
                let window: Vec<&[UnitQuaternion<f64>; 4]> = samples
                    .iter()
                    .filter(|(ts, _)| *ts >= window_start && *ts <= window_end)
                    .map(|(_, q)| q)
                    .collect();
                let upper_now = relative_to_thorax(sensors, 1);
                let upper_mean = mean_quaternion(
                    window
                        .iter()
                        .map(|q| relative_to_thorax(q, 1))
                        .collect::<Vec<_>>()
                        .iter(),
                );
                let moved_deg = upper_mean
                    .map(|m| m.angle_to(&upper_now).to_degrees())
                    .unwrap_or(0.0);
                let raise_deadline = cfg.static_duration_s + cfg.raise_window_s;
                if moved_deg <= cfg.onset_deg {
                    if t > raise_deadline {
                        return self.finish(Err(CalibrationError::RaiseMissing {
                            from_s: cfg.static_duration_s,
                            to_s: raise_deadline,
                        }));
                    }
                    return CalibrationProgress::RaiseArm {
                        remaining_s: raise_deadline - t,
                    };
                }
                // The raise passed `onset_deg` now; trace it back to where it left the
                // pose (within `RAISE_START_DEG` of the rolling average), and average the
                // window just before that, so no raise motion leaks into the reference.
                let Some(upper_mean) = upper_mean else {
                    return self.finish(Err(CalibrationError::EndedDuringCalibration {
                        duration_s: t,
                    }));
                };
                let start_s = samples
                    .iter()
                    .rev()
                    .find(|(_, q)| {
                        upper_mean.angle_to(&relative_to_thorax(q, 1)).to_degrees()
                            <= RAISE_START_DEG
                    })
                    .map(|(ts, _)| *ts)
                    .unwrap_or(window_end);
                if start_s < cfg.static_duration_s {
                    return self.finish(Err(CalibrationError::PoseTooShort {
                        moved_at_s: start_s,
                        min_s: cfg.static_duration_s,
                    }));
                }
                let end_s = start_s - RAISE_START_GUARD_S;
                let begin_s = (end_s - cfg.reference_window_s).max(cfg.settle_s);
                let window: Vec<&[UnitQuaternion<f64>; 4]> = samples
                    .iter()
                    .filter(|(ts, _)| *ts >= begin_s && *ts <= end_s)
                    .map(|(_, q)| q)
                    .collect();
                match pose_reference(&window, begin_s, end_s, &cfg) {
                    Ok(reference) => {
                        let sample = raise_sample(&reference, sensors);
                        let peak_rad = sample.angle_rad[0];
                        self.state = State::Raise {
                            reference,
                            pose_window: window.into_iter().copied().collect(),
                            pose_span_s: (begin_s, end_s),
                            onset_s: t,
                            peak_rad,
                            samples: vec![sample],
                            raw: vec![*sensors],
                        };
                        CalibrationProgress::Raising {
                            peak_deg: peak_rad.to_degrees(),
                        }
                    }
                    Err(e) => self.finish(Err(e)),
                }
            }
            State::Raise {
                reference,
                onset_s,
                peak_rad,
                samples,
                raw,
                ..
            } => {
                let sample = raise_sample(reference, sensors);
                let angle = sample.angle_rad[0];
                let peak_deg = peak_rad.to_degrees();
                let lowered = peak_deg >= cfg.min_raise_deg && angle.to_degrees() < cfg.lowered_deg;
                if lowered || t > *onset_s + cfg.raise_window_s {
                    let result = self.evaluate();
                    return self.finish(result);
                }
                *peak_rad = peak_rad.max(angle);
                samples.push(sample);
                raw.push(*sensors);
                CalibrationProgress::Raising {
                    peak_deg: peak_rad.to_degrees(),
                }
            }
            State::Finished(result) => Self::progress_of_result(result),
        }
    }

    /// The data ended: finish with what was seen (a raise that reached its peak counts).
    pub fn finish_at_end(&mut self) -> Result<SegmentMounting, CalibrationError> {
        let duration_s = match (self.t0_s, self.last_t_s) {
            (Some(t0), Some(t1)) => t1 - t0,
            _ => 0.0,
        };
        let result = match &self.state {
            State::Finished(result) => result.clone(),
            State::Raise { .. } => self.evaluate(),
            _ => Err(CalibrationError::EndedDuringCalibration { duration_s }),
        };
        self.state = State::Finished(result.clone());
        result
    }

    /// The mounting from the pose and the raise seen so far (in the `Raise` state). With
    /// `shared_heading` off, the forearm's and hand's world frames are first turned into
    /// the upper arm's (`heading_alignment`) and the pose and raise are read again
    /// through that turn; then the same checks and frames as with a common heading.
    fn evaluate(&self) -> Result<SegmentMounting, CalibrationError> {
        let State::Raise {
            reference,
            pose_window,
            pose_span_s,
            peak_rad,
            samples,
            raw,
            ..
        } = &self.state
        else {
            return Err(CalibrationError::EndedDuringCalibration {
                duration_s: self.last_t_s.unwrap_or(0.0) - self.t0_s.unwrap_or(0.0),
            });
        };
        let cfg = &self.config;
        if cfg.shared_heading {
            return evaluate_raise(reference, *peak_rad, samples, cfg);
        }
        let alignment_rad = heading_alignment(reference, *peak_rad, samples, raw);
        let alignment = alignment_rad.map(yaw);
        let align = |q: &[UnitQuaternion<f64>; 4]| -> [UnitQuaternion<f64>; 4] {
            std::array::from_fn(|i| alignment[i] * q[i])
        };
        let window: Vec<[UnitQuaternion<f64>; 4]> = pose_window.iter().map(align).collect();
        let window: Vec<&[UnitQuaternion<f64>; 4]> = window.iter().collect();
        let reference = pose_reference(&window, pose_span_s.0, pose_span_s.1, cfg)?;
        let samples: Vec<RaiseSample> = raw
            .iter()
            .map(|q| raise_sample(&reference, &align(q)))
            .collect();
        let mounting = evaluate_raise(&reference, *peak_rad, &samples, cfg)?;
        Ok(SegmentMounting {
            heading_alignment_rad: alignment_rad,
            ..mounting
        })
    }
}

/// Without a common heading (6D): the turn about the vertical that takes each arm
/// sensor's world frame into the upper arm's, from the forward raise. The straight arm
/// swings about one horizontal axis `a`; a sensor whose world frame is turned by `psi`
/// sees the swing of its segment's long axis `d` (vertical in the pose: `d0 = z`) about
/// `Rz(-psi) a`. So over the raise's upper half (well-defined swings) the mean swing axis
/// `a_i = mean(z x d_i)` of each sensor gives `psi_i = atan2(z . (a_i x a_ua), a_i . a_ua)`,
/// and `Rz(psi_i) a_i = a_ua`. The thorax does not move in the raise and the upper arm is
/// the reference: theirs stay 0 (the thorax's turn is absorbed by its mounting,
/// exact while the trunk keeps the pose's lean; docs/joint-angles.md, 6D).
fn heading_alignment(
    reference: &PoseReference,
    peak_rad: f64,
    samples: &[RaiseSample],
    raw: &[[UnitQuaternion<f64>; 4]],
) -> [f64; 4] {
    let mut axes = [Vector3::zeros(); 4];
    for (sample, q) in samples.iter().zip(raw) {
        if sample.angle_rad[0] < 0.5 * peak_rad {
            continue;
        }
        for i in 1..4 {
            let d = q[i] * reference.vertical_s[i];
            axes[i] += Vector3::z()
                .cross(&d)
                .try_normalize(1e-6)
                .unwrap_or_default();
        }
    }
    let mut alignment = [0.0; 4];
    let reference_axis = axes[1];
    for (psi, axis) in alignment.iter_mut().zip(&axes).skip(2) {
        if axis.norm() > 1e-9 && reference_axis.norm() > 1e-9 {
            *psi = Vector3::z()
                .dot(&axis.cross(&reference_axis))
                .atan2(axis.dot(&reference_axis));
        }
    }
    alignment
}

fn relative_to_thorax(sensors: &[UnitQuaternion<f64>; 4], i: usize) -> UnitQuaternion<f64> {
    sensors[0].inverse() * sensors[i]
}

fn pose_reference(
    window: &[&[UnitQuaternion<f64>; 4]],
    from_s: f64,
    to_s: f64,
    cfg: &SegmentCalibrationConfig,
) -> Result<PoseReference, CalibrationError> {
    let mut vertical_s = [Vector3::y(); 4];
    let mut relative = [UnitQuaternion::identity(); 4];
    for (i, segment) in Segment::ALL.into_iter().enumerate() {
        // Thorax: still in the world; arm sensors: still relative to the thorax.
        let track: Vec<UnitQuaternion<f64>> = window
            .iter()
            .map(|q| {
                if i == 0 {
                    q[0]
                } else {
                    relative_to_thorax(q, i)
                }
            })
            .collect();
        let mean = mean_quaternion(track.iter())
            .ok_or(CalibrationError::EndedDuringCalibration { duration_s: to_s })?;
        let moved_rad = track.iter().map(|q| q.angle_to(&mean)).fold(0.0, f64::max);
        if moved_rad.to_degrees() > cfg.still_max_deg {
            return Err(CalibrationError::MovedDuringPose {
                segment,
                moved_deg: moved_rad.to_degrees(),
                from_s,
                to_s,
            });
        }
        if i > 0 {
            relative[i] = mean;
        }
        let up_sum: Vector3<f64> = window
            .iter()
            .map(|q| q[i].inverse_transform_vector(&Vector3::z()))
            .sum();
        vertical_s[i] = up_sum.try_normalize(1e-9).unwrap_or_else(Vector3::y);
    }
    Ok(PoseReference {
        vertical_s,
        relative,
    })
}

fn raise_sample(reference: &PoseReference, sensors: &[UnitQuaternion<f64>; 4]) -> RaiseSample {
    let mut angle_rad = [0.0; 3];
    let mut axis_t = [Vector3::zeros(); 3];
    let mut bend_rad = [0.0; 2];
    for i in 2..4 {
        let reference_joint = reference.relative[i - 1].inverse() * reference.relative[i];
        let joint = sensors[i - 1].inverse() * sensors[i];
        bend_rad[i - 2] = joint.angle_to(&reference_joint);
    }
    for i in 1..4 {
        // The segment's long axis relative to the thorax sensor: in the pose and now.
        let d0 = reference.relative[i] * reference.vertical_s[i];
        let d = relative_to_thorax(sensors, i) * reference.vertical_s[i];
        angle_rad[i - 1] = angle_between(&d0, &d);
        // Swing axis d0 x d (zero while the swing is too small to define it).
        axis_t[i - 1] = d0
            .cross(&d)
            .try_normalize(1e-6)
            .unwrap_or_else(Vector3::zeros);
    }
    RaiseSample {
        angle_rad,
        axis_t,
        bend_rad,
    }
}

fn evaluate_raise(
    reference: &PoseReference,
    peak_rad: f64,
    samples: &[RaiseSample],
    cfg: &SegmentCalibrationConfig,
) -> Result<SegmentMounting, CalibrationError> {
    let peak_deg = peak_rad.to_degrees();
    if peak_deg < cfg.min_raise_deg {
        return Err(CalibrationError::RaiseTooSmall {
            peak_deg,
            min_deg: cfg.min_raise_deg,
        });
    }
    if peak_deg > cfg.max_raise_deg {
        return Err(CalibrationError::RaiseTooLarge {
            peak_deg,
            max_deg: cfg.max_raise_deg,
        });
    }
    // The upper half of the raise: well-defined axes (the axis of a small rotation is
    // dominated by noise).
    let top: Vec<&RaiseSample> = samples
        .iter()
        .filter(|s| s.angle_rad[0] >= 0.5 * peak_rad)
        .collect();
    let mean_axis = |k: usize| -> Vector3<f64> {
        top.iter()
            .map(|s| s.axis_t[k])
            .sum::<Vector3<f64>>()
            .try_normalize(1e-9)
            .unwrap_or_else(Vector3::zeros)
    };
    let upper_axis = mean_axis(0);
    let forearm_axis = mean_axis(1);

    let wander_deg = top
        .iter()
        .map(|s| angle_between(&s.axis_t[0], &upper_axis))
        .fold(0.0, f64::max)
        .to_degrees();
    if wander_deg > cfg.max_axis_wander_deg {
        return Err(CalibrationError::RaiseNotPlanar { wander_deg });
    }
    // Elbow and wrist straight: neither joint moved since the pose, and the forearm turned
    // about the upper arm's axis.
    for (k, segment) in [(0, Segment::Forearm), (1, Segment::Hand)] {
        let mut bend_deg = samples
            .iter()
            .map(|s| s.bend_rad[k])
            .fold(0.0, f64::max)
            .to_degrees();
        if k == 0 {
            bend_deg = bend_deg.max(angle_between(&forearm_axis, &upper_axis).to_degrees());
        }
        if bend_deg > cfg.max_bend_deg {
            return Err(CalibrationError::ArmNotStraight { segment, bend_deg });
        }
    }

    let z_t = (upper_axis + forearm_axis)
        .try_normalize(1e-9)
        .unwrap_or(upper_axis);

    let mut sensor_to_segment = [UnitQuaternion::identity(); 4];
    for (mount, (relative, vertical)) in sensor_to_segment
        .iter_mut()
        .zip(reference.relative.iter().zip(&reference.vertical_s))
    {
        let z_s = relative.inverse_transform_vector(&z_t);
        *mount = frame_from_y_z(vertical, &z_s)
            .ok_or(CalibrationError::RaiseNotPlanar { wander_deg: 90.0 })?;
    }
    Ok(SegmentMounting {
        sensor_to_segment,
        heading_alignment_rad: [0.0; 4],
        raise_peak_deg: peak_deg,
    })
}
