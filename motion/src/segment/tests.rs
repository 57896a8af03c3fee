use super::*;
use crate::joints::{JointAngles, forward_kinematics};

use crate::test_rng::Rng;

/// Raised-cosine 0 -> 1 over [t0, t1].
fn ramp(t: f64, t0: f64, t1: f64) -> f64 {
    let u = ((t - t0) / (t1 - t0)).clamp(0.0, 1.0);
    0.5 - 0.5 * (std::f64::consts::PI * u).cos()
}

/// Body frame B in ENU for a facing direction (angle of X_B from east toward north):
/// columns X_B, Y_B = z_W, Z_B = X_B x Y_B.
fn body_frame(facing_rad: f64) -> UnitQuaternion<f64> {
    let x = Vector3::new(facing_rad.cos(), facing_rad.sin(), 0.0);
    let y = Vector3::z();
    let m = Matrix3::from_columns(&[x, y, x.cross(&y)]);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m))
}

/// A synthetic recording at 100 Hz: `pose(t)` gives the arm posture and the thorax
/// orientation relative to B; sensors sit at `mounts` (q_S,seg).
struct Recording {
    t: Vec<f64>,
    sensors: Vec<[UnitQuaternion<f64>; 4]>,
    truth: Vec<ArmPose>,
}

fn record(
    duration_s: f64,
    side: Side,
    facing_rad: f64,
    mounts: &[UnitQuaternion<f64>; 4],
    pose: impl Fn(f64) -> (ArmPose, UnitQuaternion<f64>),
) -> Recording {
    let body = body_frame(facing_rad);
    let mut rec = Recording {
        t: Vec::new(),
        sensors: Vec::new(),
        truth: Vec::new(),
    };
    let n = (duration_s * 100.0) as usize;
    for k in 0..n {
        let t = k as f64 / 100.0;
        let (p, sway) = pose(t);
        let seg = forward_kinematics(&p, &(body * sway), side);
        let s = [seg.thorax, seg.upper_arm, seg.forearm, seg.hand];
        let sensors: [UnitQuaternion<f64>; 4] = std::array::from_fn(|i| s[i] * mounts[i].inverse());
        rec.t.push(t);
        rec.sensors.push(sensors);
        rec.truth.push(p);
    }
    rec
}

/// The BRIEF protocol: pose 0..2.5 s, forward raise to `raise_deg` 2.5..4.5, down
/// 4.5..6.5, then `exercise(t)` from 7 s.
fn protocol(raise_deg: f64, exercise: impl Fn(f64) -> JointAngles) -> impl Fn(f64) -> JointAngles {
    move |t| {
        if t < 7.0 {
            let f = raise_deg * (ramp(t, 2.5, 4.5) - ramp(t, 4.5, 6.5));
            JointAngles {
                shoulder_flexion_deg: f,
                ..JointAngles::default()
            }
        } else {
            exercise(t)
        }
    }
}

fn elbow_and_shoulder_exercise(t: f64) -> JointAngles {
    let u = ramp((t - 7.0) % 4.0, 0.0, 2.0) - ramp((t - 7.0) % 4.0, 2.0, 4.0);
    JointAngles {
        shoulder_flexion_deg: 40.0 * u,
        shoulder_abduction_deg: 30.0 * u,
        shoulder_rotation_deg: -20.0 * u,
        elbow_flexion_deg: 120.0 * u,
        forearm_pronation_deg: 60.0 * u,
        wrist_flexion_deg: -30.0 * u,
        wrist_deviation_deg: 15.0 * u,
    }
}

fn max_error_deg(rec: &Recording, poses: &[ArmPose]) -> f64 {
    rec.truth
        .iter()
        .zip(poses)
        .flat_map(|(t, p)| {
            t.angles
                .to_array()
                .into_iter()
                .zip(p.angles.to_array())
                .map(|(a, b)| (a - b).abs())
        })
        .fold(0.0, f64::max)
}

