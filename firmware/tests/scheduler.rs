//! Scheduler behaviour on a small hand-written fake bus with virtual time: discovery over
//! several multiplexers, round-robin order and timing, loss and recovery, counters, a full
//! sink. The fake models only what the scheduler relies on: TCA9548A channel routing (and
//! detects two devices answering at once), MPU-9250 registers with H_RESET, the AK8963
//! behind BYPASS_EN with a 100 Hz measurement clock and DRDY cleared by reading ST2.
//! The full register-level simulator is telearm-sim's.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::cell::Cell;
use std::rc::Rc;

use embedded_hal::i2c::{ErrorKind, ErrorType, I2c, NoAcknowledgeSource, Operation};
use telearm_firmware::{
    BoardKind, Config, ConfigError, FrameSink, MicrosClock, Period, Scheduler, SensorState,
    frame_buffer_len,
};
use telearm_protocol::sample_flags::{MAG_FRESH, MAG_OVERFLOW};
use telearm_protocol::{Frame, Hello, Sample, Status, StatusEvent, decode_one};

// ------------------------------------------------------------------ fake hardware

/// Virtual time in nanoseconds, shared by the bus (transfers take time) and the clock.
type Time = Rc<Cell<u64>>;

struct Clock(Time);

impl MicrosClock for Clock {
    fn now_us(&mut self) -> u32 {
        (self.0.get() / 1000) as u32
    }
}

struct FakeMux {
    address: u8,
    control: u8,
    plugged: bool,
}

struct FakeImu {
    mux: u8,
    channel: u8,
    address: u8,
    plugged: bool,
    who_am_i: u8,
    regs: [u8; 128],
    /// Next N transactions to this MPU fail (NACK).
    nack_next: u32,
    /// Next N transactions to its AK8963 fail (NACK).
    ak_nack_next: u32,
    reads: u16,
    ak_mode: u8,
    ak_mode_since_ns: u64,
    ak_last_read_measurement: u64,
    ak_asa: [u8; 3],
    ak_hofl: bool,
}

impl FakeImu {
    fn new(mux: u8, channel: u8, address: u8, asa: [u8; 3]) -> Self {
        let mut imu = Self {
            mux,
            channel,
            address,
            plugged: true,
            who_am_i: 0x71,
            regs: [0; 128],
            nack_next: 0,
            ak_nack_next: 0,
            reads: 0,
            ak_mode: 0,
            ak_mode_since_ns: 0,
            ak_last_read_measurement: 0,
            ak_asa: asa,
            ak_hofl: false,
        };
        imu.power_on();
        imu
    }

    /// Register reset values (register map: all 0 except PWR_MGMT_1 = 0x01, WHO_AM_I).
    fn power_on(&mut self) {
        self.regs = [0; 128];
        self.regs[0x6B] = 0x01;
        self.regs[0x75] = self.who_am_i;
    }

    fn bypass(&self) -> bool {
        self.regs[0x37] & 0x02 != 0
    }

    /// Measurements the AK8963 has made since entering continuous mode 2 (100 Hz).
    fn ak_measurements(&self, now_ns: u64) -> u64 {
        if self.ak_mode == 0x16 {
            (now_ns - self.ak_mode_since_ns) / 10_000_000
        } else {
            0
        }
    }

    fn imu_read(&mut self, reg: u8, buf: &mut [u8]) {
        if reg == 0x3B && buf.len() == 14 {
            // Distinct per chip and per read: accel x = address + channel marker, gyro z =
            // read counter.
            self.reads = self.reads.wrapping_add(1);
            let marker = i16::from(self.mux) * 100
                + i16::from(self.channel) * 10
                + i16::from(self.address - 0x68);
            let vals: [i16; 7] = [marker, -2, 2048, 0, 1, 2, self.reads as i16];
            for (i, v) in vals.iter().enumerate() {
                buf[2 * i..2 * i + 2].copy_from_slice(&v.to_be_bytes());
            }
            return;
        }
        for (i, b) in buf.iter_mut().enumerate() {
            *b = self.regs[(usize::from(reg) + i) % 128];
        }
    }

    fn imu_write(&mut self, data: &[u8]) {
        let Some((&reg, values)) = data.split_first() else {
            return;
        };
        for (i, &v) in values.iter().enumerate() {
            let r = (usize::from(reg) + i) % 128;
            if r == 0x6B && v & 0x80 != 0 {
                self.power_on();
                continue;
            }
            if r != 0x75 {
                self.regs[r] = v;
            }
        }
    }

    fn ak_read(&mut self, reg: u8, buf: &mut [u8], now_ns: u64) {
        let measured = self.ak_measurements(now_ns);
        let drdy = measured > self.ak_last_read_measurement;
        let fuse = self.ak_mode & 0x0F == 0x0F;
        let mut read_st2 = false;
        for (i, b) in buf.iter_mut().enumerate() {
            let r = usize::from(reg) + i;
            *b = match r {
                0x00 => 0x48,
                0x02 => u8::from(drdy),
                0x03 => 0x34, // HX = 0x1234
                0x04 => 0x12,
                0x05 => 0xFE, // HY = -2
                0x06 => 0xFF,
                0x07 => 0x00, // HZ = 0x0100
                0x08 => 0x01,
                0x09 => {
                    read_st2 = true;
                    0x10 | if self.ak_hofl { 0x08 } else { 0 }
                }
                0x0A => self.ak_mode,
                0x10..=0x12 if fuse => self.ak_asa[r - 0x10],
                _ => 0,
            };
        }
        if read_st2 {
            self.ak_last_read_measurement = measured;
        }
    }

