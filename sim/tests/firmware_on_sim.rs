//! The firmware's drivers and scheduler (unchanged) against the register models.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use nalgebra::Vector3;
use std::sync::{Arc, Mutex};
use telearm_firmware::{AccelRange, GyroRange, ImuConfig};
use telearm_firmware::{
    Ak8963, BoardKind, Config, FrameSink, MagRate, MicrosClock, Mpu9250, Scheduler,
};
use telearm_protocol::{Decoder, Frame, StatusEvent};
use telearm_sim::arm::Arm;
use telearm_sim::bus::{Fault, SimBus, SimClock};
use telearm_sim::chips::{ConstantSignals, InertialSignal};
use telearm_sim::imu::{Environment, ErrorModel, raw_mag_to_ut};
use telearm_sim::signals::{ArmSignals, Physical};
use telearm_sim::{Exercise, Side};

/// DelayNs on virtual time.
struct VirtualDelay(SimClock);
impl embedded_hal::delay::DelayNs for VirtualDelay {
    fn delay_ns(&mut self, ns: u32) {
        self.0.advance_by(u64::from(ns).div_ceil(1000));
    }
}

struct Clock(SimClock);
impl MicrosClock for Clock {
    fn now_us(&mut self) -> u32 {
        self.0.now_us() as u32
    }
}

#[derive(Default, Clone)]
struct VecSink(Arc<Mutex<Vec<u8>>>);
impl FrameSink for VecSink {
    fn send(&mut self, frame: &[u8]) -> bool {
        self.0.lock().unwrap().extend_from_slice(frame);
        true
    }
}

#[test]
fn drivers_initialise_the_models_and_read_values_back_within_quantisation() {
    let clock = SimClock::new();
    let signals = ConstantSignals {
        inertial: InertialSignal {
            gyro_dps: Vector3::new(12.5, -40.25, 100.0),
            accel_g: Vector3::new(0.25, -0.5, 0.9),
            temperature_c: 30.0,
        },
        mag_ut: Vector3::new(20.0, -15.0, -40.0),
    };
    let asa = [176, 181, 165];
    let mut bus = SimBus::board(clock.clone(), Box::new(signals), &[asa]);
    let mut delay = VirtualDelay(clock.clone());
    telearm_firmware::Tca9548a::new(&mut bus, 0x70)
        .select(0)
        .unwrap();
    let cfg = ImuConfig {
        gyro_range: GyroRange::Dps500,
        accel_range: AccelRange::G4,
        ..ImuConfig::default()
    };
    Mpu9250::new(&mut bus, 0x68).init(&mut delay, &cfg).unwrap();
    bus.with_state(|s| {
        assert_eq!(s.sensors[0].mpu.gyro_full_scale_dps(), 500);
        assert_eq!(s.sensors[0].mpu.accel_full_scale_g(), 4);
        assert_eq!(s.sensors[0].mpu.output_rate_hz(), 100.0);
        assert!(s.sensors[0].mpu.bypass_active());
    });
    let got_asa = Ak8963::new(&mut bus)
        .init(&mut delay, MagRate::Hz100)
        .unwrap();
    assert_eq!(got_asa, asa);
    clock.advance_by(20_000);
    let m = Mpu9250::new(&mut bus, 0x68).read_motion().unwrap();
    for i in 0..3 {
        let g = f64::from(m.gyro[i]) / 65.5;
        assert!(
            (g - signals.inertial.gyro_dps[i]).abs() <= 0.5 / 65.5 + 1e-12,
            "{i}: {g}"
        );
        let a = f64::from(m.accel[i]) / 8192.0;
        assert!(
            (a - signals.inertial.accel_g[i]).abs() <= 0.5 / 8192.0 + 1e-12,
            "{i}: {a}"
        );
    }
    assert!((f64::from(m.temp) / 333.87 + 21.0 - 30.0).abs() < 0.01);
    let r = Ak8963::new(&mut bus).read().unwrap();
    assert!(r.data_ready && !r.overflow);
    let back = raw_mag_to_ut(r.raw, asa, true);
    assert!(
        (back - signals.mag_ut).norm() < 0.5 * 0.15 * 1.3 * 3f64.sqrt(),
        "{back}"
    );
    // The AK8963 axes differ: raw x carries MPU y (-15 uT), raw z carries -MPU z (+40 uT).
    assert!(r.raw[0] < 0 && r.raw[2] > 0, "{:?}", r.raw);
    // Read again at once: no new data yet.
    let r = Ak8963::new(&mut bus).read().unwrap();
    assert!(!r.data_ready);
}

/// Runs the scheduler on a bus for `until_us` of virtual time; returns decoded frames.
fn run(
    sched: &mut Scheduler<SimBus, Clock, 8>,
    clock: &SimClock,
    sink: &mut VecSink,
    until_us: u64,
    mut each: impl FnMut(u64),
) {
    while clock.now_us() < until_us {
        let next = sched.poll(sink);
        let now = clock.now_us() as u32;
        let wait = next.wrapping_sub(now) as i32;
        if wait > 0 {
            clock.advance_by(wait as u64);
        } else {
            clock.advance_by(1);
        }
        each(clock.now_us());
    }
}

