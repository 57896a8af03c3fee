//! telearm firmware core: `no_std`, no-alloc drivers for the TCA9548A multiplexer, the
//! MPU-9250 IMU and its AK8963 magnetometer, and the sampling [`Scheduler`] that turns a
//! bus of them into telearm serial frames. Generic over `embedded_hal::i2c::I2c` (1.0),
//! a [`MicrosClock`] and a [`FrameSink`], so the same code runs on a board and in the
//! host simulator. See `firmware/README.md` for the timing and memory budget.
//!
//! ```ignore
//! let config = Config::new(BoardKind::Pico, device_id);
//! let mut scheduler: Scheduler<_, _, 8> = Scheduler::new(i2c, timer, config)?;
//! loop {
//!     scheduler.poll(&mut usb_sink);
//! }
//! ```
#![no_std]

pub mod ak8963;
pub mod mpu9250;
mod scheduler;
pub mod tca9548a;

pub use ak8963::{Ak8963, MagRate, MagReading};
pub use mpu9250::{AccelDlpf, AccelRange, GyroDlpf, GyroRange, ImuConfig, Mpu9250, RawMotion};
pub use scheduler::{
    Config, ConfigError, Counters, FIRMWARE_VERSION, FrameSink, MAX_PERIOD_US, MicrosClock,
    REFUSED_RETRY_US, Scheduler, SensorState, frame_buffer_len, is_supported_rate,
};
pub use tca9548a::Tca9548a;
/// The frame types this crate emits, re-exported so a board needs no second dependency.
pub use telearm_protocol::{BoardKind, MAX_FRAME_LEN, SensorSlot};
