//! Offline recordings: four sensors on the arm in the `angles` input format of BRIEF.md,
//! single sensors in the `fuse` format, and the ground truth beside them.

use crate::arm::Arm;
use crate::exercise::{Exercise, ExerciseTruth, Trajectory};
use crate::imu::{
    Environment, ErrorModel, ErrorState, SensorErrors, accel_bandwidth_hz, dlpf_delay_s,
    gyro_bandwidth_hz, quantize_accel, quantize_gyro, quantize_mag, raw_inertial_to_si,
    raw_mag_to_ut,
};
use crate::kinematics::{Joint, JointAngles, Segment, Side};
use crate::rng::SimRng;
use nalgebra::{UnitQuaternion, Vector3};
use std::io::{self, Write};

/// What to record. Build with [`RecordConfig::new`] and adjust the public fields.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordConfig {
    pub exercise: Exercise,
    /// Exercises that follow `exercise` in the same recording (a session; with a
    /// `duration_s` the list repeats while whole blocks fit). Empty by default.
    pub more_exercises: Vec<Exercise>,
    pub side: Side,
    /// Seeds everything: facing direction, mounts, sensor errors, noise, natural variation.
    pub seed: u64,
    /// Sample rate of the accelerometer/gyro rows (Hz). Rows of the four segments share t.
    pub rate_hz: f64,
    /// None: as many as fit in `duration_s`, or 5 when no duration is given.
    pub repetitions: Option<u32>,
    /// None: calibration prefix + repetitions + 1 s rest.
    pub duration_s: Option<f64>,
    pub errors: ErrorModel,
    pub environment: Environment,
    /// Register configuration the values are quantised with.
    pub gyro_full_scale_dps: u16,
    pub accel_full_scale_g: u8,
    /// MPU-9250 DLPF_CFG and A_DLPF_CFG (sets the noise bandwidth; the filter's delay is
    /// not modelled).
    pub dlpf_cfg: u8,
    /// AK8963 continuous mode: 100 (mode 2) or 8 (mode 1) Hz.
    pub mag_rate_hz: u8,
    /// A trunk compensation in every repetition (None: the trunk only sways).
    pub trunk_lean: Option<crate::exercise::TrunkLean>,
}

impl RecordConfig {
    /// Defaults (those of the firmware's `Config::new`): 100 Hz, +-2000 dps, +-16 g,
    /// DLPF 3 (41 Hz gyro / 44.8 Hz accel), magnetometer at 100 Hz; datasheet errors;
    /// 48 uT field with 60 deg dip.
    pub fn new(exercise: Exercise, side: Side, seed: u64) -> Self {
        Self {
            exercise,
            more_exercises: Vec::new(),
            side,
            seed,
            rate_hz: 100.0,
            repetitions: None,
            duration_s: None,
            errors: ErrorModel::mpu9250(),
            environment: Environment::default(),
            gyro_full_scale_dps: 2000,
            accel_full_scale_g: 16,
            dlpf_cfg: 3,
            mag_rate_hz: 100,
            trunk_lean: None,
        }
    }
}

/// One sensor's reading in the recording: scaled to SI but not calibrated.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reading {
    /// rad/s, MPU-9250 axes.
    pub gyro_rad_s: Vector3<f64>,
    /// m/s^2, MPU-9250 axes.
    pub accel_mps2: Vector3<f64>,
    /// uT on the MPU-9250 axes (AK8963 axes swapped and ASA applied); None when the
    /// magnetometer had no new reading since the previous row.
    pub mag_ut: Option<Vector3<f64>>,
}

/// Ground truth at one instant.
#[derive(Debug, Clone, PartialEq)]
pub struct Truth {
    pub t_s: f64,
    /// The seven clinical angles (degrees, BRIEF.md signs).
    pub angles: JointAngles,
    /// Anatomical segment orientations in the world, [thorax, upper arm, forearm, hand].
    pub q_w_segment: [UnitQuaternion<f64>; 4],
    /// Sensor orientations in the world (q_W,S: sensor frame -> world).
    pub q_w_sensor: [UnitQuaternion<f64>; 4],
}

