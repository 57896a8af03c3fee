//! The live chain on the patient's computer, per reading: sensor calibration ->
//! orientation filter (one per sensor) -> time steps of four orientations -> segment
//! calibration and joint angles (telearm-motion's `AnglePipeline`, the same code as the
//! offline `angles` command).
//!
//! Size: over 800 lines, of which about 500 are the tests (from `mod tests`): the code is
//! one concept, the chain of one board, and stays whole.

use nalgebra::UnitQuaternion;
use telearm_motion::ekf::MagState;
use telearm_motion::ekf::{FilterSettings, ImuSample, OrientationFilter, SharedRejection};
use telearm_motion::joints::{ArmPose, Side};
use telearm_motion::segment::{AnglePipeline, PipelineOutput, Segment, SegmentCalibrationConfig};
use telearm_motion::trust::TrustInput;

use crate::board::Reading;

/// Sensors of the board in hello order: the board is wired so that multiplexer channels
/// 0..3 carry thorax, upper arm, forearm and hand (docs/simulator.md, firmware/boards/README.md).
pub const SEGMENT_COUNT: usize = 4;

/// A sensor is considered dropped out when it has not delivered for this long (s): ten
/// sample periods at 100 Hz.
pub const STALE_AFTER_S: f64 = 0.1;

/// Which joints depend on which sensors: a joint angle is missing (NaN) while one of its
/// two segments' sensors is out. Index = sensor, value = mask over the seven joints in
/// `Joint::ALL` order (telearm-body's [`telearm_wire::Joint::uses`]).
fn joints_using_sensor(sensor: usize) -> [bool; 7] {
    let segment = telearm_wire::Segment::ALL[sensor];
    telearm_wire::Joint::ALL.map(|j| j.uses(segment))
}

/// Maps a reading (SI, uncalibrated) to the filter's input. The per-sensor calibration
/// (gyro bias, accel offsets/scale, mag hard/soft iron) plugs in here.
pub trait SensorCorrection {
    fn correct(&self, sensor_index: usize, reading: &Reading) -> ImuSample;
}

/// No stored calibration: the filter's online bias estimate and its magnetic
/// disturbance rejection do what they can.
pub struct Uncorrected;

impl SensorCorrection for Uncorrected {
    fn correct(&self, _sensor_index: usize, r: &Reading) -> ImuSample {
        ImuSample {
            t_s: r.t_s,
            gyro_rad_s: r.gyro_rad_s,
            accel_m_s2: r.accel_m_s2,
            mag: r.mag_ut,
        }
    }
}

/// One time step of the live stream.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    pub t_s: f64,
    /// Sensor orientations q_W,S in segment order (the last estimate for a sensor that
    /// is out).
    pub sensors: [UnitQuaternion<f64>; SEGMENT_COUNT],
    pub output: StepOutput,
    /// What the magnetic trust needs of this step (telearm_motion::trust), with angles in
    /// 9D; `None` in 6D (no field is used, so none is distrusted) and while calibrating.
    pub trust: Option<TrustInput>,
}

#[derive(Debug, Clone, PartialEq)]
pub enum StepOutput {
    Calibrating(String),
    CalibrationFailed(String),
    /// Joint angles; angles whose sensors are out are NaN.
    Angles {
        pose: ArmPose,
        segments: [UnitQuaternion<f64>; SEGMENT_COUNT],
    },
}

/// Where the segment calibration (pose, forward raise) stands, for the patient's screen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PoseStage {
    /// Not every sensor delivers yet.
    WaitingForSensors,
    /// Hold the calibration pose still for this many more seconds.
    HoldStill { remaining_s: f64 },
    /// Pose accepted: raise the arm forward (this many seconds left to start).
    RaiseArm { remaining_s: f64 },
    /// The raise is under way; its largest rotation so far.
    Raising { peak_deg: f64 },
}

pub struct LivePipeline<C: SensorCorrection> {
    correction: C,
    /// The calibration stage of the last step (`None` once angles flow, or after a
    /// failure until the next step).
    pose_stage: Option<PoseStage>,
    filters: Vec<OrientationFilter>,
    last_t_s: [Option<f64>; SEGMENT_COUNT],
    fresh: [bool; SEGMENT_COUNT],
    /// Time of the first reading since (re)start: a sensor never heard from counts as
    /// out only once it had [`STALE_AFTER_S`] to show up.
    first_t_s: Option<f64>,
    angles: AnglePipeline,
}

