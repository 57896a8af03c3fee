//! The sampling scheduler: discovery, non-blocking bring-up, round-robin sampling, frame
//! emission, loss detection and recovery. See the crate README for the timing budget.
//!
//! Time is a wrapping `u32` microsecond count; "t has been reached" is
//! `now.wrapping_sub(t) as i32 >= 0`, valid while deadlines are less than 35 min away
//! (every period is validated to at most 60 s).

use embedded_hal::i2c::I2c;
use telearm_protocol::{
    BoardKind, HelloHeader, MAX_FRAME_LEN, MAX_SENSORS, Sample, SensorSlot, Status, StatusEvent,
    encode_hello, encode_sample, encode_status, hello_wire_len_max,
};

use crate::ak8963::{self, Ak8963, MagRate};
use crate::mpu9250::{self, AccelDlpf, AccelRange, GyroDlpf, GyroRange, ImuConfig, Mpu9250};
use crate::tca9548a::{self, Tca9548a};

/// A free-running microsecond clock, wrapping at 2^32 (about 71.6 min).
///
/// On a board: a hardware timer. In a simulator: virtual time. The scheduler never waits
/// on it; it only compares deadlines, so a virtual clock need not advance by itself.
pub trait MicrosClock {
    /// Microseconds since an arbitrary origin, wrapping.
    fn now_us(&mut self) -> u32;
}

impl<T: MicrosClock + ?Sized> MicrosClock for &mut T {
    fn now_us(&mut self) -> u32 {
        (**self).now_us()
    }
}

/// Where encoded frames go (USB CDC, UART, a simulator's pipe).
pub trait FrameSink {
    /// Queues one complete frame (COBS body and 0x00 delimiter). Returns `false` when there
    /// is no room for the whole frame; then nothing of it may have been sent. Must not
    /// block: a full link drops samples (counted), it does not stall the sensor bus.
    /// The very first call after start is a single 0x00 (idle filler that resynchronises
    /// a receiver), not a frame.
    fn send(&mut self, frame: &[u8]) -> bool;
}

impl<T: FrameSink + ?Sized> FrameSink for &mut T {
    fn send(&mut self, frame: &[u8]) -> bool {
        (**self).send(frame)
    }
}

/// Firmware version sent in the hello frame: this crate's version.
pub const FIRMWARE_VERSION: [u8; 3] = [
    parse_u8(env!("CARGO_PKG_VERSION_MAJOR")),
    parse_u8(env!("CARGO_PKG_VERSION_MINOR")),
    parse_u8(env!("CARGO_PKG_VERSION_PATCH")),
];

/// Decimal string to u8 at compile time (saturating, non-digits ignored).
const fn parse_u8(s: &str) -> u8 {
    let b = s.as_bytes();
    let mut v: u32 = 0;
    let mut i = 0;
    while i < b.len() {
        let d = b[i];
        if d.is_ascii_digit() {
            v = v * 10 + (d - b'0') as u32;
            if v > 255 {
                v = 255;
            }
        }
        i += 1;
    }
    v as u8
}

/// Frame buffer bytes a scheduler with `sensors` table entries needs (its largest frame is
/// the hello). Use it as the `FRAME_BUF` parameter of [`Scheduler`] to save SRAM on a small
/// MCU: `Scheduler<I2C, C, 4, { frame_buffer_len(4) }>` (55 bytes instead of 475).
pub const fn frame_buffer_len(sensors: usize) -> usize {
    hello_wire_len_max(sensors)
}

/// Sample rates the scheduler accepts: 4..=200 Hz and a divisor of the MPU-9250's 1 kHz
/// internal rate, so that the chip's output rate (1 kHz / (1 + SMPLRT_DIV)) equals the read
/// rate and no sample is read twice or skipped.
pub const fn is_supported_rate(rate_hz: u16) -> bool {
    rate_hz >= 4 && rate_hz <= 200 && mpu9250::INTERNAL_RATE_HZ.is_multiple_of(rate_hz)
}

/// Scheduler configuration. Start from [`Config::new`] and change fields.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Config {
    /// Announced in the hello frame.
    pub board: BoardKind,
    /// Announced in the hello frame; the agent keys calibration files by it.
    pub device_id: u64,
    /// Per-sensor sample rate, see [`is_supported_rate`]. Default 100.
    pub sample_rate_hz: u16,
    /// Default +-2000 dps.
    pub gyro_range: GyroRange,
    /// Default +-16 g.
    pub accel_range: AccelRange,
    /// Default 41 Hz.
    pub gyro_dlpf: GyroDlpf,
    /// Default 44.8 Hz.
    pub accel_dlpf: AccelDlpf,
    /// Default 100 Hz (16-bit output always).
    pub mag_rate: MagRate,
    /// Hello frame period. Default [`telearm_protocol::HELLO_PERIOD_US`] (1 s).
    pub hello_period_us: u32,
    /// Periodic status frame period. Default [`telearm_protocol::STATUS_PERIOD_US`] (1 s).
    pub status_period_us: u32,
    /// How often a lost sensor is probed again. Default 500 ms.
    pub reprobe_period_us: u32,
    /// Consecutive failed reads after which an active sensor is declared lost. Default 3
    /// (30 ms at 100 Hz: a single glitch does not drop a sensor, an unplug is seen fast).
    pub lost_after_failures: u8,
}

