//! From serial bytes to physical readings: frame decoding, raw-to-SI conversion using the
//! board's hello, device-time unwrapping and link-loss accounting. Pure: no I/O, so it is
//! tested with hand-made frames and used unchanged on a real port or the simulator's
//! pseudo-terminal.

use nalgebra::Vector3;
use telearm_protocol::{Decoder, Frame, Hello, Sample, Status, sample_flags};

/// Standard gravity, m/s^2 (the MPU-9250's accelerometer sensitivity is in LSB/g).
pub const STANDARD_GRAVITY: f64 = 9.806_65;

/// One sensor reading in SI units, in the MPU-9250 accelerometer/gyroscope frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reading {
    pub sensor_index: u8,
    /// Board time, seconds since the first sample seen, unwrapped (the board's u32
    /// microsecond counter wraps every 71.6 min).
    pub t_s: f64,
    pub gyro_rad_s: Vector3<f64>,
    pub accel_m_s2: Vector3<f64>,
    /// Magnetic field in uT, only when the sample carries a fresh, valid AK8963 reading.
    pub mag_ut: Option<Vector3<f64>>,
    /// Raw sample, kept for calibration files and diagnostics.
    pub raw: Sample,
}

/// What the stream produced.
#[derive(Debug, Clone, PartialEq)]
pub enum BoardEvent {
    /// A hello with a configuration different from the last one (first one included).
    Hello(Box<Hello>),
    Reading(Reading),
    Status(Status),
    /// Samples lost on the link (gap in the sequence numbers).
    SamplesLost {
        count: u64,
    },
}

/// Converts raw register values to SI units for one board configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scales {
    /// rad/s per LSB: full scale / 32768 (MPU-9250 datasheet 3.1: 16.4 LSB/dps at 2000 dps).
    pub gyro_rad_s_per_lsb: f64,
    /// m/s^2 per LSB: full scale / 32768 (datasheet 3.2: 2048 LSB/g at 16 g).
    pub accel_m_s2_per_lsb: f64,
    /// uT per LSB: 0.15 in 16-bit mode, 0.6 in 14-bit mode (AK8963 datasheet 5.3).
    pub mag_ut_per_lsb: f64,
}

impl Scales {
    pub fn from_hello(hello: &Hello) -> Self {
        Scales {
            gyro_rad_s_per_lsb: f64::from(hello.gyro_full_scale_dps) / 32768.0
                * std::f64::consts::PI
                / 180.0,
            accel_m_s2_per_lsb: f64::from(hello.accel_full_scale_g) / 32768.0 * STANDARD_GRAVITY,
            mag_ut_per_lsb: if hello.mag_bits == 14 { 0.6 } else { 0.15 },
        }
    }
}

/// AK8963 sensitivity adjustment factor: Hadj = H * ((ASA - 128) * 0.5 / 128 + 1)
/// (AK8963 datasheet 8.3.11).
pub fn asa_factor(asa: u8) -> f64 {
    (f64::from(asa) - 128.0) * 0.5 / 128.0 + 1.0
}

/// The AK8963 inside the MPU-9250 has its own axes: x_ak = y_mpu, y_ak = x_mpu,
/// z_ak = -z_mpu (MPU-9250 product specification 9.1, orientation of axes). Returns the
/// field in the MPU frame.
pub fn ak8963_to_mpu_axes(v: [f64; 3]) -> Vector3<f64> {
    Vector3::new(v[1], v[0], -v[2])
}

fn vec3(raw: [i16; 3], scale: f64) -> Vector3<f64> {
    Vector3::new(
        f64::from(raw[0]) * scale,
        f64::from(raw[1]) * scale,
        f64::from(raw[2]) * scale,
    )
}

/// Decoder plus the state needed to interpret samples.
pub struct BoardStream {
    decoder: Decoder,
    hello: Option<Box<Hello>>,
    scales: Option<Scales>,
    last_seq: Option<u32>,
    last_t_us: Option<u32>,
    t_us_unwrapped: u64,
    samples_before_hello: u64,
    samples_lost: u64,
}