/// A four-sensor recording with its ground truth.
#[derive(Debug, Clone)]
pub struct Recording {
    pub config: RecordConfig,
    pub arm: Arm,
    /// Per sensor (thorax, upper arm, forearm, hand): the errors drawn for it.
    pub sensor_errors: Vec<SensorErrors>,
    pub t_s: Vec<f64>,
    /// `readings[i][segment index]` at `t_s[i]`.
    pub readings: Vec<[Reading; 4]>,
    /// `truth[i]` at `t_s[i]`.
    pub truth: Vec<Truth>,
    /// The (first) exercise's repetitions.
    pub exercise: ExerciseTruth,
    /// Every exercise block of a session, in order (one entry for a single exercise).
    pub exercises: Vec<ExerciseTruth>,
}

/// A single-sensor recording (`fuse` input) with its orientation truth.
#[derive(Debug, Clone)]
pub struct SingleRecording {
    pub segment: Segment,
    pub t_s: Vec<f64>,
    pub readings: Vec<Reading>,
    /// q_W,S at `t_s[i]`.
    pub truth_q: Vec<UnitQuaternion<f64>>,
    pub sensor_errors: SensorErrors,
}

/// Stream of random numbers for sensor k's errors and noise.
pub(crate) fn sensor_streams(k: usize) -> (u64, u64) {
    (0x6572_7230 + 2 * k as u64, 0x6e6f_6930 + 2 * k as u64)
}

/// Generate a recording in memory.
pub fn record(config: &RecordConfig) -> Recording {
    let cfg = config.clone();
    let mut exercises = vec![cfg.exercise];
    exercises.extend_from_slice(&cfg.more_exercises);
    let mut trajectory = Trajectory::session(&exercises, cfg.seed, cfg.repetitions, cfg.duration_s);
    if let Some(lean) = cfg.trunk_lean {
        trajectory = trajectory.with_trunk_lean(lean);
    }
    let arm = Arm::with_trajectory(trajectory, cfg.side, cfg.seed, 4);
    let env = &cfg.environment;
    let duration = arm.trajectory.duration_s();
    let mut states: Vec<ErrorState> = (0..4)
        .map(|k| {
            let (draw, noise) = sensor_streams(k);
            let errors = cfg.errors.draw(&mut SimRng::new(cfg.seed, draw));
            ErrorState::new(errors, cfg.seed, noise)
        })
        .collect();
    let sensor_errors = states.iter().map(|s| s.errors.clone()).collect();
    let gyro_bw = gyro_bandwidth_hz(cfg.dlpf_cfg, 0);
    let accel_bw = accel_bandwidth_hz(cfg.dlpf_cfg, false);
    let mag_period_us: i64 = if cfg.mag_rate_hz == 8 {
        125_000
    } else {
        10_000
    };
    let mut phase_rng = SimRng::new(cfg.seed, 0x7068_6173);
    let mag_phase_us: Vec<i64> = (0..4)
        .map(|_| (phase_rng.uniform() * mag_period_us as f64) as i64)
        .collect();
    let n = (duration * cfg.rate_hz).floor() as usize + 1;
    let mut t_s = Vec::with_capacity(n);
    let mut readings = Vec::with_capacity(n);
    let mut truth = Vec::with_capacity(n);
    let mut last_mag_tick: [Option<i64>; 4] = [None; 4];
    for i in 0..n {
        let t_us = (i as f64 * 1e6 / cfg.rate_hz).round() as i64;
        let t = t_us as f64 * 1e-6;
        let pose = arm.pose(t);
        let mut row = [Reading {
            gyro_rad_s: Vector3::zeros(),
            accel_mps2: Vector3::zeros(),
            mag_ut: None,
        }; 4];
        let mut q_w_sensor = [UnitQuaternion::identity(); 4];
        for k in 0..4 {
            let (gyro_rad_s, specific_force_mps2) = if cfg.errors.dlpf_group_delay {
                let g = arm.ideal_imu(t - dlpf_delay_s(gyro_bw), k, env);
                let a = arm.ideal_imu(t - dlpf_delay_s(accel_bw), k, env);
                (g.gyro_rad_s, a.specific_force_mps2)
            } else {
                let i = arm.ideal_imu(t, k, env);
                (i.gyro_rad_s, i.specific_force_mps2)
            };
            let (g_dps, a_g) =
                states[k].inertial(t, &gyro_rad_s, &specific_force_mps2, gyro_bw, accel_bw);
            let (g, a) = raw_inertial_to_si(
                quantize_gyro(&g_dps, cfg.gyro_full_scale_dps),
                quantize_accel(&a_g, cfg.accel_full_scale_g),
                cfg.gyro_full_scale_dps,
                cfg.accel_full_scale_g,
            );
            // The AK8963 measures on its own clock: a row carries a field when a
            // measurement completed since the previous row.
            let phase = mag_phase_us[k];
            let tick = if t_us >= phase {
                Some(phase + (t_us - phase) / mag_period_us * mag_period_us)
            } else {
                None
            };
            let mag_ut = match tick {
                Some(tk) if Some(tk) != last_mag_tick[k] => {
                    last_mag_tick[k] = Some(tk);
                    let tm = tk as f64 * 1e-6;
                    let field = arm.ideal_imu(tm, k, env).mag_ut;
                    let measured = states[k].magnetic(&field);
                    let asa = states[k].errors.mag_asa;
                    let (raw, _) = quantize_mag(&measured, asa, true);
                    Some(raw_mag_to_ut(raw, asa, true))
                }
                _ => None,
            };
            row[k] = Reading {
                gyro_rad_s: g,
                accel_mps2: a,
                mag_ut,
            };
            q_w_sensor[k] = arm.sensor_orientation(t, k);
        }
        t_s.push(t);
        readings.push(row);
        truth.push(Truth {
            t_s: t,
            angles: pose.angles,
            q_w_segment: pose.q_w_seg,
            q_w_sensor,
        });
    }
    let exercise = arm.trajectory.truth().clone();
    let exercises = arm.trajectory.truths().to_vec();
    Recording {
        config: cfg,
        arm,
        sensor_errors,
        t_s,
        readings,
        truth,
        exercise,
        exercises,
    }
}

