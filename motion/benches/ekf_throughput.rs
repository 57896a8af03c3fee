//! Filter updates per second on one core: our MEKF (9D, 6D) against VQF (vqf-rs 0.3) on
//! the same BROAD recording, in the same run. Falls back to a synthetic recording when
//! the BROAD folder is absent.
//!
//! `cargo bench -p telearm-motion --bench ekf_throughput`
#![allow(clippy::unwrap_used, clippy::expect_used)]

#[path = "../tests/broad_support/mod.rs"]
mod broad_support;

use std::hint::black_box;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use nalgebra::Vector3;
use telearm_motion::ekf::{FilterSettings, ImuSample, OrientationFilter};

fn samples() -> (Vec<ImuSample>, f64) {
    if let Some(dir) = broad_support::broad_dir() {
        let t = broad_support::load_trial(&dir, "06_undisturbed_fast_rotation_A");
        let n = t.imu.len().min(50_000);
        return (t.imu[..n].to_vec(), t.dt_s);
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
    (v, dt)
}

fn bench(c: &mut Criterion) {
    let (data, dt) = samples();
    let mut g = c.benchmark_group("filter_updates");
    g.throughput(Throughput::Elements(data.len() as u64));
    g.sample_size(10);
    for (label, use_mag) in [("ours_9d", true), ("ours_6d", false)] {
        g.bench_function(label, |b| {
            b.iter(|| {
                let mut f = OrientationFilter::new(FilterSettings {
                    use_magnetometer: use_mag,
                    ..FilterSettings::default()
                });
                let mut acc = 0.0;
                for s in &data {
                    acc += f.update(black_box(s)).w;
                }
                acc
            })
        });
    }
    for (label, use_mag) in [("vqf_9d", true), ("vqf_6d", false)] {
        g.bench_function(label, |b| {
            b.iter(|| {
                let mut v = vqf_rs::VQF::new(dt, None, None, None);
                let mut acc = 0.0;
                for s in &data {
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
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
