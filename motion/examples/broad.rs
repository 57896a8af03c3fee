//! BROAD comparison: our MEKF (9D and 6D) against VQF (vqf-rs 0.3, defaults) and a
//! textbook Madgwick on the same input, all trials, the official metric.
//!
//! `cargo run --release -p telearm-motion --example broad [-- --mpu]`
//! (`--mpu`: also the MPU-9250-like downsampled run: 142.9 Hz gyro/accel, 100 Hz mag).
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
        "mag_gate" => s.mag_gate_chi2 = v,
        "mag_norm_tol" => s.mag_norm_tolerance = v,
        "mag_dip_tol" => s.mag_dip_tolerance_rad = v,
        "mag_max_rej" => s.mag_max_rejection_s = v,
        "mag_rej_factor" => s.mag_rejection_factor = v,
        "mag_new_ref" => s.mag_new_reference_s = v,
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