fn q_cells(q: &UnitQuaternion<f64>) -> [f64; 4] {
    let c = q.quaternion();
    let s = if c.w < 0.0 { -1.0 } else { 1.0 };
    [s * c.w, s * c.i, s * c.j, s * c.k]
}

fn write_reading<W: Write>(w: &mut W, r: &Reading) -> io::Result<()> {
    let (g, a) = (r.gyro_rad_s, r.accel_mps2);
    write!(
        w,
        ",{:.6},{:.6},{:.6},{:.5},{:.5},{:.5}",
        g.x, g.y, g.z, a.x, a.y, a.z
    )?;
    match r.mag_ut {
        Some(m) => writeln!(w, ",{:.3},{:.3},{:.3}", m.x, m.y, m.z),
        None => writeln!(w, ",,,"),
    }
}

/// Header of the `angles` input CSV.
pub const ANGLES_INPUT_HEADER: &str = "t,segment,gx,gy,gz,ax,ay,az,mx,my,mz";
/// Header of the `fuse` input CSV.
pub const FUSE_INPUT_HEADER: &str = "t,gx,gy,gz,ax,ay,az,mx,my,mz";

impl Recording {
    /// `t,segment,gx,gy,gz,ax,ay,az,mx,my,mz`: four rows per t (thorax, upper_arm,
    /// forearm, hand), gyro rad/s, accel m/s^2, mag uT (empty when not fresh).
    pub fn write_csv<W: Write>(&self, mut w: W) -> io::Result<()> {
        writeln!(w, "{ANGLES_INPUT_HEADER}")?;
        for (t, row) in self.t_s.iter().zip(&self.readings) {
            for seg in Segment::ALL {
                write!(w, "{t:.6},{}", seg.name())?;
                write_reading(&mut w, &row[seg.index()])?;
            }
        }
        Ok(())
    }

    /// Header of [`Recording::write_truth_csv`].
    pub fn truth_header() -> String {
        let mut h = String::from("t");
        for j in Joint::ALL.map(Joint::name) {
            h.push(',');
            h.push_str(j);
        }
        for suffix in ["", "_sensor"] {
            for seg in Segment::ALL {
                for c in ["qw", "qx", "qy", "qz"] {
                    h.push_str(&format!(",{}{suffix}_{c}", seg.name()));
                }
            }
        }
        h
    }