/// Exact synthetic orientations with random mounting and facing, both arms, with
/// trunk sway: the calibration recovers every mounting and the angles match the
/// postures that made the recording.
#[test]
fn recovers_random_mounting_and_angles() {
    let mut rng = Rng(7);
    for case in 0..12 {
        let side = if case % 2 == 0 {
            Side::Right
        } else {
            Side::Left
        };
        let mounts: [UnitQuaternion<f64>; 4] = std::array::from_fn(|_| rng.rotation());
        let facing = rng.uniform(-3.1, 3.1);
        let angles = protocol(90.0, elbow_and_shoulder_exercise);
        // Sway: the thorax leans forward by up to 6 deg and yaws during the exercise
        // (still during the pose).
        let sway = |t: f64| {
            let a = ramp(t, 2.5, 4.0) * (0.7 * t).sin();
            UnitQuaternion::from_scaled_axis(Vector3::new(0.02 * a, 0.08 * a, 0.1 * a))
        };
        let rec = record(15.0, side, facing, &mounts, |t| {
            (ArmPose::from_angles(angles(t)), sway(t))
        });
        let (mounting, poses) = offline_arm_poses(
            &rec.t,
            &rec.sensors,
            side,
            SegmentCalibrationConfig::default(),
        )
        .unwrap();
        for (i, (got, want)) in mounting.sensor_to_segment.iter().zip(&mounts).enumerate() {
            let err = got.angle_to(want).to_degrees();
            assert!(
                err < 1e-6,
                "case {case} segment {i}: mounting off by {err} deg"
            );
        }
        assert!((mounting.raise_peak_deg - 90.0).abs() < 1e-6);
        let err = max_error_deg(&rec, &poses);
        assert!(err < 1e-6, "case {case}: angle error {err} deg");
    }
}

/// 6D: every sensor's world frame turned about the vertical by its own angle (each
/// filter starts from its own heading). With `shared_heading` off the raise aligns
/// the forearm and hand with the upper arm, the thorax's turn goes into its mounting,
/// and with the trunk still the angles are exact; with a common heading assumed the
/// same recording is refused as a bent arm.
#[test]
fn six_d_headings_are_aligned_by_the_raise() {
    let mut rng = Rng(11);
    for case in 0..12 {
        let side = if case % 2 == 0 {
            Side::Right
        } else {
            Side::Left
        };
        let mounts: [UnitQuaternion<f64>; 4] = std::array::from_fn(|_| rng.rotation());
        let facing = rng.uniform(-3.1, 3.1);
        let mut turns: [f64; 4] = std::array::from_fn(|_| rng.uniform(-3.1, 3.1));
        // Far enough from the upper arm's that a common heading cannot pass.
        turns[2] = turns[1] + rng.uniform(0.6, 2.5);
        let angles = protocol(90.0, elbow_and_shoulder_exercise);
        let mut rec = record(15.0, side, facing, &mounts, |t| {
            (ArmPose::from_angles(angles(t)), UnitQuaternion::identity())
        });
        for q in &mut rec.sensors {
            for (q, turn) in q.iter_mut().zip(turns) {
                *q = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), turn) * *q;
            }
        }
        let six_d = SegmentCalibrationConfig {
            shared_heading: false,
            ..SegmentCalibrationConfig::default()
        };
        let (mounting, poses) = offline_arm_poses(&rec.t, &rec.sensors, side, six_d).unwrap();
        for i in 1..4 {
            let err = mounting.sensor_to_segment[i]
                .angle_to(&mounts[i])
                .to_degrees();
            assert!(
                err < 1e-6,
                "case {case} segment {i}: mounting off by {err} deg"
            );
            // The alignment undoes the turn relative to the upper arm's.
            let want = yaw(turns[1] - turns[i]);
            let err = yaw(mounting.heading_alignment_rad[i])
                .angle_to(&want)
                .to_degrees();
            assert!(
                err < 1e-6,
                "case {case} segment {i}: alignment off by {err} deg"
            );
        }
        let err = max_error_deg(&rec, &poses);
        assert!(err < 1e-6, "case {case}: angle error {err} deg");
        assert!(
            matches!(
                offline_arm_poses(&rec.t, &rec.sensors, side, Default::default()),
                Err(CalibrationError::ArmNotStraight { .. })
            ),
            "case {case}: a common heading was assumed and passed"
        );
    }
}

