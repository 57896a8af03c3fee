//! What the simulated chips measure: the arm's true kinematics through each sensor's
//! error model, with an optional log of every value handed to a chip (for tests that check
//! decoded samples against the physics).

use crate::arm::Arm;
use crate::chips::{InertialSignal, SensorSignals};
use crate::imu::{Environment, ErrorModel, ErrorState, SensorErrors, dlpf_delay_s};
use crate::record::sensor_streams;
use crate::rng::SimRng;
use nalgebra::Vector3;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

/// One value handed to a chip.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Physical {
    Inertial(InertialSignal),
    /// uT, MPU-9250 axes.
    Mag(Vector3<f64>),
}

/// A logged measurement: sensor index, virtual time of the sample (us), value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhysicalRecord {
    pub sensor: usize,
    pub t_us: u64,
    pub value: Physical,
}

/// Shared log of measurements (enabled by the board's `log_physical`).
pub type PhysicalLog = Arc<Mutex<Vec<PhysicalRecord>>>;

/// Upper bound of the log, so a forgotten flag cannot eat the memory (about 10 min of 8
/// sensors at 100 Hz is 1 M entries).
pub const PHYSICAL_LOG_MAX: usize = 4_000_000;

/// The arm and its sensors as a [`SensorSignals`] source.
pub struct ArmSignals {
    pub arm: Arm,
    pub env: Environment,
    states: Vec<ErrorState>,
    log: Option<PhysicalLog>,
    dlpf_group_delay: bool,
    motion_origin_us: Arc<AtomicU64>,
    /// Die temperature drift: warms from 28 towards 33 deg C over minutes.
    temp_rng: SimRng,
}

impl ArmSignals {
    /// Errors for each sensor are drawn exactly as [`crate::record()`] draws them, so a board
    /// and a recording with the same seed share sensors 0-3.
    pub fn new(
        arm: Arm,
        env: Environment,
        errors: &ErrorModel,
        seed: u64,
        log: Option<PhysicalLog>,
    ) -> Self {
        let states = (0..arm.mounts.len())
            .map(|k| {
                let (draw, noise) = sensor_streams(k);
                let e = errors.draw(&mut SimRng::new(seed, draw));
                ErrorState::new(e, seed, noise)
            })
            .collect();
        Self {
            arm,
            env,
            states,
            log,
            dlpf_group_delay: errors.dlpf_group_delay,
            motion_origin_us: Arc::new(AtomicU64::new(0)),
            temp_rng: SimRng::new(seed, 0x7465_6d70),
        }
    }

    pub fn sensor_errors(&self) -> Vec<SensorErrors> {
        self.states.iter().map(|s| s.errors.clone()).collect()
    }

    /// Shares the motion's time origin (virtual us at which the motion's t = 0): a board
    /// can restart the motion or delay it. Before the origin the patient stands in the
    /// calibration pose (the trajectory at negative times).
    pub fn set_motion_origin(&mut self, origin_us: Arc<AtomicU64>) {
        self.motion_origin_us = origin_us;
    }

    fn motion_t(&self, t_us: u64) -> f64 {
        let origin = self.motion_origin_us.load(Ordering::SeqCst);
        (t_us as f64 - origin as f64) * 1e-6
    }

    fn push(&self, rec: PhysicalRecord) {
        if let Some(log) = &self.log {
            let mut l = log.lock().unwrap_or_else(|e| e.into_inner());
            if l.len() < PHYSICAL_LOG_MAX {
                l.push(rec);
            }
        }
    }
}

impl SensorSignals for ArmSignals {
    fn inertial(
        &mut self,
        sensor: usize,
        t_us: u64,
        gyro_bw_hz: f64,
        accel_bw_hz: f64,
    ) -> InertialSignal {
        let t = t_us as f64 * 1e-6;
        let tm = self.motion_t(t_us);
        let k = sensor.min(self.arm.mounts.len().saturating_sub(1));
        let (gyro_rad_s, specific_force_mps2) = if self.dlpf_group_delay {
            let g = self
                .arm
                .ideal_imu(tm - dlpf_delay_s(gyro_bw_hz), k, &self.env);
            let a = self
                .arm
                .ideal_imu(tm - dlpf_delay_s(accel_bw_hz), k, &self.env);
            (g.gyro_rad_s, a.specific_force_mps2)
        } else {
            let i = self.arm.ideal_imu(tm, k, &self.env);
            (i.gyro_rad_s, i.specific_force_mps2)
        };
        let (gyro_dps, accel_g) = match self.states.get_mut(k) {
            Some(st) => st.inertial(
                t,
                &gyro_rad_s,
                &specific_force_mps2,
                gyro_bw_hz,
                accel_bw_hz,
            ),
            None => (Vector3::zeros(), Vector3::zeros()),
        };
        let temperature_c = 33.0 - 5.0 * (-t / 300.0).exp() + 0.02 * self.temp_rng.normal();
        let s = InertialSignal {
            gyro_dps,
            accel_g,
            temperature_c,
        };
        self.push(PhysicalRecord {
            sensor,
            t_us,
            value: Physical::Inertial(s),
        });
        s
    }

    fn magnetic(&mut self, sensor: usize, t_us: u64) -> Vector3<f64> {
        let tm = self.motion_t(t_us);
        let k = sensor.min(self.arm.mounts.len().saturating_sub(1));
        let ideal = self.arm.ideal_imu(tm, k, &self.env);
        let m = match self.states.get_mut(k) {
            Some(st) => st.magnetic(&ideal.mag_ut),
            None => Vector3::zeros(),
        };
        self.push(PhysicalRecord {
            sensor,
            t_us,
            value: Physical::Mag(m),
        });
        m
    }
}