    /// One row per t: the seven joint angles (deg), then each segment's orientation
    /// (`thorax_qw..hand_qz`), then each sensor's (`thorax_sensor_qw..hand_sensor_qz`),
    /// world frame, scalar first, w >= 0.
    pub fn write_truth_csv<W: Write>(&self, mut w: W) -> io::Result<()> {
        writeln!(w, "{}", Self::truth_header())?;
        for tr in &self.truth {
            write!(w, "{:.6}", tr.t_s)?;
            for a in tr.angles.deg {
                write!(w, ",{a:.4}")?;
            }
            for q in tr.q_w_segment.iter().chain(&tr.q_w_sensor) {
                for c in q_cells(q) {
                    write!(w, ",{c:.7}")?;
                }
            }
            writeln!(w)?;
        }
        Ok(())
    }

    /// The recording as an `angles` input CSV string.
    pub fn to_csv(&self) -> String {
        let mut buf = Vec::new();
        // Writing to a Vec cannot fail.
        let _ = self.write_csv(&mut buf);
        String::from_utf8_lossy(&buf).into_owned()
    }

    /// The truth CSV as a string.
    pub fn truth_csv(&self) -> String {
        let mut buf = Vec::new();
        let _ = self.write_truth_csv(&mut buf);
        String::from_utf8_lossy(&buf).into_owned()
    }

    /// The sensor on one segment alone, as a `fuse` recording.
    pub fn single(&self, segment: Segment) -> SingleRecording {
        let k = segment.index();
        SingleRecording {
            segment,
            t_s: self.t_s.clone(),
            readings: self.readings.iter().map(|r| r[k]).collect(),
            truth_q: self.truth.iter().map(|t| t.q_w_sensor[k]).collect(),
            sensor_errors: self.sensor_errors[k].clone(),
        }
    }
}

impl SingleRecording {
    /// `t,gx,gy,gz,ax,ay,az,mx,my,mz` (the `fuse` input format).
    pub fn write_csv<W: Write>(&self, mut w: W) -> io::Result<()> {
        writeln!(w, "{FUSE_INPUT_HEADER}")?;
        for (t, r) in self.t_s.iter().zip(&self.readings) {
            write!(w, "{t:.6}")?;
            write_reading(&mut w, r)?;
        }
        Ok(())
    }

    /// `t,qw,qx,qy,qz`: the true sensor orientation (sensor -> world), w >= 0.
    pub fn write_truth_csv<W: Write>(&self, mut w: W) -> io::Result<()> {
        writeln!(w, "t,qw,qx,qy,qz")?;
        for (t, q) in self.t_s.iter().zip(&self.truth_q) {
            let [a, b, c, d] = q_cells(q);
            writeln!(w, "{t:.6},{a:.7},{b:.7},{c:.7},{d:.7}")?;
        }
        Ok(())
    }

    pub fn to_csv(&self) -> String {
        let mut buf = Vec::new();
        let _ = self.write_csv(&mut buf);
        String::from_utf8_lossy(&buf).into_owned()
    }

