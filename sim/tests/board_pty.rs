//! End to end: the simulated board on a pseudo-terminal, read with `serialport` like a
//! real port, decoded with the protocol crate.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::HashMap;
use std::io::Read;
use std::time::{Duration, Instant};
use telearm_protocol::{Decoder, Frame, Sample, StatusEvent, sample_flags};
use telearm_sim::imu::raw_mag_to_ut;
use telearm_sim::signals::Physical;
use telearm_sim::{BoardConfig, Exercise, Pace, RunningBoard, Side, SimBoard};

/// Reads the port until the board has finished and the port stays quiet.
fn read_all(
    board: &RunningBoard,
    wall_limit: Duration,
) -> (Vec<Frame>, telearm_protocol::DecoderStats) {
    let mut port = serialport::new(board.port_path(), 115_200)
        .timeout(Duration::from_millis(100))
        .open_native()
        .expect("open the simulated board's pty");
    let mut dec = Decoder::new();
    let mut frames = Vec::new();
    let mut buf = [0u8; 8192];
    let t0 = Instant::now();
    while t0.elapsed() < wall_limit {
        // Checked before the read: once everything is written, an empty read means the
        // whole stream has been read.
        let done = board.all_written();
        match port.read(&mut buf) {
            Ok(n) if n > 0 => {
                dec.push(&buf[..n], |f| {
                    if let Ok(f) = f {
                        frames.push(f)
                    }
                });
            }
            _ if done => break,
            _ => {}
        }
    }
    (frames, *dec.stats())
}

