//! telearm firmware core: `no_std`, no-alloc drivers for the TCA9548A multiplexer, the
//! MPU-9250 IMU and its AK8963 magnetometer, and the sampling [`Scheduler`] that turns a
//! bus of them into telearm serial frames. Generic over `embedded_hal::i2c::I2c` (1.0),
//! a [`MicrosClock`] and a [`FrameSink`], so the same code runs on a board and in the
//! host simulator. See `firmware/README.md` for the timing and memory budget.
//!
//! A board's main loop (the simulator's is the same with a virtual bus and clock):
//!
//! ```
//! use telearm_firmware::{BoardKind, Config, ConfigError, FrameSink, MicrosClock, Scheduler};
//!
//! fn run<I2C, C, S>(i2c: I2C, timer: C, usb: &mut S, device_id: u64) -> Result<(), ConfigError>
//! where
//!     I2C: embedded_hal::i2c::I2c,
//!     C: MicrosClock,
//!     S: FrameSink,
//! {
//!     let config = Config::new(BoardKind::Pico, device_id);
//!     let mut scheduler: Scheduler<I2C, C, 8> = Scheduler::new(i2c, timer, config)?;
//!     loop {
//!         let _next_due_us = scheduler.poll(usb);
//!     }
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
    Config, ConfigError, Counters, FIRMWARE_VERSION, FrameSink, MAX_PERIOD_US, MicrosClock, Period,
    REFUSED_RETRY_US, Scheduler, SensorState, frame_buffer_len, is_supported_rate,
};
pub use tca9548a::Tca9548a;
/// The frame types this crate emits, re-exported so a board needs no second dependency.
pub use telearm_protocol::{BoardKind, MAX_FRAME_LEN, SensorSlot};