impl Config {
    /// Defaults for a board.
    pub const fn new(board: BoardKind, device_id: u64) -> Self {
        Self {
            board,
            device_id,
            sample_rate_hz: 100,
            gyro_range: GyroRange::Dps2000,
            accel_range: AccelRange::G16,
            gyro_dlpf: GyroDlpf::Hz41,
            accel_dlpf: AccelDlpf::Hz45,
            mag_rate: MagRate::Hz100,
            hello_period_us: telearm_protocol::HELLO_PERIOD_US,
            status_period_us: telearm_protocol::STATUS_PERIOD_US,
            reprobe_period_us: 500_000,
            lost_after_failures: 3,
        }
    }

    /// Checks the ranges [`Scheduler::new`] relies on.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !is_supported_rate(self.sample_rate_hz) {
            return Err(ConfigError::UnsupportedSampleRate {
                rate_hz: self.sample_rate_hz,
            });
        }
        for (period, period_us) in [
            (Period::Hello, self.hello_period_us),
            (Period::Status, self.status_period_us),
            (Period::Reprobe, self.reprobe_period_us),
        ] {
            if period_us == 0 || period_us > MAX_PERIOD_US {
                return Err(ConfigError::PeriodOutOfRange { period, period_us });
            }
        }
        if self.lost_after_failures == 0 {
            return Err(ConfigError::ZeroLostAfterFailures);
        }
        Ok(())
    }

    /// The MPU-9250 register settings this configuration implies.
    pub const fn imu_config(&self, bypass: bool) -> ImuConfig {
        ImuConfig {
            gyro_range: self.gyro_range,
            accel_range: self.accel_range,
            gyro_dlpf: self.gyro_dlpf,
            accel_dlpf: self.accel_dlpf,
            sample_rate_divider: ImuConfig::divider_for_rate(self.sample_rate_hz),
            bypass,
        }
    }

    /// The fixed part of the hello frame.
    pub const fn hello_header(&self) -> HelloHeader {
        HelloHeader {
            firmware_version: FIRMWARE_VERSION,
            board: self.board,
            device_id: self.device_id,
            gyro_full_scale_dps: self.gyro_range.full_scale_dps(),
            accel_full_scale_g: self.accel_range.full_scale_g(),
            mag_bits: 16,
            sample_rate_hz: self.sample_rate_hz,
            mag_rate_hz: self.mag_rate.hz(),
            dlpf_cfg: self.gyro_dlpf as u8,
        }
    }
}

/// Longest accepted period: keeps every deadline far inside the 35-minute window of the
/// wrapping comparison.
pub const MAX_PERIOD_US: u32 = 60_000_000;

/// Which period of [`Config`] an error is about. (An enum, not the field name as a
/// string: on an AVR every string constant occupies SRAM.)
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Period {
    /// [`Config::hello_period_us`].
    Hello,
    /// [`Config::status_period_us`].
    Status,
    /// [`Config::reprobe_period_us`].
    Reprobe,
}

/// A configuration [`Scheduler::new`] refuses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConfigError {
    /// Rate outside 4..=200 Hz or not a divisor of 1000.
    UnsupportedSampleRate { rate_hz: u16 },
    /// A period is 0 or longer than [`MAX_PERIOD_US`].
    PeriodOutOfRange { period: Period, period_us: u32 },
    /// `lost_after_failures` must be at least 1.
    ZeroLostAfterFailures,
}

impl core::fmt::Display for ConfigError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            ConfigError::UnsupportedSampleRate { rate_hz } => write!(
                f,
                "sample rate {rate_hz} Hz unsupported: use 4..=200 Hz dividing 1000 \
                 (e.g. 50, 100, 125, 200)"
            ),
            ConfigError::PeriodOutOfRange { period, period_us } => {
                let name = match period {
                    Period::Hello => "hello_period_us",
                    Period::Status => "status_period_us",
                    Period::Reprobe => "reprobe_period_us",
                };
                write!(
                    f,
                    "{name} = {period_us} us out of range: use 1..={MAX_PERIOD_US} us"
                )
            }
            ConfigError::ZeroLostAfterFailures => {
                write!(f, "lost_after_failures must be at least 1")
            }
        }
    }
}

impl core::error::Error for ConfigError {}

/// Where a sensor is in its life cycle (see [`Scheduler::sensor_state`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SensorState {
    /// H_RESET written; the registers are configured once `at_us` is reached.
    Resetting { at_us: u32 },
    /// Configured, AK8963 in power-down; the fuse ROM is read once `at_us` is reached.
    MagFuseRom { at_us: u32 },
    /// ASA read, AK8963 back in power-down; continuous mode starts once `at_us` is reached.
    MagStart { at_us: u32 },
    /// Sampled every period.
    Active,
    /// Not answering; probed again once `probe_at_us` is reached.
    Lost { probe_at_us: u32 },
}

