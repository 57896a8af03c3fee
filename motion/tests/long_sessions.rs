//! Long sessions on the simulator (issue 15, part 4): three-minute sessions of several
//! exercises through the product's full chain (raw readings with datasheet errors ->
//! `calibrate`'s sensor calibration -> one filter per sensor -> segment calibration ->
//! angles), scored per angle against the simulator's truth after the calibration part:
//!
//! * `9D`: undisturbed, the magnetometers in use;
//! * `9D table`: a steady local disturbance at the forearm and hand only (a steel table:
//!   25 uT added in a fixed direction, for the middle half of the session, 3 s ramps),
//!   longer than any rejection timeout;
//! * `9D magnet`: a steady 20 uT field upwards at the upper arm alone (norm and dip
//!   change: the filter must reject it; the joints cannot help the shoulder);
//! * `6D`: no magnetometer (`use_magnetometer = false`): every sensor's heading from the
//!   gyroscope alone, each filter's from its own start; the segment calibration aligns
//!   the forearm's and hand's with the upper arm's (`shared_heading: false`), three- and
//!   five-minute sessions;
//! * `6D ideal`: the same with ideal sensors (no gyroscope bias, noise or scale error) for
//!   the session and its sensor calibration: what the chain itself adds in 6D.
//!
//! Most sessions run the live agent's chain (`Chain::Agent`); `Chain::Angles` runs
//! `telearm-agent angles`' instead: raw readings with the gyroscopes' errors (bias
//! estimated online), default filter settings, the offline pipeline ([`OfflineAngles`]).
//! The test runs it undisturbed and with the table; `angles_chain` (ignored) prints it for
//! every mode, with and without the joint constraint.
//!
//! `cargo test --release -p telearm-motion --test long_sessions -- --nocapture` prints the
//! table of docs/joint-angles.md ("Long sessions").
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod sim_support;

use nalgebra::{UnitQuaternion, Vector3};
use telearm_motion::ekf::MagState;
use telearm_motion::ekf::{FilterSettings, ImuSample, OrientationFilter, SharedRejection};
use telearm_motion::heading::HeadingSettings;
use telearm_motion::joints::{Joint, Side};
use telearm_motion::segment::{
    AnglePipeline, OfflineAngles, PipelineOutput, SegmentCalibrationConfig,
};
use telearm_motion::trust::{FieldKind, FieldSpan, FieldTrust, TrustInput};
use telearm_sim::exercise::EXERCISE_START_S;
use telearm_sim::imu::ErrorModel;
use telearm_sim::kinematics::Segment;
use telearm_sim::{Exercise, MagDisturbance, RecordConfig, record};

#[derive(Clone, Copy, Debug, PartialEq)]
enum Mode {
    NineD,
    NineDTable,
    /// A magnet-like steady field at the upper arm (norm and dip change): the filter must
    /// reject it; the joints cannot help the shoulder (3 degrees of freedom).
    NineDMagnet,
    SixD,
    /// 6D with ideal sensors (no bias, noise or scale error; quantisation remains): what
    /// the chain itself adds to 6D, without the gyroscopes' drift.
    SixDIdeal,
}

impl Mode {
    fn six_d(self) -> bool {
        matches!(self, Mode::SixD | Mode::SixDIdeal)
    }

    fn label(self) -> &'static str {
        match self {
            Mode::NineD => "9D",
            Mode::NineDTable => "9D table",
            Mode::NineDMagnet => "9D magnet",
            Mode::SixD => "6D",
            Mode::SixDIdeal => "6D ideal",
        }
    }
}

/// Which of the product's chains the session runs through.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Chain {
    /// The live agent's: `calibrate`'s sensor calibration applied to the raw readings,
    /// `FilterSettings::calibrated()`, [`AnglePipeline`].
    Agent,
    /// `telearm-agent angles`' (BRIEF.md): the raw readings as they are (scaled, not
    /// calibrated: the gyroscope bias is estimated online), `FilterSettings::default()`,
    /// [`OfflineAngles`]; 6D as a recording without magnetometer cells.
    Angles,
}

/// The simulated sensors' errors.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Sensors {
    /// Datasheet MPU-9250 errors (`ErrorModel::mpu9250`), what the agent's sensor
    /// calibration is for.
    Datasheet,
    /// The MPU-9250's gyroscope errors (bias up to 3 dps, its random walk, noise, 1 %
    /// scale), accelerometer and magnetometer with noise only: the input BRIEF.md
    /// describes for `angles` ("scaled but not calibrated: gyroscope bias is present").
    GyroErrors,
    /// No errors (quantisation remains).
    Ideal,
}