fn decode(bytes: &[u8]) -> Vec<Frame> {
    let mut d = Decoder::new();
    let mut out = Vec::new();
    d.push(bytes, |f| out.push(f.unwrap()));
    out
}

#[test]
fn scheduler_reports_a_vanished_sensor_and_its_return_while_the_others_stream() {
    let clock = SimClock::new();
    let arm = Arm::new(Exercise::ElbowFlexion, Side::Right, 5, 4, None, Some(10.0));
    let signals = ArmSignals::new(arm, Environment::default(), &ErrorModel::mpu9250(), 5, None);
    let asa: Vec<[u8; 3]> = signals.sensor_errors().iter().map(|e| e.mag_asa).collect();
    let bus = SimBus::board(clock.clone(), Box::new(signals), &asa);
    bus.schedule(1_000_000, Fault::Unplug { sensor: 2 });
    bus.schedule(2_000_000, Fault::Replug { sensor: 2 });
    let mut sink = VecSink::default();
    let mut sched: Scheduler<SimBus, Clock, 8> = Scheduler::new(
        bus.clone(),
        Clock(clock.clone()),
        Config::new(BoardKind::Simulator, 7),
    )
    .unwrap();
    run(&mut sched, &clock, &mut sink, 3_500_000, |_| {});
    let frames = decode(&sink.0.lock().unwrap());
    let mut lost_at = None;
    let mut recovered_at = None;
    let mut per_sensor_in_gap = [0usize; 4];
    let mut last_seq = None;
    for f in &frames {
        match f {
            Frame::Status(s) if s.event == StatusEvent::SensorLost => {
                assert_eq!(s.sensor_index, 2);
                lost_at.get_or_insert(s.t_us);
                assert_eq!(s.present_mask & 0b0100, 0);
            }
            Frame::Status(s) if s.event == StatusEvent::SensorRecovered => {
                assert_eq!(s.sensor_index, 2);
                recovered_at.get_or_insert(s.t_us);
                assert_eq!(s.present_mask, 0b1111);
            }
            Frame::Sample(s) => {
                if let Some(prev) = last_seq {
                    assert_eq!(s.seq, prev + 1, "no gap in sequence numbers");
                }
                last_seq = Some(s.seq);
                if (1_100_000..1_900_000).contains(&s.t_us) {
                    per_sensor_in_gap[usize::from(s.sensor_index)] += 1;
                }
            }
            _ => {}
        }
    }
    let lost_at = lost_at.expect("a SensorLost status");
    let recovered_at = recovered_at.expect("a SensorRecovered status");
    // Lost within 3 failed reads (30 ms) of the unplug; back within the 500 ms re-probe
    // period plus the 100 ms reset wait of the replug.
    assert!((1_000_000..1_060_000).contains(&lost_at), "{lost_at}");
    assert!(
        (2_000_000..2_700_000).contains(&recovered_at),
        "{recovered_at}"
    );
    assert_eq!(per_sensor_in_gap[2], 0);
    for k in [0, 1, 3] {
        assert!(
            (79..=81).contains(&per_sensor_in_gap[k]),
            "sensor {k}: {}",
            per_sensor_in_gap[k]
        );
    }
}

#[test]
fn flapping_sensor_and_transient_nacks_do_not_stop_the_others() {
    let clock = SimClock::new();
    let bus = SimBus::board(
        clock.clone(),
        Box::new(ConstantSignals::default()),
        &[[128; 3]; 4],
    );
    bus.schedule(
        500_000,
        Fault::Nack {
            sensor: 0,
            count: 1,
        },
    );
    bus.schedule(
        800_000,
        Fault::Flap {
            sensor: 1,
            period_us: 200_000,
            duration_us: 1_000_000,
        },
    );
    let mut sink = VecSink::default();
    let mut sched: Scheduler<SimBus, Clock, 8> = Scheduler::new(
        bus.clone(),
        Clock(clock.clone()),
        Config::new(BoardKind::Simulator, 7),
    )
    .unwrap();
    run(&mut sched, &clock, &mut sink, 2_500_000, |_| {});
    let frames = decode(&sink.0.lock().unwrap());
    let count = |k: u8, lo: u32, hi: u32| {
        frames
            .iter()
            .filter(|f| matches!(f, Frame::Sample(s) if s.sensor_index == k && (lo..hi).contains(&s.t_us)))
            .count()
    };
    // A single NACK is one I2C error, not a loss: sensor 0 misses one sample at most.
    assert!(
        count(0, 400_000, 600_000) >= 19,
        "{}",
        count(0, 400_000, 600_000)
    );
    assert!(!frames.iter().any(|f| matches!(f, Frame::Status(s) if s.event == StatusEvent::SensorLost && s.sensor_index == 0)));
    // Sensors 2 and 3 stream undisturbed through the flapping of sensor 1.
    for k in [2, 3] {
        assert_eq!(count(k, 800_000, 1_800_000), 100, "sensor {k}");
    }
    assert!(frames.iter().any(|f| matches!(f, Frame::Status(s) if s.event == StatusEvent::SensorLost && s.sensor_index == 1)));
    // After the flapping ends (1.8 s) sensor 1 is back by 2.5 s.
    assert!(
        count(1, 2_400_000, 2_500_000) >= 9,
        "{}",
        count(1, 2_400_000, 2_500_000)
    );
}

