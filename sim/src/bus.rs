//! In-memory I2C bus implementing `embedded_hal::i2c::I2c`, with the board's chips behind
//! TCA9548A multiplexers, a virtual microsecond clock, and fault injection.
//!
//! Routing: a transaction to a multiplexer's address reaches its control register; any
//! other address reaches every device on every connected channel (of every multiplexer)
//! that answers at it. The AK8963 of a sensor answers at 0x0C only while its MPU-9250 has
//! bypass enabled. An address nobody answers is NACKed. When several devices answer (two
//! channels enabled with an MPU-9250 at 0x68 on each), writes reach all of them and reads
//! return the wired-AND of their bytes, as on a real open-drain bus.

use crate::chips::{Ak8963Model, Mpu9250Model, SensorSignals, Tca9548aModel};
use embedded_hal::i2c::{ErrorKind, ErrorType, I2c, NoAcknowledgeSource, Operation};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};

/// Virtual time in microseconds since the simulation started, shared by the bus (which
/// advances it by each transaction's duration) and the board loop.
#[derive(Debug, Clone, Default)]
pub struct SimClock {
    us: Arc<AtomicU64>,
}

impl SimClock {
    pub fn new() -> Self {
        Self::default()
    }
    pub fn now_us(&self) -> u64 {
        self.us.load(Ordering::SeqCst)
    }
    pub fn now_s(&self) -> f64 {
        self.now_us() as f64 * 1e-6
    }
    /// Moves time forward to `t_us` (never backward).
    pub fn advance_to(&self, t_us: u64) {
        self.us.fetch_max(t_us, Ordering::SeqCst);
    }
    pub fn advance_by(&self, dt_us: u64) {
        self.us.fetch_add(dt_us, Ordering::SeqCst);
    }
}

/// AK8963 address (bypassed onto the host bus).
pub const AK8963_ADDRESS: u8 = 0x0C;

/// The bus error: always a NACK (no bus contention or arbitration loss is simulated).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SimI2cError(pub NoAcknowledgeSource);

impl embedded_hal::i2c::Error for SimI2cError {
    fn kind(&self) -> ErrorKind {
        ErrorKind::NoAcknowledge(self.0)
    }
}

impl core::fmt::Display for SimI2cError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "simulated I2C NACK ({:?})", self.0)
    }
}

impl std::error::Error for SimI2cError {}

/// A fault to inject into one sensor (index into the bus's sensor list).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Fault {
    /// The sensor (MPU-9250 and its AK8963) disappears from the bus.
    Unplug { sensor: usize },
    /// It comes back powered up afresh (registers at their reset values).
    Replug { sensor: usize },
    /// Its next `count` transactions are NACKed (a glitch, a loose contact).
    Nack { sensor: usize, count: u32 },
    /// It flaps: present for half of `period_us`, absent for the other half, for
    /// `duration_us`, each return being a fresh power-up; then present.
    Flap {
        sensor: usize,
        period_us: u64,
        duration_us: u64,
    },
}

/// One sensor module (MPU-9250 + AK8963) on a multiplexer channel.
#[derive(Debug, Clone)]
pub struct SimSensor {
    /// Index into the bus's multiplexers.
    pub mux: usize,
    pub channel: u8,
    pub imu_address: u8,
    pub mpu: Mpu9250Model,
    pub ak: Ak8963Model,
    pub present: bool,
    nack_next: u32,
    flap: Option<(u64, u64, u64)>,
    clock_error_ppm: f64,
}

impl SimSensor {
    fn power_cycle(&mut self, t_us: u64) {
        self.mpu = Mpu9250Model::new(t_us);
        self.mpu.set_clock_error_ppm(self.clock_error_ppm);
        self.ak = Ak8963Model::new(self.ak.asa());
    }
}

/// Counters of the bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct BusStats {
    pub transactions: u64,
    pub nacks: u64,
}

/// Everything behind the bus.
pub struct BusState {
    pub clock: SimClock,
    pub muxes: Vec<Tca9548aModel>,
    pub sensors: Vec<SimSensor>,
    signals: Box<dyn SensorSignals>,
    /// Bus clock for transaction durations; None = transactions take no time.
    pub i2c_hz: Option<u32>,
    scheduled: Vec<(u64, Fault)>,
    pub stats: BusStats,
}

impl BusState {
    fn apply(&mut self, fault: Fault, now: u64) {
        match fault {
            Fault::Unplug { sensor } => {
                if let Some(s) = self.sensors.get_mut(sensor) {
                    s.present = false;
                    s.flap = None;
                }
            }
            Fault::Replug { sensor } => {
                if let Some(s) = self.sensors.get_mut(sensor) {
                    if !s.present {
                        s.power_cycle(now);
                    }
                    s.present = true;
                    s.flap = None;
                }
            }
            Fault::Nack { sensor, count } => {
                if let Some(s) = self.sensors.get_mut(sensor) {
                    s.nack_next = s.nack_next.saturating_add(count);
                }
            }
            Fault::Flap {
                sensor,
                period_us,
                duration_us,
            } => {
                if let Some(s) = self.sensors.get_mut(sensor) {
                    s.flap = Some((now, period_us.max(2), now + duration_us));
                }
            }
        }
    }

