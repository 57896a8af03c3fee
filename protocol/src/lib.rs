//! Serial wire protocol between the telearm sensor board (firmware) and the agent.
//!
//! `#![no_std]`, no allocation, no dependencies. One definition used by both sides of the
//! wire. The byte-level format (COBS framing, CRC, field layout, version policy, test
//! vectors) is documented in `docs/serial-protocol.md`.
//!
//! On the wire a frame is `COBS(version, type, payload, crc16_le) 0x00`:
//! - encode with [`encode`] or the cheap specialised [`encode_sample`], [`encode_status`],
//!   [`encode_hello`] (the latter takes the sensor map as a slice, so a microcontroller
//!   never builds a 64-entry array);
//! - decode a byte stream in arbitrary chunks with [`Decoder::push`] (or [`Decoder::feed`]),
//!   which resynchronises at the next 0x00 after garbage and counts what it rejected in
//!   [`DecoderStats`].
#![no_std]

mod crc;
mod decode;
mod encode;

pub use crc::{CRC_INIT, crc16, crc16_update};
pub use decode::{DecodeError, Decoder, DecoderStats, decode_one};
pub use encode::{EncodeError, encode, encode_hello, encode_sample, encode_status};

/// Version byte carried by every frame. A decoder rejects frames of other versions.
pub const PROTOCOL_VERSION: u8 = 1;

/// Largest number of sensors a board can carry: 8 TCA9548A multiplexers x 8 channels.
pub const MAX_SENSORS: usize = 64;

/// Bytes before the payload in a decoded frame: version, type.
pub const FRAME_HEADER_LEN: usize = 2;
/// Bytes after the payload: CRC-16, little-endian.
pub const FRAME_CRC_LEN: usize = 2;
/// Smallest decoded frame (empty payload): version, type, CRC.
pub const MIN_RAW_FRAME_LEN: usize = FRAME_HEADER_LEN + FRAME_CRC_LEN;

/// Payload bytes of a sample frame.
pub const SAMPLE_PAYLOAD_LEN: usize = 28;
/// Payload bytes of a status frame.
pub const STATUS_PAYLOAD_LEN: usize = 22;
/// Payload bytes of a hello frame before the sensor map (fixed fields + sensor_count).
pub const HELLO_HEADER_PAYLOAD_LEN: usize = 21;
/// Bytes of one sensor-map entry in a hello frame.
pub const SENSOR_SLOT_LEN: usize = 7;

/// Payload bytes of a hello frame announcing `sensor_count` sensors.
pub const fn hello_payload_len(sensor_count: usize) -> usize {
    HELLO_HEADER_PAYLOAD_LEN + SENSOR_SLOT_LEN * sensor_count
}

/// Decoded (pre-COBS) length of a frame with a `payload_len`-byte payload.
pub const fn raw_frame_len(payload_len: usize) -> usize {
    FRAME_HEADER_LEN + payload_len + FRAME_CRC_LEN
}

/// Largest COBS encoding of `raw_len` bytes: one code byte per started 254-byte block
/// (Cheshire & Baker 1999: overhead at most 1 byte in 254, at least 1).
pub const fn cobs_max_len(raw_len: usize) -> usize {
    if raw_len == 0 {
        1
    } else {
        raw_len + raw_len.div_ceil(254)
    }
}

/// Largest on-wire length (COBS body + 0x00 delimiter) of a frame with a `payload_len`-byte
/// payload. Exact for raw frames shorter than 254 bytes (COBS then always adds one byte).
pub const fn wire_len_max(payload_len: usize) -> usize {
    cobs_max_len(raw_frame_len(payload_len)) + 1
}

/// On-wire bytes of every sample frame (constant: 32 raw bytes + 1 COBS code + delimiter).
pub const SAMPLE_WIRE_LEN: usize = wire_len_max(SAMPLE_PAYLOAD_LEN);
/// On-wire bytes of every status frame.
pub const STATUS_WIRE_LEN: usize = wire_len_max(STATUS_PAYLOAD_LEN);
/// Largest on-wire bytes of a hello frame with `sensor_count` sensors (exact up to 32).
pub const fn hello_wire_len_max(sensor_count: usize) -> usize {
    wire_len_max(hello_payload_len(sensor_count))
}
/// Largest on-wire bytes of a hello frame (64 sensors).
pub const HELLO_WIRE_LEN_MAX: usize = hello_wire_len_max(MAX_SENSORS);
/// Largest on-wire frame of any type, delimiter included: size transmit buffers with it.
pub const MAX_FRAME_LEN: usize = HELLO_WIRE_LEN_MAX;
/// Largest decoded frame (version..CRC) of any type: the decoder's buffer.
pub const MAX_RAW_FRAME_LEN: usize = raw_frame_len(hello_payload_len(MAX_SENSORS));

/// How often the firmware sends a hello frame while running (and once at start-up), in
/// microseconds. The link budget (docs/serial-protocol.md) assumes this rate.
pub const HELLO_PERIOD_US: u32 = 1_000_000;
/// How often the firmware sends a periodic status frame, in microseconds. Event status
/// frames (sensor lost/recovered) come on top, rarely.
pub const STATUS_PERIOD_US: u32 = 1_000_000;

