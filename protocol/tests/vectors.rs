//! The wire test vectors of docs/serial-protocol.md (protocol/tests/vectors.txt, written by
//! an independent Python implementation, protocol/tests/vectors.py) checked both ways:
//! encoding the fields gives exactly the bytes, decoding the bytes gives exactly the fields
//! (or the listed error).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use telearm_protocol::{
    BoardKind, DecodeError, Decoder, Frame, Hello, HelloHeader, MAX_FRAME_LEN, Sample, SensorSlot,
    Status, StatusEvent, encode,
};

const VECTORS: &str = include_str!("vectors.txt");

fn num(s: &str) -> u64 {
    match s.strip_prefix("0x") {
        Some(hex) => u64::from_str_radix(hex, 16).unwrap(),
        None => s.parse().unwrap(),
    }
}

fn i16x3(s: &str) -> [i16; 3] {
    let v: Vec<i16> = s.split(',').map(|x| x.parse().unwrap()).collect();
    [v[0], v[1], v[2]]
}

fn fields(text: &str) -> (&str, std::collections::HashMap<&str, &str>) {
    let mut words = text.split_whitespace();
    let kind = words.next().unwrap();
    let map = words.map(|w| w.split_once('=').unwrap()).collect();
    (kind, map)
}

fn frame_from_fields(text: &str) -> Frame {
    let (kind, f) = fields(text);
    let n = |k: &str| num(f[k]);
    match kind {
        "sample" => Frame::Sample(Sample {
            seq: n("seq") as u32,
            t_us: n("t_us") as u32,
            sensor_index: n("sensor_index") as u8,
            gyro: i16x3(f["gyro"]),
            accel: i16x3(f["accel"]),
            mag: i16x3(f["mag"]),
            flags: n("flags") as u8,
        }),
        "status" => Frame::Status(Status {
            t_us: n("t_us") as u32,
            event: StatusEvent::from_u8(n("event") as u8).unwrap(),
            sensor_index: n("sensor_index") as u8,
            present_mask: n("present_mask"),
            i2c_errors: n("i2c_errors") as u32,
            dropped_samples: n("dropped_samples") as u32,
        }),
        "hello" => {
            let fw: Vec<u8> = f["firmware_version"]
                .split('.')
                .map(|x| x.parse().unwrap())
                .collect();
            let header = HelloHeader {
                firmware_version: [fw[0], fw[1], fw[2]],
                board: BoardKind::from_u8(n("board") as u8),
                device_id: n("device_id"),
                gyro_full_scale_dps: n("gyro_full_scale_dps") as u16,
                accel_full_scale_g: n("accel_full_scale_g") as u8,
                mag_bits: n("mag_bits") as u8,
                sample_rate_hz: n("sample_rate_hz") as u16,
                mag_rate_hz: n("mag_rate_hz") as u8,
                dlpf_cfg: n("dlpf_cfg") as u8,
            };
            let slots: Vec<SensorSlot> = if f["sensors"] == "-" {
                Vec::new()
            } else {
                f["sensors"]
                    .split(';')
                    .map(|s| {
                        let v: Vec<u8> = s.split(':').map(|x| num(x) as u8).collect();
                        SensorSlot {
                            sensor_index: v[0],
                            mux_address: v[1],
                            mux_channel: v[2],
                            imu_address: v[3],
                            mag_asa: [v[4], v[5], v[6]],
                        }
                    })
                    .collect()
            };
            Frame::Hello(Hello::from_parts(&header, &slots).unwrap())
        }
        other => panic!("unknown vector kind {other}"),
    }
}

fn error_name(e: &DecodeError) -> &'static str {
    match e {
        DecodeError::Truncated => "truncated",
        DecodeError::TooShort { .. } => "framing",
        DecodeError::Crc { .. } => "crc",
        DecodeError::UnknownVersion { .. } => "unknown_version",
        DecodeError::UnknownType { .. } => "unknown_type",
        DecodeError::Oversize => "oversize",
        DecodeError::Length { .. } => "length",
        DecodeError::InvalidField { .. } => "invalid_field",
    }
}

struct Vector<'a> {
    name: &'a str,
    wire: Vec<u8>,
    expect: &'a str,
}

fn vectors() -> Vec<Vector<'static>> {
    VECTORS
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .map(|l| {
            let parts: Vec<&str> = l.split(" | ").collect();
            assert_eq!(parts.len(), 3, "bad vector line: {l}");
            let wire = parts[1]
                .split(' ')
                .map(|h| u8::from_str_radix(h, 16).unwrap())
                .collect();
            Vector {
                name: parts[0],
                wire,
                expect: parts[2],
            }
        })
        .collect()
}

fn decode_all(wire: &[u8]) -> Vec<Result<Frame, DecodeError>> {
    let mut decoder = Decoder::new();
    let mut out = Vec::new();
    decoder.push(wire, |r| out.push(r));
    out
}

#[test]
fn file_has_every_frame_type_and_error_kind() {
    let v = vectors();
    for kind in ["sample ", "status ", "hello "] {
        assert!(v.iter().any(|x| x.expect.starts_with(kind)), "{kind}");
    }
    for err in [
        "crc",
        "unknown_version",
        "unknown_type",
        "truncated",
        "length",
        "invalid_field",
        "framing",
    ] {
        let tag = format!("error={err}");
        assert!(v.iter().any(|x| x.expect == tag), "{tag}");
    }
    // The 64-sensor vector has runs longer than 254 bytes: full COBS blocks are covered.
    let long = v.iter().find(|x| x.name == "hello_64_long_runs").unwrap();
    assert!(long.wire.len() > 256);
}

#[test]
fn encoding_fields_gives_the_bytes() {
    for v in vectors().iter().filter(|v| !v.expect.starts_with("error=")) {
        let frame = frame_from_fields(v.expect);
        let mut out = [0u8; MAX_FRAME_LEN];
        let n = encode(&frame, &mut out).unwrap();
        assert_eq!(&out[..n], &v.wire[..], "vector {}", v.name);
    }
}

#[test]
fn decoding_bytes_gives_the_fields() {
    for v in vectors() {
        let results = decode_all(&v.wire);
        assert_eq!(results.len(), 1, "vector {}: one frame", v.name);
        match (&results[0], v.expect.strip_prefix("error=")) {
            (Ok(frame), None) => assert_eq!(*frame, frame_from_fields(v.expect), "{}", v.name),
            (Err(e), Some(expected)) => assert_eq!(error_name(e), expected, "{}", v.name),
            (got, _) => panic!("vector {}: got {got:?}, expected {}", v.name, v.expect),
        }
    }
}

#[test]
fn all_vectors_back_to_back_decode_in_order() {
    let v = vectors();
    let stream: Vec<u8> = v.iter().flat_map(|x| x.wire.clone()).collect();
    let results = decode_all(&stream);
    assert_eq!(results.len(), v.len());
    let good = v.iter().filter(|x| !x.expect.starts_with("error=")).count() as u64;
    let mut decoder = Decoder::new();
    decoder.push(&stream, |_| {});
    let stats = decoder.stats();
    assert_eq!(stats.frames, good);
    assert_eq!(stats.rejected(), (v.len() as u64) - good);
    assert_eq!(stats.bytes_in, stream.len() as u64);
    let rejected_bytes: usize = v
        .iter()
        .filter(|x| x.expect.starts_with("error="))
        .map(|x| x.wire.len() - 1)
        .sum();
    assert_eq!(stats.bytes_discarded, rejected_bytes as u64);
}
