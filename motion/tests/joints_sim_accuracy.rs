//! Joint-angle accuracy on simulated recordings with ground truth (telearm-sim: random
//! sensor mounting, random facing direction, trunk sway, natural co-movement, datasheet
//! MPU-9250 errors including magnetometer hard and soft iron), for each movement of the
//! thesis table, right and left arm.
//!
//! Two chains:
//! * segment calibration + joint angles on the simulator's TRUE sensor orientations
//!   (what the segment/joints code adds on its own);
//! * the product's full chain, as the live agent runs it: the sensor calibration of
//!   `telearm-agent calibrate` ([`CalibrationProcedure`] on the simulator's six-face and
//!   tumble recordings of the same sensors) -> [`SensorCalibration::apply`] on the raw
//!   readings of the exercise -> one [`OrientationFilter`] per sensor
//!   ([`FilterSettings::calibrated`])
//!   -> [`AnglePipeline`] (segment calibration from the pose and the forward raise, then
//!   angles). Scored from the end of the calibration part (`EXERCISE_START_S`, 8 s)
//!   against the bounds: exercised angle <= 2 deg RMSE, every other angle
//!   <= 3 deg; with a magnetic disturbance episode during the exercise, every angle
//!   <= 4 deg.
//!
//! The default tests run every movement once (alternating arms) undisturbed, and four
//! disturbed cases. The sweep (every movement, both arms, three seeds, undisturbed and
//! disturbed) prints the table of docs/joint-angles.md ("Accuracy"):
//! `cargo test --release -p telearm-motion --test joints_sim_accuracy -- --include-ignored --nocapture`
#![allow(clippy::unwrap_used, clippy::expect_used)]

use nalgebra::UnitQuaternion;
mod sim_support;
use sim_support::sensor_calibration;
use telearm_motion::ekf::{FilterSettings, ImuSample, OrientationFilter, SharedRejection};
use telearm_motion::heading::HeadingSettings;
use telearm_motion::joints::{Joint, Side};
use telearm_motion::repetitions::{RepetitionConfig, detect_repetitions, exercised_joint};
use telearm_motion::segment::{AnglePipeline, OfflineAngles, PipelineOutput, offline_arm_poses};
use telearm_sim::ErrorModel;
use telearm_sim::exercise::EXERCISE_START_S;
use telearm_sim::{Exercise, MagDisturbance, RecordConfig, Recording, record};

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

/// Length of each exercise recording, s (8 s calibration part + 22 s of repetitions).
const DURATION_S: f64 = 30.0;

/// Which orientations feed the segment calibration.
#[derive(Clone, Copy, PartialEq)]
enum Source {
    /// The simulator's true sensor orientations.
    Truth,
    /// The product chain: sensor calibration -> orientation filter per sensor.
    Filter,
    /// `telearm-agent angles`' chain (BRIEF.md: readings scaled but not calibrated, the
    /// gyroscope bias estimated online): recordings with the MPU-9250's gyroscope errors
    /// and an accelerometer and magnetometer with noise only, `FilterSettings::default()`
    /// on the raw readings, [`OfflineAngles`] with the joint constraint on or off.
    Angles { constraint: bool },
}

#[derive(Clone, Copy)]
struct Case {
    exercise: Exercise,
    side: Side,
    seed: u64,
    disturbed: bool,
}

struct Outcome {
    case: Case,
    primary: usize,
    rmse_deg: [f64; 7],
    reps_truth: u32,
    reps_found: usize,
    /// Largest |found peak - commanded peak| over the repetitions, deg.
    peak_error_deg: f64,
    /// Why the sensor or segment calibration failed, if it did.
    failure: Option<String>,
    /// The joint `exercised_joint` picks from the exercise part alone.
    exercised: Option<Joint>,
}

impl Outcome {
    fn label(&self) -> String {
        let c = &self.case;
        format!(
            "{}{} {} #{}",
            c.exercise.name(),
            if c.disturbed { "+mag" } else { "" },
            c.side,
            c.seed
        )
    }
}

fn sim_side(side: Side) -> telearm_sim::Side {
    match side {
        Side::Right => telearm_sim::Side::Right,
        Side::Left => telearm_sim::Side::Left,
    }
}

fn wrap_deg(a: f64) -> f64 {
    (a + 180.0).rem_euclid(360.0) - 180.0
}

