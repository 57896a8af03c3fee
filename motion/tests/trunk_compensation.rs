//! Movement quality through the product's full angle chain against the simulator's truth
//! (issue 16, validation): trunk compensation injected with a known amplitude and timing
//! ([`TrunkLean`]: the thorax leans in every repetition, `sin^2` over the repetition, peak
//! at its middle), and clean sessions (only the simulator's natural trunk sway, under 1.5
//! deg).
//!
//! Chain: the simulated board's raw readings (datasheet MPU-9250 errors, random mounting
//! and facing direction) -> the sensor calibration of `telearm-agent calibrate` -> one
//! orientation filter per sensor (`FilterSettings::calibrated`) -> segment calibration
//! (pose, forward raise) -> the seven angles and the thorax segment's orientation -> the
//! server's movement-quality analysis (`telearm_exercise::quality::analyse_quality`, on
//! the exercise part as one set). The same analysis on the simulator's TRUE angles and
//! thorax orientation is the truth each figure is compared with, repetition by
//! repetition.
//!
//! Bounds (issue 16): peak trunk angles within 2 deg of truth; a compensation (a true
//! trunk peak of at least the default 10 deg threshold: injected 10 or 15 deg, back,
//! sideways or turning, with the sway on top) flagged in >= 95 % of repetitions, every one
//! injected at 15 deg; false flags in <= 2 % of clean repetitions; SPARC within 0.1 and peak
//! angular speed within 5 % of the same analysis on the true angles. The table (also SPARC and peak
//! angular speed, measured vs truth) is printed by
//! `cargo test --release -p telearm-motion --test trunk_compensation -- --nocapture`
//! and quoted in docs/server.md ("Movement quality").
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod sim_support;

use nalgebra::UnitQuaternion;
use telearm_exercise::ExerciseId;
use telearm_exercise::quality::{QualityConfig, Quat, SetQuality, analyse_quality};
use telearm_exercise::sets::count_repetitions;
use telearm_motion::ekf::{FilterSettings, ImuSample, OrientationFilter};
use telearm_motion::joints::Side;
use telearm_motion::segment::{AnglePipeline, PipelineOutput};
use telearm_sim::exercise::EXERCISE_START_S;
use telearm_sim::{Exercise, RecordConfig, TrunkLean, record};

/// Exercise part of each recording, s (after the 8 s calibration part).
const DURATION_S: f64 = 40.0;

#[derive(Clone, Copy, Debug)]
struct Case {
    exercise: Exercise,
    lean: Option<TrunkLean>,
    seed: u64,
}

fn exercise_id(e: Exercise) -> ExerciseId {
    ExerciseId::from_name(e.name()).expect("the thesis movements are catalogued")
}

fn q(u: &UnitQuaternion<f64>) -> Quat {
    [u.w, u.i, u.j, u.k]
}

/// Per repetition, measured vs truth.
#[derive(Default, Debug)]
struct Scores {
    repetitions: usize,
    unpaired: usize,
    flagged: usize,
    /// Repetitions whose TRUE trunk peak reaches the threshold, and how many of those
    /// were flagged.
    truly_compensating: usize,
    truly_compensating_flagged: usize,
    /// Largest ||measured| - |truth|| of a repetition's trunk peak (any of the three), deg.
    trunk_err_deg: f64,
    /// Every |measured - truth| of a trunk peak, deg.
    trunk_errs: Vec<f64>,
    /// Largest error per axis (flexion, lateral, axial), deg.
    axis_err_deg: [f64; 3],
    /// Largest |truth peak - injected amplitude| on the leaning axis, deg (the sway).
    truth_vs_injected_deg: f64,
    sparc_err: Vec<f64>,
    peak_velocity_rel_err: Vec<f64>,
}

fn analyse(exercise: ExerciseId, t: &[f64], values: &[f64], thorax: &[Quat]) -> SetQuality {
    let direction = exercise.exercise().primary().direction;
    let reps = count_repetitions(direction, t, values);
    analyse_quality(
        direction,
        telearm_body::Side::Right,
        t,
        values,
        thorax,
        &reps,
        &QualityConfig::default(),
    )
}