impl SensorState {
    /// Still being brought up (neither sampled nor given up on).
    pub const fn is_initializing(&self) -> bool {
        matches!(
            self,
            SensorState::Resetting { .. }
                | SensorState::MagFuseRom { .. }
                | SensorState::MagStart { .. }
        )
    }
}

/// Per-sensor run-time data (the static part is the [`SensorSlot`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct SensorRuntime {
    state: SensorState,
    /// Consecutive failed sample reads while active.
    failures: u8,
    /// The AK8963 is read with this sensor. False for a second MPU on a channel (both
    /// AK8963s would answer at 0x0C) or when WIA did not read 0x48.
    has_mag: bool,
    /// A SensorLost was reported; becoming active again reports SensorRecovered.
    was_lost: bool,
    /// This sensor is the first MPU found on its channel, so its AK8963 may be bypassed
    /// onto the bus.
    mag_allowed: bool,
    /// A lost/recovered status frame still to be sent (kept per sensor rather than as a
    /// 64-bit mask: 64-bit arithmetic is costly on an 8-bit MCU).
    pending: Option<StatusEvent>,
}

impl SensorRuntime {
    const EMPTY: Self = Self {
        state: SensorState::Lost { probe_at_us: 0 },
        failures: 0,
        has_mag: false,
        was_lost: false,
        mag_allowed: false,
        pending: None,
    };
}

/// What the scheduler knows about a multiplexer's control register.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum MuxState {
    /// Not found at start.
    Absent,
    /// Control register holds this value.
    Known(u8),
    /// A write failed or a transaction behind it failed: rewrite before relying on it.
    Unknown,
    /// Deselecting it failed (most likely unplugged): assumed not to bridge, not retried
    /// until one of its own sensors is selected.
    Unreachable,
}

/// Counters of the status frames, plus the next sequence number.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Counters {
    /// Failed I2C transactions since start. Not counted: NACKs of the discovery scan and of
    /// re-probes of sensors already reported lost (expected while unplugged).
    pub i2c_errors: u32,
    /// Samples due but not sent: refused by the sink, or skipped because `poll` came more
    /// than one sample period late. A failed sensor read is an I2C error, not a drop.
    pub dropped_samples: u32,
    /// Sequence number the next sample frame will carry (= sample frames made so far,
    /// wrapping; a frame refused by the sink still used its number, so the agent sees the
    /// gap).
    pub next_seq: u32,
    /// Sample frames the sink accepted.
    pub samples_sent: u32,
    /// Status frames the sink accepted.
    pub status_sent: u32,
    /// Hello frames the sink accepted.
    pub hello_sent: u32,
}

/// The sampling scheduler for up to `N` sensors (`N <= 64`), encoding frames into an
/// internal `FRAME_BUF`-byte buffer (default: enough for 64 sensors; use
/// [`frame_buffer_len`]`(N)` on a small MCU).
///
/// Construct with [`Scheduler::new`], then call [`Scheduler::poll`] from the main loop as
/// often as possible. The first poll scans the bus (blocking, bounded: about 200 short
/// transactions); every later poll does at most one sensor's slot of bus work plus at most
/// one hello or status frame, and never waits.
pub struct Scheduler<I2C, C, const N: usize, const FRAME_BUF: usize = MAX_FRAME_LEN> {
    i2c: I2C,
    clock: C,
    config: Config,
    period_us: u32,
    slots: [SensorSlot; N],
    runtime: [SensorRuntime; N],
    sensor_count: u8,
    muxes: [MuxState; tca9548a::CHANNELS as usize],
    discovered: bool,
    first_hello_sent: bool,
    /// When the slot at `cursor` is due. Slot k of a cycle starting at c is due at
    /// `c + floor(period_us * k / sensor_count)`, kept incrementally (Bresenham) so that a
    /// poll does no 32-bit division, which costs ~700 cycles on an AVR.
    slot_due_us: u32,
    /// floor(period_us / sensor_count) and period_us mod sensor_count.
    slot_step_us: u32,
    slot_step_rem: u8,
    /// (period_us * cursor) mod sensor_count.
    slot_acc: u8,
    cursor: u8,
    next_hello_us: u32,
    next_status_us: u32,
    counters: Counters,
    buf: [u8; FRAME_BUF],
}

/// Time `t` has been reached at `now` (wrapping; see module docs).
const fn reached(now: u32, t: u32) -> bool {
    (now.wrapping_sub(t) as i32) >= 0
}

const NO_SENSOR: u8 = 0xFF;

/// A hello or periodic status the sink refused is tried again this much later (a full
/// link drains in about this time at 500 kbaud: 1 ms = 50 bytes).
pub const REFUSED_RETRY_US: u32 = 1_000;