fn exercise_recording(case: &Case, source: Source) -> Recording {
    let mut cfg = RecordConfig::new(case.exercise, sim_side(case.side), case.seed);
    cfg.duration_s = Some(DURATION_S);
    if matches!(source, Source::Angles { .. }) {
        cfg.errors = ErrorModel::gyro_errors_only();
    }
    if case.disturbed {
        // One 2-6 s episode of 15-40 uT in a random direction (a steel table, a
        // loudspeaker) during the repetitions.
        cfg.environment.disturbances =
            MagDisturbance::random_episodes(case.seed, 1, 10.0, DURATION_S - 2.0);
    }
    record(&cfg)
}

fn failed(case: Case, rec: &Recording, why: String) -> Outcome {
    Outcome {
        case,
        primary: rec.exercise.primary.unwrap_or(0),
        rmse_deg: [f64::NAN; 7],
        reps_truth: rec.exercise.repetitions,
        reps_found: 0,
        peak_error_deg: f64::NAN,
        failure: Some(why),
        exercised: None,
    }
}

fn run(case: Case, source: Source) -> Outcome {
    let rec = exercise_recording(&case, source);
    // (t, estimated angles) of every step with angles, and their truth.
    let mut estimated: Vec<(usize, [f64; 7])> = Vec::new();
    match source {
        Source::Truth => {
            let sensors: Vec<[UnitQuaternion<f64>; 4]> =
                rec.truth.iter().map(|t| t.q_w_sensor).collect();
            match offline_arm_poses(&rec.t_s, &sensors, case.side, Default::default()) {
                Ok((_, poses)) => estimated.extend(
                    poses
                        .iter()
                        .enumerate()
                        .map(|(i, p)| (i, p.angles.to_array())),
                ),
                Err(e) => return failed(case, &rec, e.to_string()),
            }
        }
        Source::Filter => {
            let calibration = match sensor_calibration(case.seed) {
                Ok(c) => c,
                Err(e) => return failed(case, &rec, e),
            };
            let mut filters: Vec<OrientationFilter> = telearm_body::Segment::ALL
                .into_iter()
                .map(|segment| {
                    OrientationFilter::new(FilterSettings::calibrated().for_segment(segment))
                })
                .collect();
            let mut pipeline = AnglePipeline::new(case.side, Default::default());
            for (i, (t, row)) in rec.t_s.iter().zip(&rec.readings).enumerate() {
                SharedRejection::default().apply(&mut filters);
                let q: [UnitQuaternion<f64>; 4] = std::array::from_fn(|k| {
                    let raw = ImuSample {
                        t_s: *t,
                        gyro_rad_s: row[k].gyro_rad_s,
                        accel_m_s2: row[k].accel_mps2,
                        mag: row[k].mag_ut,
                    };
                    filters[k].update(&calibration[k].apply(&raw))
                });
                pipeline.set_filter_corrections(std::array::from_fn(|k| {
                    filters[k].heading_corrections_rad()
                }));
                match pipeline.push(*t, &q) {
                    PipelineOutput::Angles(pose) => estimated.push((i, pose.angles.to_array())),
                    PipelineOutput::CalibrationFailed(e) => {
                        return failed(case, &rec, e.to_string());
                    }
                    PipelineOutput::Calibrating(_) => {}
                }
            }
        }
        Source::Angles { constraint } => {
            let mut filters: Vec<OrientationFilter> = telearm_body::Segment::ALL
                .into_iter()
                .map(|segment| {
                    OrientationFilter::new(FilterSettings::default().for_segment(segment))
                })
                .collect();
            let heading = HeadingSettings {
                enabled: constraint,
                ..HeadingSettings::default()
            };
            let mut chain = OfflineAngles::new(case.side, Default::default(), heading);
            for (t, row) in rec.t_s.iter().zip(&rec.readings) {
                SharedRejection::default().apply(&mut filters);
                let q: [UnitQuaternion<f64>; 4] = std::array::from_fn(|k| {
                    filters[k].update(&ImuSample {
                        t_s: *t,
                        gyro_rad_s: row[k].gyro_rad_s,
                        accel_m_s2: row[k].accel_mps2,
                        mag: row[k].mag_ut,
                    })
                });
                chain.set_filter_corrections(std::array::from_fn(|k| {
                    filters[k].heading_corrections_rad()
                }));
                if let Err(e) = chain.push(*t, &q) {
                    return failed(case, &rec, e.to_string());
                }
            }
            if let Err(e) = chain.finish() {
                return failed(case, &rec, e.to_string());
            }
            // Every step has a row, in order.
            estimated.extend(
                chain
                    .take_ready()
                    .enumerate()
                    .map(|(i, (_, p))| (i, p.angles.to_array())),
            );
        }
    }
    let primary = rec
        .exercise
        .primary
        .expect("thesis movements have a primary joint");
    let mut sum_sq = [0.0; 7];
    let mut n = 0usize;
    let mut t_ex = Vec::new();
    let mut primary_ex = Vec::new();
    let mut angles_ex = Vec::new();
    for (i, got) in &estimated {
        let (t, truth) = (rec.t_s[*i], &rec.truth[*i]);
        if t < EXERCISE_START_S {
            continue;
        }
        for j in 0..7 {
            sum_sq[j] += wrap_deg(got[j] - truth.angles.deg[j]).powi(2);
        }
        n += 1;
        t_ex.push(t);
        primary_ex.push(got[primary]);
        angles_ex.push(telearm_motion::joints::JointAngles::from_array(*got));
    }
    if n == 0 {
        return failed(case, &rec, "no angles after the calibration part".into());
    }
    let rmse_deg = sum_sq.map(|s| (s / n as f64).sqrt());
    let reps = detect_repetitions(&t_ex, &primary_ex, &RepetitionConfig::default());
    let peak_error_deg = reps
        .iter()
        .zip(&rec.exercise.rep_extremes_deg)
        .map(|(r, (hi, _))| (r.peak_deg - hi).abs())
        .fold(0.0, f64::max);
    Outcome {
        case,
        primary,
        rmse_deg,
        reps_truth: rec.exercise.repetitions,
        reps_found: reps.len(),
        peak_error_deg,
        failure: None,
        exercised: exercised_joint(&t_ex, &angles_ex, &RepetitionConfig::default()),
    }
}

