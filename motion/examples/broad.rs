//! BROAD comparison: our MEKF (9D and 6D) against VQF (vqf-rs 0.3, defaults) and a
//! textbook Madgwick on the same input, all trials, the official metric.
//!
//! `cargo run --release -p telearm-motion --example broad [-- --mpu]`
//! (`--mpu`: also the MPU-9250-like downsampled run: 142.9 Hz gyro/accel, 100 Hz mag).
//!
//! `cargo run --release -p telearm-motion --example broad -- --kfold [--folds K] [--trust]`: the
//! tuning protocol (docs/orientation-filter.md, "Held-out evaluation"): the trials are
//! grouped by motion (the A/B/C/D variants of one motion and the attached magnets at every
//! distance form one group), the groups are dealt into K folds (default 5), and for each
//! fold the free parameters are chosen on the other folds only and scored on it. Without
//! `--trust` the grid is the earlier one with the magnetometer trust off (gyro noise,
//! accelerometer and magnetometer noise, undisturbed time); with `--trust` it searches the
//! accelerometer and magnetometer noise and `mag_trust_tau_s` (docs/orientation-filter.md,
//! "Trust in a field that keeps matching").
//!
//! `... --example broad -- --scenarios`: robustness by scenario, a magnet attached to the
//! sensor (constant sensor-frame offset, 5-300 uT) added to four undisturbed trials.
//! Data: BROAD (Laidig, Caruso, Cereatti, Seel 2021, CC BY 4.0), see docs/orientation-filter.md.
#![allow(clippy::unwrap_used, clippy::expect_used)]

#[path = "../tests/broad_support/mod.rs"]
mod broad_support;

use broad_support::*;
use telearm_motion::ekf::FilterSettings;

/// VQF 2.1.2 per-trial total RMSE from the data README (for the cross-check of vqf-rs).
const VQF_README_TOTAL: [(&str, f64); 20] = [
    ("01_undisturbed_slow_rotation_A", 1.986),
    ("02_undisturbed_slow_rotation_B", 1.382),
    ("04_undisturbed_slow_rotation_with_breaks_A", 1.075),
    ("05_undisturbed_slow_rotation_with_breaks_B", 0.986),
    ("06_undisturbed_fast_rotation_A", 4.034),
    ("08_undisturbed_fast_rotation_with_breaks_A", 3.344),
    ("10_undisturbed_slow_translation_A", 1.802),
    ("12_undisturbed_slow_translation_C", 1.355),
    ("14_undisturbed_slow_translation_with_breaks_B", 0.733),
    ("15_undisturbed_fast_translation_A", 2.309),
    ("18_undisturbed_fast_translation_with_breaks_B", 0.812),
    ("21_undisturbed_fast_combined", 4.077),
    ("24_disturbed_tapping_A", 1.546),
    ("26_disturbed_phone_vibration_A", 1.754),
    ("28_disturbed_stationary_magnet_A", 4.042),
    ("29_disturbed_stationary_magnet_B", 2.382),
    ("31_disturbed_stationary_magnet_D", 3.207),
    ("32_disturbed_attached_magnet_1cm", 7.673),
    ("34_disturbed_attached_magnet_3cm", 3.350),
    ("35_disturbed_attached_magnet_4cm", 1.086),
];

/// Madgwick gain: the paper's MARG value (sec. 7, beta = 0.041).
const MADGWICK_BETA: f64 = 0.041;