#[test]
fn eight_sensors_at_100_hz_arrive_complete_in_order_and_match_the_physics() {
    let mut cfg = BoardConfig::new(Exercise::ShoulderFlexion, Side::Right, 21);
    cfg.sensors = 8;
    cfg.pace = Pace::AsFastAsPossible;
    cfg.stop_after_s = Some(4.0);
    cfg.log_physical = true;
    // Exercise the 32-bit wrap of the board clock inside the run.
    cfg.clock_offset_us = u32::MAX - 2_000_000;
    let board = SimBoard::spawn(cfg).unwrap();
    let wall = Instant::now();
    let (frames, stats) = read_all(&board, Duration::from_secs(60));
    let wall_s = wall.elapsed().as_secs_f64();
    let log = board.physical_log();
    let errors = board.sensor_errors().to_vec();
    // Frame timestamps map back to virtual time across the clock wrap.
    let mapped: Vec<(u32, f64)> = frames
        .iter()
        .filter_map(|f| {
            if let Frame::Sample(s) = f {
                Some(s.t_us)
            } else {
                None
            }
        })
        .step_by(500)
        .map(|t| (t, board.board_us_to_s(t)))
        .collect();
    let summary = board.stop();
    for (t_us, t_s) in mapped {
        let want = f64::from(t_us.wrapping_sub(u32::MAX - 2_000_000)) * 1e-6;
        assert!((t_s - want).abs() < 1e-9, "{t_us}: {t_s} vs {want}");
    }
    assert!(summary.error.is_none(), "{:?}", summary.error);
    assert_eq!(stats.rejected(), 0, "{stats:?}");
    // Not asserted (no timed assertions): printed for the record.
    eprintln!("4 s of virtual time for 8 sensors read in {wall_s:.2} s of wall time");

    let hello = frames
        .iter()
        .find_map(|f| {
            if let Frame::Hello(h) = f {
                Some(*h)
            } else {
                None
            }
        })
        .expect("a hello frame");
    assert_eq!(hello.sensor_count, 8);
    let samples: Vec<&Sample> = frames
        .iter()
        .filter_map(|f| {
            if let Frame::Sample(s) = f {
                Some(s)
            } else {
                None
            }
        })
        .collect();
    // No sample lost or reordered: sequence numbers count up by one.
    for w in samples.windows(2) {
        assert_eq!(w[1].seq, w[0].seq.wrapping_add(1));
    }
    assert_eq!(summary.firmware.dropped_samples, 0);
    // Every sensor streams at 100 Hz from about 0.1 s (reset wait) to 4 s.
    let mut per: HashMap<u8, Vec<&Sample>> = HashMap::new();
    for s in &samples {
        per.entry(s.sensor_index).or_default().push(s);
    }
    assert_eq!(per.len(), 8);
    for (k, v) in &per {
        assert!(
            (385..=392).contains(&v.len()),
            "sensor {k}: {} samples",
            v.len()
        );
        for w in v.windows(2) {
            // Wrapping board clock: consecutive samples 10 ms apart.
            assert_eq!(w[1].t_us.wrapping_sub(w[0].t_us), 10_000, "sensor {k}");
        }
    }
    // The latest hello carries each sensor's ASA.
    let hello = frames
        .iter()
        .rev()
        .find_map(|f| {
            if let Frame::Hello(h) = f {
                Some(*h)
            } else {
                None
            }
        })
        .unwrap();
    for (k, slot) in hello.sensors().iter().enumerate() {
        assert_eq!(slot.mag_asa, errors[k].mag_asa, "sensor {k}");
        assert_eq!((slot.mux_address, slot.mux_channel), (0x70, k as u8));
    }
    assert!(
        !frames
            .iter()
            .any(|f| matches!(f, Frame::Status(s) if s.event != StatusEvent::Periodic))
    );

    // Decoded raw values convert back to what the chips measured, within quantisation.
    let offset = u32::MAX - 2_000_000;
    let gyro_lsb = match hello.gyro_full_scale_dps {
        2000 => 16.4,
        1000 => 32.8,
        500 => 65.5,
        _ => 131.0,
    };
    let accel_lsb = 32768.0 / f64::from(hello.accel_full_scale_g);
    let mut by_sensor: HashMap<usize, Vec<(u64, Physical)>> = HashMap::new();
    for r in &log {
        by_sensor
            .entry(r.sensor)
            .or_default()
            .push((r.t_us, r.value));
    }
    let mut mag_checked = 0;
    for s in &samples {
        let k = usize::from(s.sensor_index);
        let t_virtual = u64::from(s.t_us.wrapping_sub(offset));
        let entries = &by_sensor[&k];
        let inertial = entries
            .iter()
            .rev()
            .find_map(|(t, v)| match v {
                Physical::Inertial(p) if *t <= t_virtual => Some(*p),
                _ => None,
            })
            .unwrap();
        for i in 0..3 {
            let g = f64::from(s.gyro[i]) / gyro_lsb;
            assert!(
                (g - inertial.gyro_dps[i]).abs() <= 0.5 / gyro_lsb + 1e-9,
                "gyro {k} {i}"
            );
            let a = f64::from(s.accel[i]) / accel_lsb;
            assert!(
                (a - inertial.accel_g[i]).abs() <= 0.5 / accel_lsb + 1e-9,
                "accel {k} {i}"
            );
        }
        if s.flags & sample_flags::MAG_FRESH != 0 {
            let mag = entries
                .iter()
                .rev()
                .find_map(|(t, v)| match v {
                    Physical::Mag(m) if *t <= t_virtual => Some(*m),
                    _ => None,
                })
                .unwrap();
            let asa = errors[k].mag_asa;
            let back = raw_mag_to_ut(s.mag, asa, true);
            for i in 0..3 {
                // Half an LSB of 0.15 uT, times the ASA factor of that axis (<= 1.29).
                assert!(
                    (back[i] - mag[i]).abs() <= 0.5 * 0.15 * 1.3,
                    "mag {k} {i}: {back} vs {mag}"
                );
            }
            mag_checked += 1;
        }
    }
    // At 100 Hz both, nearly every sample carries a fresh magnetometer reading.
    assert!(
        mag_checked as f64 > 0.95 * samples.len() as f64,
        "{mag_checked} of {}",
        samples.len()
    );
}