/// Runs the cases on all cores (each case is independent), in order.
fn run_all(cases: &[Case], source: Source) -> Vec<Outcome> {
    let threads = std::thread::available_parallelism().map_or(2, |n| n.get());
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results = std::sync::Mutex::new(Vec::new());
    std::thread::scope(|s| {
        for _ in 0..threads.min(cases.len()) {
            s.spawn(|| {
                loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some(case) = cases.get(i) else { break };
                    let outcome = run(*case, source);
                    results.lock().unwrap().push((i, outcome));
                }
            });
        }
    });
    let mut results = results.into_inner().unwrap();
    results.sort_by_key(|(i, _)| *i);
    results.into_iter().map(|(_, o)| o).collect()
}

fn short(j: Joint) -> &'static str {
    match j {
        Joint::ShoulderFlexion => "sh_flex",
        Joint::ShoulderAbduction => "sh_abd",
        Joint::ShoulderRotation => "sh_rot",
        Joint::ElbowFlexion => "elbow",
        Joint::ForearmPronation => "pron",
        Joint::WristFlexion => "wr_flex",
        Joint::WristDeviation => "wr_dev",
    }
}

fn print_cases(title: &str, outcomes: &[Outcome]) {
    println!("\n{title}: RMSE (deg) after the calibration part, * = exercised joint");
    print!("{:<36}", "movement side #seed");
    for j in Joint::ALL {
        print!(" {:>8}", short(j));
    }
    println!("  reps found/true  peak err  exercised joint found");
    for o in outcomes {
        print!("{:<36}", o.label());
        if let Some(why) = &o.failure {
            println!(" FAILED: {why}");
            continue;
        }
        for j in 0..7 {
            let mark = if j == o.primary { "*" } else { " " };
            print!(" {:>7.2}{mark}", o.rmse_deg[j]);
        }
        println!(
            "  {:>5}/{:<5}       {:>4.1}      {}",
            o.reps_found,
            o.reps_truth,
            o.peak_error_deg,
            o.exercised.map_or("none", Joint::name)
        );
    }
}

/// The markdown table of docs/joint-angles.md: per movement, per angle, the largest RMSE
/// over the cases of that movement (seeds and arms), exercised joint in bold.
fn print_summary(title: &str, outcomes: &[Outcome]) {
    println!("\n{title}: max RMSE (deg) over seeds and arms, **exercised**");
    print!("| movement | cases |");
    for j in Joint::ALL {
        print!(" {} |", j.name());
    }
    println!();
    println!("|---|---|{}", "---|".repeat(7));
    for m in MOVEMENTS {
        let of: Vec<&Outcome> = outcomes.iter().filter(|o| o.case.exercise == m).collect();
        if of.is_empty() {
            continue;
        }
        let failures = of.iter().filter(|o| o.failure.is_some()).count();
        print!("| {} | {}{} |", m.name(), of.len(), {
            if failures > 0 {
                format!(" ({failures} failed)")
            } else {
                String::new()
            }
        });
        for j in 0..7 {
            let worst = of
                .iter()
                .filter(|o| o.failure.is_none())
                .map(|o| o.rmse_deg[j])
                .fold(0.0, f64::max);
            if of[0].primary == j {
                print!(" **{worst:.2}** |");
            } else {
                print!(" {worst:.2} |");
            }
        }
        println!();
    }
}