impl<C: SensorCorrection> LivePipeline<C> {
    pub fn new(side: Side, settings: FilterSettings, correction: C) -> Self {
        LivePipeline {
            correction,
            pose_stage: None,
            filters: Segment::ALL
                .into_iter()
                .map(|segment| OrientationFilter::new(settings.for_segment(segment)))
                .collect(),
            last_t_s: [None; SEGMENT_COUNT],
            fresh: [false; SEGMENT_COUNT],
            first_t_s: None,
            // 6D: each filter has its own heading; the forward raise aligns the forearm's
            // and hand's with the upper arm's (SegmentCalibrationConfig::shared_heading).
            angles: AnglePipeline::new(
                side,
                SegmentCalibrationConfig {
                    shared_heading: settings.use_magnetometer,
                    ..SegmentCalibrationConfig::default()
                },
            ),
        }
    }

    /// Restarts the orientation filters (board re-plugged, the arm may have moved while
    /// no data came). The sensors are still strapped on as before, but whether the segment
    /// calibration still holds depends on the heading: with the magnetometer (9D) every
    /// restarted filter finds the same magnetic heading again and the calibration stays;
    /// without it (6D) each filter starts from an arbitrary heading, the heading offsets
    /// between sensors that the calibration absorbed are gone, and the pose and forward
    /// raise must be done again. Returns true when they must (the pipeline then asks for
    /// them like at the start).
    pub fn restart_filters(&mut self) -> bool {
        for f in &mut self.filters {
            *f = OrientationFilter::new(*f.settings());
        }
        self.last_t_s = [None; SEGMENT_COUNT];
        self.fresh = [false; SEGMENT_COUNT];
        self.first_t_s = None;
        self.angles.reset_heading();
        let pose_needed = !self.uses_magnetometer() && self.angles.mounting().is_some();
        if pose_needed {
            self.angles.restart_calibration();
        }
        pose_needed
    }

    /// Whether the filters use the magnetometer (9D, a common heading for all sensors).
    pub fn uses_magnetometer(&self) -> bool {
        self.filters
            .first()
            .is_some_and(|f| f.settings().use_magnetometer)
    }

    /// Time of the latest reading of any sensor (0 before the first).
    pub fn last_time_s(&self) -> f64 {
        self.last_t_s.iter().flatten().fold(0.0, |a, &b| a.max(b))
    }

    /// True for sensors that have not delivered for [`STALE_AFTER_S`] at time `t_s`.
    pub fn sensors_out(&self, t_s: f64) -> [bool; SEGMENT_COUNT] {
        std::array::from_fn(|k| match self.last_t_s[k] {
            Some(last) => t_s - last > STALE_AFTER_S,
            None => self
                .first_t_s
                .is_none_or(|first| t_s - first > STALE_AFTER_S),
        })
    }