    /// Applies scheduled faults and flapping up to `now`.
    fn catch_up(&mut self, now: u64) {
        while let Some(&(at, fault)) = self.scheduled.first() {
            if at > now {
                break;
            }
            self.scheduled.remove(0);
            self.apply(fault, at);
        }
        for s in &mut self.sensors {
            let Some((start, period, end)) = s.flap else {
                continue;
            };
            if now >= end {
                s.flap = None;
                if !s.present {
                    s.power_cycle(end);
                }
                s.present = true;
                continue;
            }
            // Even half-periods absent (starting with an absence), odd ones present.
            let half = (period / 2).max(1);
            let k = (now - start) / half;
            let present = k % 2 == 1;
            if present && !s.present {
                s.power_cycle(start + k * half);
            }
            s.present = present;
        }
    }

    fn duration_us(&self, bytes: usize, operations: usize) -> u64 {
        match self.i2c_hz {
            // Each operation: (repeated) start + address byte; each byte 9 clocks (with
            // the ACK bit); plus the stop condition.
            Some(hz) => {
                let clocks = 9 * (bytes + operations) + operations + 1;
                (clocks as u64 * 1_000_000).div_ceil(u64::from(hz.max(1)))
            }
            None => 0,
        }
    }

    fn transaction(
        &mut self,
        address: u8,
        operations: &mut [Operation<'_>],
    ) -> Result<(), SimI2cError> {
        let now = self.clock.now_us();
        self.catch_up(now);
        self.stats.transactions += 1;
        let bytes: usize = operations
            .iter()
            .map(|op| match op {
                Operation::Read(b) => b.len(),
                Operation::Write(b) => b.len(),
            })
            .sum();
        let dt = self.duration_us(bytes, operations.len());
        let result = self.route(address, operations, now);
        self.clock.advance_by(dt);
        if result.is_err() {
            self.stats.nacks += 1;
        }
        result
    }

    fn route(
        &mut self,
        address: u8,
        operations: &mut [Operation<'_>],
        now: u64,
    ) -> Result<(), SimI2cError> {
        if let Some(m) = self.muxes.iter_mut().find(|m| m.address == address) {
            for op in operations.iter_mut() {
                match op {
                    Operation::Write(b) => m.write(b),
                    Operation::Read(b) => m.read(b),
                }
            }
            return Ok(());
        }
        // Who answers: (sensor index, is the AK8963).
        let mut targets: Vec<(usize, bool)> = Vec::new();
        for (k, s) in self.sensors.iter_mut().enumerate() {
            let connected = self
                .muxes
                .get(s.mux)
                .is_some_and(|m| m.control() & (1 << s.channel) != 0);
            if !s.present || !connected {
                continue;
            }
            let is_mpu = s.imu_address == address;
            let is_ak = address == AK8963_ADDRESS && s.mpu.bypass_active();
            if !(is_mpu || is_ak) {
                continue;
            }
            if s.nack_next > 0 {
                s.nack_next -= 1;
                continue;
            }
            targets.push((k, is_ak));
        }
        if targets.is_empty() {
            return Err(SimI2cError(NoAcknowledgeSource::Address));
        }
        for &(k, is_ak) in &targets {
            let s = &mut self.sensors[k];
            if is_ak {
                s.ak.update(now, k, self.signals.as_mut());
            } else {
                s.mpu.update(now, k, self.signals.as_mut());
            }
        }
        // Adjacent writes form one write (embedded-hal: no start condition between
        // operations of the same kind).
        let mut pending: Vec<u8> = Vec::new();
        for op in operations.iter_mut() {
            match op {
                Operation::Write(b) => pending.extend_from_slice(b),
                Operation::Read(buf) => {
                    if !pending.is_empty() {
                        self.write_targets(&targets, &pending, now);
                        pending.clear();
                    }
                    buf.fill(0xFF);
                    let mut tmp = vec![0u8; buf.len()];
                    for &(k, is_ak) in &targets {
                        let s = &mut self.sensors[k];
                        if is_ak {
                            s.ak.read(&mut tmp);
                        } else {
                            s.mpu.read(&mut tmp);
                        }
                        for (o, t) in buf.iter_mut().zip(&tmp) {
                            *o &= *t;
                        }
                    }
                }
            }
        }
        if !pending.is_empty() {
            self.write_targets(&targets, &pending, now);
        }
        Ok(())
    }

    fn write_targets(&mut self, targets: &[(usize, bool)], bytes: &[u8], now: u64) {
        for &(k, is_ak) in targets {
            let s = &mut self.sensors[k];
            if is_ak {
                s.ak.write(bytes, now);
            } else {
                s.mpu.write(bytes, now);
            }
        }
    }
}

/// Handle on the simulated bus. Clones share the same bus (the firmware owns one, the
/// test or board controller another for fault injection).
#[derive(Clone)]
pub struct SimBus {
    state: Arc<Mutex<BusState>>,
}

impl SimBus {
    /// An empty bus (no multiplexer, no sensor).
    pub fn new(clock: SimClock, signals: Box<dyn SensorSignals>) -> Self {
        Self {
            state: Arc::new(Mutex::new(BusState {
                clock,
                muxes: Vec::new(),
                sensors: Vec::new(),
                signals,
                i2c_hz: Some(400_000),
                scheduled: Vec::new(),
                stats: BusStats::default(),
            })),
        }
    }

    /// The standard board: sensor k (MPU-9250 at 0x68, AK8963 with `asa[k]`) on
    /// multiplexer 0x70 + k / 8, channel k % 8.
    pub fn board(clock: SimClock, signals: Box<dyn SensorSignals>, asa: &[[u8; 3]]) -> Self {
        let bus = Self::new(clock, signals);
        for (k, a) in asa.iter().enumerate() {
            let mux = 0x70 + (k / 8) as u8;
            bus.add_sensor(mux, (k % 8) as u8, 0x68, *a);
        }
        bus
    }

    fn lock(&self) -> MutexGuard<'_, BusState> {
        // A panic while holding the lock leaves the chip models consistent enough to go on.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Runs `f` on the bus state (inspect chips, change the bus clock).
    pub fn with_state<R>(&self, f: impl FnOnce(&mut BusState) -> R) -> R {
        f(&mut self.lock())
    }

    /// Adds a multiplexer if none is at `address`; returns its index.
    pub fn add_mux(&self, address: u8) -> usize {
        let mut st = self.lock();
        if let Some(i) = st.muxes.iter().position(|m| m.address == address) {
            return i;
        }
        st.muxes.push(Tca9548aModel::new(address));
        st.muxes.len() - 1
    }

    /// Adds a sensor module on `channel` of the multiplexer at `mux_address` (added if
    /// needed); returns its sensor index (the order the firmware discovers them in when
    /// added in mux address / channel / IMU address order).
    pub fn add_sensor(&self, mux_address: u8, channel: u8, imu_address: u8, asa: [u8; 3]) -> usize {
        let mux = self.add_mux(mux_address);
        let mut st = self.lock();
        let now = st.clock.now_us();
        st.sensors.push(SimSensor {
            mux,
            channel,
            imu_address,
            mpu: Mpu9250Model::new(now),
            ak: Ak8963Model::new(asa),
            present: true,
            nack_next: 0,
            flap: None,
            clock_error_ppm: 0.0,
        });
        st.sensors.len() - 1
    }

    /// Sets sensor k's MPU-9250 sample clock error (ppm, positive = slow).
    pub fn set_clock_error_ppm(&self, k: usize, ppm: f64) {
        let mut st = self.lock();
        if let Some(s) = st.sensors.get_mut(k) {
            s.clock_error_ppm = ppm;
            s.mpu.set_clock_error_ppm(ppm);
        }
    }

    /// Applies a fault now.
    pub fn inject(&self, fault: Fault) {
        let mut st = self.lock();
        let now = st.clock.now_us();
        st.apply(fault, now);
    }

    /// Applies a fault when virtual time reaches `at_us`.
    pub fn schedule(&self, at_us: u64, fault: Fault) {
        let mut st = self.lock();
        let i = st.scheduled.partition_point(|(t, _)| *t <= at_us);
        st.scheduled.insert(i, (at_us, fault));
    }

    pub fn stats(&self) -> BusStats {
        self.lock().stats
    }

    /// Whether sensor k is on the bus now.
    pub fn present(&self, k: usize) -> bool {
        let mut st = self.lock();
        let now = st.clock.now_us();
        st.catch_up(now);
        st.sensors.get(k).is_some_and(|s| s.present)
    }
}

impl ErrorType for SimBus {
    type Error = SimI2cError;
}

impl I2c for SimBus {
    fn transaction(
        &mut self,
        address: u8,
        operations: &mut [Operation<'_>],
    ) -> Result<(), Self::Error> {
        self.lock().transaction(address, operations)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::chips::ConstantSignals;

    fn bus(n: usize) -> (SimBus, SimClock) {
        let clock = SimClock::new();
        let b = SimBus::board(
            clock.clone(),
            Box::new(ConstantSignals::default()),
            &vec![[128; 3]; n],
        );
        (b, clock)
    }

    fn who_am_i(b: &mut SimBus) -> Result<u8, SimI2cError> {
        let mut v = [0u8];
        b.write_read(0x68, &[0x75], &mut v)?;
        Ok(v[0])
    }

    #[test]
    fn channel_routing_reaches_only_enabled_channels() {
        let (mut b, _) = bus(10);
        assert!(who_am_i(&mut b).is_err(), "power-on: no channel enabled");
        assert!(b.write(0x72, &[0]).is_err(), "no third multiplexer");
        b.write(0x70, &[1 << 3]).unwrap();
        assert_eq!(who_am_i(&mut b).unwrap(), 0x71);
        let mut c = [0u8];
        b.read(0x70, &mut c).unwrap();
        assert_eq!(c[0], 1 << 3);
        // Configure sensor 3 only: GYRO_CONFIG = 0x18.
        b.write(0x68, &[0x1B, 0x18]).unwrap();
        b.with_state(|s| {
            assert_eq!(s.sensors[3].mpu.gyro_full_scale_dps(), 2000);
            assert_eq!(s.sensors[2].mpu.gyro_full_scale_dps(), 250);
        });
        // Second multiplexer, channel 1 = sensor 9, while 0x70 still bridges sensor 3:
        // both answer and writes reach both.
        b.write(0x71, &[1 << 1]).unwrap();
        b.write(0x68, &[0x1C, 0x08]).unwrap();
        b.with_state(|s| {
            assert_eq!(s.sensors[3].mpu.accel_full_scale_g(), 4);
            assert_eq!(s.sensors[9].mpu.accel_full_scale_g(), 4);
        });
        // Reads are the wired-AND: GYRO_CONFIG 0x18 & 0x00.
        let mut v = [0u8];
        b.write_read(0x68, &[0x1B], &mut v).unwrap();
        assert_eq!(v[0], 0x00);
    }

    #[test]
    fn bypass_exposes_the_ak8963_on_that_channel_only() {
        let (mut b, _) = bus(2);
        b.write(0x70, &[1]).unwrap();
        let mut v = [0u8];
        assert!(b.write_read(0x0C, &[0x00], &mut v).is_err());
        b.write(0x68, &[0x37, 0x02]).unwrap();
        b.write_read(0x0C, &[0x00], &mut v).unwrap();
        assert_eq!(v[0], 0x48);
        b.write(0x70, &[2]).unwrap();
        assert!(
            b.write_read(0x0C, &[0x00], &mut v).is_err(),
            "sensor 1 has no bypass"
        );
    }

    #[test]
    fn faults_unplug_nack_flap() {
        let (mut b, clock) = bus(1);
        b.write(0x70, &[1]).unwrap();
        b.write(0x68, &[0x1B, 0x18]).unwrap();
        b.inject(Fault::Nack {
            sensor: 0,
            count: 2,
        });
        assert!(who_am_i(&mut b).is_err());
        assert!(who_am_i(&mut b).is_err());
        assert!(who_am_i(&mut b).is_ok());
        b.schedule(clock.now_us() + 1000, Fault::Unplug { sensor: 0 });
        assert!(who_am_i(&mut b).is_ok());
        clock.advance_by(1000);
        assert!(who_am_i(&mut b).is_err());
        b.inject(Fault::Replug { sensor: 0 });
        assert!(who_am_i(&mut b).is_ok());
        b.with_state(|s| {
            assert_eq!(
                s.sensors[0].mpu.gyro_full_scale_dps(),
                250,
                "fresh power-up"
            )
        });
        // Flap with a 100 ms period for 1 s, each period starting absent.
        let t0 = clock.now_us();
        b.inject(Fault::Flap {
            sensor: 0,
            period_us: 100_000,
            duration_us: 1_000_000,
        });
        let mut pattern = Vec::new();
        for i in 0..12 {
            clock.advance_to(t0 + i * 100_000 + 25_000);
            let a = who_am_i(&mut b).is_ok();
            clock.advance_to(t0 + i * 100_000 + 75_000);
            let p = who_am_i(&mut b).is_ok();
            pattern.push((a, p));
        }
        for (i, &(a, p)) in pattern.iter().enumerate() {
            if i < 10 {
                assert_eq!((a, p), (false, true), "cycle {i}");
            } else {
                assert_eq!((a, p), (true, true), "after flapping, cycle {i}");
            }
        }
    }

    #[test]
    fn transactions_take_bus_time_at_400_khz() {
        let (mut b, clock) = bus(1);
        b.write(0x70, &[1]).unwrap();
        let t0 = clock.now_us();
        let mut buf = [0u8; 14];
        b.write_read(0x68, &[0x3B], &mut buf).unwrap();
        // 2 operations, 15 bytes: 9 * 17 + 3 = 156 clocks = 390 us at 400 kHz.
        assert_eq!(clock.now_us() - t0, 390);
    }
}