impl<I2C: I2c, C: MicrosClock, const N: usize, const FRAME_BUF: usize>
    Scheduler<I2C, C, N, FRAME_BUF>
{
    /// A scheduler that owns the bus and the clock. No bus traffic until the first
    /// [`Scheduler::poll`]. Fails only on an invalid `config`.
    ///
    /// Compile-time checks: `N` is 1..=64 and `FRAME_BUF` holds a hello for `N` sensors.
    pub fn new(i2c: I2C, clock: C, config: Config) -> Result<Self, ConfigError> {
        const {
            assert!(
                N >= 1 && N <= MAX_SENSORS,
                "sensor table must hold 1..=64 sensors"
            );
            assert!(
                FRAME_BUF >= frame_buffer_len(N),
                "FRAME_BUF too small for a hello with N sensors: use frame_buffer_len(N)"
            );
        }
        config.validate()?;
        Ok(Self {
            i2c,
            clock,
            period_us: 1_000_000 / u32::from(config.sample_rate_hz),
            config,
            slots: [SensorSlot::default(); N],
            runtime: [SensorRuntime::EMPTY; N],
            sensor_count: 0,
            muxes: [MuxState::Absent; tca9548a::CHANNELS as usize],
            discovered: false,
            first_hello_sent: false,
            slot_due_us: 0,
            slot_step_us: 0,
            slot_step_rem: 0,
            slot_acc: 0,
            cursor: 0,
            next_hello_us: 0,
            next_status_us: 0,
            counters: Counters::default(),
            buf: [0; FRAME_BUF],
        })
    }

    /// Does whatever is due at the current clock time and returns the clock time at which
    /// the next timed work is due (a board may sleep until then; a simulator may advance
    /// virtual time to it). Call it again at once after it returns if unsure.
    ///
    /// The first call scans the bus ([`Scheduler::discover`]).
    pub fn poll(&mut self, sink: &mut impl FrameSink) -> u32 {
        if !self.discovered {
            // A lone delimiter first, so that a frame cut short by the reset is not glued
            // to the first new one (docs/serial-protocol.md, "Delimiter"). Best effort.
            let _ = sink.send(&[0x00]);
            self.discover();
        }
        let now = self.clock.now_us();
        self.skip_missed_cycles(now);
        if self.sensor_count > 0 && reached(now, self.slot_due_us) {
            self.run_slot(sink);
        }
        let now = self.clock.now_us();
        self.emit_one_frame(now, sink);
        self.next_due_us(now)
    }

    /// Scans the bus and starts bringing up every sensor found. Called by the first
    /// [`Scheduler::poll`]; calling it again rescans from scratch (sensor indices may then
    /// change, so a hello is sent again).
    ///
    /// For each multiplexer address 0x70..=0x77 that acknowledges a write of 0 (all
    /// channels off), for each channel 0..=7, for each of 0x68 and 0x69: a sensor is an
    /// MPU-9250/9255 whose WHO_AM_I reads 0x71/0x73. Found sensors get dense indices in
    /// that order (mux address, channel, IMU address), up to `N`; the rest are ignored.
    /// Each is reset at once (H_RESET) and configured in its slots once the reset time has
    /// passed, so the first samples come about 100 ms after the scan.
    pub fn discover(&mut self) {
        self.sensor_count = 0;
        self.first_hello_sent = false;
        for k in 0..tca9548a::CHANNELS {
            let address = tca9548a::BASE_ADDRESS + k;
            let found = Tca9548a::new(&mut self.i2c, address).deselect().is_ok();
            if let Some(m) = self.muxes.get_mut(usize::from(k)) {
                *m = if found {
                    MuxState::Known(tca9548a::CONTROL_NONE)
                } else {
                    MuxState::Absent
                };
            }
        }
        for k in 0..tca9548a::CHANNELS {
            if matches!(self.mux_state(k), MuxState::Absent) {
                continue;
            }
            for channel in 0..tca9548a::CHANNELS {
                if self.select(k, channel).is_err() {
                    self.counters.i2c_errors = self.counters.i2c_errors.wrapping_add(1);
                    continue;
                }
                let mut mag_taken = false;
                for imu_address in [mpu9250::ADDRESS_AD0_LOW, mpu9250::ADDRESS_AD0_HIGH] {
                    let index = usize::from(self.sensor_count);
                    if index >= N {
                        break;
                    }
                    if Mpu9250::new(&mut self.i2c, imu_address)
                        .check_who_am_i()
                        .is_err()
                    {
                        continue;
                    }
                    let now = self.clock.now_us();
                    let reset_ok = Mpu9250::new(&mut self.i2c, imu_address).reset().is_ok();
                    let state = if reset_ok {
                        SensorState::Resetting {
                            at_us: now.wrapping_add(mpu9250::RESET_WAIT_US),
                        }
                    } else {
                        self.counters.i2c_errors = self.counters.i2c_errors.wrapping_add(1);
                        SensorState::Lost {
                            probe_at_us: now.wrapping_add(self.config.reprobe_period_us),
                        }
                    };
                    if let (Some(slot), Some(rt)) =
                        (self.slots.get_mut(index), self.runtime.get_mut(index))
                    {
                        *slot = SensorSlot {
                            sensor_index: self.sensor_count,
                            mux_address: tca9548a::BASE_ADDRESS + k,
                            mux_channel: channel,
                            imu_address,
                            mag_asa: [0; 3],
                        };
                        *rt = SensorRuntime {
                            state,
                            failures: 0,
                            // Only one AK8963 per channel can be bypassed onto the bus.
                            has_mag: !mag_taken,
                            was_lost: false,
                            mag_allowed: !mag_taken,
                            pending: None,
                        };
                        mag_taken = true;
                        self.sensor_count += 1;
                    }
                }
            }
        }
        let now = self.clock.now_us();
        self.discovered = true;
        let n = u32::from(self.sensor_count.max(1));
        self.slot_due_us = now;
        self.slot_step_us = self.period_us / n;
        // Less than n <= 64.
        self.slot_step_rem = (self.period_us % n) as u8;
        self.slot_acc = 0;
        self.cursor = 0;
        self.next_hello_us = now;
        self.next_status_us = now.wrapping_add(self.config.status_period_us);
    }

    /// The sensor map (also sent in the hello frame): index, mux address and channel, IMU
    /// address, ASA (zero until the sensor's fuse ROM has been read).
    pub fn sensors(&self) -> &[SensorSlot] {
        self.slots
            .get(..usize::from(self.sensor_count))
            .unwrap_or(&[])
    }

    /// The life-cycle state of sensor `index`, `None` when there is no such sensor.
    pub fn sensor_state(&self, index: u8) -> Option<SensorState> {
        if index >= self.sensor_count {
            return None;
        }
        self.runtime.get(usize::from(index)).map(|rt| rt.state)
    }

    /// Bit n set = sensor n is being sampled (as in the status frame).
    pub fn present_mask(&self) -> u64 {
        let mut mask = 0u64;
        let mut bit = 1u64;
        for rt in self.runtime.iter().take(usize::from(self.sensor_count)) {
            if rt.state == SensorState::Active {
                mask |= bit;
            }
            bit <<= 1;
        }
        mask
    }

    /// Error, drop and frame counters.
    pub fn counters(&self) -> Counters {
        self.counters
    }

    /// The configuration in use.
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// Per-sensor sample period (1 s / sample rate).
    pub fn period_us(&self) -> u32 {
        self.period_us
    }

    /// The bus, e.g. for a simulator to unplug a sensor between polls.
    pub fn i2c_mut(&mut self) -> &mut I2C {
        &mut self.i2c
    }

    /// The clock, e.g. for a simulator to advance virtual time between polls.
    pub fn clock_mut(&mut self) -> &mut C {
        &mut self.clock
    }

    /// Gives the bus and the clock back.
    pub fn release(self) -> (I2C, C) {
        (self.i2c, self.clock)
    }

    fn mux_state(&self, k: u8) -> MuxState {
        self.muxes
            .get(usize::from(k))
            .copied()
            .unwrap_or(MuxState::Absent)
    }

    fn set_mux_state(&mut self, k: u8, state: MuxState) {
        if let Some(m) = self.muxes.get_mut(usize::from(k)) {
            *m = state;
        }
    }

    /// Connects exactly `channel` of multiplexer `k` (address 0x70 + k) to the trunk:
    /// first every other multiplexer is switched off unless known to be off (two channels
    /// of different chips would join two MPUs at 0x68), then `k` is written unless it is
    /// known to hold that channel already. Cached state saves the writes on most slots.
    fn select(&mut self, k: u8, channel: u8) -> Result<(), ()> {
        for other in 0..tca9548a::CHANNELS {
            if other == k {
                continue;
            }
            if matches!(
                self.mux_state(other),
                MuxState::Unknown | MuxState::Known(1..)
            ) {
                let address = tca9548a::BASE_ADDRESS + other;
                let next = match Tca9548a::new(&mut self.i2c, address).deselect() {
                    Ok(()) => MuxState::Known(tca9548a::CONTROL_NONE),
                    Err(_) => {
                        self.counters.i2c_errors = self.counters.i2c_errors.wrapping_add(1);
                        MuxState::Unreachable
                    }
                };
                self.set_mux_state(other, next);
            }
        }
        let control = tca9548a::control_for_channel(channel).ok_or(())?;
        if self.mux_state(k) == MuxState::Known(control) {
            return Ok(());
        }
        let address = tca9548a::BASE_ADDRESS + k;
        match Tca9548a::new(&mut self.i2c, address).set_control(control) {
            Ok(()) => {
                self.set_mux_state(k, MuxState::Known(control));
                Ok(())
            }
            Err(_) => {
                self.set_mux_state(k, MuxState::Unknown);
                Err(())
            }
        }
    }

    /// Selects the mux channel of the sensor in `slot`. On failure the caller counts the error.
    fn select_sensor(&mut self, slot: &SensorSlot) -> Result<(), ()> {
        let k = slot.mux_address.wrapping_sub(tca9548a::BASE_ADDRESS);
        self.select(k, slot.mux_channel)
    }

    /// After a failed transaction behind a multiplexer its state is no longer trusted.
    fn distrust_mux(&mut self, slot: &SensorSlot) {
        let k = slot.mux_address.wrapping_sub(tca9548a::BASE_ADDRESS);
        if !matches!(self.mux_state(k), MuxState::Absent) {
            self.set_mux_state(k, MuxState::Unknown);
        }
    }

    fn count_i2c_error(&mut self) {
        self.counters.i2c_errors = self.counters.i2c_errors.wrapping_add(1);
    }

    /// Moves `slot_due_us` to the next slot: by floor(P / n), plus 1 whenever the
    /// accumulated remainder reaches n, so n steps add exactly P.
    fn advance_slot(&mut self) {
        let mut step = self.slot_step_us;
        self.slot_acc += self.slot_step_rem;
        if self.slot_acc >= self.sensor_count {
            self.slot_acc -= self.sensor_count;
            step += 1;
        }
        self.slot_due_us = self.slot_due_us.wrapping_add(step);
    }

    /// When `poll` comes more than a whole period late (a stalled main loop, a debugger),
    /// skips the missed cycles instead of reading them back to back: every active sensor's
    /// missed sample counts as dropped and the schedule moves forward by whole periods.
    fn skip_missed_cycles(&mut self, now: u32) {
        if self.sensor_count == 0 {
            return;
        }
        let late_us = now.wrapping_sub(self.slot_due_us) as i32;
        if late_us <= self.period_us as i32 {
            return;
        }
        let cycles = late_us as u32 / self.period_us;
        let active = self
            .runtime
            .iter()
            .take(usize::from(self.sensor_count))
            .filter(|rt| rt.state == SensorState::Active)
            .count() as u32;
        self.counters.dropped_samples = self
            .counters
            .dropped_samples
            .wrapping_add(cycles.saturating_mul(active));
        self.slot_due_us = self
            .slot_due_us
            .wrapping_add(cycles.wrapping_mul(self.period_us));
    }

    /// One sensor's slot: a sample read if it is active, else the next bring-up step or a
    /// re-probe when due. Then the cursor moves on.
    fn run_slot(&mut self, sink: &mut impl FrameSink) {
        let index = self.cursor;
        self.cursor += 1;
        if self.cursor >= self.sensor_count {
            self.cursor = 0;
        }
        self.advance_slot();
        let (Some(slot), Some(rt)) = (
            self.slots.get(usize::from(index)).copied(),
            self.runtime.get(usize::from(index)).copied(),
        ) else {
            return;
        };
        let now = self.clock.now_us();
        let next = match rt.state {
            SensorState::Active => self.sample(&slot, rt, sink),
            SensorState::Lost { probe_at_us } if reached(now, probe_at_us) => {
                self.reprobe(&slot, rt, now)
            }
            SensorState::Resetting { at_us } if reached(now, at_us) => {
                self.configure(&slot, rt, now)
            }
            SensorState::MagFuseRom { at_us } if reached(now, at_us) => {
                self.read_fuse(index, &slot, rt, now)
            }
            SensorState::MagStart { at_us } if reached(now, at_us) => self.start_mag(&slot, rt),
            _ => rt,
        };
        if let Some(r) = self.runtime.get_mut(usize::from(index)) {
            *r = next;
        }
    }

    /// A bring-up step failed: count it, give up until the next probe.
    fn init_failed(&mut self, slot: &SensorSlot, rt: SensorRuntime, now: u32) -> SensorRuntime {
        self.count_i2c_error();
        self.distrust_mux(slot);
        SensorRuntime {
            state: SensorState::Lost {
                probe_at_us: now.wrapping_add(self.config.reprobe_period_us),
            },
            ..rt
        }
    }

    fn reprobe(&mut self, slot: &SensorSlot, rt: SensorRuntime, now: u32) -> SensorRuntime {
        let retry = SensorRuntime {
            state: SensorState::Lost {
                probe_at_us: now.wrapping_add(self.config.reprobe_period_us),
            },
            ..rt
        };
        // Failures here are expected while unplugged: not counted as I2C errors.
        if self.select_sensor(slot).is_err() {
            // The multiplexer itself is gone: do not let other slots retry it every time.
            let k = slot.mux_address.wrapping_sub(tca9548a::BASE_ADDRESS);
            self.set_mux_state(k, MuxState::Unreachable);
            return retry;
        }
        if Mpu9250::new(&mut self.i2c, slot.imu_address)
            .check_who_am_i()
            .is_err()
        {
            return retry;
        }
        match Mpu9250::new(&mut self.i2c, slot.imu_address).reset() {
            Ok(()) => SensorRuntime {
                state: SensorState::Resetting {
                    at_us: now.wrapping_add(mpu9250::RESET_WAIT_US),
                },
                failures: 0,
                // Topology decides again; a WIA mismatch last time may have been another chip.
                has_mag: rt.mag_allowed,
                ..rt
            },
            Err(_) => self.init_failed(slot, rt, now),
        }
    }

    /// Reset time passed: MPU registers, then (with a magnetometer) WIA check and
    /// power-down, the required first step before fuse-ROM access (AK8963 datasheet 6.3).
    fn configure(&mut self, slot: &SensorSlot, rt: SensorRuntime, now: u32) -> SensorRuntime {
        if self.select_sensor(slot).is_err() {
            return self.init_failed(slot, rt, now);
        }
        let imu_config = self.config.imu_config(rt.has_mag);
        if Mpu9250::new(&mut self.i2c, slot.imu_address)
            .configure(&imu_config)
            .is_err()
        {
            return self.init_failed(slot, rt, now);
        }
        if !rt.has_mag {
            return Self::activate(rt);
        }
        let mut mag = Ak8963::new(&mut self.i2c);
        match mag.check_wia() {
            Ok(()) => {}
            // Something else answers at 0x0C: run without magnetometer rather than lose
            // the gyro and accelerometer.
            Err(ak8963::Error::UnexpectedWia(_)) => {
                return Self::activate(SensorRuntime {
                    has_mag: false,
                    ..rt
                });
            }
            Err(ak8963::Error::I2c(_)) => return self.init_failed(slot, rt, now),
        }
        match mag.power_down() {
            Ok(()) => SensorRuntime {
                state: SensorState::MagFuseRom {
                    at_us: now.wrapping_add(ak8963::MODE_CHANGE_WAIT_US),
                },
                ..rt
            },
            Err(_) => self.init_failed(slot, rt, now),
        }
    }

    fn read_fuse(
        &mut self,
        index: u8,
        slot: &SensorSlot,
        rt: SensorRuntime,
        now: u32,
    ) -> SensorRuntime {
        if self.select_sensor(slot).is_err() {
            return self.init_failed(slot, rt, now);
        }
        let mut mag = Ak8963::new(&mut self.i2c);
        let asa = match mag.read_fuse_asa() {
            Ok(asa) => asa,
            Err(_) => return self.init_failed(slot, rt, now),
        };
        if mag.power_down().is_err() {
            return self.init_failed(slot, rt, now);
        }
        if let Some(s) = self.slots.get_mut(usize::from(index))
            && s.mag_asa != asa
        {
            s.mag_asa = asa;
            // A different chip (or the first read): tell the agent soon.
            if self.first_hello_sent {
                self.next_hello_us = now;
            }
        }
        SensorRuntime {
            state: SensorState::MagStart {
                at_us: now.wrapping_add(ak8963::MODE_CHANGE_WAIT_US),
            },
            ..rt
        }
    }

    fn start_mag(&mut self, slot: &SensorSlot, rt: SensorRuntime) -> SensorRuntime {
        let now = self.clock.now_us();
        if self.select_sensor(slot).is_err() {
            return self.init_failed(slot, rt, now);
        }
        match Ak8963::new(&mut self.i2c).start_continuous(self.config.mag_rate) {
            Ok(()) => Self::activate(rt),
            Err(_) => self.init_failed(slot, rt, now),
        }
    }

    fn activate(rt: SensorRuntime) -> SensorRuntime {
        SensorRuntime {
            state: SensorState::Active,
            failures: 0,
            was_lost: false,
            // A lost report not yet sent is replaced by the recovery (present_mask tells).
            pending: if rt.was_lost {
                Some(StatusEvent::SensorRecovered)
            } else {
                rt.pending
            },
            ..rt
        }
    }

    /// One sample: mux select (if needed), 14-byte IMU burst, 8-byte AK8963 read.
    fn sample(
        &mut self,
        slot: &SensorSlot,
        rt: SensorRuntime,
        sink: &mut impl FrameSink,
    ) -> SensorRuntime {
        let motion = if self.select_sensor(slot).is_ok() {
            let t_us = self.clock.now_us();
            Mpu9250::new(&mut self.i2c, slot.imu_address)
                .read_motion()
                .ok()
                .map(|m| (t_us, m))
        } else {
            None
        };
        let Some((t_us, motion)) = motion else {
            self.count_i2c_error();
            self.distrust_mux(slot);
            let failures = rt.failures.saturating_add(1);
            if failures < self.config.lost_after_failures {
                return SensorRuntime { failures, ..rt };
            }
            let now = self.clock.now_us();
            return SensorRuntime {
                state: SensorState::Lost {
                    probe_at_us: now.wrapping_add(self.config.reprobe_period_us),
                },
                failures: 0,
                was_lost: true,
                pending: Some(StatusEvent::SensorLost),
                ..rt
            };
        };
        let (mag, flags) = if rt.has_mag {
            match Ak8963::new(&mut self.i2c).read() {
                Ok(m) => (m.raw, m.sample_flags()),
                Err(_) => {
                    // Gyro and accel are good: send them, mag marked not fresh.
                    self.count_i2c_error();
                    self.distrust_mux(slot);
                    ([0; 3], 0)
                }
            }
        } else {
            ([0; 3], 0)
        };
        let sample = Sample {
            seq: self.counters.next_seq,
            t_us,
            sensor_index: slot.sensor_index,
            gyro: motion.gyro,
            accel: motion.accel,
            mag,
            flags,
        };
        self.counters.next_seq = self.counters.next_seq.wrapping_add(1);
        let sent = match encode_sample(&sample, &mut self.buf) {
            Ok(len) => self.buf.get(..len).is_some_and(|frame| sink.send(frame)),
            Err(_) => false,
        };
        if sent {
            self.counters.samples_sent = self.counters.samples_sent.wrapping_add(1);
        } else {
            self.counters.dropped_samples = self.counters.dropped_samples.wrapping_add(1);
        }
        SensorRuntime { failures: 0, ..rt }
    }

    fn status(&self, now: u32, event: StatusEvent, sensor_index: u8) -> Status {
        Status {
            t_us: now,
            event,
            sensor_index,
            present_mask: self.present_mask(),
            i2c_errors: self.counters.i2c_errors,
            dropped_samples: self.counters.dropped_samples,
        }
    }

    fn send_status(&mut self, status: &Status, sink: &mut impl FrameSink) -> bool {
        let sent = match encode_status(status, &mut self.buf) {
            Ok(len) => self.buf.get(..len).is_some_and(|frame| sink.send(frame)),
            Err(_) => false,
        };
        if sent {
            self.counters.status_sent = self.counters.status_sent.wrapping_add(1);
        }
        sent
    }

    /// At most one non-sample frame per poll, most urgent first: a pending lost/recovered
    /// event, the hello, the periodic status. A refused frame stays pending for a later
    /// poll.
    fn emit_one_frame(&mut self, now: u32, sink: &mut impl FrameSink) {
        let count = usize::from(self.sensor_count);
        let pending = self
            .runtime
            .iter()
            .take(count)
            .enumerate()
            .find_map(|(i, rt)| rt.pending.map(|event| (i, event)));
        if let Some((i, event)) = pending {
            // i < sensor_count <= 64: fits in u8.
            let status = self.status(now, event, i as u8);
            if self.send_status(&status, sink)
                && let Some(rt) = self.runtime.get_mut(i)
            {
                rt.pending = None;
            }
            return;
        }
        if self.hello_due(now) {
            let header = self.config.hello_header();
            let count = usize::from(self.sensor_count);
            let sent = match self.slots.get(..count) {
                Some(sensors) => match encode_hello(&header, sensors, &mut self.buf) {
                    Ok(len) => self.buf.get(..len).is_some_and(|frame| sink.send(frame)),
                    Err(_) => false,
                },
                None => false,
            };
            self.next_hello_us = if sent {
                self.counters.hello_sent = self.counters.hello_sent.wrapping_add(1);
                let period_us = self.config.hello_period_us;
                if core::mem::replace(&mut self.first_hello_sent, true) {
                    next_period(self.next_hello_us, now, period_us)
                } else {
                    // The first one went out after bring-up: count periods from it.
                    now.wrapping_add(period_us)
                }
            } else {
                now.wrapping_add(REFUSED_RETRY_US)
            };
            return;
        }
        if reached(now, self.next_status_us) {
            let status = self.status(now, StatusEvent::Periodic, NO_SENSOR);
            self.next_status_us = if self.send_status(&status, sink) {
                next_period(self.next_status_us, now, self.config.status_period_us)
            } else {
                now.wrapping_add(REFUSED_RETRY_US)
            };
        }
    }

    /// The first hello waits until no sensor is still being brought up, so that it carries
    /// every sensor's ASA; later ones follow the hello period.
    fn hello_due(&self, now: u32) -> bool {
        if !reached(now, self.next_hello_us) {
            return false;
        }
        self.first_hello_sent || !self.any_initializing()
    }

    /// Earliest deadline of work that can be done, clamped to `now` (then poll again at
    /// once). A hello waiting for bring-up is not a deadline of its own: bring-up advances
    /// in slots.
    fn next_due_us(&self, now: u32) -> u32 {
        let mut due: Option<u32> = None;
        let mut consider = |t: u32| {
            let until = t.wrapping_sub(now) as i32;
            match due {
                Some(d) if (d.wrapping_sub(now) as i32) <= until => {}
                _ => due = Some(t),
            }
        };
        consider(self.next_status_us);
        if self.first_hello_sent || !self.any_initializing() {
            consider(self.next_hello_us);
        }
        if self.sensor_count > 0 {
            consider(self.slot_due_us);
        }
        match due {
            Some(t) if !reached(now, t) => t,
            _ => now,
        }
    }

    fn any_initializing(&self) -> bool {
        self.runtime
            .iter()
            .take(usize::from(self.sensor_count))
            .any(|rt| rt.state.is_initializing())
    }
}

/// The next periodic deadline after `due`, skipping periods that already passed at `now`.
const fn next_period(due: u32, now: u32, period_us: u32) -> u32 {
    let next = due.wrapping_add(period_us);
    if reached(now, next) {
        now.wrapping_add(period_us)
    } else {
        next
    }
}
