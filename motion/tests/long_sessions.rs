//! Long sessions on the simulator (issue 15, part 4): three-minute sessions of several
//! exercises through the product's full chain (raw readings with datasheet errors ->
//! `calibrate`'s sensor calibration -> one filter per sensor -> segment calibration ->
//! angles), scored per angle against the simulator's truth after the calibration part:
//!
//! * `9D`: undisturbed, the magnetometers in use;
//! * `9D table`: a steady local disturbance at the forearm and hand only (a steel table:
//!   25 uT added in a fixed direction, for the middle half of the session, 3 s ramps),
//!   longer than any rejection timeout;
//! * `6D`: no magnetometer (`use_magnetometer = false`): every sensor's heading from the
//!   gyroscope alone after the segment calibration.
//!
//! `cargo test --release -p telearm-motion --test long_sessions -- --nocapture` prints the
//! table of docs/joint-angles.md ("Long sessions").
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod sim_support;

use nalgebra::{UnitQuaternion, Vector3};
use telearm_motion::ekf::{FilterSettings, ImuSample, OrientationFilter};
use telearm_motion::heading::HeadingSettings;
use telearm_motion::joints::{Joint, Side};
use telearm_motion::segment::{AnglePipeline, PipelineOutput};
use telearm_sim::exercise::EXERCISE_START_S;
use telearm_sim::kinematics::Segment;
use telearm_sim::{Exercise, MagDisturbance, RecordConfig, record};

#[derive(Clone, Copy, Debug, PartialEq)]
enum Mode {
    NineD,
    NineDTable,
    SixD,
}

impl Mode {
    fn label(self) -> &'static str {
        match self {
            Mode::NineD => "9D",
            Mode::NineDTable => "9D table",
            Mode::SixD => "6D",
        }
    }
}

#[derive(Clone, Copy, Debug)]
struct Case {
    mode: Mode,
    seed: u64,
    duration_s: f64,
    /// The elbow and wrist heading constraint (telearm_motion::heading) on.
    constraint: bool,
}

struct Outcome {
    case: Case,
    /// RMSE per angle over the session after the calibration part, deg.
    rmse_deg: [f64; 7],
    /// RMSE of each block's exercised angle, worst block, deg.
    exercised_worst_deg: f64,
    /// RMSE of the angles a block does not exercise, worst angle and block, deg.
    others_worst_deg: f64,
    /// Why the segment calibration failed, if it did.
    failure: Option<String>,
}

const EXERCISES: [Exercise; 5] = [
    Exercise::ShoulderFlexion,
    Exercise::ElbowFlexion,
    Exercise::ForearmPronation,
    Exercise::WristFlexion,
    Exercise::ShoulderAbduction,
];

fn wrap_deg(a: f64) -> f64 {
    (a + 180.0).rem_euclid(360.0) - 180.0
}

fn run(case: Case) -> Outcome {
    let mut cfg = RecordConfig::new(EXERCISES[0], telearm_sim::Side::Right, case.seed);
    cfg.more_exercises = EXERCISES[1..].to_vec();
    cfg.duration_s = Some(case.duration_s);
    if case.mode == Mode::NineDTable {
        let quarter = 0.25 * case.duration_s;
        cfg.environment.disturbances = vec![MagDisturbance {
            start_s: quarter,
            duration_s: 2.0 * quarter,
            ramp_s: 3.0,
            // The horizontal field turned by 40 deg about the vertical, norm and dip kept (a
            // soft-iron table bends the field's direction): nothing in the field's
            // magnitude or inclination tells a filter that it is disturbed.
            field_world_ut: {
                let earth = cfg.environment.earth_field_ut();
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 40f64.to_radians()) * earth
                    - earth
            },
            segments: vec![Segment::Forearm, Segment::Hand],
        }];
    }
    let rec = record(&cfg);
    let calibration = sim_support::sensor_calibration(case.seed).expect("sensor calibration");
    let settings = FilterSettings {
        use_magnetometer: case.mode != Mode::SixD,
        ..FilterSettings::calibrated()
    };
    let mut filters: Vec<OrientationFilter> =
        (0..4).map(|_| OrientationFilter::new(settings)).collect();
    let mut pipeline = AnglePipeline::with_heading(
        Side::Right,
        Default::default(),
        HeadingSettings {
            enabled: case.constraint,
            ..HeadingSettings::default()
        },
    );
    // Per block (index into rec.exercises by time) and angle: sum of squares, count.
    let blocks: Vec<(f64, f64, Option<usize>)> = rec
        .exercises
        .iter()
        .map(|e| {
            let a = e.rep_windows_s.first().map_or(f64::NAN, |w| w.0);
            let b = e.rep_windows_s.last().map_or(f64::NAN, |w| w.1);
            (a, b, e.primary)
        })
        .collect();
    let mut per_block = vec![([0.0f64; 7], 0usize); blocks.len()];
    let mut all = ([0.0f64; 7], 0usize);
    for (i, (t, row)) in rec.t_s.iter().zip(&rec.readings).enumerate() {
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
        let out = pipeline.push(*t, &q);
        let pose = match out {
            PipelineOutput::Angles(pose) => pose,
            PipelineOutput::CalibrationFailed(e) => {
                return Outcome {
                    case,
                    rmse_deg: [f64::NAN; 7],
                    exercised_worst_deg: f64::NAN,
                    others_worst_deg: f64::NAN,
                    failure: Some(format!("segment calibration failed at {t:.1} s: {e}")),
                };
            }
            PipelineOutput::Calibrating(_) => continue,
        };
        if *t < EXERCISE_START_S {
            continue;
        }
        let got = pose.angles.to_array();
        let truth = rec.truth[i].angles.deg;
        let err: [f64; 7] = std::array::from_fn(|j| wrap_deg(got[j] - truth[j]).powi(2));
        for (sum, e) in all.0.iter_mut().zip(err) {
            *sum += e;
        }
        all.1 += 1;
        if let Some(b) = blocks.iter().position(|(a, b, _)| *t >= *a && *t <= *b) {
            for (sum, e) in per_block[b].0.iter_mut().zip(err) {
                *sum += e;
            }
            per_block[b].1 += 1;
        }
    }
    let rmse_deg = all.0.map(|s| (s / all.1.max(1) as f64).sqrt());
    let (mut exercised_worst_deg, mut others_worst_deg) = (0.0f64, 0.0f64);
    for ((sums, n), (_, _, primary)) in per_block.iter().zip(&blocks) {
        if *n == 0 {
            continue;
        }
        for (j, sum) in sums.iter().enumerate() {
            let r = (sum / *n as f64).sqrt();
            if Some(j) == *primary {
                exercised_worst_deg = exercised_worst_deg.max(r);
            } else {
                others_worst_deg = others_worst_deg.max(r);
            }
        }
    }
    Outcome {
        case,
        rmse_deg,
        exercised_worst_deg,
        others_worst_deg,
        failure: None,
    }
}