fn main() {
    let mpu = std::env::args().any(|a| a == "--mpu");
    // `--ours-only`: skip the peers (faster, for development runs).
    let peers = !std::env::args().any(|a| a == "--ours-only");
    let only: Option<String> = std::env::args().skip_while(|a| a != "--only").nth(1);
    let Some(dir) = broad_dir() else {
        eprintln!(
            "BROAD data not found: set TELEARM_BROAD_DIR or place it at ../shared/data/broad"
        );
        std::process::exit(2);
    };
    let names: Vec<String> = trial_names(&dir)
        .into_iter()
        .filter(|n| only.as_ref().is_none_or(|o| n.contains(o.as_str())))
        .collect();
    let mut nine = FilterSettings::default();
    // Development aid: `--set field=value` (SI units) overrides one default for a run.
    let args: Vec<String> = std::env::args().collect();
    for w in args.windows(2).filter(|w| w[0] == "--set") {
        let (k, v) = w[1].split_once('=').expect("--set field=value");
        let v: f64 = v.parse().expect("number");
        set_field(&mut nine, k, v);
    }
    let six = FilterSettings {
        use_magnetometer: false,
        ..nine
    };
    if args.iter().any(|a| a == "--kfold") {
        let k: usize = args
            .windows(2)
            .find(|w| w[0] == "--folds")
            .and_then(|w| w[1].parse().ok())
            .unwrap_or(5);
        kfold(&dir, &names, k.max(2), args.iter().any(|a| a == "--trust"));
        return;
    }
    if args.iter().any(|a| a == "--scenarios") {
        scenarios(&dir, &nine);
        return;
    }
    if args.iter().any(|a| a == "--trace") {
        // Development aid: error and filter state once a second for the selected trials.
        for name in trial_names(&dir)
            .iter()
            .filter(|n| only.as_ref().is_none_or(|o| n.contains(o.as_str())))
        {
            let t = load_trial(&dir, name);
            let mut f = telearm_motion::ekf::OrientationFilter::new(nine);
            let mut v = vqf_rs::VQF::new(t.dt_s, None, None, None);
            for (i, s) in t.imu.iter().enumerate() {
                let q = f.update(s);
                v.update(
                    [s.gyro_rad_s.x, s.gyro_rad_s.y, s.gyro_rad_s.z],
                    [s.accel_m_s2.x, s.accel_m_s2.y, s.accel_m_s2.z],
                    s.mag.map(|m| [m.x, m.y, m.z]),
                );
                if i % 286 == 0 {
                    let e = telearm_motion::metrics::error_angles(&q, &t.truth[i]);
                    let vq = v.quat_9d();
                    let vq = nalgebra::UnitQuaternion::new_normalize(nalgebra::Quaternion::new(
                        vq.0, vq.1, vq.2, vq.3,
                    ));
                    let ev = telearm_motion::metrics::error_angles(&vq, &t.truth[i]);
                    let b = f.gyro_bias_rad_s() * 180.0 / std::f64::consts::PI;
                    let (vb, _) = v.bias_estimate();
                    println!(
                        "{:6.1} mv={} head {:6.2} incl {:5.2} | vqf head {:6.2} incl {:5.2} | bias {:6.3} {:6.3} {:6.3} vqf {:6.3} {:6.3} {:6.3} rest={} {:?}",
                        s.t_s,
                        t.movement[i] as u8,
                        e.heading_rad.to_degrees(),
                        e.inclination_rad.to_degrees(),
                        ev.heading_rad.to_degrees(),
                        ev.inclination_rad.to_degrees(),
                        b.x,
                        b.y,
                        b.z,
                        vb[0].to_degrees(),
                        vb[1].to_degrees(),
                        vb[2].to_degrees(),
                        f.is_at_rest() as u8,
                        f.mag_state()
                    );
                }
            }
        }
        return;
    }

    let mut runs: Vec<(&str, RunFn)> = vec![(
        "BROAD at 285.7 Hz (gyro, accel and mag every sample)",
        Box::new(|t: &Trial| vec![compare(t, &nine, &six, t.dt_s, peers)]),
    )];
    if mpu {
        runs.push((
            "MPU-9250-like: 142.9 Hz gyro/accel (2-sample mean), mag at 100 Hz (empty between)",
            Box::new(|t: &Trial| {
                let d = downsample(t, 2, 100.0);
                vec![compare(&d, &nine, &six, 0.01, peers)]
            }),
        ));
    }
    for (title, run) in &runs {
        println!("\n## {title}\n");
        println!(
            "| trial | ours 9D total | heading | incl | VQF total | heading | incl | VQF/README | ours 6D incl | VQF 6D incl | Madgwick total | incl |"
        );
        println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
        let mut all = Vec::new();
        for name in &names {
            let trial = load_trial(&dir, name);
            for r in run(&trial) {
                let readme = VQF_README_TOTAL
                    .iter()
                    .find(|(n, _)| n == name)
                    .map(|x| x.1);
                println!(
                    "| {name} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {} | {:.3} | {:.3} | {:.3} | {:.3} |",
                    r.ours.total,
                    r.ours.heading,
                    r.ours.inclination,
                    r.vqf.total,
                    r.vqf.heading,
                    r.vqf.inclination,
                    readme.map_or("-".into(), |v| format!("{:.3}", r.vqf.total / v)),
                    r.ours6.inclination,
                    r.vqf6.inclination,
                    r.madg.total,
                    r.madg.inclination,
                );
                all.push(r);
            }
        }
        let n = all.len() as f64;
        let mean = |f: &dyn Fn(&Row) -> f64| all.iter().map(f).sum::<f64>() / n;
        let worst = all
            .iter()
            .map(|r| r.ours.total / r.vqf.total)
            .fold(0.0f64, f64::max);
        println!(
            "| **mean** | **{:.3}** | **{:.3}** | **{:.3}** | **{:.3}** | **{:.3}** | **{:.3}** | | **{:.3}** | **{:.3}** | **{:.3}** | **{:.3}** |",
            mean(&|r| r.ours.total),
            mean(&|r| r.ours.heading),
            mean(&|r| r.ours.inclination),
            mean(&|r| r.vqf.total),
            mean(&|r| r.vqf.heading),
            mean(&|r| r.vqf.inclination),
            mean(&|r| r.ours6.inclination),
            mean(&|r| r.vqf6.inclination),
            mean(&|r| r.madg.total),
            mean(&|r| r.madg.inclination),
        );
        println!("\nworst trial ratio ours/VQF (total): {worst:.3}");
    }
    println!("\n6D: no heading alignment is applied; only inclination is compared.");
    println!(
        "Madgwick: textbook MARG, beta = {MADGWICK_BETA}, started from our first-sample orientation."
    );
}