fn run(case: Case) -> Scores {
    let mut cfg = RecordConfig::new(case.exercise, telearm_sim::Side::Right, case.seed);
    cfg.duration_s = Some(EXERCISE_START_S + DURATION_S);
    cfg.trunk_lean = case.lean;
    let rec = record(&cfg);
    let calibration = sim_support::sensor_calibration(case.seed).expect("sensor calibration");
    let mut filters: Vec<OrientationFilter> = telearm_body::Segment::ALL
        .into_iter()
        .map(|segment| OrientationFilter::new(FilterSettings::calibrated().for_segment(segment)))
        .collect();
    let mut pipeline = AnglePipeline::new(Side::Right, Default::default());
    let id = exercise_id(case.exercise);
    let joint = id.exercise().primary().joint.index();
    let (mut t, mut meas, mut meas_thorax, mut truth, mut truth_thorax) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for (i, (ts, row)) in rec.t_s.iter().zip(&rec.readings).enumerate() {
        let sensors: [UnitQuaternion<f64>; 4] = std::array::from_fn(|k| {
            let raw = ImuSample {
                t_s: *ts,
                gyro_rad_s: row[k].gyro_rad_s,
                accel_m_s2: row[k].accel_mps2,
                mag: row[k].mag_ut,
            };
            filters[k].update(&calibration[k].apply(&raw))
        });
        let out = pipeline.push(*ts, &sensors);
        let PipelineOutput::Angles(pose) = out else {
            assert!(
                !matches!(out, PipelineOutput::CalibrationFailed(_)),
                "{case:?}: segment calibration failed"
            );
            continue;
        };
        if *ts < EXERCISE_START_S {
            continue;
        }
        let mounting = pipeline.mounting().expect("calibrated");
        t.push(*ts);
        meas.push(pose.angles.to_array()[joint]);
        meas_thorax.push(q(&mounting.segments(&sensors).thorax));
        truth.push(rec.truth[i].angles.deg[joint]);
        truth_thorax.push(q(&rec.truth[i].q_w_segment[0]));
    }
    let m = analyse(id, &t, &meas, &meas_thorax);
    let tr = analyse(id, &t, &truth, &truth_thorax);
    let mut s = Scores::default();
    // Pair each true repetition with the measured one nearest in time (the detector runs
    // on each signal on its own).
    for tq in &tr.repetitions {
        s.repetitions += 1;
        let mid = 0.5 * (tq.outward.map_or(0.0, |p| p.start_s) + tq.back.map_or(0.0, |p| p.end_s));
        let found = m.repetitions.iter().find(|mq| {
            let a = mq.outward.map_or(f64::NAN, |p| p.start_s);
            let b = mq.back.map_or(f64::NAN, |p| p.end_s);
            mid >= a && mid <= b
        });
        let Some(mq) = found else {
            s.unpaired += 1;
            continue;
        };
        let (Some(mt), Some(tt)) = (mq.trunk, tq.trunk) else {
            s.unpaired += 1;
            continue;
        };
        s.flagged += usize::from(mt.compensation);
        if tt.max_abs_deg >= QualityConfig::default().trunk_threshold_deg {
            s.truly_compensating += 1;
            s.truly_compensating_flagged += usize::from(mt.compensation);
        }
        for (k, (a, b)) in [
            (mt.flexion_deg, tt.flexion_deg),
            (mt.lateral_deg, tt.lateral_deg),
            (mt.axial_deg, tt.axial_deg),
        ]
        .into_iter()
        .enumerate()
        {
            // The peaks' magnitudes: on an axis the patient does not lean along, the
            // signed peak is the larger of two near-equal sway excursions of opposite sign
            // (+0.9 or -1.0), so its sign can differ between two close signals; on the
            // leaning axis the sign is never in doubt (asserted below).
            let err = (a.abs() - b.abs()).abs();
            if b.abs() > 5.0 {
                assert_eq!(
                    a.signum(),
                    b.signum(),
                    "{case:?}: lean of {b:.1} read as {a:.1}"
                );
            }
            s.axis_err_deg[k] = s.axis_err_deg[k].max(err);
            s.trunk_err_deg = s.trunk_err_deg.max(err);
            s.trunk_errs.push(err);
        }
        if let Some(lean) = case.lean {
            for (injected, truth) in [
                (lean.flexion_deg, tt.flexion_deg),
                (lean.lateral_deg, tt.lateral_deg),
                (lean.axial_deg, tt.axial_deg),
            ] {
                if injected != 0.0 {
                    s.truth_vs_injected_deg = s.truth_vs_injected_deg.max((truth - injected).abs());
                }
            }
        }
        if let (Some(a), Some(b)) = (mq.sparc, tq.sparc) {
            s.sparc_err.push(a - b);
        }
        if let (Some(a), Some(b)) = (mq.peak_velocity_deg_s, tq.peak_velocity_deg_s) {
            s.peak_velocity_rel_err.push((a - b) / b);
        }
    }
    s
}