impl Default for BoardStream {
    fn default() -> Self {
        Self::new()
    }
}

impl BoardStream {
    pub fn new() -> Self {
        BoardStream {
            decoder: Decoder::new(),
            hello: None,
            scales: None,
            last_seq: None,
            last_t_us: None,
            t_us_unwrapped: 0,
            samples_before_hello: 0,
            samples_lost: 0,
        }
    }

    pub fn decoder_stats(&self) -> &telearm_protocol::DecoderStats {
        self.decoder.stats()
    }

    /// Samples dropped because they arrived before the first hello (scales unknown).
    #[cfg(test)]
    pub fn samples_before_hello(&self) -> u64 {
        self.samples_before_hello
    }

    /// Samples the sequence numbers say never arrived.
    #[cfg(test)]
    pub fn samples_lost(&self) -> u64 {
        self.samples_lost
    }

    /// Feeds bytes as they come from the port; appends what they completed to `out`.
    pub fn push_bytes(&mut self, bytes: &[u8], out: &mut Vec<BoardEvent>) {
        let mut frames = Vec::new();
        // Decode errors are counted by the decoder (CRC, framing); nothing else to do here.
        self.decoder.push(bytes, |r| {
            if let Ok(frame) = r {
                frames.push(frame);
            }
        });
        for frame in frames {
            self.handle(frame, out);
        }
    }

    fn handle(&mut self, frame: Frame, out: &mut Vec<BoardEvent>) {
        match frame {
            Frame::Hello(hello) => {
                if self.hello.as_deref() != Some(&hello) {
                    self.scales = Some(Scales::from_hello(&hello));
                    self.hello = Some(Box::new(hello));
                    out.push(BoardEvent::Hello(Box::new(hello)));
                }
            }
            Frame::Status(status) => out.push(BoardEvent::Status(status)),
            Frame::Sample(sample) => self.handle_sample(sample, out),
        }
    }

    fn handle_sample(&mut self, sample: Sample, out: &mut Vec<BoardEvent>) {
        let (Some(scales), Some(hello)) = (self.scales, self.hello.as_deref()) else {
            self.samples_before_hello += 1;
            return;
        };
        if let Some(last) = self.last_seq {
            let gap = sample.seq.wrapping_sub(last).wrapping_sub(1);
            // A "gap" of more than half the counter range is a sample from before the
            // last one (duplicate or reordered): drop it rather than go back in time.
            if gap >= u32::MAX / 2 {
                return;
            }
            if gap > 0 {
                self.samples_lost += u64::from(gap);
                out.push(BoardEvent::SamplesLost {
                    count: u64::from(gap),
                });
            }
        }
        self.last_seq = Some(sample.seq);
        if let Some(last_t) = self.last_t_us {
            self.t_us_unwrapped += u64::from(sample.t_us.wrapping_sub(last_t));
        }
        self.last_t_us = Some(sample.t_us);

        let fresh = sample.flags & sample_flags::MAG_FRESH != 0;
        let overflow = sample.flags & sample_flags::MAG_OVERFLOW != 0;
        let slot = hello.sensors.get(usize::from(sample.sensor_index));
        let mag_ut = match (fresh && !overflow, slot) {
            (true, Some(slot)) => {
                let m = sample.mag;
                let adj = |i: usize| {
                    f64::from(m[i]) * asa_factor(slot.mag_asa[i]) * scales.mag_ut_per_lsb
                };
                Some(ak8963_to_mpu_axes([adj(0), adj(1), adj(2)]))
            }
            _ => None,
        };
        out.push(BoardEvent::Reading(Reading {
            sensor_index: sample.sensor_index,
            t_s: self.t_us_unwrapped as f64 * 1e-6,
            gyro_rad_s: vec3(sample.gyro, scales.gyro_rad_s_per_lsb),
            accel_m_s2: vec3(sample.accel, scales.accel_m_s2_per_lsb),
            mag_ut,
            raw: sample,
        }));
    }
}