/// Frame type byte.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum FrameType {
    Hello = 1,
    Sample = 2,
    Status = 3,
}

/// Where one sensor sits on the board's bus, and its fixed per-chip data.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SensorSlot {
    /// Index used in sample frames (0-based, dense: 0..sensor_count).
    pub sensor_index: u8,
    /// TCA9548A address, 0x70..=0x77.
    pub mux_address: u8,
    /// Multiplexer channel, 0..=7.
    pub mux_channel: u8,
    /// MPU-9250 address on that channel (0x68 or 0x69).
    pub imu_address: u8,
    /// AK8963 fuse-ROM sensitivity adjustment (ASAX, ASAY, ASAZ) as read from the chip.
    /// Adjusted value = raw * ((asa - 128) / 256 + 1) (AK8963 datasheet, 8.3.11).
    pub mag_asa: [u8; 3],
}

/// Sent at start-up and periodically, so an agent that opens the port mid-stream learns
/// the configuration within a second or two.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Hello {
    /// Firmware version (major, minor, patch).
    pub firmware_version: [u8; 3],
    /// Board kind (see [`BoardKind`]).
    pub board: BoardKind,
    /// Stable identity of the board (RP2040 flash unique ID, or an ID stored in EEPROM).
    /// The agent keys per-sensor calibration files by it.
    pub device_id: u64,
    /// Gyroscope full scale in degrees per second (250, 500, 1000 or 2000).
    pub gyro_full_scale_dps: u16,
    /// Accelerometer full scale in g (2, 4, 8 or 16).
    pub accel_full_scale_g: u8,
    /// Magnetometer output resolution in bits (14 or 16).
    pub mag_bits: u8,
    /// Per-sensor sample rate in Hz (gyro and accelerometer).
    pub sample_rate_hz: u16,
    /// Magnetometer continuous-mode rate in Hz (8 or 100).
    pub mag_rate_hz: u8,
    /// MPU-9250 digital low-pass filter setting (DLPF_CFG, 0..=7).
    pub dlpf_cfg: u8,
    /// Number of valid entries in `sensors`.
    pub sensor_count: u8,
    /// Sensor map; entries at `sensor_count..` are ignored (and not sent).
    pub sensors: [SensorSlot; MAX_SENSORS],
}

/// The fixed fields of a [`Hello`] (everything but the sensor map), so that firmware can
/// encode a hello from a header and a slice of slots ([`encode_hello`]) without building a
/// 64-entry array (450 bytes) in the 2 KB SRAM of an ATmega328P.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HelloHeader {
    /// See [`Hello::firmware_version`].
    pub firmware_version: [u8; 3],
    /// See [`Hello::board`].
    pub board: BoardKind,
    /// See [`Hello::device_id`].
    pub device_id: u64,
    /// See [`Hello::gyro_full_scale_dps`].
    pub gyro_full_scale_dps: u16,
    /// See [`Hello::accel_full_scale_g`].
    pub accel_full_scale_g: u8,
    /// See [`Hello::mag_bits`].
    pub mag_bits: u8,
    /// See [`Hello::sample_rate_hz`].
    pub sample_rate_hz: u16,
    /// See [`Hello::mag_rate_hz`].
    pub mag_rate_hz: u8,
    /// See [`Hello::dlpf_cfg`].
    pub dlpf_cfg: u8,
}

impl Hello {
    /// Builds a hello from its fixed fields and the active sensor map.
    ///
    /// Fails with [`EncodeError::TooManySensors`] when `sensors` has more than
    /// [`MAX_SENSORS`] entries.
    pub fn from_parts(header: &HelloHeader, sensors: &[SensorSlot]) -> Result<Self, EncodeError> {
        if sensors.len() > MAX_SENSORS {
            return Err(EncodeError::TooManySensors {
                count: sensors.len(),
            });
        }
        let mut slots = [SensorSlot::default(); MAX_SENSORS];
        for (dst, src) in slots.iter_mut().zip(sensors) {
            *dst = *src;
        }
        Ok(Hello {
            firmware_version: header.firmware_version,
            board: header.board,
            device_id: header.device_id,
            gyro_full_scale_dps: header.gyro_full_scale_dps,
            accel_full_scale_g: header.accel_full_scale_g,
            mag_bits: header.mag_bits,
            sample_rate_hz: header.sample_rate_hz,
            mag_rate_hz: header.mag_rate_hz,
            dlpf_cfg: header.dlpf_cfg,
            // Cannot truncate: checked against MAX_SENSORS (64) above.
            sensor_count: sensors.len() as u8,
            sensors: slots,
        })
    }