    /// Feeds one reading; returns a step when it completes one (every live sensor has a
    /// new orientation since the last step).
    pub fn push(&mut self, reading: &Reading) -> Option<Step> {
        let k = usize::from(reading.sensor_index);
        let filter = self.filters.get_mut(k)?;
        if self.last_t_s[k].is_some_and(|last| reading.t_s <= last) {
            return None; // not after the last one of this sensor: a duplicate
        }
        self.first_t_s.get_or_insert(reading.t_s);
        let sample = self.correction.correct(k, reading);
        filter.update(&sample);
        self.last_t_s[k] = Some(reading.t_s);
        self.fresh[k] = true;

        let out = self.sensors_out(reading.t_s);
        if (0..SEGMENT_COUNT).any(|j| !out[j] && !self.fresh[j]) {
            return None;
        }
        if out.iter().all(|&o| o) {
            return None;
        }
        self.fresh = [false; SEGMENT_COUNT];
        // The body-level magnetometer rule, for the next step's readings: a disturbance
        // one sensor rejects is rejected by those whose field moved too (SharedRejection).
        SharedRejection::default().apply(&mut self.filters);
        let sensors: [UnitQuaternion<f64>; SEGMENT_COUNT] =
            std::array::from_fn(|j| self.filters[j].orientation());
        self.pose_stage = None;
        let output = if out.iter().any(|&o| o) && self.angles.mounting().is_none() {
            self.pose_stage = Some(PoseStage::WaitingForSensors);
            StepOutput::Calibrating("waiting for all four sensors".into())
        } else {
            // The joints' heading constraint follows what each filter did on its
            // magnetometer (telearm_motion::heading).
            self.angles.set_filter_corrections(std::array::from_fn(|j| {
                self.filters[j].heading_corrections_rad()
            }));
            self.angles
                .set_heading_learning(!(out[1] || out[2] || out[3]));
            match self.angles.push(reading.t_s, &sensors) {
                PipelineOutput::Calibrating(p) => {
                    self.pose_stage = pose_stage(&p);
                    StepOutput::Calibrating(describe_progress(&p))
                }
                PipelineOutput::CalibrationFailed(e) => {
                    self.angles.restart_calibration();
                    StepOutput::CalibrationFailed(e.to_string())
                }
                PipelineOutput::Angles(mut pose) => {
                    let mut a = pose.angles.to_array();
                    for (sensor, &is_out) in out.iter().enumerate() {
                        if is_out {
                            for (angle, used) in a.iter_mut().zip(joints_using_sensor(sensor)) {
                                if used {
                                    *angle = f64::NAN;
                                }
                            }
                        }
                    }
                    pose.angles = telearm_motion::joints::JointAngles::from_array(a);
                    // The segments the angles came from (forearm and hand headings
                    // corrected by the joints), so the 3D arm shows what the angles say.
                    let segments = match self.angles.last_segments() {
                        Some(s) => [s.thorax, s.upper_arm, s.forearm, s.hand],
                        None => sensors,
                    };
                    StepOutput::Angles { pose, segments }
                }
            }
        };
        let trust =
            (matches!(output, StepOutput::Angles { .. }) && self.uses_magnetometer()).then(|| {
                TrustInput {
                    t_s: reading.t_s,
                    rejected: std::array::from_fn(|k| {
                        matches!(
                            self.filters[k].mag_state(),
                            MagState::Disturbed | MagState::DisturbedLong
                        )
                    }),
                    heading_sigma_deg: std::array::from_fn(|k| {
                        self.filters[k].heading_sigma_rad().to_degrees()
                    }),
                    joint_offsets_deg: self.angles.heading_offsets_deg(),
                    joint_offset_sigmas_deg: self.angles.heading_offset_sigmas_deg(),
                }
            });
        Some(Step {
            t_s: reading.t_s,
            sensors,
            output,
            trust,
        })
    }
}

impl<C: SensorCorrection> LivePipeline<C> {
    /// The calibration stage of the last step: `None` while angles flow (and on the step
    /// of a failed calibration).
    pub fn pose_stage(&self) -> Option<PoseStage> {
        self.pose_stage
    }
}

fn pose_stage(p: &telearm_motion::segment::CalibrationProgress) -> Option<PoseStage> {
    use telearm_motion::segment::CalibrationProgress as P;
    match p {
        P::HoldStill { remaining_s } => Some(PoseStage::HoldStill {
            remaining_s: *remaining_s,
        }),
        P::RaiseArm { remaining_s } => Some(PoseStage::RaiseArm {
            remaining_s: *remaining_s,
        }),
        P::Raising { peak_deg } => Some(PoseStage::Raising {
            peak_deg: *peak_deg,
        }),
        P::Done(_) | P::Failed(_) => None,
    }
}