/// Asserts the bounds, the exact repetition count and the exercised joint.
fn check(outcomes: &[Outcome], exercised_max: f64, other_max: f64) {
    let mut problems = Vec::new();
    for o in outcomes {
        let label = o.label();
        if let Some(why) = &o.failure {
            problems.push(format!("{label}: {why}"));
            continue;
        }
        if o.exercised != Some(Joint::ALL[o.primary]) {
            problems.push(format!("{label}: exercised joint {:?}", o.exercised));
        }
        for j in 0..7 {
            let limit = if j == o.primary {
                exercised_max
            } else {
                other_max
            };
            if o.rmse_deg[j] > limit {
                problems.push(format!(
                    "{label}: {} RMSE {:.2} deg > {limit}",
                    Joint::ALL[j],
                    o.rmse_deg[j]
                ));
            }
        }
        if o.reps_found as u32 != o.reps_truth {
            problems.push(format!(
                "{label}: {} repetitions found, {} performed",
                o.reps_found, o.reps_truth
            ));
        }
        // Commanded extremes exclude co-movement and wander (~2 deg, telearm-sim).
        if o.peak_error_deg >= 5.0 {
            problems.push(format!("{label}: peak error {:.1} deg", o.peak_error_deg));
        }
    }
    assert!(problems.is_empty(), "{}", problems.join("\n"));
}

/// Every movement once, arms alternating, seeds `seed0..`.
fn each_movement(seed0: u64, disturbed: bool) -> Vec<Case> {
    MOVEMENTS
        .iter()
        .enumerate()
        .map(|(i, &exercise)| Case {
            exercise,
            side: if i % 2 == 0 { Side::Right } else { Side::Left },
            seed: seed0 + i as u64,
            disturbed,
        })
        .collect()
}

/// Every movement, both arms, `seeds` seeds each.
fn sweep(seed0: u64, seeds: u64, disturbed: bool) -> Vec<Case> {
    let mut cases = Vec::new();
    for (i, &exercise) in MOVEMENTS.iter().enumerate() {
        for side in [Side::Right, Side::Left] {
            for s in 0..seeds {
                cases.push(Case {
                    exercise,
                    side,
                    seed: seed0 + 100 * s + 10 * i as u64 + u64::from(side == Side::Left),
                    disturbed,
                });
            }
        }
    }
    cases
}

/// Segment calibration + joint angles alone (true sensor orientations): the error left
/// is the calibration's, from the co-movement during the forward raise (the simulated
/// raise carries 1-3 deg of rotation and elbow flexion) and the pose's natural wander.
/// Measured: <= 0.8 deg RMSE on every angle; asserted: <= 1.5 deg, the exact repetition
/// counts and the exercised joint.
#[test]
fn calibration_and_angles_on_true_orientations() {
    let outcomes = run_all(&each_movement(100, false), Source::Truth);
    print_cases("true sensor orientations", &outcomes);
    check(&outcomes, 1.5, 1.5);
}

/// The product chain, undisturbed field, every movement once (arms alternating):
/// exercised angle <= 2 deg RMSE, every other angle <= 3 deg.
#[test]
fn full_chain_meets_the_accuracy_targets() {
    let outcomes = run_all(&each_movement(100, false), Source::Filter);
    print_cases("full chain, undisturbed", &outcomes);
    check(&outcomes, 2.0, 3.0);
}

/// The product chain with one magnetic disturbance episode (2-6 s, 15-40 uT) during the
/// exercise: every angle <= 4 deg. The four movements whose exercised angle is a twist
/// or a heading-sensitive one (shoulder rotation, pronation, abduction, wrist deviation).
#[test]
fn full_chain_with_a_magnetic_disturbance() {
    let cases: Vec<Case> = each_movement(200, true)
        .into_iter()
        .filter(|c| {
            matches!(
                c.exercise,
                Exercise::ShoulderAbduction
                    | Exercise::ShoulderRotation
                    | Exercise::ForearmPronation
                    | Exercise::WristDeviation
            )
        })
        .collect();
    let outcomes = run_all(&cases, Source::Filter);
    print_cases("full chain, magnetic disturbance", &outcomes);
    check(&outcomes, 4.0, 4.0);
}