#[test]
fn unplugged_sensor_is_reported_and_garbage_is_skipped() {
    let mut cfg = BoardConfig::new(Exercise::Still, Side::Left, 3);
    // Back-pressure instead of real-time pacing: what the reader gets does not depend on
    // how fast this test process is scheduled.
    cfg.pace = Pace::AsFastAsPossible;
    cfg.stop_after_s = Some(3.0);
    let board = SimBoard::spawn(cfg).unwrap();
    board.schedule(1.0, telearm_sim::Fault::Unplug { sensor: 1 });
    board.schedule(1.8, telearm_sim::Fault::Replug { sensor: 1 });
    board.inject_garbage(500);
    let (frames, stats) = read_all(&board, Duration::from_secs(30));
    let summary = board.stop();
    assert!(summary.error.is_none());
    assert!(
        stats.rejected() >= 1,
        "the garbage burst is rejected: {stats:?}"
    );
    let lost = frames
        .iter()
        .any(|f| matches!(f, Frame::Status(s) if s.event == StatusEvent::SensorLost && s.sensor_index == 1));
    let back = frames
        .iter()
        .any(|f| matches!(f, Frame::Status(s) if s.event == StatusEvent::SensorRecovered && s.sensor_index == 1));
    assert!(lost && back, "lost {lost}, recovered {back}");
    let sensor0 = frames
        .iter()
        .filter(|f| matches!(f, Frame::Sample(s) if s.sensor_index == 0))
        .count();
    assert!(sensor0 >= 280, "sensor 0 keeps streaming: {sensor0}");
}

#[test]
fn a_slow_uart_link_drops_samples_and_the_firmware_counts_them() {
    // 8 sensors x 100 Hz x 35 bytes = 28 kB/s through a 115200-baud link (11.5 kB/s).
    let mut cfg = BoardConfig::new(Exercise::Still, Side::Right, 4);
    cfg.sensors = 8;
    cfg.pace = Pace::AsFastAsPossible;
    cfg.link_baud = Some(115_200);
    cfg.stop_after_s = Some(3.0);
    let board = SimBoard::spawn(cfg).unwrap();
    let (frames, stats) = read_all(&board, Duration::from_secs(30));
    let summary = board.stop();
    assert_eq!(stats.rejected(), 0);
    let samples: Vec<&Sample> = frames
        .iter()
        .filter_map(|f| {
            if let Frame::Sample(s) = f {
                Some(s)
            } else {
                None
            }
        })
        .collect();
    // The bytes that got through fit the link: 3 s x 11520 B/s plus the 256-byte buffer.
    assert!(
        summary.bytes_written <= 3 * 11_520 + 256 + 64,
        "{}",
        summary.bytes_written
    );
    assert!(
        summary.firmware.dropped_samples > 1000,
        "{:?}",
        summary.firmware
    );
    // Dropped samples show as gaps in the sequence numbers, never as reordering.
    let gaps: u32 = samples
        .windows(2)
        .map(|w| w[1].seq.wrapping_sub(w[0].seq) - 1)
        .sum();
    assert!(samples.windows(2).all(|w| w[1].seq > w[0].seq));
    assert!(gaps > 1000, "{gaps}");
}

#[test]
fn delayed_motion_keeps_signals_and_truth_on_one_time_axis() {
    let mut cfg = BoardConfig::new(Exercise::Still, Side::Right, 8);
    cfg.pace = Pace::AsFastAsPossible;
    cfg.errors = telearm_sim::ErrorModel::ideal();
    cfg.motion_delay_s = 2.0;
    cfg.stop_after_s = Some(8.0);
    let board = SimBoard::spawn(cfg).unwrap();
    let (frames, _) = read_all(&board, Duration::from_secs(30));
    // Top of the calibration raise (held 4.5..4.9 s of motion time): virtual 6.7 s.
    assert!((board.truth_at(6.7).angles.deg[0] - 90.0).abs() < 2.0);
    assert!(
        board.truth_at(1.0).angles.deg[0].abs() < 1.0,
        "standing still before"
    );
    let mut checked = 0;
    for f in &frames {
        let Frame::Sample(s) = f else { continue };
        let t = board.board_us_to_s(s.t_us);
        if !(6.55..6.85).contains(&t) {
            continue;
        }
        // Specific force rotated to the world with the true orientation reads +g up
        // (the raised arm is nearly still at the top).
        let a = nalgebra::Vector3::new(s.accel[0], s.accel[1], s.accel[2])
            .map(|v| f64::from(v) / 2048.0 * 9.80665);
        let up = board.sensor_orientation(t, usize::from(s.sensor_index)) * a;
        assert!(
            (up - nalgebra::Vector3::new(0.0, 0.0, 9.81)).norm() < 0.3,
            "{t}: {up}"
        );
        checked += 1;
    }
    assert!(checked >= 80, "{checked}");
    drop(board);
}