fn set_field(s: &mut FilterSettings, k: &str, v: f64) {
    match k {
        "gyro_scale_error" => s.gyro_scale_error = v,
        "gyro_noise" => s.gyro_noise_rad_s_sqrt_hz = v,
        "bias_rw" => s.gyro_bias_random_walk_rad_s_sqrt_s = v,
        "bias_clip" => s.gyro_bias_clip_rad_s = v,
        "bias_init" => s.gyro_bias_sigma_init_rad_s = v,
        "accel_noise" => s.accel_direction_noise_rad_sqrt_s = v,
        "accel_tau" => s.accel_tau_s = v,
        "accel_norm_noise" => s.accel_norm_noise_rad_sqrt_s_per_m_s2 = v,
        "accel_gate" => s.accel_gate_chi2 = v,
        "accel_max_norm" => s.accel_max_norm_error_m_s2 = v,
        "mag_noise" => s.mag_heading_noise_rad_sqrt_s = v,
        "trust_tau" => s.mag_trust_tau_s = v,
        "trust_floor" => s.mag_trust_floor = v,
        "mag_gate" => s.mag_gate_chi2 = v,
        "mag_norm_tol" => s.mag_norm_tolerance = v,
        "mag_dip_tol" => s.mag_dip_tolerance_rad = v,
        "mag_max_rej" => s.mag_max_rejection_s = v,
        "mag_rej_factor" => s.mag_rejection_factor = v,
        "mag_new_ref" => s.mag_new_reference_s = v,
        "mag_min_undist" => s.mag_min_undisturbed_s = v,
        "mag_new_rate" => s.mag_new_min_rate_rad_s = v,
        "mag_offset_tau" => s.mag_offset_tau_s = v,
        "mag_offset_scatter" => s.mag_offset_max_scatter = v,
        "rest_bias_noise" => s.rest_bias_noise_rad_s = v,
        "rest_gyro_th" => s.rest_gyro_threshold_rad_s = v,
        "rest_min" => s.rest_min_duration_s = v,
        _ => panic!("unknown field {k}"),
    }
}

type RunFn<'a> = Box<dyn Fn(&Trial) -> Vec<Row> + 'a>;

struct Row {
    ours: telearm_motion::metrics::RmseDeg,
    ours6: telearm_motion::metrics::RmseDeg,
    vqf: telearm_motion::metrics::RmseDeg,
    vqf6: telearm_motion::metrics::RmseDeg,
    madg: telearm_motion::metrics::RmseDeg,
}

fn compare(
    t: &Trial,
    nine: &FilterSettings,
    six: &FilterSettings,
    mag_dt_s: f64,
    peers: bool,
) -> Row {
    let none = telearm_motion::metrics::RmseDeg {
        total: f64::NAN,
        heading: f64::NAN,
        inclination: f64::NAN,
        samples: 0,
    };
    Row {
        ours: score(t, &run_ours(t, nine)),
        ours6: score(t, &run_ours(t, six)),
        vqf: if peers {
            score(t, &run_vqf(t, true, mag_dt_s))
        } else {
            none
        },
        vqf6: if peers {
            score(t, &run_vqf(t, false, mag_dt_s))
        } else {
            none
        },
        madg: if peers {
            score(t, &run_madgwick(t, true, MADGWICK_BETA))
        } else {
            none
        },
    }
}

