//! Decoder throughput in MB/s over a realistic stream (8 sensors of samples with a hello
//! and a status every 800 samples), against baselines over the same bytes in the same run:
//! a memcpy and a plain CRC-16 pass (the decoder's own per-byte CRC cost).
//!
//!     cargo bench -p telearm-protocol --bench decode
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::hint::black_box;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use telearm_protocol::{
    BoardKind, Decoder, HelloHeader, MAX_FRAME_LEN, Sample, SensorSlot, Status, StatusEvent, crc16,
    encode_hello, encode_sample, encode_status,
};

fn stream() -> Vec<u8> {
    let mut out = Vec::new();
    let mut buf = [0u8; MAX_FRAME_LEN];
    let header = HelloHeader {
        firmware_version: [1, 0, 0],
        board: BoardKind::Pico,
        device_id: 0xE660_5838_8372_4A2E,
        gyro_full_scale_dps: 2000,
        accel_full_scale_g: 16,
        mag_bits: 16,
        sample_rate_hz: 100,
        mag_rate_hz: 100,
        dlpf_cfg: 3,
    };
    let slots: Vec<SensorSlot> = (0..8u8)
        .map(|i| SensorSlot {
            sensor_index: i,
            mux_address: 0x70,
            mux_channel: i,
            imu_address: 0x68,
            mag_asa: [0xB0, 0xB2, 0xA5],
        })
        .collect();
    let mut seq = 0u32;
    for second in 0..20u32 {
        let n = encode_hello(&header, &slots, &mut buf).unwrap();
        out.extend_from_slice(&buf[..n]);
        let status = Status {
            t_us: second * 1_000_000,
            event: StatusEvent::Periodic,
            sensor_index: 0xFF,
            present_mask: 0xFF,
            i2c_errors: second,
            dropped_samples: 0,
        };
        let n = encode_status(&status, &mut buf).unwrap();
        out.extend_from_slice(&buf[..n]);
        for tick in 0..100u32 {
            for s in 0..8u8 {
                // Slowly varying values like a sensor at rest (with a few zero bytes).
                let w = (seq % 97) as i16;
                let sample = Sample {
                    seq,
                    t_us: second * 1_000_000 + tick * 10_000 + u32::from(s) * 300,
                    sensor_index: s,
                    gyro: [61 + w, -146, -130 - w],
                    accel: [-343, 1974 + w, 15835],
                    mag: [-10, -138 + w, 208],
                    flags: u8::from(tick % 2 == 0),
                };
                let n = encode_sample(&sample, &mut buf).unwrap();
                out.extend_from_slice(&buf[..n]);
                seq += 1;
            }
        }
    }
    out
}

fn bench(c: &mut Criterion) {
    let bytes = stream();
    let mut g = c.benchmark_group("decode");
    g.throughput(Throughput::Bytes(bytes.len() as u64));
    g.bench_function("baseline_memcpy", |b| {
        let mut dst = vec![0u8; bytes.len()];
        b.iter(|| {
            dst.copy_from_slice(black_box(&bytes));
            black_box(&dst);
        })
    });
    g.bench_function("baseline_crc16", |b| b.iter(|| crc16(black_box(&bytes))));
    g.bench_function("decoder_push_4k_chunks", |b| {
        b.iter(|| {
            let mut d = Decoder::new();
            let mut frames = 0u32;
            for chunk in black_box(&bytes).chunks(4096) {
                d.push(chunk, |r| frames += u32::from(r.is_ok()));
            }
            assert_eq!(d.stats().rejected(), 0);
            frames
        })
    });
    g.bench_function("decoder_push_64b_usb_packets", |b| {
        b.iter(|| {
            let mut d = Decoder::new();
            let mut frames = 0u32;
            for chunk in black_box(&bytes).chunks(64) {
                d.push(chunk, |r| frames += u32::from(r.is_ok()));
            }
            frames
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