    pub fn truth_csv(&self) -> String {
        let mut buf = Vec::new();
        let _ = self.write_truth_csv(&mut buf);
        String::from_utf8_lossy(&buf).into_owned()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recording_has_the_angles_layout_and_truth_per_row() {
        let mut cfg = RecordConfig::new(Exercise::ShoulderFlexion, Side::Right, 1);
        cfg.repetitions = Some(1);
        let rec = record(&cfg);
        let csv = rec.to_csv();
        let mut lines = csv.lines();
        assert_eq!(lines.next(), Some(ANGLES_INPUT_HEADER));
        let rows: Vec<&str> = lines.collect();
        assert_eq!(rows.len(), 4 * rec.t_s.len());
        assert!(rows[0].starts_with("0.000000,thorax,"));
        assert!(rows[3].starts_with("0.000000,hand,"));
        assert_eq!(rows[0].split(',').count(), 11);
        let truth = rec.truth_csv();
        assert_eq!(truth.lines().count(), rec.t_s.len() + 1);
        assert_eq!(
            truth.lines().next().map(|h| h.split(',').count()),
            Some(1 + 7 + 32)
        );
        // 1 repetition: 8 s prefix + 5.3 s + 1 s rest at 100 Hz.
        assert_eq!(rec.t_s.len(), 1431);
    }

    #[test]
    fn at_100_hz_every_row_has_a_fresh_magnetometer_reading() {
        let mut cfg = RecordConfig::new(Exercise::Still, Side::Left, 2);
        cfg.duration_s = Some(3.0);
        let rec = record(&cfg);
        let fresh = rec
            .readings
            .iter()
            .filter(|r| r[0].mag_ut.is_some())
            .count();
        // The first row may precede the magnetometer's first measurement.
        assert!(fresh >= rec.t_s.len() - 1, "{fresh} of {}", rec.t_s.len());
        cfg.rate_hz = 200.0;
        let rec = record(&cfg);
        let fresh = rec
            .readings
            .iter()
            .filter(|r| r[1].mag_ut.is_some())
            .count();
        assert!((fresh as i64 - 300).abs() <= 1, "{fresh}");
    }

    #[test]
    fn still_recording_reads_gravity_and_the_field_through_the_errors() {
        let mut cfg = RecordConfig::new(Exercise::Still, Side::Right, 3);
        cfg.duration_s = Some(2.0);
        cfg.errors = ErrorModel::ideal();
        let rec = record(&cfg);
        for (row, tr) in rec.readings.iter().zip(&rec.truth).skip(1) {
            for k in 0..4 {
                let up = tr.q_w_sensor[k] * row[k].accel_mps2;
                assert!((up - Vector3::new(0.0, 0.0, 9.81)).norm() < 0.06, "{up}");
                let m = tr.q_w_sensor[k] * row[k].mag_ut.unwrap_or_default();
                // Quantisation 0.15 uT x ASA factor <= 1.28, plus 10 ms of sway.
                assert!(
                    (m - rec.config.environment.earth_field_ut()).norm() < 0.4,
                    "{m}"
                );
            }
        }
    }

    #[test]
    fn single_sensor_truth_matches_the_four_sensor_truth() {
        let mut cfg = RecordConfig::new(Exercise::Drink, Side::Right, 4);
        cfg.duration_s = Some(9.0);
        let rec = record(&cfg);
        let s = rec.single(Segment::Forearm);
        assert_eq!(s.truth_q[500], rec.truth[500].q_w_sensor[2]);
        let csv = s.to_csv();
        assert!(csv.starts_with(FUSE_INPUT_HEADER));
        assert!(s.truth_csv().starts_with("t,qw,qx,qy,qz\n"));
    }

    #[test]
    fn dlpf_group_delay_shifts_the_gyro_by_the_datasheet_delay() {
        // With the delay the gyro at t equals the undelayed gyro at t - 5.9 ms (41 Hz).
        let mut cfg = RecordConfig::new(Exercise::ElbowFlexion, Side::Right, 6);
        cfg.repetitions = Some(1);
        cfg.errors = ErrorModel::ideal();
        cfg.rate_hz = 1000.0 / 5.9;
        let plain = record(&cfg);
        cfg.errors.dlpf_group_delay = true;
        let delayed = record(&cfg);
        let lsb = (1.0f64 / 16.4).to_radians();
        let mut moving = 0;
        for i in 1..plain.t_s.len() {
            let a = delayed.readings[i][2].gyro_rad_s;
            let b = plain.readings[i - 1][2].gyro_rad_s;
            assert!((a - b).amax() <= lsb * 1.01 + 2e-4, "{i}: {a} vs {b}");
            if b.norm() > 0.5 {
                moving += 1;
            }
        }
        assert!(moving > 50, "{moving}");
    }

    #[test]
    fn same_seed_same_recording_other_seed_other_mounts() {
        let mut cfg = RecordConfig::new(Exercise::Reach, Side::Right, 10);
        cfg.duration_s = Some(1.0);
        let a = record(&cfg).to_csv();
        let b = record(&cfg).to_csv();
        assert_eq!(a, b);
        cfg.seed = 11;
        assert_ne!(a, record(&cfg).to_csv());
    }
}