/// The live pipeline reports progress through the protocol, then angles from the
/// sample that completes the calibration, equal to the offline ones.
#[test]
fn streaming_pipeline_follows_the_protocol() {
    let mut rng = Rng(99);
    let mounts: [UnitQuaternion<f64>; 4] = std::array::from_fn(|_| rng.rotation());
    let angles = protocol(85.0, elbow_and_shoulder_exercise);
    let rec = record(12.0, Side::Right, 1.0, &mounts, |t| {
        (ArmPose::from_angles(angles(t)), UnitQuaternion::identity())
    });
    let mut pipeline = AnglePipeline::new(Side::Right, SegmentCalibrationConfig::default());
    let mut first_angles_t = None;
    let mut saw = [false; 3];
    for (k, (t, q)) in rec.t.iter().zip(&rec.sensors).enumerate() {
        match pipeline.push(*t, q) {
            PipelineOutput::Calibrating(CalibrationProgress::HoldStill { .. }) => {
                assert!(*t < 2.3, "{t}"); // max(2 s, settle 1 + window 0.8 + margin 0.5)
                saw[0] = true;
            }
            PipelineOutput::Calibrating(CalibrationProgress::RaiseArm { .. }) => {
                saw[1] = true;
            }
            PipelineOutput::Calibrating(CalibrationProgress::Raising { .. }) => {
                saw[2] = true;
            }
            PipelineOutput::Calibrating(other) => panic!("unexpected {other:?}"),
            PipelineOutput::CalibrationFailed(e) => panic!("{e}"),
            PipelineOutput::Angles(p) => {
                first_angles_t.get_or_insert(*t);
                let err = p
                    .angles
                    .to_array()
                    .iter()
                    .zip(rec.truth[k].angles.to_array())
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f64::max);
                assert!(err < 1e-6, "t = {t}: {err}");
            }
        }
    }
    assert_eq!(saw, [true; 3]);
    // Lowered below 20 deg on the way down: 85 (1 - u) < 20 with the raised cosine.
    let t_done = first_angles_t.unwrap();
    assert!(t_done > 5.5 && t_done < 6.5, "calibration done at {t_done}");
}

fn calibrate(
    angles: impl Fn(f64) -> JointAngles,
    duration_s: f64,
) -> Result<SegmentMounting, CalibrationError> {
    calibrate_with(angles, duration_s, SegmentCalibrationConfig::default())
}

fn calibrate_with(
    angles: impl Fn(f64) -> JointAngles,
    duration_s: f64,
    config: SegmentCalibrationConfig,
) -> Result<SegmentMounting, CalibrationError> {
    let mut rng = Rng(3);
    let mounts: [UnitQuaternion<f64>; 4] = std::array::from_fn(|_| rng.rotation());
    let rec = record(duration_s, Side::Right, 0.3, &mounts, |t| {
        (ArmPose::from_angles(angles(t)), UnitQuaternion::identity())
    });
    offline_arm_poses(&rec.t, &rec.sensors, Side::Right, config).map(|(m, _)| m)
}

fn still(_: f64) -> JointAngles {
    JointAngles::default()
}

#[test]
fn movement_during_the_pose_is_reported() {
    // The elbow bends 15 deg around t = 2.0 s, inside the reference window (the raise
    // starts at 2.5 s, so the window is about 1.6..2.4 s).
    let angles = move |t: f64| {
        let mut a = protocol(90.0, still)(t);
        a.elbow_flexion_deg = 15.0 * (ramp(t, 1.8, 2.0) - ramp(t, 2.0, 2.2));
        a
    };
    match calibrate(angles, 10.0) {
        Err(CalibrationError::MovedDuringPose {
            segment, moved_deg, ..
        }) => {
            assert_eq!(segment, Segment::Forearm);
            // Peak minus the window's average (which includes part of the bend).
            assert!(moved_deg > 8.0 && moved_deg < 15.5, "{moved_deg}");
        }
        other => panic!("{other:?}"),
    }
    // The thorax turning (the patient walks off) is reported too.
    let mut rng = Rng(5);
    let mounts: [UnitQuaternion<f64>; 4] = std::array::from_fn(|_| rng.rotation());
    let rec = record(10.0, Side::Right, 0.3, &mounts, |t| {
        let turn = UnitQuaternion::from_scaled_axis(Vector3::y() * 0.3 * ramp(t, 1.8, 2.2));
        (ArmPose::from_angles(protocol(90.0, still)(t)), turn)
    });
    let got = offline_arm_poses(&rec.t, &rec.sensors, Side::Right, Default::default());
    assert!(
        matches!(
            got,
            Err(CalibrationError::MovedDuringPose {
                segment: Segment::Thorax,
                ..
            })
        ),
        "{got:?}"
    );
}

/// Movement before the reference window does not matter (the filters are still
/// converging there anyway); a raise that starts before the 2 s pose is over is
/// reported.
#[test]
fn only_the_reference_window_must_be_still() {
    let early_fidget = move |t: f64| {
        let mut a = protocol(90.0, still)(t);
        a.elbow_flexion_deg = 30.0 * (ramp(t, 0.2, 0.5) - ramp(t, 0.5, 0.8));
        a
    };
    assert!(calibrate(early_fidget, 10.0).is_ok());
    let early_raise = |t: f64| JointAngles {
        shoulder_flexion_deg: 90.0 * (ramp(t, 1.2, 3.2) - ramp(t, 3.2, 5.2)),
        ..JointAngles::default()
    };
    assert!(
        matches!(
            calibrate(early_raise, 10.0),
            Err(CalibrationError::PoseTooShort { .. })
        ),
        "{:?}",
        calibrate(early_raise, 10.0)
    );
}

