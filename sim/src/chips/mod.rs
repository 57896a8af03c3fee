//! Register-level models of the chips on the telearm board.
//!
//! Each model keeps its registers and an address pointer like the real chip and updates
//! its data registers lazily from a [`SensorSignals`] source when a transaction reaches it
//! at a (virtual) time: only the latest output sample before that time is computed.

pub mod ak8963;
pub mod mpu9250;
pub mod tca9548a;

pub use ak8963::Ak8963Model;
pub use mpu9250::Mpu9250Model;
pub use tca9548a::Tca9548aModel;

use nalgebra::Vector3;

/// Physical values the chips measure (errors included, not yet quantised).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InertialSignal {
    /// Angular rate, dps, MPU-9250 axes.
    pub gyro_dps: Vector3<f64>,
    /// Specific force, g, MPU-9250 axes.
    pub accel_g: Vector3<f64>,
    /// Die temperature, deg C.
    pub temperature_c: f64,
}

/// Source of what sensor `sensor` measures at time `t_us` (virtual microseconds since the
/// simulation started). Calls for one sensor come with non-decreasing times.
pub trait SensorSignals: Send {
    /// Gyro/accel/temperature sample, with noise for the given noise bandwidths.
    fn inertial(
        &mut self,
        sensor: usize,
        t_us: u64,
        gyro_bw_hz: f64,
        accel_bw_hz: f64,
    ) -> InertialSignal;
    /// Magnetic field in uT on the MPU-9250 axes (the AK8963 model swaps to its own).
    fn magnetic(&mut self, sensor: usize, t_us: u64) -> Vector3<f64>;
}

/// A source with constant values (register-model tests, bring-up).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConstantSignals {
    pub inertial: InertialSignal,
    pub mag_ut: Vector3<f64>,
}

impl Default for ConstantSignals {
    /// At rest, z up, in a 48 uT field with 60 deg dip, y north.
    fn default() -> Self {
        Self {
            inertial: InertialSignal {
                gyro_dps: Vector3::zeros(),
                accel_g: Vector3::new(0.0, 0.0, 1.0),
                temperature_c: 25.0,
            },
            mag_ut: Vector3::new(0.0, 24.0, -41.569_219_381_653_05),
        }
    }
}

impl SensorSignals for ConstantSignals {
    fn inertial(&mut self, _: usize, _: u64, _: f64, _: f64) -> InertialSignal {
        self.inertial
    }
    fn magnetic(&mut self, _: usize, _: u64) -> Vector3<f64> {
        self.mag_ut
    }
}

/// How a device answered one byte-level transaction.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ack {
    Ack,
    Nack,
}