#[test]
fn arm_signals_reach_the_firmware_through_quantisation() {
    // The values the firmware reads are the logged physical values, quantised.
    let clock = SimClock::new();
    let arm = Arm::new(
        Exercise::ShoulderAbduction,
        Side::Left,
        9,
        4,
        None,
        Some(10.0),
    );
    let log = Arc::new(Mutex::new(Vec::new()));
    let signals = ArmSignals::new(
        arm,
        Environment::default(),
        &ErrorModel::mpu9250(),
        9,
        Some(log.clone()),
    );
    let asa: Vec<[u8; 3]> = signals.sensor_errors().iter().map(|e| e.mag_asa).collect();
    let bus = SimBus::board(clock.clone(), Box::new(signals), &asa);
    let mut sink = VecSink::default();
    let mut sched: Scheduler<SimBus, Clock, 8> = Scheduler::new(
        bus.clone(),
        Clock(clock.clone()),
        Config::new(BoardKind::Simulator, 7),
    )
    .unwrap();
    run(&mut sched, &clock, &mut sink, 1_000_000, |_| {});
    let frames = decode(&sink.0.lock().unwrap());
    let log = log.lock().unwrap().clone();
    let mut checked = 0;
    for f in &frames {
        let Frame::Sample(s) = f else { continue };
        let k = usize::from(s.sensor_index);
        let phys = log
            .iter()
            .rev()
            .find(|r| {
                r.sensor == k
                    && r.t_us <= u64::from(s.t_us)
                    && matches!(r.value, Physical::Inertial(_))
            })
            .unwrap();
        let Physical::Inertial(p) = phys.value else {
            unreachable!()
        };
        for i in 0..3 {
            assert!((f64::from(s.gyro[i]) / 16.4 - p.gyro_dps[i]).abs() <= 0.5 / 16.4 + 1e-9);
            assert!((f64::from(s.accel[i]) / 2048.0 - p.accel_g[i]).abs() <= 0.5 / 2048.0 + 1e-9);
        }
        checked += 1;
    }
    assert!(checked > 300, "{checked}");
}

#[test]
fn a_drifting_mpu_clock_makes_the_reader_see_a_repeated_sample_now_and_then() {
    // 1 % slow: the chip produces 99 samples while the firmware reads 100 per second, so
    // about once a second a read returns the previous sample again.
    struct Counter(u64);
    impl telearm_sim::chips::SensorSignals for Counter {
        fn inertial(&mut self, _: usize, _: u64, _: f64, _: f64) -> InertialSignal {
            self.0 += 1;
            InertialSignal {
                gyro_dps: Vector3::new(self.0 as f64 * 0.1, 0.0, 0.0),
                accel_g: Vector3::new(0.0, 0.0, 1.0),
                temperature_c: 25.0,
            }
        }
        fn magnetic(&mut self, _: usize, _: u64) -> Vector3<f64> {
            Vector3::zeros()
        }
    }
    let clock = SimClock::new();
    let bus = SimBus::board(clock.clone(), Box::new(Counter(0)), &[[128; 3]]);
    bus.set_clock_error_ppm(0, 10_000.0);
    let mut sink = VecSink::default();
    let mut sched: Scheduler<SimBus, Clock, 8> = Scheduler::new(
        bus.clone(),
        Clock(clock.clone()),
        Config::new(BoardKind::Simulator, 7),
    )
    .unwrap();
    run(&mut sched, &clock, &mut sink, 5_200_000, |_| {});
    let frames = decode(&sink.0.lock().unwrap());
    let gyro: Vec<i16> = frames
        .iter()
        .filter_map(|f| {
            if let Frame::Sample(s) = f {
                Some(s.gyro[0])
            } else {
                None
            }
        })
        .collect();
    let repeats = gyro.windows(2).filter(|w| w[0] == w[1]).count();
    let skips = gyro.windows(2).filter(|w| w[1] - w[0] > 2).count();
    // 5 s of reads at 1 % drift: 5 repeats (give or take one at the ends), no skips.
    assert!(
        (4..=6).contains(&repeats),
        "{repeats} repeats in {} samples",
        gyro.len()
    );
    assert_eq!(skips, 0);
}