/// Reads `port` for `wall` and decodes what arrives; stops at the first read error.
fn read_for(
    port: &mut serialport::TTYPort,
    wall: Duration,
) -> (Vec<Frame>, Option<std::io::Error>) {
    let mut dec = Decoder::new();
    let mut frames = Vec::new();
    let mut buf = [0u8; 8192];
    let t0 = Instant::now();
    while t0.elapsed() < wall {
        match port.read(&mut buf) {
            Ok(n) => dec.push(&buf[..n], |f| {
                if let Ok(f) = f {
                    frames.push(f)
                }
            }),
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
            Err(e) => return (frames, Some(e)),
        }
    }
    (frames, None)
}

#[test]
fn a_pulled_cable_closes_the_port_and_a_plugged_one_comes_back_behind_the_same_link() {
    let dir = tempfile::tempdir().unwrap();
    let link = dir.path().join("telearm-board");
    let mut cfg = BoardConfig::new(Exercise::ElbowFlexion, Side::Right, 5);
    cfg.pace = Pace::RealTime;
    cfg.port_link = Some(link.clone());
    let board = SimBoard::spawn(cfg).unwrap();
    assert_eq!(board.port_path(), link.display().to_string());
    let open = || {
        serialport::new(board.port_path(), 115_200)
            .timeout(Duration::from_millis(50))
            .open_native()
    };
    let mut port = open().unwrap();
    let (before, err) = read_for(&mut port, Duration::from_millis(1500));
    assert!(err.is_none(), "{err:?}");
    let times = |frames: &[Frame]| -> Vec<u32> {
        frames
            .iter()
            .filter_map(|f| match f {
                Frame::Sample(s) if s.sensor_index == 0 => Some(s.t_us),
                _ => None,
            })
            .collect()
    };
    assert!(
        times(&before).len() > 100,
        "{} samples",
        times(&before).len()
    );

    // Pulled: the open port fails like an unplugged USB device, the link is gone.
    board.pull_cable().unwrap();
    assert!(!board.cable_plugged());
    let (_, err) = read_for(&mut port, Duration::from_secs(2));
    assert!(err.is_some(), "a read on a pulled cable must fail");
    assert!(!link.exists(), "the link outlived the cable");
    assert!(open().is_err());
    std::thread::sleep(Duration::from_millis(500));

    // Plugged back: the same path opens a new pty; a hello within its period; the
    // firmware ran on meanwhile (its clock did not restart), the pulled time is a gap.
    board.plug_cable().unwrap();
    let mut port = open().unwrap();
    let (after, err) = read_for(&mut port, Duration::from_millis(1500));
    assert!(err.is_none(), "{err:?}");
    assert!(
        after.iter().any(|f| matches!(f, Frame::Hello(_))),
        "no hello after the re-plug"
    );
    let after_t = times(&after);
    let (last_before, first_after) = (*times(&before).last().unwrap(), after_t[0]);
    let gap_s = f64::from(first_after.wrapping_sub(last_before)) * 1e-6;
    assert!(
        gap_s > 0.4,
        "gap {gap_s} s: frames of the pulled time arrived"
    );
    assert!(
        after_t
            .windows(2)
            .all(|w| w[1].wrapping_sub(w[0]) == 10_000),
        "the re-plugged stream has gaps"
    );
    let summary = board.stop();
    assert!(summary.error.is_none(), "{:?}", summary.error);
    assert!(!link.exists(), "the link outlived the board");
}