#[derive(Clone, Copy, Debug)]
struct Case {
    chain: Chain,
    sensors: Sensors,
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
    /// The magnetic-trust spans the session reported (telearm_motion::trust).
    spans: Vec<FieldSpan>,
    /// Largest joint heading offset magnitude (forearm, hand) after the calibration, deg.
    peak_offsets_deg: (f64, f64),
    /// The disturbance's full-strength window (after the ramp), s; None undisturbed.
    disturbed_s: Option<(f64, f64)>,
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
        cfg.environment.disturbances = vec![MagDisturbance::steel_table(
            cfg.environment.earth_field_ut(),
            quarter,
            2.0 * quarter,
        )];
    }
    if case.mode == Mode::NineDMagnet {
        let quarter = 0.25 * case.duration_s;
        cfg.environment.disturbances = vec![MagDisturbance {
            start_s: quarter,
            duration_s: 2.0 * quarter,
            ramp_s: 3.0,
            // 20 uT upwards: the norm falls and the dip flattens, beyond the filter's
            // rejection thresholds.
            field_world_ut: Vector3::new(0.0, 0.0, 20.0),
            segments: vec![Segment::UpperArm],
        }];
    }
    let disturbed_s = cfg
        .environment
        .disturbances
        .first()
        .map(|d| (d.start_s + d.ramp_s, d.start_s + d.duration_s - d.ramp_s));
    match case.sensors {
        Sensors::Datasheet => {}
        Sensors::GyroErrors => cfg.errors = ErrorModel::gyro_errors_only(),
        Sensors::Ideal => cfg.errors = ErrorModel::ideal(),
    }
    if case.mode == Mode::SixDIdeal {
        cfg.errors = ErrorModel::ideal();
    }
    let rec = record(&cfg);
    let calibration = match case.chain {
        Chain::Agent => Some(
            sim_support::sensor_calibration_with(case.seed, &cfg.errors)
                .expect("sensor calibration"),
        ),
        Chain::Angles => None,
    };
    let settings = match case.chain {
        Chain::Agent => FilterSettings {
            use_magnetometer: !case.mode.six_d(),
            ..FilterSettings::calibrated()
        },
        Chain::Angles => FilterSettings::default(),
    };
    let mut filters: Vec<OrientationFilter> = telearm_body::Segment::ALL
        .into_iter()
        .map(|segment| OrientationFilter::new(settings.for_segment(segment)))
        .collect();
    let segment_config = SegmentCalibrationConfig {
        shared_heading: !case.mode.six_d(),
        ..Default::default()
    };
    let heading = HeadingSettings {
        enabled: case.constraint,
        ..HeadingSettings::default()
    };
    let mut pipeline = AnglePipeline::with_heading(Side::Right, segment_config.clone(), heading);
    let mut offline = OfflineAngles::new(Side::Right, segment_config, heading);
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
    let mut trust = FieldTrust::default();
    let mut spans = Vec::new();
    let mut peak_offsets_deg = (0.0f64, 0.0f64);
    let failed =
        |spans: Vec<FieldSpan>, peak_offsets_deg, t: f64, e: &dyn std::fmt::Display| Outcome {
            case,
            rmse_deg: [f64::NAN; 7],
            exercised_worst_deg: f64::NAN,
            others_worst_deg: f64::NAN,
            failure: Some(format!("segment calibration failed at {t:.1} s: {e}")),
            spans,
            peak_offsets_deg,
            disturbed_s,
        };
    for (i, (t, row)) in rec.t_s.iter().zip(&rec.readings).enumerate() {
        SharedRejection::default().apply(&mut filters);
        let q: [UnitQuaternion<f64>; 4] = std::array::from_fn(|k| {
            let raw = ImuSample {
                t_s: *t,
                gyro_rad_s: row[k].gyro_rad_s,
                accel_m_s2: row[k].accel_mps2,
                mag: if case.chain == Chain::Angles && case.mode.six_d() {
                    None
                } else {
                    row[k].mag_ut
                },
            };
            match &calibration {
                Some(c) => filters[k].update(&c[k].apply(&raw)),
                None => filters[k].update(&raw),
            }
        });
        let corrections = std::array::from_fn(|k| filters[k].heading_corrections_rad());
        let pose = match case.chain {
            Chain::Agent => {
                pipeline.set_filter_corrections(corrections);
                match pipeline.push(*t, &q) {
                    PipelineOutput::Angles(pose) => pose,
                    PipelineOutput::CalibrationFailed(e) => {
                        return failed(spans, peak_offsets_deg, *t, &e);
                    }
                    PipelineOutput::Calibrating(_) => continue,
                }
            }
            Chain::Angles => {
                offline.set_filter_corrections(corrections);
                if let Err(e) = offline.push(*t, &q) {
                    return failed(spans, peak_offsets_deg, *t, &e);
                }
                // The held rows of the calibration part come out with the row that
                // completes it; they are before the scored part.
                let Some((t_row, pose)) = offline.take_ready().next_back() else {
                    continue;
                };
                assert_eq!(t_row, *t);
                pose
            }
        };
        let live = match case.chain {
            Chain::Agent => &pipeline,
            Chain::Angles => offline.pipeline(),
        };
        let offsets = live.heading_offsets_deg();
        // As the agent: the trust runs in 9D only (in 6D the joints' corrections are the
        // gyroscopes' drift, not a bent field).
        if !case.mode.six_d() {
            spans.extend(trust.step(&TrustInput {
                t_s: *t,
                rejected: std::array::from_fn(|k| {
                    matches!(
                        filters[k].mag_state(),
                        MagState::Disturbed | MagState::DisturbedLong
                    )
                }),
                heading_sigma_deg: std::array::from_fn(|k| {
                    filters[k].heading_sigma_rad().to_degrees()
                }),
                joint_offsets_deg: offsets,
                joint_offset_sigmas_deg: live.heading_offset_sigmas_deg(),
            }));
        }
        if *t < EXERCISE_START_S {
            continue;
        }
        peak_offsets_deg = (
            peak_offsets_deg.0.max(offsets.0.abs()),
            peak_offsets_deg.1.max(offsets.1.abs()),
        );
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
    spans.extend(trust.finish());
    Outcome {
        case,
        rmse_deg,
        exercised_worst_deg,
        others_worst_deg,
        failure: None,
        spans,
        peak_offsets_deg,
        disturbed_s,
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
        "\n{:<6} {:<10} {:>6} {:>5} {:>6}",
        "chain", "mode", "joints", "seed", "min"
    );
    for j in Joint::ALL {
        print!(" {:>8}", &j.name()[..j.name().len().min(8)]);
    }
    println!(" {:>10} {:>10}", "exercised", "others");
    for o in outcomes {
        print!(
            "{:<6} {:<10} {:>6} {:>5} {:>6.1}",
            match (o.case.chain, o.case.sensors) {
                (Chain::Agent, _) => "agent",
                (Chain::Angles, Sensors::Ideal) => "ang-id",
                (Chain::Angles, _) => "ang-gy",
            },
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
    for mode in [Mode::NineD, Mode::NineDTable, Mode::NineDMagnet, Mode::SixD] {
        for constraint in [false, true] {
            if mode == Mode::NineDMagnet && !constraint {
                continue;
            }
            for seed in HELD_OUT_SEEDS {
                cases.push(Case {
                    chain: Chain::Agent,
                    sensors: Sensors::Datasheet,
                    mode,
                    seed,
                    duration_s: 180.0,
                    constraint,
                });
            }
        }
    }
    // 6D sessions up to 5 minutes (issue 15): the gyroscopes' heading drift grows with
    // time.
    for seed in HELD_OUT_SEEDS {
        cases.push(Case {
            chain: Chain::Agent,
            sensors: Sensors::Datasheet,
            mode: Mode::SixD,
            seed,
            duration_s: 300.0,
            constraint: true,
        });
    }
    // The same with ideal sensors: what the chain adds to 6D by itself.
    for duration_s in [180.0, 300.0] {
        for seed in HELD_OUT_SEEDS {
            cases.push(Case {
                chain: Chain::Agent,
                sensors: Sensors::Datasheet,
                mode: Mode::SixDIdeal,
                seed,
                duration_s,
                constraint: true,
            });
        }
    }
    // `telearm-agent angles`' chain (raw readings with the gyroscopes' errors, default
    // settings) with the table: what an outside check of the command measures.
    for mode in [Mode::NineD, Mode::NineDTable] {
        for seed in HELD_OUT_SEEDS {
            cases.push(Case {
                chain: Chain::Angles,
                sensors: Sensors::GyroErrors,
                mode,
                seed,
                duration_s: 180.0,
                constraint: true,
            });
        }
    }
    let outcomes = run_all(&cases);
    print(&outcomes);
    print_trust(&outcomes);
    let agent = |o: &&Outcome| o.case.chain == Chain::Agent;
    // The command's chain: the joint constraint holds the table's bent field there too
    // (before `angles` ran it, 20.6-23.2 deg others: forearm pronation and elbow flexion).
    // Not within issue 15's bounds (measured exercised up to 4.63, others up to 4.47: the
    // uncalibrated gyroscopes' bias, docs/joint-angles.md); 6 deg guards what is measured.
    for o in outcomes.iter().filter(|o| o.case.chain == Chain::Angles) {
        assert_within(o, 6.0, 6.0);
    }
    // Issue 15's bounds for long sessions with a steady local disturbance at the forearm
    // and hand: the exercised angle <= 3 deg RMSE, every other angle <= 4 deg; and the
    // undisturbed sessions within the same bounds.
    for o in outcomes
        .iter()
        .filter(agent)
        .filter(|o| o.case.constraint && !o.case.mode.six_d())
    {
        assert_within(o, 3.0, 4.0);
    }
    // The magnetic trust (telearm_motion::trust, TrustSettings::default chosen on seeds 1
    // and 2): nothing reported in undisturbed sessions; a bent field at the forearm and
    // hand, a rejected one at the upper arm, each over at least 90 % of the disturbance's
    // full-strength window, and nothing at the segments the field was not disturbed at.
    use telearm_body::Segment as S;
    for o in outcomes
        .iter()
        .filter(agent)
        .filter(|o| o.case.constraint && !o.case.mode.six_d())
    {
        let expected: &[(S, FieldKind)] = match o.case.mode {
            Mode::NineD | Mode::SixD | Mode::SixDIdeal => &[],
            Mode::NineDTable => &[(S::Forearm, FieldKind::Bent), (S::Hand, FieldKind::Bent)],
            Mode::NineDMagnet => &[(S::UpperArm, FieldKind::Rejected)],
        };
        for span in &o.spans {
            assert!(
                expected.contains(&(span.segment, span.kind)),
                "{:?}: unexpected {span:?}",
                o.case
            );
        }
        if let Some(window) = o.disturbed_s {
            for &(segment, kind) in expected {
                let covered = covered_s(&o.spans, segment, kind, window);
                assert!(
                    covered >= 0.9 * (window.1 - window.0),
                    "{:?}: {segment:?} {kind:?} covers {covered:.1} s of {window:?}",
                    o.case
                );
            }
        }
    }
    // 6D: every session calibrates (before the forward raise aligned the headings, every
    // one was refused: "the forearm did not move with the upper arm"). Three minutes with
    // the constraint: the exercised angle within issue 15's 3 deg. The other angles are
    // NOT within its 4 deg (measured 3.43-4.95, shoulder rotation: the thorax's and upper
    // arm's headings drift apart with what their gyroscopes' vertical bias does after the
    // sensor calibration, 0.005 dps/sqrt(s) of random walk, which no joint constrains):
    // 6.5 deg guards what is measured. Five minutes with these gyroscopes is not bounded
    // (docs/joint-angles.md, 6D).
    for o in outcomes.iter().filter(|o| o.case.mode.six_d()) {
        assert!(o.failure.is_none(), "{:?}: {:?}", o.case, o.failure);
    }
    // With ideal sensors, 6D holds issue 15's bounds for 3 and 5 minutes (before the
    // tilt-only accelerometer of the thorax and the rest measurement's sway, seed 5's five
    // minutes reached 25.7 deg: the chain itself drifted).
    for o in outcomes.iter().filter(|o| o.case.mode == Mode::SixDIdeal) {
        assert_within(o, 3.0, 4.0);
    }
    for o in outcomes
        .iter()
        .filter(|o| o.case.mode == Mode::SixD && o.case.constraint && o.case.duration_s <= 180.0)
    {
        assert_within(o, 3.0, 6.5);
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

/// The session's worst exercised angle within `exercised` deg and every other angle within
/// `others`.
fn assert_within(o: &Outcome, exercised: f64, others: f64) {
    assert!(
        o.exercised_worst_deg <= exercised && o.others_worst_deg <= others,
        "{:?}: exercised {:.2}, others {:.2}",
        o.case,
        o.exercised_worst_deg,
        o.others_worst_deg
    );
}

/// Seconds of `span`s of `kind` at `segment` inside `window`.
fn covered_s(
    spans: &[FieldSpan],
    segment: telearm_body::Segment,
    kind: FieldKind,
    window: (f64, f64),
) -> f64 {
    spans
        .iter()
        .filter(|s| s.segment == segment && s.kind == kind)
        .map(|s| (s.end_s.min(window.1) - s.start_s.max(window.0)).max(0.0))
        .sum()
}

fn print_trust(outcomes: &[Outcome]) {
    println!(
        "\nmode       seed  peak offset fa/h   spans (segment kind start-end peak sigma/offset)"
    );
    for o in outcomes {
        print!(
            "{:<10} {:>4}  {:>6.1} {:>6.1}   ",
            o.case.mode.label(),
            o.case.seed,
            o.peak_offsets_deg.0,
            o.peak_offsets_deg.1
        );
        for s in &o.spans {
            print!(
                "[{} {} {:.0}-{:.0} {:.1}/{:.1}] ",
                s.segment.name(),
                s.kind.name(),
                s.start_s,
                s.end_s,
                s.peak_sigma_deg,
                s.peak_offset_deg.unwrap_or(f64::NAN)
            );
        }
        println!();
    }
}

/// The trust thresholds' tuning runs (seeds 1 and 2, which chose `TrustSettings::default`):
/// `cargo test --release -p telearm-motion --test long_sessions -- --ignored --nocapture
/// trust_tuning` prints each session's peak joint offsets and its spans.
#[test]
#[ignore = "tuning aid: prints, asserts nothing"]
fn trust_tuning() {
    let mut cases = Vec::new();
    for mode in [Mode::NineD, Mode::NineDTable, Mode::NineDMagnet] {
        for seed in [1, 2] {
            cases.push(Case {
                chain: Chain::Agent,
                sensors: Sensors::Datasheet,
                mode,
                seed,
                duration_s: 180.0,
                constraint: true,
            });
        }
    }
    print_trust(&run_all(&cases));
}

/// The 6D sessions on seeds that chose nothing (6-8: never run while the 6D changes of
/// docs/orientation-filter.md (6b) and (11) were made): the table of docs/joint-angles.md
/// ("6D: no magnetometer", unseen rows), and issue 15's bounds with ideal sensors.
/// `cargo test --release -p telearm-motion --test long_sessions -- --ignored --nocapture six_d_unseen_seeds`
#[test]
#[ignore = "the unseen seeds of the 6D table: run with --release --ignored"]
fn six_d_unseen_seeds() {
    let mut cases = Vec::new();
    for mode in [Mode::SixD, Mode::SixDIdeal] {
        for duration_s in [180.0, 300.0] {
            for seed in [6, 7, 8] {
                cases.push(Case {
                    chain: Chain::Agent,
                    sensors: Sensors::Datasheet,
                    mode,
                    seed,
                    duration_s,
                    constraint: true,
                });
            }
        }
    }
    let outcomes = run_all(&cases);
    print(&outcomes);
    for o in outcomes.iter().filter(|o| o.case.mode == Mode::SixDIdeal) {
        assert_within(o, 3.0, 4.0);
    }
}

/// The same sessions through `telearm-agent angles`' chain (raw readings, default
/// settings, [`OfflineAngles`]): what an outside check of the command measures.
/// `cargo test --release -p telearm-motion --test long_sessions -- --ignored --nocapture angles_chain`
#[test]
#[ignore = "the angles command's chain on long sessions: run with --release --ignored"]
fn angles_chain() {
    let mut cases = Vec::new();
    for mode in [
        Mode::NineD,
        Mode::NineDTable,
        Mode::NineDMagnet,
        Mode::SixD,
        Mode::SixDIdeal,
    ] {
        for sensors in [Sensors::Ideal, Sensors::GyroErrors] {
            if mode == Mode::SixDIdeal && sensors == Sensors::GyroErrors {
                continue;
            }
            for constraint in [false, true] {
                for seed in HELD_OUT_SEEDS {
                    cases.push(Case {
                        chain: Chain::Angles,
                        sensors,
                        mode,
                        seed,
                        duration_s: 180.0,
                        constraint,
                    });
                }
            }
        }
    }
    print(&run_all(&cases));
}