/// The motion a trial belongs to: its name without the number and the variant letter
/// (`_A`..`_D`); the attached-magnet trials (one per distance) are one group.
fn motion_group(name: &str) -> String {
    let body = name.split_once('_').map_or(name, |(_, b)| b);
    if body.starts_with("disturbed_attached_magnet") {
        return "disturbed_attached_magnet".into();
    }
    for v in ["_A", "_B", "_C", "_D"] {
        if let Some(b) = body.strip_suffix(v) {
            return b.to_string();
        }
    }
    body.to_string()
}

/// One candidate setting of the free parameters.
#[derive(Clone, Copy)]
struct Candidate {
    gyro_noise: f64,
    accel_noise: f64,
    mag_noise: f64,
    min_undisturbed_s: f64,
    trust_tau_s: f64,
}

impl Candidate {
    fn settings(&self) -> FilterSettings {
        FilterSettings {
            gyro_noise_rad_s_sqrt_hz: self.gyro_noise,
            accel_direction_noise_rad_sqrt_s: self.accel_noise,
            mag_heading_noise_rad_sqrt_s: self.mag_noise,
            mag_min_undisturbed_s: self.min_undisturbed_s,
            mag_trust_tau_s: self.trust_tau_s,
            ..FilterSettings::default()
        }
    }
    fn label(&self) -> String {
        format!(
            "gyro {:.2e}, acc {:.0e}, mag {:.3}, undist {:.1} s, trust {:.0} s",
            self.gyro_noise,
            self.accel_noise,
            self.mag_noise,
            self.min_undisturbed_s,
            self.trust_tau_s
        )
    }
}

/// A tuning procedure: which candidates it may choose from.
struct Procedure {
    name: &'static str,
    candidates: Vec<usize>,
}

