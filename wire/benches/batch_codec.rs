//! Cost of one live batch (10 samples = 100 ms at 100 Hz) through each wire format, both
//! directions, in the same run: JSON text (protocol version 1, the baseline) against the
//! binary frame (version 2). Decoding includes validation, as on the server.
//!
//!     cargo bench -p telearm-wire --bench batch_codec
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::hint::black_box;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use telearm_wire::{AgentMessage, Batch, Sample};
use uuid::Uuid;

/// A live batch of smooth arm motion with values that print as long decimals in JSON.
fn batch(n: usize) -> Batch {
    let samples = (0..n)
        .map(|i| {
            let t = i as f32 / 100.0;
            let elbow = 60.0 - 60.0 * (1.5 * t).cos();
            let half = elbow.to_radians() / 2.0;
            let mut angles_deg = [0.0f32; 7];
            for (j, a) in angles_deg.iter_mut().enumerate() {
                *a = elbow * (j as f32 + 1.0) / 8.0 + 0.123;
            }
            Sample {
                t_us: i as i64 * 10_000,
                angles_deg,
                orientations: [
                    [1.0, 0.0, 0.0, 0.0],
                    [(half / 2.0).cos(), (half / 2.0).sin(), 0.0, 0.0],
                    [half.cos(), 0.0, half.sin(), 0.0],
                    [half.cos(), 0.0, half.sin() * 0.6, half.sin() * 0.8],
                ],
            }
        })
        .collect();
    Batch {
        session_id: Uuid::from_u128(0x0123_4567_89ab_cdef_1032_5476_98ba_dcfe),
        seq: 42,
        samples,
    }
}

fn codecs(c: &mut Criterion) {
    let b = batch(10);
    let json = AgentMessage::Batch(b.clone()).to_json();
    let bin = b.to_binary().unwrap();
    println!(
        "10-sample batch: JSON {} bytes, binary {} bytes",
        json.len(),
        bin.len()
    );
    let mut g = c.benchmark_group("batch_10_samples");
    g.throughput(Throughput::Elements(10));
    g.bench_function("decode_json", |x| {
        x.iter(|| AgentMessage::parse(black_box(&json)).unwrap())
    });
    g.bench_function("decode_binary", |x| {
        x.iter(|| AgentMessage::parse_binary(black_box(&bin)).unwrap())
    });
    g.bench_function("validate_only", |x| x.iter(|| black_box(&b).validate()));
    let msg = AgentMessage::Batch(b.clone());
    g.bench_function("encode_json", |x| x.iter(|| black_box(&msg).to_json()));
    g.bench_function("encode_binary", |x| {
        x.iter(|| black_box(&b).to_binary().unwrap())
    });
    g.finish();
}

criterion_group!(benches, codecs);
criterion_main!(benches);