fn cases(seeds: &[u64]) -> Vec<Case> {
    let lean = |flexion_deg: f64, lateral_deg: f64, axial_deg: f64| {
        Some(TrunkLean {
            flexion_deg,
            lateral_deg,
            axial_deg,
        })
    };
    // Back and sideways away from the arm (the usual compensations of a weak shoulder),
    // turning the arm's shoulder forward; at the threshold (10) and beyond it (15).
    let leans = [
        None,
        lean(-10.0, 0.0, 0.0),
        lean(0.0, -10.0, 0.0),
        lean(0.0, 0.0, 10.0),
        lean(-15.0, 0.0, 0.0),
        lean(0.0, -15.0, 0.0),
        lean(0.0, 0.0, 15.0),
    ];
    let mut out = Vec::new();
    for exercise in [
        Exercise::ShoulderFlexion,
        Exercise::ShoulderAbduction,
        Exercise::ElbowFlexion,
    ] {
        for lean in leans {
            for &seed in seeds {
                out.push(Case {
                    exercise,
                    lean,
                    seed,
                });
            }
        }
    }
    out
}

fn lean_label(lean: Option<TrunkLean>) -> String {
    match lean {
        None => "clean".into(),
        Some(l) if l.flexion_deg != 0.0 => format!("back {:.0}", -l.flexion_deg),
        Some(l) if l.lateral_deg != 0.0 => format!("sideways {:.0}", -l.lateral_deg),
        Some(l) => format!("turn {:.0}", l.axial_deg),
    }
}

/// Runs the cases on both cores, in order.
fn run_all(cases: &[Case]) -> Vec<(Case, Scores)> {
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results = std::sync::Mutex::new(Vec::new());
    std::thread::scope(|s| {
        for _ in 0..2 {
            s.spawn(|| {
                loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some(case) = cases.get(i) else { break };
                    let scores = run(*case);
                    results.lock().unwrap().push((i, *case, scores));
                }
            });
        }
    });
    let mut r = results.into_inner().unwrap();
    r.sort_by_key(|(i, _, _)| *i);
    r.into_iter().map(|(_, c, s)| (c, s)).collect()
}

fn percentile_abs(v: &[f64], p: f64) -> f64 {
    let mut a: Vec<f64> = v.iter().map(|x| x.abs()).collect();
    if a.is_empty() {
        return f64::NAN;
    }
    a.sort_by(f64::total_cmp);
    a[((a.len() - 1) as f64 * p).round() as usize]
}