fn kfold(dir: &std::path::Path, names: &[String], k: usize, trust: bool) {
    // The grid. Fixed from physics or the datasheet (not searched): everything else in
    // FilterSettings. Searched: the two measurement noise densities (their ratio to the
    // gyro noise sets the accelerometer and magnetometer correction time constants), the
    // gyro noise itself (datasheet 0.01 dps/sqrt(Hz) = 1.75e-4 rad/s/sqrt(Hz), or the
    // previous 1e-3 that also models unmodelled gyro errors), and whether a field must
    // match for VQF's 0.5 s before a disturbance ends.
    let datasheet_gyro = 0.01 * std::f64::consts::PI / 180.0;
    let mut grid = Vec::new();
    if trust {
        // `--trust`: the magnetometer trust time (0 = off) searched with the two
        // measurement noise densities; the gyro noise at 1e-3 and the undisturbed time at
        // VQF's 0.5 s, which every fold of the full grid chose (18 December run).
        for &accel_noise in &[1e-5, 2e-5, 5e-5] {
            for &mag_noise in &[0.01, 0.03, 0.1] {
                for &trust_tau_s in &[0.0, 15.0, 30.0, 60.0, 120.0] {
                    grid.push(Candidate {
                        gyro_noise: 1e-3,
                        accel_noise,
                        mag_noise,
                        min_undisturbed_s: 0.5,
                        trust_tau_s,
                    });
                }
            }
        }
    }
    let gyro_values = [datasheet_gyro, 1e-3];
    let gyro_values: &[f64] = if trust { &[] } else { &gyro_values };
    for &gyro_noise in gyro_values {
        for &accel_noise in &[1e-5, 2e-5, 5e-5, 1e-4, 2e-4] {
            for &mag_noise in &[0.01, 0.03, 0.1] {
                for &min_undisturbed_s in &[0.0, 0.25, 0.5] {
                    grid.push(Candidate {
                        gyro_noise,
                        accel_noise,
                        mag_noise,
                        min_undisturbed_s,
                        trust_tau_s: 0.0,
                    });
                }
            }
        }
    }
    let def = FilterSettings::default();
    let is_default = |c: &Candidate| {
        (c.gyro_noise - def.gyro_noise_rad_s_sqrt_hz).abs() < 1e-12
            && (c.accel_noise - def.accel_direction_noise_rad_sqrt_s).abs() < 1e-12
            && (c.mag_noise - def.mag_heading_noise_rad_sqrt_s).abs() < 1e-12
            && (c.min_undisturbed_s - def.mag_min_undisturbed_s).abs() < 1e-12
            // The grid without `--trust` is the older protocol's, all with the trust off:
            // its "defaults" are the defaults with the trust off.
            && (!trust || (c.trust_tau_s - def.mag_trust_tau_s).abs() < 1e-12)
    };
    let all: Vec<usize> = (0..grid.len()).collect();
    // The grid's candidates that `keep` accepts.
    let pick = |keep: &dyn Fn(&Candidate) -> bool| -> Vec<usize> {
        (0..grid.len()).filter(|&i| keep(&grid[i])).collect()
    };
    let procedures = if trust {
        vec![
            Procedure {
                name: "defaults (no tuning)",
                candidates: pick(&|c| is_default(c)),
            },
            Procedure {
                name: "tune acc/mag noise, no trust (gyro 1e-3, undisturbed 0.5 s)",
                candidates: pick(&|c| c.trust_tau_s == 0.0),
            },
            Procedure {
                name: "tune acc/mag noise and the trust time (gyro 1e-3, undisturbed 0.5 s)",
                candidates: all.clone(),
            },
        ]
    } else {
        vec![
            Procedure {
                name: "defaults with the trust off (no tuning)",
                candidates: pick(&|c| is_default(c)),
            },
            Procedure {
                name: "datasheet gyro noise, tune acc/mag noise and the undisturbed time",
                candidates: pick(&|c| (c.gyro_noise - datasheet_gyro).abs() < 1e-12),
            },
            Procedure {
                name: "tune all four",
                candidates: all.clone(),
            },
            Procedure {
                // The undisturbed time is a published constant (VQF's 0.5 s), not a fit: when it
                // is searched, the folds without stationary magnets pick 0 s, and that choice
                // costs the held-out stationary-magnet trials.
                name: "tune the three noise densities, undisturbed time fixed at VQF's 0.5 s",
                candidates: pick(&|c| (c.min_undisturbed_s - 0.5).abs() < 1e-12),
            },
        ]
    };

    // Score every candidate on every trial once (ours 9D); VQF once per trial.
    eprintln!(
        "scoring {} candidates x {} trials ...",
        grid.len(),
        names.len()
    );
    let mut ours = vec![vec![(0.0, 0.0); names.len()]; grid.len()];
    let mut vqf = Vec::new();
    for (j, name) in names.iter().enumerate() {
        let t = load_trial(dir, name);
        let v = score(&t, &run_vqf(&t, true, t.dt_s));
        vqf.push((v.total, v.inclination));
        for (i, c) in grid.iter().enumerate() {
            let r = score(&t, &run_ours(&t, &c.settings()));
            ours[i][j] = (r.total, r.inclination);
        }
        eprintln!("  {name}");
    }

    // Folds: the groups, sorted, dealt round-robin.
    let mut groups: Vec<String> = names.iter().map(|n| motion_group(n)).collect();
    groups.sort();
    groups.dedup();
    let fold_of = |name: &str| {
        let g = motion_group(name);
        groups.iter().position(|x| *x == g).unwrap_or(0) % k
    };
    println!("\n## Held-out evaluation: {k} folds by motion group\n");
    for f in 0..k {
        let members: Vec<&str> = names
            .iter()
            .filter(|n| fold_of(n) == f)
            .map(|n| n.as_str())
            .collect();
        println!("fold {f}: {}", members.join(", "));
    }
    let mean_total = |i: usize, idx: &[usize]| {
        idx.iter().map(|&j| ours[i][j].0).sum::<f64>() / idx.len().max(1) as f64
    };
    for p in &procedures {
        println!("\n### Procedure: {}\n", p.name);
        println!(
            "| fold | held-out trials | chosen on the other folds | ours total | VQF total | ours incl | VQF incl | worst ours/VQF |"
        );
        println!("|---|---|---|---|---|---|---|---|");
        // Held-out figure of every trial, from the fold that held it out.
        let mut held = vec![(0.0, 0.0); names.len()];
        for f in 0..k {
            let test: Vec<usize> = (0..names.len())
                .filter(|&j| fold_of(&names[j]) == f)
                .collect();
            if test.is_empty() {
                continue;
            }
            let train: Vec<usize> = (0..names.len())
                .filter(|&j| fold_of(&names[j]) != f)
                .collect();
            let best = p
                .candidates
                .iter()
                .copied()
                .min_by(|&a, &b| mean_total(a, &train).total_cmp(&mean_total(b, &train)))
                .unwrap_or(0);
            for &j in &test {
                held[j] = ours[best][j];
            }
            let n = test.len() as f64;
            let m = |v: &dyn Fn(usize) -> f64| test.iter().map(|&j| v(j)).sum::<f64>() / n;
            let worst = test
                .iter()
                .map(|&j| ours[best][j].0 / vqf[j].0)
                .fold(0.0f64, f64::max);
            println!(
                "| {f} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.2} |",
                test.len(),
                grid[best].label(),
                m(&|j| ours[best][j].0),
                m(&|j| vqf[j].0),
                m(&|j| ours[best][j].1),
                m(&|j| vqf[j].1),
                worst
            );
        }
        let n = names.len() as f64;
        let worst = (0..names.len())
            .map(|j| held[j].0 / vqf[j].0)
            .fold(0.0f64, f64::max);
        let worse = (0..names.len()).filter(|&j| held[j].0 > vqf[j].0).count();
        println!(
            "| **all {} trials held out** | | | **{:.3}** | **{:.3}** | **{:.3}** | **{:.3}** | **{:.2}** |",
            names.len(),
            held.iter().map(|h| h.0).sum::<f64>() / n,
            vqf.iter().map(|v| v.0).sum::<f64>() / n,
            held.iter().map(|h| h.1).sum::<f64>() / n,
            vqf.iter().map(|v| v.1).sum::<f64>() / n,
            worst
        );
        println!(
            "\nworse than VQF on {worse} of {} held-out trials",
            names.len()
        );
        println!(
            "\n| trial | fold | ours total (held out) | VQF total | ours/VQF | ours incl | VQF incl |"
        );
        println!("|---|---|---|---|---|---|---|");
        for (j, name) in names.iter().enumerate() {
            println!(
                "| {name} | {} | {:.3} | {:.3} | {:.2} | {:.3} | {:.3} |",
                fold_of(name),
                held[j].0,
                vqf[j].0,
                held[j].0 / vqf[j].0,
                held[j].1,
                vqf[j].1
            );
        }
        let best_all = p
            .candidates
            .iter()
            .copied()
            .min_by(|&a, &b| {
                let idx: Vec<usize> = (0..names.len()).collect();
                mean_total(a, &idx).total_cmp(&mean_total(b, &idx))
            })
            .unwrap_or(0);
        println!(
            "chosen on all trials (the default this procedure gives): {}",
            grid[best_all].label()
        );
    }
}

