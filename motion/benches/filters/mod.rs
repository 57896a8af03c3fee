//! What both filter benchmarks run (benches/ekf_throughput.rs with criterion,
//! benches/ekf_paired.rs in interleaved rounds): the recording and one pass of each filter.

#[path = "../../tests/broad_support/mod.rs"]
mod broad_support;

use std::hint::black_box;

use nalgebra::Vector3;
use telearm_motion::ekf::{FilterSettings, ImuSample, OrientationFilter};

/// 50 000 samples of BROAD trial 06 with its sample period and a name, or a synthetic
/// recording when the BROAD folder is absent.
pub fn samples() -> (Vec<ImuSample>, f64, &'static str) {
    if let Some(dir) = broad_support::broad_dir() {
        let t = broad_support::load_trial(&dir, "06_undisturbed_fast_rotation_A");
        let n = t.imu.len().min(50_000);
        return (t.imu[..n].to_vec(), t.dt_s, "BROAD 06");
    }
    let dt = 0.0035;
    let v = (0..50_000)
        .map(|i| {
            let t = i as f64 * dt;
            ImuSample {
                t_s: t,
                gyro_rad_s: Vector3::new((t * 1.3).sin(), (t * 0.7).cos(), 0.3),
                accel_m_s2: Vector3::new(0.5 * t.sin(), 0.2, 9.8),
                mag: Some(Vector3::new(20.0, 5.0 * t.cos(), -35.0)),
            }
        })
        .collect();
    (v, dt, "synthetic (BROAD not found)")
}

pub fn ours(data: &[ImuSample], use_mag: bool) -> f64 {
    let mut f = OrientationFilter::new(FilterSettings {
        use_magnetometer: use_mag,
        ..FilterSettings::default()
    });
    let mut acc = 0.0;
    for s in data {
        acc += f.update(black_box(s)).w;
    }
    acc
}

pub fn vqf(data: &[ImuSample], dt: f64, use_mag: bool) -> f64 {
    let mut v = vqf_rs::VQF::new(dt, None, None, None);
    let mut acc = 0.0;
    for s in data {
        let s = black_box(s);
        let m = if use_mag {
            s.mag.map(|m| [m.x, m.y, m.z])
        } else {
            None
        };
        v.update(
            [s.gyro_rad_s.x, s.gyro_rad_s.y, s.gyro_rad_s.z],
            [s.accel_m_s2.x, s.accel_m_s2.y, s.accel_m_s2.z],
            m,
        );
        acc += if use_mag {
            v.quat_9d().0
        } else {
            v.quat_6d().0
        };
    }
    acc
}
