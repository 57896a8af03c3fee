//! Link budget (docs/serial-protocol.md, "Link budget"): 8 sensors at 100 Hz each, plus
//! the periodic hello and status frames, must use at most 60 % of a 500000-baud UART
//! (8N1: 10 bit times per byte). Frame lengths come from the real encoder.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use telearm_protocol::{
    BoardKind, HELLO_PERIOD_US, HelloHeader, MAX_FRAME_LEN, STATUS_PERIOD_US, Sample, SensorSlot,
    Status, StatusEvent, encode_hello, encode_sample, encode_status,
};

const BAUD: f64 = 500_000.0;
const BITS_PER_BYTE: f64 = 10.0; // start + 8 data + stop
const SENSORS: usize = 8;
const RATE_HZ: f64 = 100.0;

fn worst_case_lengths() -> (usize, usize, usize) {
    let mut out = [0u8; MAX_FRAME_LEN];
    // Sample and status lengths do not depend on the values (raw frames < 254 bytes), but
    // take the maximum over extreme values anyway rather than trust that.
    let sample = [0i16, -1, i16::MIN, i16::MAX]
        .iter()
        .map(|&v| {
            let s = Sample {
                seq: v as u32,
                t_us: v as u32,
                sensor_index: 7,
                gyro: [v; 3],
                accel: [v; 3],
                mag: [v; 3],
                flags: 1,
            };
            encode_sample(&s, &mut out).unwrap()
        })
        .max()
        .unwrap();
    let status = encode_status(
        &Status {
            t_us: u32::MAX,
            event: StatusEvent::Periodic,
            sensor_index: 0xFF,
            present_mask: 0xFF,
            i2c_errors: u32::MAX,
            dropped_samples: u32::MAX,
        },
        &mut out,
    )
    .unwrap();
    let header = HelloHeader {
        firmware_version: [1, 0, 0],
        board: BoardKind::Nano,
        device_id: u64::MAX,
        gyro_full_scale_dps: 2000,
        accel_full_scale_g: 16,
        mag_bits: 16,
        sample_rate_hz: 100,
        mag_rate_hz: 100,
        dlpf_cfg: 3,
    };
    let slots: Vec<SensorSlot> = (0..SENSORS as u8)
        .map(|i| SensorSlot {
            sensor_index: i,
            mux_address: 0x70,
            mux_channel: i,
            imu_address: 0x68,
            mag_asa: [0xB0, 0xB2, 0xA5],
        })
        .collect();
    let hello = encode_hello(&header, &slots, &mut out).unwrap();
    (sample, status, hello)
}

#[test]
fn eight_sensors_at_100_hz_fit_in_60_percent_of_500_kbaud() {
    let (sample_len, status_len, hello_len) = worst_case_lengths();
    let hello_hz = 1e6 / f64::from(HELLO_PERIOD_US);
    let status_hz = 1e6 / f64::from(STATUS_PERIOD_US);
    let rows = [
        ("sample", sample_len, SENSORS as f64 * RATE_HZ),
        ("hello (8 sensors)", hello_len, hello_hz),
        ("status", status_len, status_hz),
    ];
    let mut total_bps = 0.0;
    println!("| frame | bytes on wire | frames/s | bit/s | % of 500 kbaud |");
    for (name, len, hz) in rows {
        let bps = len as f64 * BITS_PER_BYTE * hz;
        total_bps += bps;
        println!(
            "| {name} | {len} | {hz} | {bps:.0} | {:.2} |",
            100.0 * bps / BAUD
        );
    }
    let share = total_bps / BAUD;
    println!("| total | | | {total_bps:.0} | {:.2} |", 100.0 * share);
    assert!(share <= 0.60, "link use {:.1} % > 60 %", 100.0 * share);

    // Against the thesis prototype: ~48 ASCII lines/s for one sensor. The same link now
    // carries this many sample frames per second at 100 % use:
    let samples_per_s_at_full_link = BAUD / (BITS_PER_BYTE * sample_len as f64);
    assert!(samples_per_s_at_full_link > 30.0 * 48.0);
}

#[test]
fn frame_lengths_match_the_documented_sizes() {
    // docs/serial-protocol.md, "Frame sizes": raw = 2 + payload + 2; wire = raw + 1 COBS
    // code byte (raw < 254) + 1 delimiter.
    let (sample_len, status_len, hello_len) = worst_case_lengths();
    assert_eq!(sample_len, 2 + 28 + 2 + 2);
    assert_eq!(status_len, 2 + 22 + 2 + 2);
    assert_eq!(hello_len, 2 + 21 + 7 * SENSORS + 2 + 2);
}
