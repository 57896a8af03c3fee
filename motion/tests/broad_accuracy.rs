//! Accuracy of the orientation filter on real BROAD recordings (Laidig, Caruso, Cereatti,
//! Seel 2021, CC BY 4.0) against the published VQF 2.1.2 numbers of the data README:
//! undisturbed slow and fast trials, a stationary and an attached magnet, the 6D mode and
//! an MPU-9250-like downsampled version. One set of default settings for all.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod broad_support;

use broad_support::*;
use telearm_motion::ekf::FilterSettings;

/// (trial, VQF total, VQF inclination) from the BROAD README's VQF table.
const CASES: [(&str, f64, f64); 4] = [
    ("02_undisturbed_slow_rotation_B", 1.382, 0.429),
    ("15_undisturbed_fast_translation_A", 2.309, 0.470),
    ("29_disturbed_stationary_magnet_B", 2.382, 1.063),
    ("34_disturbed_attached_magnet_3cm", 3.350, 0.646),
];

fn dir() -> std::path::PathBuf {
    broad_dir().expect(
        "BROAD trials not found: set TELEARM_BROAD_DIR or keep shared/data/broad beside the repo",
    )
}

#[test]
fn nine_d_stays_within_bounds_of_vqf() {
    let dir = dir();
    for (name, vqf_total, vqf_incl) in CASES {
        let trial = load_trial(&dir, name);
        let r = score(&trial, &run_ours(&trial, &FilterSettings::default()));
        // Goal: no trial worse than 1.5x VQF; measured 0.36-0.93x on these four (02 0.93,
        // 15 0.92, 29 0.71, 34 0.36: the 3 cm attached magnet is rejected, not followed).
        assert!(
            r.total <= 1.5 * vqf_total,
            "{name}: total {:.3} vs VQF {vqf_total}",
            r.total
        );
        // Inclination measured within 3 % of VQF's; allow 25 %.
        assert!(
            r.inclination <= 1.25 * vqf_incl,
            "{name}: inclination {:.3} vs VQF {vqf_incl}",
            r.inclination
        );
        assert!(
            r.samples > 10_000,
            "{name}: only {} scored samples",
            r.samples
        );
    }
}

#[test]
fn six_d_inclination_matches_nine_d_quality() {
    let dir = dir();
    let six = FilterSettings {
        use_magnetometer: false,
        ..FilterSettings::default()
    };
    let (name, _, vqf_incl) = CASES[1];
    let trial = load_trial(&dir, name);
    let r = score(&trial, &run_ours(&trial, &six));
    // No heading alignment: only inclination is meaningful in 6D.
    assert!(
        r.inclination <= 1.25 * vqf_incl,
        "{name} 6D: inclination {:.3}",
        r.inclination
    );
}

#[test]
fn mpu9250_rates_with_sparse_magnetometer() {
    let dir = dir();
    let (name, vqf_total, vqf_incl) = CASES[2];
    let trial = downsample(&load_trial(&dir, name), 2, 100.0);
    // Magnetometer cells are empty between the 100 Hz readings.
    let with_mag = trial.imu.iter().filter(|s| s.mag.is_some()).count();
    assert!(
        with_mag * 10 < trial.imu.len() * 8,
        "{with_mag} of {}",
        trial.imu.len()
    );
    let r = score(&trial, &run_ours(&trial, &FilterSettings::default()));
    // Measured 1.89 / 1.16 deg (VQF on the same downsampled input: 2.53 / 1.15).
    assert!(
        r.total <= 1.5 * vqf_total,
        "{name} MPU: total {:.3}",
        r.total
    );
    assert!(
        r.inclination <= 1.25 * vqf_incl,
        "{name} MPU: inclination {:.3}",
        r.inclination
    );
}