fn describe_progress(p: &telearm_motion::segment::CalibrationProgress) -> String {
    use telearm_motion::segment::CalibrationProgress as P;
    match p {
        P::HoldStill { remaining_s } => {
            format!("stand still, arms hanging, palms facing the thighs ({remaining_s:.1} s)")
        }
        P::RaiseArm { remaining_s } => {
            format!(
                "now raise the straight arm forward to shoulder height and lower it ({remaining_s:.1} s left)"
            )
        }
        P::Raising { peak_deg } => format!("raising: {peak_deg:.0} deg"),
        P::Done(_) => "calibrated".into(),
        P::Failed(e) => e.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;
    use telearm_protocol::Sample;

    fn reading(sensor_index: u8, t_s: f64) -> Reading {
        Reading {
            sensor_index,
            t_s,
            gyro_rad_s: Vector3::zeros(),
            accel_m_s2: Vector3::new(0.0, 0.0, 9.81),
            mag_ut: Some(Vector3::new(0.0, 24.0, -41.0)),
            raw: Sample::default(),
        }
    }

    #[test]
    fn one_step_per_round_and_dropouts_are_reported() {
        let mut p = LivePipeline::new(Side::Right, FilterSettings::default(), Uncorrected);
        let mut steps = 0;
        for i in 0..100 {
            for k in 0..4u8 {
                let t = f64::from(i) * 0.01 + f64::from(k) * 0.001;
                if let Some(step) = p.push(&reading(k, t)) {
                    assert_eq!(k, 3, "a step completes with the last sensor of the round");
                    assert!(
                        matches!(step.output, StepOutput::Calibrating(_)),
                        "{step:?}"
                    );
                    steps += 1;
                }
            }
        }
        assert_eq!(steps, 100);
        // The hand sensor stops: after STALE_AFTER_S the others complete steps alone.
        let mut late_steps = 0;
        for i in 100..200 {
            for k in 0..3u8 {
                if p.push(&reading(k, f64::from(i) * 0.01 + f64::from(k) * 0.001))
                    .is_some()
                {
                    late_steps += 1;
                }
            }
        }
        assert!(late_steps >= 85, "{late_steps}");
        assert_eq!(p.sensors_out(2.0), [false, false, false, true]);
        // A duplicate (same time again) is ignored.
        assert!(p.push(&reading(0, 1.99)).is_none());
    }
}

/// The live chain on the simulated board: the real firmware core behind a real
/// pseudo-terminal, decoded, converted, calibrated and filtered by the agent, against the
/// simulator's ground truth.
#[cfg(test)]
mod sim_tests {
    use super::*;
    use crate::board::BoardEvent;
    use crate::sensor_calibration::{BoardCalibration, Calibrated};
    use crate::serial::{LinkEvent, SerialLink};
    use std::time::Duration;
    use telearm_sim::{BoardConfig, Exercise, Pace, SimBoard};

    /// The sensor calibration the patient would make first (same simulated sensors).
    fn calibration(seed: u64) -> BoardCalibration {
        let sensors = crate::calibrate::calibrate_simulated(seed).unwrap_or_else(|e| panic!("{e}"));
        BoardCalibration {
            device_id: String::new(),
            created_unix_s: 0,
            sensors,
        }
    }

    #[test]
    fn joint_angles_follow_the_simulator_through_the_real_serial_path() {
        let seed = 3;
        let mut config = BoardConfig::new(Exercise::ElbowFlexion, telearm_sim::Side::Right, seed);
        config.pace = Pace::AsFastAsPossible;
        config.stop_after_s = Some(40.0);
        let board = SimBoard::spawn(config).unwrap();
        let (link, events) = SerialLink::spawn(board.port_path().into(), Duration::from_millis(50));
        let mut pipeline = LivePipeline::new(
            Side::Right,
            FilterSettings::default(),
            Calibrated(calibration(seed)),
        );
        let mut angle_errors: Vec<[f64; 7]> = Vec::new();
        let mut inclination_errors: Vec<f64> = Vec::new();
        let mut first_angles_t = None;
        let mut failures = Vec::new();
        let deadline = std::time::Instant::now() + Duration::from_secs(300);
        let mut last_reading = std::time::Instant::now();
        while std::time::Instant::now() < deadline {
            if board.finished() && last_reading.elapsed() > Duration::from_secs(1) {
                break;
            }
            let Ok(event) = events.recv_timeout(Duration::from_millis(200)) else {
                continue;
            };
            let LinkEvent::Board(BoardEvent::Reading(r)) = event else {
                continue;
            };
            last_reading = std::time::Instant::now();
            let t_true = board.board_us_to_s(r.raw.t_us);
            let k = usize::from(r.sensor_index);
            let Some(step) = pipeline.push(&r) else {
                continue;
            };
            if t_true > 3.0 {
                let up = nalgebra::Vector3::z();
                let est = step.sensors[k];
                let tru = board.sensor_orientation(t_true, k);
                inclination_errors.push(
                    (est.inverse() * up)
                        .angle(&(tru.inverse() * up))
                        .to_degrees(),
                );
            }
            match &step.output {
                StepOutput::CalibrationFailed(msg) => {
                    failures.push(format!("t={t_true:.1}: {msg}"))
                }
                StepOutput::Angles { pose, .. } => {
                    first_angles_t.get_or_insert(t_true);
                    let truth = board.truth_at(t_true).angles.deg;
                    let est = pose.angles.to_array();
                    if t_true > 8.0 {
                        angle_errors.push(std::array::from_fn(|j| est[j] - truth[j]));
                    }
                }
                StepOutput::Calibrating(_) => {}
            }
        }
        drop(link);
        board.stop();
        let rms = |v: &[f64]| (v.iter().map(|e| e * e).sum::<f64>() / v.len().max(1) as f64).sqrt();
        eprintln!(
            "sensor inclination RMS error after 3 s: {:.2} deg",
            rms(&inclination_errors)
        );
        let first = first_angles_t
            .unwrap_or_else(|| panic!("the segment calibration never completed: {failures:?}"));
        eprintln!("angles from t = {first:.1} s, {} steps", angle_errors.len());
        let mut per_joint = [0.0; 7];
        for (j, joint) in telearm_motion::joints::Joint::ALL.iter().enumerate() {
            let e: Vec<f64> = angle_errors.iter().map(|e| e[j]).collect();
            per_joint[j] = rms(&e);
            eprintln!("{:>20}: RMSE {:.2} deg", joint.name(), per_joint[j]);
        }
        assert!(rms(&inclination_errors) < 3.0);
        assert!(angle_errors.len() > 1000, "{}", angle_errors.len());
        // The exercised joint (elbow flexion, 0..140 deg) within 2 deg, the others within
        // 4 deg (measured: shoulder rotation and pronation, the twist angles, ~3 deg).
        assert!(per_joint[3] < 2.0, "elbow_flexion RMSE {:.2}", per_joint[3]);
        for (j, e) in per_joint.iter().enumerate() {
            assert!(
                *e < 4.0,
                "{} RMSE {e:.2}",
                telearm_motion::joints::Joint::ALL[j].name()
            );
        }
    }
}

/// The live chain restarted in the middle of an exercise (the agent killed and started
/// again, resuming the session: it asks for the calibration pose again) against one
/// started with the patient standing still. Offline, on the simulator's recording of the
/// same patient: the restarted pipeline first sees the exercise; a moment after its
/// "stand still" (1.5 s: the backlog a restarted agent reads first) the patient is back
/// at the start of the recording (pose, forward raise, exercise), and again at every
/// later "stand still". The jump into the pose has no gyroscope signal, like a gap in
/// the stream while the arm moved.
#[cfg(test)]
mod restart_tests {
    use super::*;
    use crate::sensor_calibration::{BoardCalibration, Calibrated};
    use telearm_protocol::Sample;
    use telearm_sim::{Exercise, RecordConfig, Recording, record};

    /// Seconds of angles scored after the calibration.
    const SCORED_S: f64 = 25.0;

    /// Feeds one round of the recording (the four sensors' readings, 0.1 ms apart from
    /// `t_s` on) as the board would; returns the step it completed, if any.
    fn push_row<C: SensorCorrection>(
        p: &mut LivePipeline<C>,
        row: &[telearm_sim::Reading; 4],
        t_s: f64,
    ) -> Option<Step> {
        let mut step = None;
        for (k, r) in row.iter().enumerate() {
            let reading = crate::board::Reading {
                sensor_index: k as u8,
                t_s: t_s + k as f64 * 1e-4,
                gyro_rad_s: r.gyro_rad_s,
                accel_m_s2: r.accel_mps2,
                mag_ut: r.mag_ut,
                raw: Sample::default(),
            };
            step = p.push(&reading).or(step);
        }
        step
    }

    /// Per-joint RMSE (deg) over the first `SCORED_S` of angles and the failed calibration
    /// attempts, for a pipeline that starts at `start_s` of the recording; `restarted`:
    /// the patient starts over at its prompts as above.
    fn run(
        rec: &Recording,
        cal: &BoardCalibration,
        start_s: f64,
        restarted: bool,
    ) -> ([f64; 7], usize) {
        run_with_backlog(rec, cal, start_s, restarted, 1.5)
    }

    fn run_with_backlog(
        rec: &Recording,
        cal: &BoardCalibration,
        start_s: f64,
        restarted: bool,
        first_backlog_s: f64,
    ) -> ([f64; 7], usize) {
        let correction = Calibrated(BoardCalibration {
            device_id: String::new(),
            created_unix_s: 0,
            sensors: cal.sensors.clone(),
        });
        // As the live agent builds it for a calibrated board (engine/quality.rs).
        let mut p = LivePipeline::new(Side::Right, FilterSettings::calibrated(), correction);
        let (mut origin_s, mut next_origin_s) = (0.0, None);
        let (mut prompted, mut failures) = (false, 0);
        let mut first_angles_s = None;
        let (mut sq, mut n) = ([0.0f64; 7], 0usize);
        let mut t = start_s;
        loop {
            if next_origin_s.is_some_and(|o| t >= o) {
                origin_s = next_origin_s.take().unwrap_or(origin_s);
            }
            let idx = ((t - origin_s) * 100.0).round() as usize;
            let Some(row) = rec.readings.get(idx) else {
                break;
            };
            let step = push_row(&mut p, row, t);
            t += 0.01;
            match step.map(|s| s.output) {
                Some(StepOutput::Calibrating(msg)) => {
                    let hold = msg.starts_with("stand still");
                    if hold && !prompted && restarted {
                        let backlog_s = if failures == 0 { first_backlog_s } else { 0.0 };
                        next_origin_s = Some(t + backlog_s);
                    }
                    prompted = hold;
                }
                Some(StepOutput::CalibrationFailed(_)) => {
                    failures += 1;
                    prompted = false;
                }
                Some(StepOutput::Angles { pose, .. }) => {
                    if t - *first_angles_s.get_or_insert(t) > SCORED_S {
                        break;
                    }
                    let truth = rec.truth[idx].angles.deg;
                    for (j, a) in pose.angles.to_array().iter().enumerate() {
                        sq[j] += (a - truth[j]).powi(2);
                    }
                    n += 1;
                }
                None => {}
            }
        }
        assert!(
            n > 2000,
            "{n} steps of angles ({failures} failed calibrations)"
        );
        (sq.map(|s| (s / n as f64).sqrt()), failures)
    }

    #[test]
    fn a_pipeline_restarted_mid_exercise_is_as_accurate_as_a_fresh_one() {
        for seed in [7, 21] {
            let cal = BoardCalibration {
                device_id: String::new(),
                created_unix_s: 0,
                sensors: crate::calibrate::calibrate_simulated(seed)
                    .unwrap_or_else(|e| panic!("{e}")),
            };
            let mut cfg = RecordConfig::new(Exercise::ElbowFlexion, telearm_sim::Side::Right, seed);
            cfg.duration_s = Some(60.0);
            let rec = record(&cfg);
            let (fresh, fresh_failures) = run(&rec, &cal, 0.0, false);
            let (restarted, failures) = run(&rec, &cal, 20.0, true);
            eprintln!(
                "seed {seed}: joint RMSE fresh {fresh:.2?} ({fresh_failures} failed calibrations), \
                 restarted mid-exercise {restarted:.2?} ({failures})"
            );
            assert_eq!((fresh_failures, failures), (0, 0));
            // Measured elbow (the exercised joint) 0.60 and 0.45 deg fresh, 0.60 and 0.45
            // restarted, every joint within 1.95 deg (pronation, seed 21). Before the
            // filters realigned at the pose (telearm_motion::ekf, realignments), seed 7
            // restarted: elbow 1.66 deg, pronation 2.99 deg, with a gyro bias learned from
            // the start-up error. (Deterministic: a seeded recording.)
            assert!(fresh[3] < 1.0, "fresh elbow {:.2}", fresh[3]);
            assert!(restarted[3] < 1.2, "restarted elbow {:.2}", restarted[3]);
            for (j, e) in restarted.iter().enumerate() {
                assert!(
                    *e < 2.5,
                    "restarted {}: {e:.2}",
                    telearm_motion::joints::Joint::ALL[j].name()
                );
            }
        }
    }

    /// Per-joint RMSE (deg) over `SCORED_S` of angles, for a pipeline that runs the
    /// recording from its start and, when `replug` is `Some((at_s, gap_s))`, sees the
    /// board unplugged at `at_s` (the filters restart, as the engine does on a disconnect) and
    /// plugged back `gap_s` later while the arm went on moving. Whenever the pipeline asks
    /// for the pose (after a failed calibration, or after a re-plug that dropped the
    /// segment calibration), the patient starts over at the recording's start (pose,
    /// forward raise, exercise). Scored from 12 s
    /// after the latest start (past the calibration) and 3 s after the re-plug. Also
    /// returns whether the pose was asked for again after the re-plug, and the failed
    /// calibrations.
    fn run_replug<C: SensorCorrection>(
        rec: &Recording,
        mut p: LivePipeline<C>,
        replug: Option<(f64, f64)>,
    ) -> ([f64; 7], bool, usize) {
        let (mut sq, mut n) = ([0.0f64; 7], 0usize);
        let (mut origin_s, mut replugged, mut asked_again) = (0.0, false, false);
        let (mut awaiting_prompt, mut failures) = (false, 0);
        let mut score_from_s: f64 = 12.0;
        let mut t = 0.0;
        loop {
            // Unplugged once the session is under way: at `at_s`, or later if the
            // pipeline is still calibrating then.
            if let Some((at_s, gap_s)) = replug
                && !replugged
                && t >= at_s
                && p.angles.mounting().is_some()
            {
                let pose_needed = p.restart_filters();
                // The pose is asked for again exactly when the pipeline dropped its
                // segment calibration; the patient then starts over at the prompt.
                asked_again = pose_needed && p.angles.mounting().is_none();
                replugged = true;
                awaiting_prompt = pose_needed;
                t += gap_s;
                score_from_s = score_from_s.max(t + 3.0);
            }
            let idx = ((t - origin_s) * 100.0).round() as usize;
            let Some(row) = rec.readings.get(idx) else {
                break;
            };
            let step = push_row(&mut p, row, t);
            t += 0.01;
            match step.map(|s| s.output) {
                Some(StepOutput::Calibrating(msg))
                    if awaiting_prompt && msg.starts_with("stand still") =>
                {
                    awaiting_prompt = false;
                    origin_s = t;
                    score_from_s = t + 12.0;
                }
                Some(StepOutput::CalibrationFailed(_)) => {
                    failures += 1;
                    awaiting_prompt = true;
                }
                Some(StepOutput::Angles { pose, .. }) if t >= score_from_s => {
                    if t - score_from_s > SCORED_S {
                        break;
                    }
                    let truth = rec.truth[idx].angles.deg;

                    for (j, a) in pose.angles.to_array().iter().enumerate() {
                        sq[j] += (a - truth[j]).powi(2);
                    }
                    n += 1;
                }
                _ => {}
            }
        }
        assert!(
            n > 2000,
            "{n} steps of angles scored ({failures} failed calibrations)"
        );
        (sq.map(|s| (s / n as f64).sqrt()), asked_again, failures)
    }

    #[test]
    fn a_board_replugged_mid_exercise_keeps_the_angles_right() {
        for seed in [7, 21] {
            let cal = BoardCalibration {
                device_id: String::new(),
                created_unix_s: 0,
                sensors: crate::calibrate::calibrate_simulated(seed)
                    .unwrap_or_else(|e| panic!("{e}")),
            };
            let mut cfg = RecordConfig::new(Exercise::ElbowFlexion, telearm_sim::Side::Right, seed);
            cfg.duration_s = Some(70.0);
            let rec = record(&cfg);
            let nine = || {
                LivePipeline::new(
                    Side::Right,
                    FilterSettings::calibrated(),
                    Calibrated(BoardCalibration {
                        device_id: String::new(),
                        created_unix_s: 0,
                        sensors: cal.sensors.clone(),
                    }),
                )
            };
            let six = || {
                LivePipeline::new(
                    Side::Right,
                    FilterSettings {
                        use_magnetometer: false,
                        ..FilterSettings::default()
                    },
                    Uncorrected,
                )
            };
            // Unplugged 2 s in the middle of the exercise (the elbow moves meanwhile).
            let replug = Some((23.3, 2.0));
            let (fresh, _, fresh_failures) = run_replug(&rec, nine(), None);
            let (replugged, asked, failures) = run_replug(&rec, nine(), replug);
            eprintln!(
                "seed {seed}: 9D joint RMSE uninterrupted {fresh:.2?}, after the re-plug \
                 {replugged:.2?} (pose asked again: {asked})"
            );
            // 9D: the restarted filters find the magnetic heading again, the calibration
            // holds and the patient goes on exercising.
            assert_eq!((fresh_failures, failures, asked), (0, 0, false));
            for j in 0..7 {
                assert!(
                    replugged[j] < fresh[j] + 0.5,
                    "9D {}: {:.2} after the re-plug, {:.2} uninterrupted",
                    telearm_motion::joints::Joint::ALL[j].name(),
                    replugged[j],
                    fresh[j]
                );
            }

            // 6D (a board without sensor calibration), on a recording without sensor
            // errors: each restarted filter takes a new arbitrary heading, so the patient is
            // asked for the pose again.
            let mut ideal =
                RecordConfig::new(Exercise::ElbowFlexion, telearm_sim::Side::Right, seed);
            ideal.duration_s = Some(70.0);
            ideal.errors = telearm_sim::ErrorModel::ideal();
            let rec = record(&ideal);
            let (six_fresh, _, _) = run_replug(&rec, six(), None);
            let (six_replugged, asked, _) = run_replug(&rec, six(), replug);
            eprintln!(
                "  6D (ideal sensors) uninterrupted {six_fresh:.2?}, after the re-plug and a new \
                 pose {six_replugged:.2?} (pose asked again: {asked})"
            );
            assert!(asked, "6D re-plug: the pose was not asked for again");
            // With the pose redone the angles are as (in)accurate as before the re-plug;
            // keeping the old calibration instead gave up to 176 deg RMSE (seed 7, measured).
            let worst = |e: &[f64; 7]| e.iter().copied().fold(0.0, f64::max);
            assert!(
                worst(&six_replugged) < worst(&six_fresh) + 2.0,
                "6D after the re-plug {six_replugged:.2?}, uninterrupted {six_fresh:.2?}"
            );
        }
    }

    /// Wherever in the exercise the restart falls (the simulator's jump into the pose is
    /// then anything from a few degrees to the full elbow range): the elbow of the seed
    /// the end-to-end fault test uses.
    #[test]
    fn any_restart_phase_is_tracked_after_the_calibration() {
        let seed = 11;
        let cal = BoardCalibration {
            device_id: String::new(),
            created_unix_s: 0,
            sensors: crate::calibrate::calibrate_simulated(seed).unwrap_or_else(|e| panic!("{e}")),
        };
        let mut cfg = RecordConfig::new(Exercise::ElbowFlexion, telearm_sim::Side::Right, seed);
        cfg.duration_s = Some(80.0);
        let rec = record(&cfg);
        let mut elbow: Vec<(f64, f64, f64)> = Vec::new();
        for backlog_s in [0.8, 1.5] {
            for i in 0..24 {
                let start_s = 12.0 + f64::from(i) * 0.61;
                let (e, _) = run_with_backlog(&rec, &cal, start_s, true, backlog_s);
                elbow.push((e[3], start_s, backlog_s));
            }
        }
        elbow.sort_by(|a, b| a.0.total_cmp(&b.0));
        let (median, worst) = (elbow[elbow.len() / 2], elbow[elbow.len() - 1]);
        eprintln!(
            "elbow RMSE over {} restarts: median {median:.2?}, worst {worst:.2?}",
            elbow.len()
        );
        // Measured: median 0.61, worst 1.54 deg (fresh 0.66). Without the realignment the
        // worst of a similar sweep was 159 deg (a filter 150 deg off after the jump
        // calibrated anyway), with realignment only beyond 3 deg of contradiction 2.4.
        assert!(median.0 < 1.0, "median {median:?}");
        assert!(worst.0 < 2.0, "worst {worst:?}");
    }
}