/// The sweep behind the table in docs/joint-angles.md: every movement, both arms, three
/// seeds, undisturbed and with a disturbance episode (96 recordings; about a minute in
/// release on two cores):
/// `cargo test --release -p telearm-motion --test joints_sim_accuracy -- --include-ignored --nocapture`
#[test]
#[ignore = "long sweep (96 recordings): run with --release --include-ignored"]
fn full_chain_sweep() {
    let clean = run_all(&sweep(1000, 3, false), Source::Filter);
    print_cases("full chain sweep, undisturbed", &clean);
    let disturbed = run_all(&sweep(5000, 3, true), Source::Filter);
    print_cases("full chain sweep, magnetic disturbance", &disturbed);
    print_summary("full chain, undisturbed", &clean);
    print_summary("full chain, magnetic disturbance episode", &disturbed);
    check(&clean, 2.0, 3.0);
    check(&disturbed, 4.0, 4.0);
}

/// The disturbed sweep on seed blocks it was not reported on (6000, 7000, 8000): the
/// table "These disturbed figures do not hold on other seeds" of docs/joint-angles.md.
/// Prints the worst other angle per block and every case over 2 deg; asserts nothing (2 of
/// its 144 recordings break the 4 deg bound, 5 before the body-level rejection rule and the
/// thorax's rest sway in 9D: the causes described there).
/// `cargo test --release -p telearm-motion --test joints_sim_accuracy -- --ignored --nocapture disturbed_sweep_other_seed_blocks`
#[test]
#[ignore = "measurement aid: prints, asserts nothing"]
fn disturbed_sweep_other_seed_blocks() {
    for block in [6000, 7000, 8000] {
        let outcomes = run_all(&sweep(block, 3, true), Source::Filter);
        let mut worst = 0.0f64;
        let mut over = Vec::new();
        for o in &outcomes {
            for (j, r) in o.rmse_deg.iter().enumerate() {
                if j == o.primary {
                    continue;
                }
                worst = worst.max(*r);
                if *r > 2.0 {
                    over.push(format!("{:?} #{} {:.2}", o.case.exercise, o.case.seed, r));
                }
            }
        }
        println!("block {block}: worst other angle {worst:.2} deg; over 2 deg: {over:?}");
    }
}

/// The short sweep through `telearm-agent angles`' chain (raw readings with the
/// gyroscopes' errors, default settings, [`OfflineAngles`]), with the joint constraint off
/// (what the command ran before 25 December) and on (what it runs): what an outside check
/// of the command on short recordings measures. Prints the tables of the undisturbed
/// sweep and of the disturbed one (block 5000), and the worst exercised and other angle
/// of each disturbed seed block (5000-8000); asserts nothing.
/// `cargo test --release -p telearm-motion --test joints_sim_accuracy -- --ignored --nocapture angles_chain_sweep`
#[test]
#[ignore = "measurement aid: prints, asserts nothing"]
fn angles_chain_sweep() {
    for constraint in [false, true] {
        let source = Source::Angles { constraint };
        let on = if constraint { "on" } else { "off" };
        let clean = run_all(&sweep(1000, 3, false), source);
        print_summary(
            &format!("angles chain, constraint {on}, undisturbed"),
            &clean,
        );
        println!("{}", worst_line("undisturbed 1000", &clean));
        for block in [5000, 6000, 7000, 8000] {
            let disturbed = run_all(&sweep(block, 3, true), source);
            if block == 5000 {
                print_summary(
                    &format!("angles chain, constraint {on}, disturbance episode"),
                    &disturbed,
                );
            }
            println!("{}", worst_line(&format!("disturbed {block}"), &disturbed));
        }
    }
}

/// The worst exercised and other angle RMSE over `outcomes`, and how many failed.
fn worst_line(label: &str, outcomes: &[Outcome]) -> String {
    let (mut exercised, mut other) = (0.0f64, 0.0f64);
    for o in outcomes.iter().filter(|o| o.failure.is_none()) {
        for (j, r) in o.rmse_deg.iter().enumerate() {
            if j == o.primary {
                exercised = exercised.max(*r);
            } else {
                other = other.max(*r);
            }
        }
    }
    let failed = outcomes.iter().filter(|o| o.failure.is_some()).count();
    format!(
        "{label}: worst exercised {exercised:.2}, worst other {other:.2} deg; {failed} of {} failed",
        outcomes.len()
    )
}