    fn ak_write(&mut self, data: &[u8], now_ns: u64) {
        if let [0x0A, mode] = data {
            self.ak_mode = *mode;
            self.ak_mode_since_ns = now_ns;
            self.ak_last_read_measurement = 0;
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
enum Op {
    Write(Vec<u8>),
    Read(usize),
}

struct FakeBus {
    time: Time,
    muxes: Vec<FakeMux>,
    imus: Vec<FakeImu>,
    /// Transactions that two devices answered at once (a bridged multiplexer).
    collisions: u32,
    /// Every transaction: (address, operations, acknowledged).
    log: Vec<(u8, Vec<Op>, bool)>,
}

#[derive(Clone, Copy)]
enum Target {
    Mux(usize),
    Imu(usize),
    Ak(usize),
}

impl FakeBus {
    fn new(time: Time) -> Self {
        Self {
            time,
            muxes: Vec::new(),
            imus: Vec::new(),
            collisions: 0,
            log: Vec::new(),
        }
    }

    fn mux(mut self, address: u8) -> Self {
        self.muxes.push(FakeMux {
            address,
            control: 0,
            plugged: true,
        });
        self
    }

    fn imu(mut self, mux: u8, channel: u8, address: u8) -> Self {
        let n = self.imus.len() as u8;
        self.imus.push(FakeImu::new(
            mux,
            channel,
            address,
            [0x80 + n, 0x90 + n, 0xA0 + n],
        ));
        self
    }

    fn imu_at(&mut self, mux: u8, channel: u8, address: u8) -> &mut FakeImu {
        self.imus
            .iter_mut()
            .find(|i| i.mux == mux && i.channel == channel && i.address == address)
            .expect("no such fake IMU")
    }

    fn routed(&self, imu: &FakeImu) -> bool {
        imu.plugged
            && self
                .muxes
                .iter()
                .any(|m| m.plugged && m.address == imu.mux && m.control & (1 << imu.channel) != 0)
    }

    fn responders(&self, address: u8) -> Vec<Target> {
        let mut out = Vec::new();
        for (i, m) in self.muxes.iter().enumerate() {
            if m.plugged && m.address == address {
                out.push(Target::Mux(i));
            }
        }
        for (i, imu) in self.imus.iter().enumerate() {
            if !self.routed(imu) {
                continue;
            }
            if imu.address == address {
                out.push(Target::Imu(i));
            } else if address == 0x0C && imu.bypass() {
                out.push(Target::Ak(i));
            }
        }
        out
    }
}

impl ErrorType for FakeBus {
    type Error = ErrorKind;
}

impl I2c for FakeBus {
    fn transaction(
        &mut self,
        address: u8,
        operations: &mut [Operation<'_>],
    ) -> Result<(), Self::Error> {
        // 9 bit times per byte at 400 kHz = 22.5 us, one address byte per operation.
        let bytes: usize = operations
            .iter()
            .map(|op| match op {
                Operation::Write(w) => 1 + w.len(),
                Operation::Read(r) => 1 + r.len(),
            })
            .sum();
        let now_ns = self.time.get();
        self.time.set(now_ns + bytes as u64 * 22_500);
        let ops: Vec<Op> = operations
            .iter()
            .map(|op| match op {
                Operation::Write(w) => Op::Write(w.to_vec()),
                Operation::Read(r) => Op::Read(r.len()),
            })
            .collect();
        let responders = self.responders(address);
        let target = match responders.as_slice() {
            [one] => Some(*one),
            [] => None,
            _ => {
                self.collisions += 1;
                None
            }
        };
        let target = match target {
            Some(Target::Imu(i)) if self.imus[i].nack_next > 0 => {
                self.imus[i].nack_next -= 1;
                None
            }
            Some(Target::Ak(i)) if self.imus[i].ak_nack_next > 0 => {
                self.imus[i].ak_nack_next -= 1;
                None
            }
            t => t,
        };
        self.log.push((address, ops, target.is_some()));
        let Some(target) = target else {
            return Err(ErrorKind::NoAcknowledge(NoAcknowledgeSource::Address));
        };
        let mut pointer = 0u8;
        for op in operations.iter_mut() {
            match (target, op) {
                (Target::Mux(m), Operation::Write(w)) => {
                    if let Some(&c) = w.last() {
                        self.muxes[m].control = c;
                    }
                }
                (Target::Mux(m), Operation::Read(r)) => r.fill(self.muxes[m].control),
                (Target::Imu(i), Operation::Write(w)) => {
                    pointer = w.first().copied().unwrap_or(pointer);
                    self.imus[i].imu_write(w);
                }
                (Target::Imu(i), Operation::Read(r)) => self.imus[i].imu_read(pointer, r),
                (Target::Ak(i), Operation::Write(w)) => {
                    pointer = w.first().copied().unwrap_or(pointer);
                    self.imus[i].ak_write(w, now_ns);
                }
                (Target::Ak(i), Operation::Read(r)) => self.imus[i].ak_read(pointer, r, now_ns),
            }
        }
        Ok(())
    }
}

/// Keeps every frame (decoded, with the virtual time it was sent); refuses when closed.
struct Sink {
    time: Time,
    open: bool,
    frames: Vec<(u64, Frame)>,
    sends: usize,
    leading_zero: bool,
}

impl FrameSink for Sink {
    fn send(&mut self, frame: &[u8]) -> bool {
        if !self.open {
            return false;
        }
        self.sends += 1;
        if frame == [0x00] {
            // The resynchronising delimiter, allowed only as the very first send.
            assert_eq!(self.sends, 1, "lone 0x00 after the first send");
            self.leading_zero = true;
            return true;
        }
        assert_eq!(
            frame.last(),
            Some(&0),
            "frame must end with the COBS delimiter"
        );
        let decoded = decode_one(frame).expect("scheduler sent an undecodable frame");
        self.frames.push((self.time.get() / 1000, decoded));
        true
    }
}

impl Sink {
    fn samples(&self) -> Vec<Sample> {
        self.frames
            .iter()
            .filter_map(|(_, f)| match f {
                Frame::Sample(s) => Some(*s),
                _ => None,
            })
            .collect()
    }

    fn statuses(&self) -> Vec<Status> {
        self.frames
            .iter()
            .filter_map(|(_, f)| match f {
                Frame::Status(s) => Some(*s),
                _ => None,
            })
            .collect()
    }

    fn hellos(&self) -> Vec<(u64, Hello)> {
        self.frames
            .iter()
            .filter_map(|(t, f)| match f {
                Frame::Hello(h) => Some((*t, *h)),
                _ => None,
            })
            .collect()
    }
}

struct Rig<const N: usize, const B: usize> {
    time: Time,
    sched: Scheduler<FakeBus, Clock, N, B>,
    sink: Sink,
}

fn rig<const N: usize, const B: usize>(
    build: impl FnOnce(FakeBus) -> FakeBus,
    config: Config,
) -> Rig<N, B> {
    let time: Time = Rc::new(Cell::new(0));
    let bus = build(FakeBus::new(time.clone()));
    let sched = Scheduler::new(bus, Clock(time.clone()), config).unwrap();
    let sink = Sink {
        time: time.clone(),
        open: true,
        frames: Vec::new(),
        sends: 0,
        leading_zero: false,
    };
    Rig { time, sched, sink }
}

type DefaultRig<const N: usize> = Rig<N, { telearm_protocol::MAX_FRAME_LEN }>;

fn config() -> Config {
    Config::new(BoardKind::Simulator, 0xDEAD_BEEF_0000_0001)
}

impl<const N: usize, const B: usize> Rig<N, B> {
    fn now_us(&self) -> u64 {
        self.time.get() / 1000
    }

    /// Polls as a board main loop would, sleeping (advancing virtual time) to the returned
    /// deadline, until `end_us`. Returns the most transactions one poll made after the
    /// discovery scan.
    fn run_until(&mut self, end_us: u64) -> usize {
        let mut max_tx = 0;
        for _ in 0..10_000_000 {
            if self.now_us() >= end_us {
                return max_tx;
            }
            let before = self.sched.i2c_mut().log.len();
            let first = before == 0;
            let due_us = self.sched.poll(&mut self.sink);
            if !first {
                max_tx = max_tx.max(self.sched.i2c_mut().log.len() - before);
            }
            let now = self.now_us();
            // The deadline is on the wrapping 32-bit clock: take it relative to now.
            let ahead_us = due_us.wrapping_sub(now as u32) as i32;
            let target = (now + ahead_us.max(0) as u64).min(end_us);
            if target > now {
                self.time.set(target * 1000);
            }
        }
        panic!("scheduler made no progress");
    }

    fn bus(&mut self) -> &mut FakeBus {
        self.sched.i2c_mut()
    }
}

fn samples_of(samples: &[Sample], index: u8) -> Vec<Sample> {
    samples
        .iter()
        .filter(|s| s.sensor_index == index)
        .copied()
        .collect()
}

fn assert_spacing(samples: &[Sample], spacing_us: u32) {
    assert_spacing_within(samples, spacing_us, 0);
}

/// Consecutive samples `spacing_us` apart, give or take `jitter_us`.
fn assert_spacing_within(samples: &[Sample], spacing_us: u32, jitter_us: u32) {
    assert!(samples.len() >= 2, "too few samples to check spacing");
    for w in samples.windows(2) {
        let d = w[1].t_us.wrapping_sub(w[0].t_us);
        assert!(
            d.abs_diff(spacing_us) <= jitter_us,
            "sensor {} samples at {} and {}",
            w[0].sensor_index,
            w[0].t_us,
            w[1].t_us
        );
    }
}

// ------------------------------------------------------------------ tests

#[test]
fn discovery_assigns_dense_indices_across_muxes_and_channels() {
    let mut r: DefaultRig<8> = rig(
        |b| {
            b.mux(0x70)
                .mux(0x73)
                .mux(0x75)
                .imu(0x70, 0, 0x68)
                .imu(0x70, 5, 0x68)
                .imu(0x73, 2, 0x68)
                .imu(0x73, 2, 0x69)
                .imu(0x73, 7, 0x69)
        },
        config(),
    );
    r.run_until(400_000);
    assert!(r.sink.leading_zero, "no 0x00 sent before the first frame");

    let sensors: Vec<_> = r
        .sched
        .sensors()
        .iter()
        .map(|s| (s.sensor_index, s.mux_address, s.mux_channel, s.imu_address))
        .collect();
    assert_eq!(
        sensors,
        vec![
            (0, 0x70, 0, 0x68),
            (1, 0x70, 5, 0x68),
            (2, 0x73, 2, 0x68),
            (3, 0x73, 2, 0x69),
            (4, 0x73, 7, 0x69),
        ]
    );
    for i in 0..5 {
        assert_eq!(
            r.sched.sensor_state(i),
            Some(SensorState::Active),
            "sensor {i}"
        );
    }
    assert_eq!(r.sched.sensor_state(5), None);
    assert_eq!(r.sched.present_mask(), 0b1_1111);

    // The first hello comes after bring-up and carries each chip's fuse-ROM ASA; the
    // second MPU on channel 2 has no magnetometer (its AK8963 would collide at 0x0C).
    let hellos = r.sink.hellos();
    let (_, hello) = hellos.first().expect("no hello sent");
    let header = hello.header();
    assert_eq!(header.board, BoardKind::Simulator);
    assert_eq!(header.device_id, 0xDEAD_BEEF_0000_0001);
    assert_eq!(header.gyro_full_scale_dps, 2000);
    assert_eq!(header.accel_full_scale_g, 16);
    assert_eq!(header.mag_bits, 16);
    assert_eq!(header.sample_rate_hz, 100);
    assert_eq!(header.mag_rate_hz, 100);
    assert_eq!(header.dlpf_cfg, 3);
    let asa: Vec<_> = hello.sensors().iter().map(|s| s.mag_asa).collect();
    assert_eq!(
        asa,
        vec![
            [0x80, 0x90, 0xA0],
            [0x81, 0x91, 0xA1],
            [0x82, 0x92, 0xA2],
            [0, 0, 0],
            [0x84, 0x94, 0xA4],
        ]
    );

    // Chip registers as the register map demands for +-2000 dps, +-16 g, 100 Hz.
    let bus = r.bus();
    for imu in &bus.imus {
        assert_eq!(imu.regs[0x6B], 0x01, "PWR_MGMT_1 CLKSEL");
        assert_eq!(imu.regs[0x1A], 0x03, "CONFIG DLPF_CFG");
        assert_eq!(imu.regs[0x19], 9, "SMPLRT_DIV");
        assert_eq!(imu.regs[0x1B], 0x18, "GYRO_CONFIG");
        assert_eq!(imu.regs[0x1C], 0x18, "ACCEL_CONFIG");
        assert_eq!(imu.regs[0x1D], 0x03, "ACCEL_CONFIG2");
    }
    let bypass: Vec<_> = bus.imus.iter().map(|i| i.regs[0x37]).collect();
    assert_eq!(bypass, vec![0x02, 0x02, 0x02, 0x00, 0x02]);
    let modes: Vec<_> = bus.imus.iter().map(|i| i.ak_mode).collect();
    assert_eq!(modes, vec![0x16, 0x16, 0x16, 0x00, 0x16]);
    // 0x68 sits behind both multiplexers: never two channels joined at once.
    assert_eq!(bus.collisions, 0);
    assert_eq!(r.sched.counters().i2c_errors, 0);

    let samples = r.sink.samples();
    assert!(
        samples_of(&samples, 3)
            .iter()
            .all(|s| s.flags == 0 && s.mag == [0; 3])
    );
    let with_mag = samples_of(&samples, 2);
    assert!(with_mag.iter().skip(1).all(|s| s.flags == MAG_FRESH));
    assert_eq!(with_mag.last().unwrap().mag, [0x1234, -2, 0x0100]);
    // accel x carries the fake's marker: mux*100 + channel*10 + (address - 0x68).
    assert_eq!(
        samples_of(&samples, 4).last().unwrap().accel[0],
        115 * 100 + 70 + 1
    );
}

#[test]
fn round_robin_order_and_timing_at_100_hz() {
    let mut r: Rig<4, { frame_buffer_len(4) }> = rig(
        |b| {
            b.mux(0x70)
                .imu(0x70, 0, 0x68)
                .imu(0x70, 1, 0x68)
                .imu(0x70, 2, 0x68)
                .imu(0x70, 3, 0x68)
        },
        config(),
    );
    r.run_until(200_000);
    let before = r.sink.samples().len();
    // One bounded piece of bus work per poll: mux select, IMU burst, AK8963 read.
    let max_tx = r.run_until(1_200_000);
    assert!(max_tx <= 3, "a poll made {max_tx} transactions");

    let samples = r.sink.samples();
    let steady = &samples[before..];
    // Strict rotation 0, 1, 2, 3, 0, ... and one board-wide sequence.
    let start = usize::from(steady[0].sensor_index);
    for (k, s) in steady.iter().enumerate() {
        assert_eq!(usize::from(s.sensor_index), (start + k) % 4);
    }
    for w in samples.windows(2) {
        assert_eq!(w[1].seq, w[0].seq + 1);
    }
    assert_eq!(samples[0].seq, 0);
    // Each sensor exactly every 10 ms, the four spread evenly over the period.
    for i in 0..4 {
        assert_spacing(&samples_of(&samples, i), 10_000);
        assert_eq!(samples_of(steady, i).len(), 100, "sensor {i} in 1 s");
    }
    for w in steady.windows(2) {
        assert_eq!(w[1].t_us - w[0].t_us, 2_500);
    }
    // Hello once a second (first one right after bring-up), status once a second.
    r.run_until(2_200_000);
    let hellos = r.sink.hellos();
    assert_eq!(hellos.len(), 3);
    for (k, (t, _)) in hellos.iter().enumerate() {
        // On a 1 s grid from the first; late by at most the slot being worked on.
        let late_us = t - (hellos[0].0 + k as u64 * 1_000_000);
        assert!(late_us < 700, "hello {k} late by {late_us} us");
    }
    let statuses = r.sink.statuses();
    assert!(statuses.iter().all(|s| s.event == StatusEvent::Periodic
        && s.sensor_index == 0xFF
        && s.i2c_errors == 0
        && s.dropped_samples == 0));
    assert_eq!(statuses.last().unwrap().present_mask, 0b1111);
}

#[test]
fn rate_200_hz_reads_every_5_ms_and_mag_every_other_sample() {
    let mut cfg = config();
    cfg.sample_rate_hz = 200;
    let mut r: DefaultRig<2> = rig(|b| b.mux(0x71).imu(0x71, 4, 0x68).imu(0x71, 6, 0x69), cfg);
    r.run_until(1_000_000);
    assert_eq!(r.bus().imus[0].regs[0x19], 4, "SMPLRT_DIV for 200 Hz");
    let samples = r.sink.samples();
    for i in 0..2 {
        let s = samples_of(&samples, i);
        assert_spacing(&s, 5_000);
        // AK8963 mode 2 measures at 100 Hz: every second read finds DRDY.
        let fresh = s.iter().filter(|x| x.flags & MAG_FRESH != 0).count();
        assert!(fresh.abs_diff(s.len() / 2) <= 1, "{fresh} of {}", s.len());
    }
}

#[test]
fn vanished_sensor_is_reported_lost_reprobed_and_recovered() {
    let mut r: DefaultRig<4> = rig(
        |b| {
            b.mux(0x70)
                .imu(0x70, 0, 0x68)
                .imu(0x70, 1, 0x68)
                .imu(0x70, 2, 0x68)
        },
        config(),
    );
    r.run_until(500_000);
    r.bus().imu_at(0x70, 1, 0x68).plugged = false;
    let unplug_us = r.now_us();
    let log_at_unplug = r.bus().log.len();
    r.run_until(1_600_000);

    let lost: Vec<_> = r
        .sink
        .statuses()
        .into_iter()
        .filter(|s| s.event == StatusEvent::SensorLost)
        .collect();
    assert_eq!(lost.len(), 1);
    assert_eq!(lost[0].sensor_index, 1);
    assert_eq!(lost[0].present_mask, 0b101);
    // Three consecutive failed reads (lost_after_failures = 3), nothing else.
    assert_eq!(lost[0].i2c_errors, 3);
    assert!(u64::from(lost[0].t_us) - unplug_us <= 30_000 + 1_000);
    // Re-probes of the lost sensor (every 500 ms) are not counted as errors.
    assert_eq!(r.sched.counters().i2c_errors, 3);
    assert!(matches!(
        r.sched.sensor_state(1),
        Some(SensorState::Lost { .. })
    ));
    let probes = r.bus().log[log_at_unplug..]
        .iter()
        .filter(|(a, ops, ack)| *a == 0x68 && !ack && ops[0] == Op::Write(vec![0x75]))
        .count();
    assert_eq!(probes, 2, "probes 500 ms and 1 s after the loss");

    // A fresh chip is plugged in (registers at reset values, other ASA).
    {
        let imu = r.bus().imu_at(0x70, 1, 0x68);
        imu.plugged = true;
        imu.power_on();
        imu.ak_mode = 0;
        imu.ak_asa = [0x11, 0x22, 0x33];
    }
    let replug_us = r.now_us();
    r.run_until(2_500_000);
    let recovered: Vec<_> = r
        .sink
        .statuses()
        .into_iter()
        .filter(|s| s.event == StatusEvent::SensorRecovered)
        .collect();
    assert_eq!(recovered.len(), 1);
    assert_eq!(recovered[0].sensor_index, 1);
    assert_eq!(recovered[0].present_mask, 0b111);
    // Re-probe within 500 ms, 100 ms reset wait, two periods of magnetometer set-up.
    assert!(u64::from(recovered[0].t_us) - replug_us <= 500_000 + 100_000 + 30_000);
    assert_eq!(r.bus().imu_at(0x70, 1, 0x68).regs[0x1B], 0x18);
    assert_eq!(r.bus().imu_at(0x70, 1, 0x68).ak_mode, 0x16);
    // The new ASA is announced without waiting for the next periodic hello.
    let (t_hello, hello) = *r
        .sink
        .hellos()
        .iter()
        .find(|(_, h)| h.sensors()[1].mag_asa == [0x11, 0x22, 0x33])
        .expect("no hello with the new chip's ASA");
    assert!(t_hello <= u64::from(recovered[0].t_us) + 20_000);
    assert_eq!(hello.sensors().len(), 3);

    // The other two sensors never missed a beat; sensor 1 resumes on its grid.
    let samples = r.sink.samples();
    assert_spacing(&samples_of(&samples, 0), 10_000);
    assert_spacing(&samples_of(&samples, 2), 10_000);
    let s1: Vec<_> = samples_of(&samples, 1)
        .into_iter()
        .filter(|s| u64::from(s.t_us) > replug_us)
        .collect();
    assert_spacing(&s1, 10_000);
    let expected = (2_500_000 - u64::from(recovered[0].t_us)) / 10_000;
    assert!(
        s1.len() as u64 >= expected - 1,
        "{} samples, {expected} expected",
        s1.len()
    );
    assert_eq!(r.sched.counters().i2c_errors, 3);
    assert_eq!(r.bus().collisions, 0);
}

#[test]
fn transient_nacks_are_counted_but_do_not_lose_the_sensor() {
    let mut r: DefaultRig<2> = rig(
        |b| b.mux(0x70).imu(0x70, 0, 0x68).imu(0x70, 1, 0x68),
        config(),
    );
    r.run_until(300_000);
    r.bus().imu_at(0x70, 1, 0x68).nack_next = 2;
    r.run_until(1_400_000);
    assert!(
        r.sink
            .statuses()
            .iter()
            .all(|s| s.event == StatusEvent::Periodic)
    );
    assert_eq!(r.sched.counters().i2c_errors, 2);
    assert_eq!(r.sink.statuses().last().unwrap().i2c_errors, 2);
    assert_eq!(r.sched.present_mask(), 0b11);
    // Failed reads make no frame: the sequence has no gap, sensor 1 has a 30 ms hole.
    let samples = r.sink.samples();
    for w in samples.windows(2) {
        assert_eq!(w[1].seq, w[0].seq + 1);
    }
    let s1 = samples_of(&samples, 1);
    let gaps: Vec<_> = s1
        .windows(2)
        .map(|w| w[1].t_us - w[0].t_us)
        .filter(|&d| d != 10_000)
        .collect();
    assert_eq!(gaps, vec![30_000]);
}

#[test]
fn full_sink_counts_dropped_samples_and_leaves_a_sequence_gap() {
    let mut r: DefaultRig<4> = rig(
        |b| {
            b.mux(0x70)
                .imu(0x70, 0, 0x68)
                .imu(0x70, 1, 0x68)
                .imu(0x70, 2, 0x68)
                .imu(0x70, 3, 0x68)
        },
        config(),
    );
    r.run_until(900_000);
    let last_before = *r.sink.samples().last().unwrap();
    let statuses_before = r.sink.statuses().len();
    let hellos_before = r.sink.hellos().len();
    // Closed over the periodic status (~1.0 s) and hello (~1.1 s) deadlines.
    r.sink.open = false;
    r.run_until(1_200_000);
    assert_eq!(
        r.sched.counters().dropped_samples,
        120,
        "4 sensors x 30 periods"
    );
    r.sink.open = true;
    r.run_until(1_205_000);
    // The refused status and hello go out within a few ms of the link opening again.
    assert_eq!(r.sink.statuses().len(), statuses_before + 1);
    assert_eq!(r.sink.hellos().len(), hellos_before + 1);
    let status = r.sink.statuses().last().copied().unwrap();
    assert_eq!(status.dropped_samples, 120);
    assert_eq!(status.i2c_errors, 0);
    r.run_until(2_000_000);
    let samples = r.sink.samples();
    let first_after = samples.iter().find(|s| s.seq > last_before.seq).unwrap();
    assert_eq!(first_after.seq, last_before.seq + 121);
    assert!(first_after.t_us >= 1_200_000);
    assert_eq!(r.sched.counters().dropped_samples, 120);
}

#[test]
fn late_poll_skips_whole_periods_and_counts_them_dropped() {
    let mut r: DefaultRig<2> = rig(
        |b| b.mux(0x70).imu(0x70, 0, 0x68).imu(0x70, 1, 0x68),
        config(),
    );
    r.run_until(300_000);
    let due = u64::from(r.sched.poll(&mut r.sink));
    // The main loop stalls: the next poll comes 55 ms after the slot was due.
    r.time.set((due + 55_000) * 1000);
    r.run_until(1_000_000);
    // 5 whole periods missed for each of the 2 sensors.
    assert_eq!(r.sched.counters().dropped_samples, 10);
    let samples = r.sink.samples();
    for i in 0..2 {
        let s = samples_of(&samples, i);
        let stall_start = due as u32;
        let before: Vec<_> = s.iter().filter(|x| x.t_us < stall_start).collect();
        let after: Vec<_> = s.iter().filter(|x| x.t_us >= stall_start).collect();
        let t_pre = before.last().unwrap().t_us;
        let t_end = after.last().unwrap().t_us;
        // Back on the 10 ms grid after the stall, and exactly 5 samples short of it.
        assert_eq!((t_end - t_pre) % 10_000, 0, "sensor {i}");
        assert_eq!(
            after.len() as u32,
            (t_end - t_pre) / 10_000 - 5,
            "sensor {i}"
        );
        assert_spacing(&s[s.len() - 50..], 10_000);
    }
}

#[test]
fn unplugged_multiplexer_loses_its_sensors_only() {
    let mut r: DefaultRig<4> = rig(
        |b| {
            b.mux(0x70)
                .mux(0x71)
                .imu(0x70, 0, 0x68)
                .imu(0x70, 1, 0x68)
                .imu(0x71, 0, 0x68)
                .imu(0x71, 1, 0x68)
        },
        config(),
    );
    r.run_until(500_000);
    r.bus().muxes[1].plugged = false;
    r.run_until(1_500_000);
    let errors_1s = r.sched.counters().i2c_errors;
    r.run_until(2_500_000);
    assert_eq!(r.sched.present_mask(), 0b0011);
    let mut lost: Vec<_> = r
        .sink
        .statuses()
        .iter()
        .filter(|s| s.event == StatusEvent::SensorLost)
        .map(|s| s.sensor_index)
        .collect();
    lost.sort();
    assert_eq!(lost, vec![2, 3]);
    // Errors while the loss is detected, then none: the dead mux is not hammered.
    assert!(errors_1s <= 12, "{errors_1s} errors");
    assert_eq!(r.sched.counters().i2c_errors, errors_1s);
    // The failed deselects of the dead mux (2 bytes, 45 us each) delay a read start.
    let samples = r.sink.samples();
    assert_spacing_within(&samples_of(&samples, 0), 10_000, 100);
    assert_spacing_within(&samples_of(&samples, 1), 10_000, 100);

    // Plugged back (power-on control byte 0): its sensors come back.
    r.bus().muxes[1].plugged = true;
    r.bus().muxes[1].control = 0;
    r.run_until(3_500_000);
    assert_eq!(r.sched.present_mask(), 0b1111);
    assert_eq!(r.bus().collisions, 0);
}

#[test]
fn sensor_table_capacity_bounds_discovery() {
    let mut r: DefaultRig<2> = rig(
        |b| {
            b.mux(0x70)
                .imu(0x70, 0, 0x68)
                .imu(0x70, 3, 0x68)
                .imu(0x70, 6, 0x68)
        },
        config(),
    );
    r.run_until(300_000);
    let channels: Vec<_> = r.sched.sensors().iter().map(|s| s.mux_channel).collect();
    assert_eq!(channels, vec![0, 3]);
    assert_eq!(r.sink.hellos()[0].1.sensors().len(), 2);
    assert_eq!(r.bus().imus[2].reads, 0);
}

#[test]
fn no_multiplexer_means_no_sensors_but_hello_and_status_flow() {
    let mut r: DefaultRig<4> = rig(|b| b, config());
    r.run_until(2_500_000);
    assert!(r.sched.sensors().is_empty());
    assert_eq!(r.sink.hellos().len(), 3);
    assert_eq!(r.sink.statuses().len(), 2);
    assert!(r.sink.samples().is_empty());
}

#[test]
fn config_is_validated() {
    let make = |f: fn(&mut Config)| {
        let mut c = config();
        f(&mut c);
        c.validate()
    };
    assert_eq!(make(|_| {}), Ok(()));
    for rate in [4, 50, 125, 200] {
        let mut c = config();
        c.sample_rate_hz = rate;
        assert_eq!(c.validate(), Ok(()), "{rate} Hz");
    }
    for rate in [0, 3, 150, 250, 1000] {
        let mut c = config();
        c.sample_rate_hz = rate;
        assert_eq!(
            c.validate(),
            Err(ConfigError::UnsupportedSampleRate { rate_hz: rate })
        );
    }
    assert!(matches!(
        make(|c| c.reprobe_period_us = 0),
        Err(ConfigError::PeriodOutOfRange {
            period: Period::Reprobe,
            ..
        })
    ));
    assert!(matches!(
        make(|c| c.hello_period_us = 61_000_000),
        Err(ConfigError::PeriodOutOfRange {
            period: Period::Hello,
            ..
        })
    ));
    assert_eq!(
        make(|c| c.lost_after_failures = 0),
        Err(ConfigError::ZeroLostAfterFailures)
    );
    let time: Time = Rc::new(Cell::new(0));
    let mut bad = config();
    bad.sample_rate_hz = 150;
    let r = Scheduler::<_, _, 4>::new(FakeBus::new(time.clone()), Clock(time), bad);
    assert!(r.is_err());
}

#[test]
fn magnetometer_overflow_is_flagged() {
    let mut r: DefaultRig<1> = rig(|b| b.mux(0x70).imu(0x70, 0, 0x68), config());
    r.run_until(300_000);
    r.bus().imus[0].ak_hofl = true;
    let n = r.sink.samples().len();
    r.run_until(400_000);
    let after = &r.sink.samples()[n..];
    assert!(!after.is_empty());
    assert!(after.iter().all(|s| s.flags == MAG_FRESH | MAG_OVERFLOW));
}

#[test]
fn schedule_survives_the_32_bit_clock_wrap() {
    let mut r: DefaultRig<2> = rig(
        |b| b.mux(0x70).imu(0x70, 0, 0x68).imu(0x70, 2, 0x69),
        config(),
    );
    // Start 0.5 s before the microsecond clock wraps (about 71.6 min after boot).
    let start_us = (1u64 << 32) - 500_000;
    r.time.set(start_us * 1000);
    r.run_until(start_us + 2_000_000);
    let samples = r.sink.samples();
    assert!(samples.iter().any(|s| s.t_us > 0xFFF0_0000));
    assert!(samples.iter().any(|s| s.t_us < 1_000_000));
    for i in 0..2 {
        let s = samples_of(&samples, i);
        assert_spacing(&s, 10_000);
        assert!(s.len() >= 185, "sensor {i}: {} samples", s.len());
    }
    let c = r.sched.counters();
    assert_eq!((c.dropped_samples, c.i2c_errors), (0, 0));
    assert_eq!(r.sink.hellos().len(), 2);
}

#[test]
fn failed_magnetometer_read_still_sends_gyro_and_accel() {
    let mut r: DefaultRig<1> = rig(|b| b.mux(0x70).imu(0x70, 0, 0x68), config());
    r.run_until(300_000);
    let n = r.sink.samples().len();
    r.bus().imus[0].ak_nack_next = 1;
    r.run_until(400_000);
    let after = r.sink.samples()[n..].to_vec();
    assert_eq!(after.len(), 10, "no sample lost");
    let failed: Vec<_> = after.iter().filter(|s| s.flags & MAG_FRESH == 0).collect();
    assert_eq!(failed.len(), 1);
    assert_eq!(failed[0].mag, [0; 3]);
    assert_eq!(failed[0].accel[2], 2048, "IMU data of that sample intact");
    assert_eq!(r.sched.counters().i2c_errors, 1);
    assert_eq!(r.sched.present_mask(), 1);
}

#[test]
fn mpu9255_is_a_sensor_and_mpu6500_is_not() {
    let mut r: DefaultRig<4> = rig(
        |mut b| {
            b = b.mux(0x70).imu(0x70, 0, 0x68).imu(0x70, 1, 0x68);
            b.imus[0].who_am_i = 0x73; // MPU-9255
            b.imus[1].who_am_i = 0x70; // MPU-6500: no magnetometer, not supported
            for imu in &mut b.imus {
                imu.power_on();
            }
            b
        },
        config(),
    );
    r.run_until(300_000);
    let found: Vec<_> = r.sched.sensors().iter().map(|s| s.mux_channel).collect();
    assert_eq!(found, vec![0]);
    assert_eq!(r.sched.present_mask(), 1);
}

#[test]
fn sensor_failing_bring_up_is_retried_until_it_works() {
    let mut r: DefaultRig<2> = rig(
        |b| b.mux(0x70).imu(0x70, 0, 0x68).imu(0x70, 1, 0x68),
        config(),
    );
    // Discovery: WHO_AM_I and H_RESET succeed; then the first configuration write fails.
    r.sched.poll(&mut r.sink);
    r.bus().imu_at(0x70, 1, 0x68).nack_next = 1;
    r.run_until(300_000);
    assert!(matches!(
        r.sched.sensor_state(1),
        Some(SensorState::Lost { .. })
    ));
    assert_eq!(r.sched.counters().i2c_errors, 1);
    // The first hello does not wait for it (it is not initialising any more).
    assert_eq!(r.sink.hellos().len(), 1);
    // Re-probed 500 ms later, reset, configured: sampled from then on.
    r.run_until(1_000_000);
    assert_eq!(r.sched.present_mask(), 0b11);
    assert_eq!(r.bus().imu_at(0x70, 1, 0x68).regs[0x1B], 0x18);
    // It was never reported present, so neither lost nor recovered.
    assert!(
        r.sink
            .statuses()
            .iter()
            .all(|s| s.event == StatusEvent::Periodic)
    );
    // Active from about 730 ms: failed configure at ~100 ms, probe +500 ms, reset +100 ms,
    // two magnetometer steps of 10 ms.
    let n1 = samples_of(&r.sink.samples(), 1).len();
    assert!((20..=30).contains(&n1), "{n1} samples");
}
