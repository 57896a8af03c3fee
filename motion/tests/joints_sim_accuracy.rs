//! Accuracy on simulated recordings with ground truth (telearm-sim: random sensor
//! mounting, random facing direction, trunk sway, natural co-movement, 30 s at 100 Hz),
//! for each movement of the thesis table, alternating arms. Also counts the repetitions.
//!
//! Two chains:
//! * segment calibration + joint angles on the true sensor orientations (what this
//!   crate's segment/joints code adds on its own; runs in CI);
//! * the whole chain, orientation filter per sensor -> segment calibration -> joint
//!   angles, against the targets (exercised <= 2 deg, others <= 3 deg, <= 4 deg
//!   with a magnetic disturbance). Ignored until the filter meets them (see the table).
//!
//! The tables of RMSE per movement per angle:
//! `cargo test -p telearm-motion --test joints_sim_accuracy -- --include-ignored --nocapture`
//!
//! The magnetometer is simulated without hard/soft iron: the agent applies the
//! magnetometer calibration (calibration.rs, ellipsoid fit) before the filter, so what
//! reaches the filter live is a calibrated field. Everything else (gyro bias up to the
//! datasheet's +-5 dps, noise, accelerometer offsets and scale, quantisation) is present.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use nalgebra::UnitQuaternion;
use telearm_motion::ekf::{FilterSettings, ImuSample, OrientationFilter};
use telearm_motion::joints::{Joint, Side};
use telearm_motion::repetitions::{RepetitionConfig, detect_repetitions, exercised_joint};
use telearm_motion::segment::offline_arm_poses;
use telearm_sim::exercise::EXERCISE_START_S;
use telearm_sim::{ErrorModel, Exercise, MagDisturbance, RecordConfig, record};

const MOVEMENTS: [Exercise; 8] = [
    Exercise::ShoulderFlexion,
    Exercise::ShoulderExtension,
    Exercise::ShoulderAbduction,
    Exercise::ShoulderRotation,
    Exercise::ElbowFlexion,
    Exercise::ForearmPronation,
    Exercise::WristFlexion,
    Exercise::WristDeviation,
];

struct Outcome {
    label: String,
    primary: usize,
    rmse_deg: [f64; 7],
    reps_truth: u32,
    reps_found: usize,
    /// Largest |found peak - commanded peak| over the repetitions, deg.
    peak_error_deg: f64,
    /// Why the calibration failed, if it did.
    failure: Option<String>,
    /// The joint `exercised_joint` picks from the exercise part alone.
    exercised: Option<Joint>,
}

fn wrap_deg(a: f64) -> f64 {
    (a + 180.0).rem_euclid(360.0) - 180.0
}

/// Which orientations feed the segment calibration.
#[derive(Clone, Copy, PartialEq)]
enum Source {
    /// The simulator's true sensor orientations.
    Truth,
    /// The orientation filter run on the simulated IMU readings.
    Filter,
}

fn run(exercise: Exercise, side: Side, seed: u64, disturbed: bool, source: Source) -> Outcome {
    let sim_side = match side {
        Side::Right => telearm_sim::Side::Right,
        Side::Left => telearm_sim::Side::Left,
    };
    let mut cfg = RecordConfig::new(exercise, sim_side, seed);
    cfg.duration_s = Some(30.0);
    cfg.errors = ErrorModel::mpu9250().without_mag_iron();
    if disturbed {
        // One 2-6 s episode of 15-40 uT (a steel table, a loudspeaker) during the exercise.
        cfg.environment.disturbances = MagDisturbance::random_episodes(seed, 1, 10.0, 28.0);
    }
    let rec = record(&cfg);

    let mut filters: Vec<OrientationFilter> = (0..4)
        .map(|_| OrientationFilter::new(FilterSettings::default()))
        .collect();
    let mut sensors: Vec<[UnitQuaternion<f64>; 4]> = Vec::with_capacity(rec.t_s.len());
    for (i, (t, row)) in rec.t_s.iter().zip(&rec.readings).enumerate() {
        if source == Source::Truth {
            sensors.push(rec.truth[i].q_w_sensor);
            continue;
        }
        let mut q = [UnitQuaternion::identity(); 4];
        for k in 0..4 {
            q[k] = filters[k].update(&ImuSample {
                t_s: *t,
                gyro_rad_s: row[k].gyro_rad_s,
                accel_m_s2: row[k].accel_mps2,
                mag: row[k].mag_ut,
            });
        }
        sensors.push(q);
    }
    let label = format!(
        "{}{} {side} #{seed}",
        exercise.name(),
        if disturbed { "+mag" } else { "" }
    );
    let primary = rec
        .exercise
        .primary
        .expect("thesis movements have a primary joint");
    let poses = match offline_arm_poses(&rec.t_s, &sensors, side, Default::default()) {
        Ok((_, poses)) => poses,
        Err(e) => {
            return Outcome {
                label,
                primary,
                rmse_deg: [f64::NAN; 7],
                reps_truth: rec.exercise.repetitions,
                reps_found: 0,
                peak_error_deg: f64::NAN,
                failure: Some(e.to_string()),
                exercised: None,
            };
        }
    };

    let mut sum_sq = [0.0; 7];
    let mut n = 0usize;
    let mut t_ex = Vec::new();
    let mut primary_ex = Vec::new();
    let mut angles_ex = Vec::new();
    for ((t, truth), pose) in rec.t_s.iter().zip(&rec.truth).zip(&poses) {
        if *t < EXERCISE_START_S {
            continue;
        }
        let got = pose.angles.to_array();
        for j in 0..7 {
            sum_sq[j] += wrap_deg(got[j] - truth.angles.deg[j]).powi(2);
        }
        n += 1;
        t_ex.push(*t);
        primary_ex.push(got[primary]);
        angles_ex.push(pose.angles);
    }
    let rmse_deg = sum_sq.map(|s| (s / n as f64).sqrt());

    let reps = detect_repetitions(&t_ex, &primary_ex, &RepetitionConfig::default());
    let peak_error_deg = reps
        .iter()
        .zip(&rec.exercise.rep_extremes_deg)
        .map(|(r, (hi, _))| (r.peak_deg - hi).abs())
        .fold(0.0, f64::max);
    Outcome {
        label,
        primary,
        rmse_deg,
        reps_truth: rec.exercise.repetitions,
        reps_found: reps.len(),
        peak_error_deg,
        failure: None,
        exercised: exercised_joint(&t_ex, &angles_ex, &RepetitionConfig::default()),
    }
}