#[test]
fn trunk_compensation_is_flagged_and_clean_repetitions_are_not() {
    let results = run_all(&cases(&[1, 2, 3]));
    println!(
        "\n{:<20} {:<17} {:>5} {:>8} {:>9} {:>9} {:>17} {:>10} {:>10} {:>10} {:>10}",
        "exercise",
        "trunk",
        "reps",
        "flagged",
        "trunk err",
        "err p95",
        "flex/lat/axial",
        "truth-inj",
        "SPARC p50",
        "SPARC max",
        "vpeak p50"
    );
    let mut groups: Vec<(Exercise, String, Scores)> = Vec::new();
    for (case, s) in results {
        let label = lean_label(case.lean);
        match groups
            .iter_mut()
            .find(|(e, l, _)| *e == case.exercise && *l == label)
        {
            Some((_, _, g)) => {
                g.repetitions += s.repetitions;
                g.unpaired += s.unpaired;
                g.flagged += s.flagged;
                g.truly_compensating += s.truly_compensating;
                g.truly_compensating_flagged += s.truly_compensating_flagged;
                g.trunk_err_deg = g.trunk_err_deg.max(s.trunk_err_deg);
                g.trunk_errs.extend(s.trunk_errs);
                for k in 0..3 {
                    g.axis_err_deg[k] = g.axis_err_deg[k].max(s.axis_err_deg[k]);
                }
                g.truth_vs_injected_deg = g.truth_vs_injected_deg.max(s.truth_vs_injected_deg);
                g.sparc_err.extend(s.sparc_err);
                g.peak_velocity_rel_err.extend(s.peak_velocity_rel_err);
            }
            None => groups.push((case.exercise, label, s)),
        }
    }
    let (mut clean_reps, mut clean_flags, mut lean_reps, mut lean_flags) = (0, 0, 0, 0);
    let (mut compensating, mut compensating_flagged) = (0, 0);
    let mut worst_trunk = 0.0f64;
    let mut unpaired = 0;
    for (e, label, g) in &groups {
        let paired = g.repetitions - g.unpaired;
        println!(
            "{:<20} {:<17} {:>5} {:>7.0}% {:>8.2}° {:>8.2}° {:>5.2}/{:.2}/{:.2}° {:>9.2}° {:>10.3} {:>10.3} {:>9.1}%",
            e.name(),
            label,
            g.repetitions,
            100.0 * g.flagged as f64 / paired.max(1) as f64,
            g.trunk_err_deg,
            percentile_abs(&g.trunk_errs, 0.95),
            g.axis_err_deg[0],
            g.axis_err_deg[1],
            g.axis_err_deg[2],
            g.truth_vs_injected_deg,
            percentile_abs(&g.sparc_err, 0.5),
            percentile_abs(&g.sparc_err, 1.0),
            100.0 * percentile_abs(&g.peak_velocity_rel_err, 0.5),
        );
        unpaired += g.unpaired;
        compensating += g.truly_compensating;
        compensating_flagged += g.truly_compensating_flagged;
        worst_trunk = worst_trunk.max(g.trunk_err_deg);
        if label == "clean" {
            clean_reps += paired;
            clean_flags += g.flagged;
        } else {
            lean_reps += paired;
            lean_flags += g.flagged;
        }
    }
    println!(
        "flagged: {lean_flags} of {lean_reps} leaning repetitions (10 and 15 deg injected), {compensating_flagged} of the {compensating} whose true trunk peak reaches 10 deg; {clean_flags} false flags in {clean_reps} clean ones; worst trunk peak error {worst_trunk:.2} deg; {unpaired} repetitions unpaired"
    );
    assert!(lean_reps >= 300 && clean_reps >= 60, "too few repetitions");
    let sparc_worst = groups
        .iter()
        .map(|(_, _, g)| percentile_abs(&g.sparc_err, 1.0))
        .fold(0.0, f64::max);
    let velocity_worst = groups
        .iter()
        .map(|(_, _, g)| percentile_abs(&g.peak_velocity_rel_err, 1.0))
        .fold(0.0, f64::max);
    println!(
        "SPARC: worst |measured - truth| {sparc_worst:.3}; peak angular speed: worst {:.1} %",
        100.0 * velocity_worst
    );
    assert!(sparc_worst <= 0.1, "SPARC off by {sparc_worst:.3}");
    assert!(
        velocity_worst <= 0.05,
        "peak speed off by {velocity_worst:.3}"
    );
    assert!(
        unpaired * 20 <= lean_reps + clean_reps,
        "{unpaired} repetitions not found in the measured angle"
    );
    assert!(
        worst_trunk <= 2.0,
        "trunk peak error {worst_trunk:.2} deg > 2"
    );
    // A lean injected at exactly the threshold is, once the sway is added, truly 8.1-11.9
    // deg at the repetition's peak (truth-inj column): the bound is on the repetitions
    // whose true trunk angle reaches the threshold; those injected at 15 deg are all
    // flagged (asserted per group).
    assert!(
        compensating >= 200 && compensating_flagged * 100 >= 95 * compensating,
        "flagged {compensating_flagged} of {compensating} truly compensating repetitions"
    );
    for (e, label, g) in &groups {
        if label.ends_with("15") {
            assert_eq!(
                g.flagged,
                g.repetitions - g.unpaired,
                "{} {label}",
                e.name()
            );
        }
    }
    assert!(
        clean_flags * 100 <= 2 * clean_reps,
        "{clean_flags} false flags of {clean_reps}"
    );
}
