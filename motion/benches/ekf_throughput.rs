//! Filter updates per second on one core: our MEKF (9D, 6D) against VQF (vqf-rs 0.3) on
//! the same BROAD recording, in the same run. Falls back to a synthetic recording when
//! the BROAD folder is absent.
//!
//! `cargo bench -p telearm-motion --bench ekf_throughput`
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod filters;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use filters::{ours, samples, vqf};

fn bench(c: &mut Criterion) {
    let (data, dt, _) = samples();
    let mut g = c.benchmark_group("filter_updates");
    g.throughput(Throughput::Elements(data.len() as u64));
    g.sample_size(10);
    for (label, use_mag) in [("ours_9d", true), ("ours_6d", false)] {
        g.bench_function(label, |b| b.iter(|| ours(&data, use_mag)));
    }
    for (label, use_mag) in [("vqf_9d", true), ("vqf_6d", false)] {
        g.bench_function(label, |b| b.iter(|| vqf(&data, dt, use_mag)));
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