fn run_all(cases: &[Case]) -> Vec<Outcome> {
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results = std::sync::Mutex::new(Vec::new());
    std::thread::scope(|s| {
        for _ in 0..2 {
            s.spawn(|| {
                loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some(case) = cases.get(i) else { break };
                    let o = run(*case);
                    results.lock().unwrap().push((i, o));
                }
            });
        }
    });
    let mut r = results.into_inner().unwrap();
    r.sort_by_key(|(i, _)| *i);
    r.into_iter().map(|(_, o)| o).collect()
}

fn print(outcomes: &[Outcome]) {
    print!(
        "\n{:<10} {:>6} {:>5} {:>6}",
        "mode", "joints", "seed", "min"
    );
    for j in Joint::ALL {
        print!(" {:>8}", &j.name()[..j.name().len().min(8)]);
    }
    println!(" {:>10} {:>10}", "exercised", "others");
    for o in outcomes {
        print!(
            "{:<10} {:>6} {:>5} {:>6.1}",
            o.case.mode.label(),
            if o.case.constraint { "on" } else { "off" },
            o.case.seed,
            o.case.duration_s / 60.0
        );
        for r in o.rmse_deg {
            print!(" {r:>8.2}");
        }
        println!(
            " {:>10.2} {:>10.2} {}",
            o.exercised_worst_deg,
            o.others_worst_deg,
            o.failure.as_deref().unwrap_or("")
        );
    }
}

/// Seeds 1 and 2 chose the heading constraint's settings (`HeadingSettings::default`);
/// the bounds are checked on seeds 3-5, which did not.
const HELD_OUT_SEEDS: [u64; 3] = [3, 4, 5];

#[test]
fn long_sessions_per_angle() {
    let mut cases = Vec::new();
    for mode in [Mode::NineD, Mode::NineDTable, Mode::SixD] {
        for constraint in [false, true] {
            for seed in HELD_OUT_SEEDS {
                cases.push(Case {
                    mode,
                    seed,
                    duration_s: 180.0,
                    constraint,
                });
            }
        }
    }
    let outcomes = run_all(&cases);
    print(&outcomes);
    // Issue 15's bounds for long sessions with a steady local disturbance at the forearm
    // and hand: the exercised angle <= 3 deg RMSE, every other angle <= 4 deg; and the
    // undisturbed sessions within the same bounds.
    for o in outcomes
        .iter()
        .filter(|o| o.case.constraint && o.case.mode != Mode::SixD)
    {
        assert!(
            o.exercised_worst_deg <= 3.0 && o.others_worst_deg <= 4.0,
            "{:?}: exercised {:.2}, others {:.2}",
            o.case,
            o.exercised_worst_deg,
            o.others_worst_deg
        );
    }
    // Without the constraint the disturbance breaks the forearm (the case it exists for).
    assert!(
        outcomes
            .iter()
            .filter(|o| !o.case.constraint && o.case.mode == Mode::NineDTable)
            .all(|o| o.others_worst_deg > 8.0),
        "the table scenario no longer disturbs the unconstrained chain: it tests nothing"
    );
}