/// Robustness by scenario on real recordings: a magnet attached to the sensor is added to
/// undisturbed BROAD trials as a constant field in the sensor frame (a hard-iron offset
/// of `d` uT along a fixed sensor direction), from 25 % to 75 % of the trial. It is the
/// attached-magnet case the data set has at 1-5 cm, at strengths in between, on motions
/// it has not: the field moves with the sensor and must never become the reference.
fn scenarios(dir: &std::path::Path, settings: &FilterSettings) {
    let trials = [
        "02_undisturbed_slow_rotation_B",
        "06_undisturbed_fast_rotation_A",
        "12_undisturbed_slow_translation_C",
        "21_undisturbed_fast_combined",
    ];
    let dir_s = nalgebra::Vector3::new(0.3, -0.5, 0.8).normalize();
    println!("\n## Scenario: magnet attached to the sensor (added to undisturbed trials)\n");
    println!("| trial | offset uT | ours total | VQF total | ours/VQF |");
    println!("|---|---|---|---|---|");
    let mut ratios = Vec::new();
    for name in trials {
        let Some(base) = trial_names(dir).into_iter().find(|n| n == name) else {
            continue;
        };
        let t0 = load_trial(dir, &base);
        for d in [5.0, 10.0, 20.0, 40.0, 80.0, 300.0] {
            let mut t = load_trial(dir, &base);
            let n = t.imu.len();
            for s in &mut t.imu[n / 4..3 * n / 4] {
                if let Some(m) = s.mag.as_mut() {
                    *m += dir_s * d;
                }
            }
            let o = score(&t, &run_ours(&t, settings));
            let v = score(&t, &run_vqf(&t, true, t.dt_s));
            ratios.push(o.total / v.total);
            println!(
                "| {name} | {d} | {:.3} | {:.3} | {:.2} |",
                o.total,
                v.total,
                o.total / v.total
            );
        }
        drop(t0);
    }
    let worst = ratios.iter().copied().fold(0.0f64, f64::max);
    println!("\nworst ours/VQF: {worst:.2}");
}