#[test]
fn missing_or_small_or_large_raise_is_reported() {
    assert!(matches!(
        calibrate(still, 12.0),
        Err(CalibrationError::RaiseMissing { .. })
    ));
    match calibrate(protocol(30.0, still), 12.0) {
        Err(CalibrationError::RaiseTooSmall { peak_deg, .. }) => {
            assert!((peak_deg - 30.0).abs() < 1e-3, "{peak_deg}")
        }
        other => panic!("{other:?}"),
    }
    assert!(matches!(
        calibrate(protocol(165.0, still), 12.0),
        Err(CalibrationError::RaiseTooLarge { .. })
    ));
    // The recording stops inside the pose.
    assert!(matches!(
        calibrate(still, 1.5),
        Err(CalibrationError::EndedDuringCalibration { .. })
    ));
}

#[test]
fn raise_out_of_one_plane_is_reported_a_twist_is_not() {
    // Flexion with a simultaneous twist about the humerus of 0.8 x the flexion: the
    // swing is still about Z_B, so the calibration is still exact.
    let twisted = |t: f64| {
        let mut a = protocol(90.0, still)(t);
        a.shoulder_rotation_deg = a.shoulder_flexion_deg * 0.8;
        a
    };
    let mut rng = Rng(3);
    let mounts: [UnitQuaternion<f64>; 4] = std::array::from_fn(|_| rng.rotation());
    let got = calibrate(twisted, 10.0).unwrap();
    for (m, want) in got.sensor_to_segment.iter().zip(&mounts) {
        assert!(m.angle_to(want).to_degrees() < 1e-3);
    }
    // Forward up to 90, then swept sideways while lowering: not one plane.
    let swept = |t: f64| {
        let mut a = protocol(90.0, still)(t);
        let u = ramp(t, 4.5, 5.5);
        let f = a.shoulder_flexion_deg;
        a.shoulder_flexion_deg = f * (1.0 - u) + f * u * 0.3;
        a.shoulder_abduction_deg = f * u * 0.9;
        a
    };
    assert!(
        matches!(
            calibrate(swept, 10.0),
            Err(CalibrationError::RaiseNotPlanar { .. })
        ),
        "{:?}",
        calibrate(swept, 10.0)
    );
}

#[test]
fn bent_elbow_or_wrist_is_reported() {
    // With a common heading and without (6D: the raise's heading alignment must not
    // hide a bend).
    for shared_heading in [true, false] {
        let config = SegmentCalibrationConfig {
            shared_heading,
            ..SegmentCalibrationConfig::default()
        };
        let elbow = |t: f64| {
            let mut a = protocol(90.0, still)(t);
            a.elbow_flexion_deg = a.shoulder_flexion_deg * 0.5;
            a
        };
        match calibrate_with(elbow, 10.0, config.clone()) {
            Err(CalibrationError::ArmNotStraight { segment, bend_deg }) => {
                assert_eq!(segment, Segment::Forearm);
                assert!(bend_deg > 40.0, "{bend_deg}");
            }
            other => panic!("shared heading {shared_heading}: {other:?}"),
        }
        let wrist = |t: f64| {
            let mut a = protocol(90.0, still)(t);
            a.wrist_flexion_deg = a.shoulder_flexion_deg * 0.6;
            a
        };
        assert!(
            matches!(
                calibrate_with(wrist, 10.0, config),
                Err(CalibrationError::ArmNotStraight {
                    segment: Segment::Hand,
                    ..
                })
            ),
            "shared heading {shared_heading}"
        );
    }
}

#[test]
fn decreasing_time_is_reported() {
    let mut cal = SegmentCalibrator::new(SegmentCalibrationConfig::default());
    let q = [UnitQuaternion::identity(); 4];
    cal.push(0.0, &q);
    cal.push(0.01, &q);
    assert!(matches!(
        cal.push(0.005, &q),
        CalibrationProgress::Failed(CalibrationError::TimeNotIncreasing { .. })
    ));
}

#[test]
fn segment_names_parse() {
    for s in Segment::ALL {
        assert_eq!(Segment::from_name(s.name()), Some(s));
        assert_eq!(Segment::ALL[s.index()], s);
    }
    assert_eq!(Segment::from_name("pelvis"), None);
}
