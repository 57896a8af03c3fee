//! Serial wire protocol between the telearm sensor board (firmware) and the agent.
//!
//! `#![no_std]`, no allocation. One definition used by both sides of the wire.
//! The byte-level format (COBS framing, CRC, field layout) is documented in
//! `docs/serial-protocol.md`.
#![no_std]

/// Version byte carried by every frame. A decoder rejects frames of other versions.
pub const PROTOCOL_VERSION: u8 = 1;

/// Largest number of sensors a board can carry: 8 TCA9548A multiplexers x 8 channels.
pub const MAX_SENSORS: usize = 64;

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
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Frame {
    Hello(Hello),
    Sample(Sample),
    Status(Status),
}