/// A hello frame as the simulator's firmware sends it (2000 dps, 16 g, 16-bit mag,
/// 100 Hz), for tests.
#[cfg(test)]
pub fn test_hello_frame(device_id: u64, slots: &[telearm_protocol::SensorSlot]) -> Vec<u8> {
    let header = telearm_protocol::HelloHeader {
        firmware_version: [0, 1, 0],
        board: telearm_protocol::BoardKind::Simulator,
        device_id,
        gyro_full_scale_dps: 2000,
        accel_full_scale_g: 16,
        mag_bits: 16,
        sample_rate_hz: 100,
        mag_rate_hz: 100,
        dlpf_cfg: 2,
    };
    let mut buf = [0u8; telearm_protocol::MAX_FRAME_LEN];
    match telearm_protocol::encode_hello(&header, slots, &mut buf) {
        Ok(n) => buf[..n].to_vec(),
        Err(e) => panic!("{e}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use telearm_protocol::{SensorSlot, encode_sample};

    fn hello_bytes() -> Vec<u8> {
        let slot = SensorSlot {
            sensor_index: 0,
            mux_address: 0x70,
            mux_channel: 0,
            imu_address: 0x68,
            mag_asa: [128, 192, 64],
        };
        test_hello_frame(42, &[slot])
    }

    fn sample_bytes(seq: u32, t_us: u32, flags: u8) -> Vec<u8> {
        let s = Sample {
            seq,
            t_us,
            sensor_index: 0,
            gyro: [1640, -164, 0],
            accel: [0, 0, 2048],
            mag: [100, 200, -300],
            flags,
        };
        let mut buf = [0u8; telearm_protocol::MAX_FRAME_LEN];
        let n = encode_sample(&s, &mut buf).unwrap();
        buf[..n].to_vec()
    }

    #[test]
    fn converts_raw_to_si_with_datasheet_scales_asa_and_axes() {
        let mut stream = BoardStream::new();
        let mut out = Vec::new();
        stream.push_bytes(&sample_bytes(0, 0, 0), &mut out);
        assert!(out.is_empty(), "samples before the hello cannot be scaled");
        assert_eq!(stream.samples_before_hello(), 1);
        stream.push_bytes(&hello_bytes(), &mut out);
        stream.push_bytes(&sample_bytes(1, 10_000, sample_flags::MAG_FRESH), &mut out);
        let BoardEvent::Reading(r) = out[1] else {
            panic!("{out:?}")
        };
        // 1640 LSB / (32768/2000 LSB/dps) = 100.098 dps.
        assert!((r.gyro_rad_s.x.to_degrees() - 1640.0 * 2000.0 / 32768.0).abs() < 1e-9);
        assert!((r.gyro_rad_s.y.to_degrees() + 10.009_765_625).abs() < 1e-9);
        // 2048 LSB at 16 g = 1 g.
        assert!((r.accel_m_s2.z - STANDARD_GRAVITY).abs() < 1e-12);
        // ASA 128 -> x1, 192 -> x1.25, 64 -> x0.75; AK axes (x,y,z) -> MPU (y,x,-z).
        let m = r.mag_ut.unwrap();
        assert!((m.x - 200.0 * 1.25 * 0.15).abs() < 1e-9);
        assert!((m.y - 100.0 * 0.15).abs() < 1e-9);
        assert!((m.z - 300.0 * 0.75 * 0.15).abs() < 1e-9);
        assert_eq!(r.t_s, 0.0);
    }

    #[test]
    fn mag_is_absent_unless_fresh_and_valid() {
        let mut stream = BoardStream::new();
        let mut out = Vec::new();
        stream.push_bytes(&hello_bytes(), &mut out);
        stream.push_bytes(&sample_bytes(0, 0, 0), &mut out);
        stream.push_bytes(
            &sample_bytes(1, 1, sample_flags::MAG_FRESH | sample_flags::MAG_OVERFLOW),
            &mut out,
        );
        for e in &out[1..] {
            let BoardEvent::Reading(r) = e else {
                panic!("{e:?}")
            };
            assert!(r.mag_ut.is_none());
        }
    }

    #[test]
    fn unwraps_device_time_and_counts_lost_samples() {
        let mut stream = BoardStream::new();
        let mut out = Vec::new();
        let mut bytes = hello_bytes();
        bytes.extend(sample_bytes(u32::MAX - 1, u32::MAX - 4_999, 0));
        bytes.extend(sample_bytes(
            u32::MAX,
            (u32::MAX - 4_999).wrapping_add(10_000),
            0,
        )); // t wraps
        bytes.extend(sample_bytes(3, 15_000, 0)); // seq wraps, 0..=2 lost
        bytes.extend(sample_bytes(2, 16_000, 0)); // late duplicate: dropped
        stream.push_bytes(&bytes, &mut out);
        let times: Vec<f64> = out
            .iter()
            .filter_map(|e| match e {
                BoardEvent::Reading(r) => Some(r.t_s),
                _ => None,
            })
            .collect();
        assert_eq!(times.len(), 3);
        assert!((times[1] - 0.010).abs() < 1e-12);
        // 5000 -> 15000 us after the wrap: 10 ms more.
        assert!((times[2] - 0.020).abs() < 1e-12);
        assert!(out.contains(&BoardEvent::SamplesLost { count: 3 }));
        assert_eq!(stream.samples_lost(), 3);
    }

    #[test]
    fn survives_garbage_between_frames() {
        let mut stream = BoardStream::new();
        let mut out = Vec::new();
        // Garbage ending in a delimiter, as after opening the port mid-frame.
        let mut bytes = vec![0x13, 0x37, 0x00, 0xFF, 0xFE, 0x00];
        bytes.extend(hello_bytes());
        bytes.extend([0xAA; 40]);
        bytes.push(0);
        bytes.extend(sample_bytes(0, 0, 0));
        for chunk in bytes.chunks(3) {
            stream.push_bytes(chunk, &mut out);
        }
        assert_eq!(out.len(), 2, "{out:?}");
        assert!(stream.decoder_stats().rejected() > 0);
    }
}

#[cfg(test)]
mod chunk_tests {
    use super::*;
    use telearm_protocol::{SensorSlot, encode_sample};

    /// Frames split at every possible place (chunks of 1..=4096 bytes) all arrive.
    #[test]
    fn no_sample_lost_whatever_the_chunking() {
        let mut bytes = test_hello_frame(1, &[SensorSlot::default(); 4]);
        let mut buf = [0u8; telearm_protocol::MAX_FRAME_LEN];
        let mut x: u32 = 12345;
        for seq in 0..20_000u32 {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            let v = (x & 0xFFFF) as i16;
            let s = Sample {
                seq,
                t_us: seq * 2500,
                sensor_index: (seq % 4) as u8,
                gyro: [v, v.wrapping_mul(3), 0],
                accel: [0, v, 2048],
                mag: [v, 0, v.wrapping_add(7)],
                flags: (x >> 16) as u8 & 7,
            };
            let n = encode_sample(&s, &mut buf).unwrap();
            bytes.extend_from_slice(&buf[..n]);
        }
        for chunk in [1usize, 7, 33, 34, 35, 1000, 4096] {
            let mut stream = BoardStream::new();
            let mut out = Vec::new();
            for c in bytes.chunks(chunk) {
                stream.push_bytes(c, &mut out);
            }
            let readings = out
                .iter()
                .filter(|e| matches!(e, BoardEvent::Reading(_)))
                .count();
            assert_eq!(
                readings,
                20_000,
                "chunk {chunk}: {:?}",
                stream.decoder_stats()
            );
            assert_eq!(stream.samples_lost(), 0);
        }
    }
}
