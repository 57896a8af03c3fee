//! Filter throughput as paired ratios: our MEKF against VQF (vqf-rs 0.3) on the same 50 000
//! samples of BROAD trial 06, timed in interleaved rounds (ours 9D, VQF 9D, ours 6D, VQF 6D,
//! the order alternating between rounds), and the ratio VQF time / our time taken within
//! each round. On a shared or throttled machine the speed drifts by tens of percent within
//! seconds (criterion's separate groups then measure ours and VQF at different speeds); a
//! drift slower than one round (~0.1 s) cancels in the ratio.
//!
//! `cargo bench -p telearm-motion --bench ekf_paired [-- --rounds N]` (default 41): prints a
//! table of median times, updates per second and the median and quartiles of the ratios.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod filters;

use std::hint::black_box;
use std::time::Instant;

use filters::{ours, samples, vqf};

fn time_s(f: impl FnOnce() -> f64) -> f64 {
    let t = Instant::now();
    black_box(f());
    t.elapsed().as_secs_f64()
}

/// The q-quantile of `v` (sorted in place), linear between order statistics.
fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    let x = q * (v.len() - 1) as f64;
    let (i, frac) = (x.floor() as usize, x - x.floor());
    let j = (i + 1).min(v.len() - 1);
    v[i] + frac * (v[j] - v[i])
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let rounds = args
        .iter()
        .position(|a| a == "--rounds")
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse::<usize>().ok())
        .unwrap_or(41)
        .max(3);
    let (data, dt, source) = samples();
    let n = data.len() as f64;
    // (ours, vqf) seconds per round, 9D and 6D.
    let mut t9 = Vec::with_capacity(rounds);
    let mut t6 = Vec::with_capacity(rounds);
    // One warm-up round, not kept.
    for keep in std::iter::once(false).chain(std::iter::repeat_n(true, rounds)) {
        let flip = t9.len() % 2 == 1;
        let pair = |mag: bool| {
            if flip {
                let v = time_s(|| vqf(&data, dt, mag));
                (time_s(|| ours(&data, mag)), v)
            } else {
                let o = time_s(|| ours(&data, mag));
                (o, time_s(|| vqf(&data, dt, mag)))
            }
        };
        let (p9, p6) = (pair(true), pair(false));
        if keep {
            t9.push(p9);
            t6.push(p6);
        }
    }
    println!(
        "filter throughput, {} samples of {source}, {rounds} interleaved rounds (median; ratio = VQF time / ours, per round)",
        data.len()
    );
    println!(
        "| mode | ours, ms | ours, updates/s | VQF, ms | VQF, updates/s | ratio median | ratio quartiles |"
    );
    println!("|---|---|---|---|---|---|---|");
    for (mode, t) in [("9D", &t9), ("6D", &t6)] {
        let mut o: Vec<f64> = t.iter().map(|p| p.0).collect();
        let mut v: Vec<f64> = t.iter().map(|p| p.1).collect();
        let mut r: Vec<f64> = t.iter().map(|p| p.1 / p.0).collect();
        let (om, vm) = (quantile(&mut o, 0.5), quantile(&mut v, 0.5));
        println!(
            "| {mode} | {:.1} | {:.2} M | {:.1} | {:.2} M | **{:.2}x** | {:.2}-{:.2} |",
            om * 1e3,
            n / om / 1e6,
            vm * 1e3,
            n / vm / 1e6,
            quantile(&mut r, 0.5),
            quantile(&mut r, 0.25),
            quantile(&mut r, 0.75)
        );
    }
}