    /// The fixed fields.
    pub fn header(&self) -> HelloHeader {
        HelloHeader {
            firmware_version: self.firmware_version,
            board: self.board,
            device_id: self.device_id,
            gyro_full_scale_dps: self.gyro_full_scale_dps,
            accel_full_scale_g: self.accel_full_scale_g,
            mag_bits: self.mag_bits,
            sample_rate_hz: self.sample_rate_hz,
            mag_rate_hz: self.mag_rate_hz,
            dlpf_cfg: self.dlpf_cfg,
        }
    }

    /// The active sensor map: the first `sensor_count` entries (all 64 if `sensor_count`
    /// is larger, which a decoded hello never is).
    pub fn sensors(&self) -> &[SensorSlot] {
        let n = usize::from(self.sensor_count).min(MAX_SENSORS);
        self.sensors.get(..n).unwrap_or(&self.sensors)
    }
}

/// Which board the firmware runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum BoardKind {
    /// Unknown or a board added later.
    Other = 0,
    /// Raspberry Pi Pico (RP2040), USB CDC.
    Pico = 1,
    /// Arduino Nano (ATmega328P), UART at 500 kbaud.
    Nano = 2,
    /// The host simulator running the firmware core.
    Simulator = 3,
}

impl BoardKind {
    /// Board kind of a wire byte. Unknown values (boards added by a later firmware) map to
    /// [`BoardKind::Other`] rather than rejecting the hello: the board is still usable.
    pub const fn from_u8(value: u8) -> Self {
        match value {
            1 => BoardKind::Pico,
            2 => BoardKind::Nano,
            3 => BoardKind::Simulator,
            _ => BoardKind::Other,
        }
    }
}

impl FrameType {
    /// Frame type of a wire byte, `None` if unknown.
    pub const fn from_u8(value: u8) -> Option<Self> {
        match value {
            1 => Some(FrameType::Hello),
            2 => Some(FrameType::Sample),
            3 => Some(FrameType::Status),
            _ => None,
        }
    }
}

impl StatusEvent {
    /// Status event of a wire byte, `None` if unknown.
    pub const fn from_u8(value: u8) -> Option<Self> {
        match value {
            0 => Some(StatusEvent::Periodic),
            1 => Some(StatusEvent::SensorLost),
            2 => Some(StatusEvent::SensorRecovered),
            _ => None,
        }
    }
}

/// Flags of a sample frame (bit set).
pub mod sample_flags {
    /// The magnetometer values are a new reading (AK8963 ST1.DRDY was set); otherwise
    /// `mag` repeats nothing and must be ignored.
    pub const MAG_FRESH: u8 = 1 << 0;
    /// AK8963 ST2.HOFL: magnetic sensor overflow, the reading is invalid.
    pub const MAG_OVERFLOW: u8 = 1 << 1;
    /// AK8963 ST1.DOR: a magnetometer reading was skipped (data overrun).
    pub const MAG_OVERRUN: u8 = 1 << 2;
}

/// One reading of one sensor, raw register values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Sample {
    /// Board-wide sample counter, +1 for every sample frame (all sensors), wrapping.
    /// A gap tells the agent how many samples were lost on the link.
    pub seq: u32,
    /// Board clock in microseconds when the burst read started, wrapping (about 71.6 min).
    pub t_us: u32,
    /// Index into the hello's sensor map.
    pub sensor_index: u8,
    /// Raw gyroscope, chip axes, LSB (scale from `Hello::gyro_full_scale_dps`).
    pub gyro: [i16; 3],
    /// Raw accelerometer, chip axes, LSB (scale from `Hello::accel_full_scale_g`).
    pub accel: [i16; 3],
    /// Raw magnetometer, AK8963 axes (NOT the MPU-9250 axes; see docs), LSB, before ASA.
    pub mag: [i16; 3],
    /// See [`sample_flags`].
    pub flags: u8,
}

/// What a status frame reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum StatusEvent {
    /// Periodic counters, no event.
    Periodic = 0,
    /// `sensor_index` stopped answering and is no longer sampled (re-probed periodically).
    SensorLost = 1,
    /// `sensor_index` answers again and is sampled again.
    SensorRecovered = 2,
}

/// Health of the board.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Status {
    /// Board clock in microseconds.
    pub t_us: u32,
    /// Why this frame was sent.
    pub event: StatusEvent,
    /// Sensor concerned by `event`, 0xFF when none.
    pub sensor_index: u8,
    /// Bit n set = sensor n is currently being sampled.
    pub present_mask: u64,
    /// Total I2C transactions that failed since start.
    pub i2c_errors: u32,
    /// Samples that were due but not taken or not sent (late scheduler, full TX buffer).
    pub dropped_samples: u32,
}

/// A decoded frame.
// The hello variant is ~470 bytes (a fixed 64-slot sensor map): without alloc there is no
// Box to shrink it, and a frame is short-lived (passed to the decoder's callback).
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Frame {
    Hello(Hello),
    Sample(Sample),
    Status(Status),
}

impl Frame {
    /// The frame's type byte.
    pub const fn frame_type(&self) -> FrameType {
        match self {
            Frame::Hello(_) => FrameType::Hello,
            Frame::Sample(_) => FrameType::Sample,
            Frame::Status(_) => FrameType::Status,
        }
    }
}