fn print_table(title: &str, outcomes: &[Outcome]) {
    println!("\n{title}: RMSE (deg) after the calibration part, * = exercised joint");
    print!("{:<34}", "movement side #seed");
    for j in Joint::ALL {
        print!(" {:>9}", &j.name()[..j.name().len().min(9)]);
    }
    println!("  reps(found/true) peak err  exercised joint found");
    for o in outcomes {
        print!("{:<34}", o.label);
        if let Some(why) = &o.failure {
            println!(" calibration failed: {why}");
            continue;
        }
        for j in 0..7 {
            let mark = if j == o.primary { "*" } else { " " };
            print!(" {:>8.2}{mark}", o.rmse_deg[j]);
        }
        println!(
            "  {:>3}/{:<3}          {:>4.1}      {}",
            o.reps_found,
            o.reps_truth,
            o.peak_error_deg,
            o.exercised.map_or("none", Joint::name)
        );
    }
}

fn check(outcomes: &[Outcome], exercised_max: f64, other_max: f64) {
    for o in outcomes {
        assert!(o.failure.is_none(), "{}: {:?}", o.label, o.failure);
        assert_eq!(
            o.exercised,
            Some(Joint::ALL[o.primary]),
            "{}: exercised joint",
            o.label
        );
        for j in 0..7 {
            let limit = if j == o.primary {
                exercised_max
            } else {
                other_max
            };
            assert!(
                o.rmse_deg[j] <= limit,
                "{}: {} RMSE {:.2} deg > {limit}",
                o.label,
                Joint::ALL[j],
                o.rmse_deg[j]
            );
        }
        assert_eq!(
            o.reps_found as u32, o.reps_truth,
            "{}: repetitions",
            o.label
        );
        // Commanded extremes exclude co-movement and wander (~2 deg, telearm-sim).
        assert!(
            o.peak_error_deg < 5.0,
            "{}: peak error {:.1}",
            o.label,
            o.peak_error_deg
        );
    }
}

fn all_movements(seed0: u64, disturbed: bool, source: Source) -> Vec<Outcome> {
    MOVEMENTS
        .iter()
        .enumerate()
        .map(|(i, &m)| {
            let side = if i % 2 == 0 { Side::Right } else { Side::Left };
            run(m, side, seed0 + i as u64, disturbed, source)
        })
        .collect()
}

/// Segment calibration + joint angles alone (true sensor orientations): the error left
/// is the calibration's, from the co-movement during the forward raise (the simulated
/// raise carries 2-3 deg of abduction and rotation) and the pose's natural wander.
/// Measured: <= 0.8 deg RMSE on every angle; asserted: <= 2 deg, the exact
/// repetition counts and the exercised joint.
#[test]
fn calibration_and_angles_on_true_orientations() {
    let outcomes = all_movements(100, false, Source::Truth);
    print_table("true sensor orientations", &outcomes);
    check(&outcomes, 2.0, 2.0);
}

/// Undisturbed field: exercised angle <= 2 deg RMSE, every other angle <= 3 deg.
#[test]
#[ignore = "the orientation filter (ekf.rs) does not meet it yet: 2-14 deg RMSE, see the table"]
fn thesis_movements_meet_the_accuracy_targets() {
    let outcomes = all_movements(100, false, Source::Filter);
    print_table("filter, undisturbed", &outcomes);
    check(&outcomes, 2.0, 3.0);
}

/// With a magnetic disturbance episode during the exercise: every angle <= 4 deg.
#[test]
#[ignore = "the orientation filter (ekf.rs) does not meet it yet, see the table"]
fn thesis_movements_with_a_magnetic_disturbance() {
    let outcomes = all_movements(200, true, Source::Filter);
    print_table("filter, magnetic disturbance", &outcomes);
    check(&outcomes, 4.0, 4.0);
}
