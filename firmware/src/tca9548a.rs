//! TCA9548A 1-to-8 I2C multiplexer (TI datasheet SCPS207).
//!
//! The chip has a single 8-bit control register and no register address: a one-byte write
//! sets it, a one-byte read returns it (datasheet 8.6.1). Bit n set connects downstream
//! channel n to the upstream bus; several bits may be set at once, 0 disconnects every
//! channel (the power-on state). Its address is 0x70 + (A2 A1 A0) (datasheet 8.6.2).
//!
//! Several multiplexers on one bus: every enabled channel of every multiplexer is joined to
//! the trunk, so before enabling a channel on one multiplexer the others must be written
//! 0, or two MPU-9250s at 0x68 on different multiplexers answer at once. The driver only
//! talks to one chip; [`crate::Scheduler`] keeps that invariant across chips.

use embedded_hal::i2c::I2c;

/// Lowest address (A2 = A1 = A0 = 0).
pub const BASE_ADDRESS: u8 = 0x70;
/// Highest address (A2 = A1 = A0 = 1).
pub const MAX_ADDRESS: u8 = 0x77;
/// Number of downstream channels.
pub const CHANNELS: u8 = 8;
/// Control byte that disconnects every channel (power-on state).
pub const CONTROL_NONE: u8 = 0x00;

/// Address of the multiplexer whose address pins read `a2 a1 a0` (datasheet 8.6.2).
pub const fn address_from_pins(a2: bool, a1: bool, a0: bool) -> u8 {
    BASE_ADDRESS | ((a2 as u8) << 2) | ((a1 as u8) << 1) | (a0 as u8)
}

/// Control byte that enables exactly `channel`, or `None` when the channel is out of range.
pub const fn control_for_channel(channel: u8) -> Option<u8> {
    if channel < CHANNELS {
        Some(1 << channel)
    } else {
        None
    }
}

/// Errors of the TCA9548A driver.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Error<E> {
    /// The bus transaction failed (NACK: no multiplexer at this address, or bus fault).
    I2c(E),
    /// Channel number outside 0..=7; nothing was written.
    InvalidChannel(u8),
}

impl<E: core::fmt::Debug> core::fmt::Display for Error<E> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Error::I2c(e) => write!(
                f,
                "TCA9548A bus error: {e:?} (check wiring and address pins)"
            ),
            Error::InvalidChannel(c) => write!(f, "TCA9548A channel {c} out of range 0..=7"),
        }
    }
}

impl<E: core::fmt::Debug> core::error::Error for Error<E> {}

/// One TCA9548A. `I2C` may be an owned bus or `&mut` to a shared one
/// (`embedded_hal::i2c::I2c` is implemented for `&mut T`).
#[derive(Debug)]
pub struct Tca9548a<I2C> {
    i2c: I2C,
    address: u8,
}

impl<I2C: I2c> Tca9548a<I2C> {
    /// A driver for the multiplexer at `address` (normally 0x70..=0x77). No bus traffic.
    pub fn new(i2c: I2C, address: u8) -> Self {
        Self { i2c, address }
    }

    /// Gives the bus back.
    pub fn release(self) -> I2C {
        self.i2c
    }

    /// The 7-bit address this driver talks to.
    pub fn address(&self) -> u8 {
        self.address
    }

    /// Writes the raw control byte (bit n = channel n).
    pub fn set_control(&mut self, control: u8) -> Result<(), Error<I2C::Error>> {
        self.i2c.write(self.address, &[control]).map_err(Error::I2c)
    }

    /// Enables exactly `channel` (0..=7) and disconnects the others of this chip.
    pub fn select(&mut self, channel: u8) -> Result<(), Error<I2C::Error>> {
        let control = control_for_channel(channel).ok_or(Error::InvalidChannel(channel))?;
        self.set_control(control)
    }

    /// Disconnects every channel of this chip.
    pub fn deselect(&mut self) -> Result<(), Error<I2C::Error>> {
        self.set_control(CONTROL_NONE)
    }

    /// Reads the control byte back (datasheet 8.6.1: a read returns the register).
    pub fn control(&mut self) -> Result<u8, Error<I2C::Error>> {
        let mut buf = [0u8; 1];
        self.i2c.read(self.address, &mut buf).map_err(Error::I2c)?;
        Ok(buf[0])
    }
}
