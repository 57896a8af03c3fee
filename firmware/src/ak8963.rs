//! AsahiKASEI AK8963 3-axis magnetometer (the magnetometer die of the MPU-9250), reached
//! through the MPU-9250's INT_PIN_CFG.BYPASS_EN on the same multiplexer channel.
//!
//! Register map and procedures from the AK8963 datasheet (MS1526-E-01): register table
//! 8.1, register descriptions 8.3, operation modes 6.3.

use embedded_hal::delay::DelayNs;
use embedded_hal::i2c::I2c;

/// Fixed address (CAD1 = CAD0 = 0 inside the MPU-9250).
pub const ADDRESS: u8 = 0x0C;
/// WIA: device ID of AsahiKASEI's AK8963 (datasheet 8.3.1).
pub const WIA_VALUE: u8 = 0x48;

/// Wait after entering power-down before setting another mode (datasheet 6.3: "at least
/// 100 us" between power-down and the next mode).
pub const MODE_CHANGE_WAIT_US: u32 = 100;

/// Bytes of one read from ST1 through ST2 (ST1, HXL, HXH, HYL, HYH, HZL, HZH, ST2).
pub const READ_LEN: usize = 8;

/// Register addresses (datasheet table 8.1).
pub mod reg {
    /// Device ID, 0x48.
    pub const WIA: u8 = 0x00;
    /// Status 1: DRDY, DOR.
    pub const ST1: u8 = 0x02;
    /// X axis low byte; the data block is HXL, HXH, HYL, HYH, HZL, HZH (little-endian).
    pub const HXL: u8 = 0x03;
    /// Status 2: HOFL, BITM. Reading it ends a data read (datasheet 8.3.5).
    pub const ST2: u8 = 0x09;
    /// Control 1: BIT (output width) and `MODE[3:0]`.
    pub const CNTL1: u8 = 0x0A;
    /// Control 2: SRST.
    pub const CNTL2: u8 = 0x0B;
    /// Sensitivity adjustment values (fuse ROM, readable only in fuse-ROM access mode).
    pub const ASAX: u8 = 0x10;
    pub const ASAY: u8 = 0x11;
    pub const ASAZ: u8 = 0x12;
}

/// Bit fields.
pub mod bits {
    /// ST1.DRDY: a new measurement is in the data registers.
    pub const ST1_DRDY: u8 = 1 << 0;
    /// ST1.DOR: a measurement was skipped because the previous one was not read.
    pub const ST1_DOR: u8 = 1 << 1;
    /// ST2.HOFL: |X|+|Y|+|Z| exceeded 4912 uT; the reading is invalid (datasheet 8.3.5).
    pub const ST2_HOFL: u8 = 1 << 3;
    /// CNTL1.BIT: 1 = 16-bit output (0.15 uT/LSB), 0 = 14-bit (0.6 uT/LSB).
    pub const CNTL1_BIT_16: u8 = 1 << 4;
}

/// CNTL1.MODE values (datasheet 8.3.6).
pub mod mode {
    pub const POWER_DOWN: u8 = 0b0000;
    pub const SINGLE: u8 = 0b0001;
    /// Continuous measurement mode 1, 8 Hz.
    pub const CONTINUOUS_1: u8 = 0b0010;
    /// Continuous measurement mode 2, 100 Hz.
    pub const CONTINUOUS_2: u8 = 0b0110;
    pub const FUSE_ROM: u8 = 0b1111;
}

/// Continuous measurement rate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MagRate {
    /// Continuous measurement mode 1.
    Hz8,
    /// Continuous measurement mode 2 (default).
    Hz100,
}

impl MagRate {
    /// Rate in Hz, as announced in the hello frame.
    pub const fn hz(self) -> u8 {
        match self {
            MagRate::Hz8 => 8,
            MagRate::Hz100 => 100,
        }
    }

    /// CNTL1 value for 16-bit output at this rate (0x16 for 100 Hz, 0x12 for 8 Hz).
    pub const fn cntl1_16bit(self) -> u8 {
        let m = match self {
            MagRate::Hz8 => mode::CONTINUOUS_1,
            MagRate::Hz100 => mode::CONTINUOUS_2,
        };
        bits::CNTL1_BIT_16 | m
    }
}

/// One read of ST1..ST2.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct MagReading {
    /// HX, HY, HZ raw (AK8963 axes), before sensitivity adjustment.
    pub raw: [i16; 3],
    /// ST1.DRDY: `raw` is a new measurement. When clear, `raw` repeats an old one.
    pub data_ready: bool,
    /// ST1.DOR: at least one measurement was overwritten before being read.
    pub overrun: bool,
    /// ST2.HOFL: magnetic overflow, `raw` is invalid.
    pub overflow: bool,
}

impl MagReading {
    /// Decodes the 8 bytes read from ST1: ST1, HXL, HXH, HYL, HYH, HZL, HZH, ST2 (the
    /// data registers are little-endian, datasheet 8.3.4).
    pub const fn from_bytes(b: &[u8; READ_LEN]) -> Self {
        Self {
            raw: [
                i16::from_le_bytes([b[1], b[2]]),
                i16::from_le_bytes([b[3], b[4]]),
                i16::from_le_bytes([b[5], b[6]]),
            ],
            data_ready: b[0] & bits::ST1_DRDY != 0,
            overrun: b[0] & bits::ST1_DOR != 0,
            overflow: b[7] & bits::ST2_HOFL != 0,
        }
    }

    /// The telearm sample-frame flags for this reading (see
    /// `telearm_protocol::sample_flags`).
    pub const fn sample_flags(&self) -> u8 {
        use telearm_protocol::sample_flags::{MAG_FRESH, MAG_OVERFLOW, MAG_OVERRUN};
        let mut f = 0;
        if self.data_ready {
            f |= MAG_FRESH;
        }
        if self.overflow {
            f |= MAG_OVERFLOW;
        }
        if self.overrun {
            f |= MAG_OVERRUN;
        }
        f
    }
}

/// Errors of the AK8963 driver.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Error<E> {
    /// The bus transaction failed (NACK: bypass not enabled, or bus fault).
    I2c(E),
    /// Something answered at 0x0C but WIA is not 0x48.
    UnexpectedWia(u8),
}

impl<E: core::fmt::Debug> core::fmt::Display for Error<E> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Error::I2c(e) => write!(
                f,
                "AK8963 bus error: {e:?} (is MPU-9250 INT_PIN_CFG.BYPASS_EN set?)"
            ),
            Error::UnexpectedWia(v) => write!(f, "AK8963 WIA is {v:#04x}, expected 0x48"),
        }
    }
}

impl<E: core::fmt::Debug> core::error::Error for Error<E> {}

/// One AK8963. `I2C` may be an owned bus or `&mut` to a shared one.
#[derive(Debug)]
pub struct Ak8963<I2C> {
    i2c: I2C,
    address: u8,
}

impl<I2C: I2c> Ak8963<I2C> {
    /// A driver for the AK8963 at 0x0C. No bus traffic.
    pub fn new(i2c: I2C) -> Self {
        Self::with_address(i2c, ADDRESS)
    }

    /// A driver for an AK8963 at another address (discrete chip with CAD pins tied).
    pub fn with_address(i2c: I2C, address: u8) -> Self {
        Self { i2c, address }
    }

    /// Gives the bus back.
    pub fn release(self) -> I2C {
        self.i2c
    }

    fn write_reg(&mut self, reg: u8, value: u8) -> Result<(), Error<I2C::Error>> {
        self.i2c
            .write(self.address, &[reg, value])
            .map_err(Error::I2c)
    }

    /// Reads WIA and checks it is 0x48.
    pub fn check_wia(&mut self) -> Result<(), Error<I2C::Error>> {
        let mut buf = [0u8; 1];
        self.i2c
            .write_read(self.address, &[reg::WIA], &mut buf)
            .map_err(Error::I2c)?;
        match buf[0] {
            WIA_VALUE => Ok(()),
            other => Err(Error::UnexpectedWia(other)),
        }
    }

    /// CNTL1 = power-down. Wait [`MODE_CHANGE_WAIT_US`] before the next mode.
    pub fn power_down(&mut self) -> Result<(), Error<I2C::Error>> {
        self.write_reg(reg::CNTL1, mode::POWER_DOWN)
    }

    /// Enters fuse-ROM access mode and reads ASAX, ASAY, ASAZ (one 3-byte read). Call it
    /// from power-down at least [`MODE_CHANGE_WAIT_US`] after entering power-down; go back
    /// to power-down afterwards (datasheet 6.3, 8.3.11).
    pub fn read_fuse_asa(&mut self) -> Result<[u8; 3], Error<I2C::Error>> {
        self.write_reg(reg::CNTL1, mode::FUSE_ROM)?;
        let mut asa = [0u8; 3];
        self.i2c
            .write_read(self.address, &[reg::ASAX], &mut asa)
            .map_err(Error::I2c)?;
        Ok(asa)
    }

    /// CNTL1 = 16-bit continuous measurement at `rate`. Call from power-down, at least
    /// [`MODE_CHANGE_WAIT_US`] after entering it.
    pub fn start_continuous(&mut self, rate: MagRate) -> Result<(), Error<I2C::Error>> {
        self.write_reg(reg::CNTL1, rate.cntl1_16bit())
    }

    /// Blocking bring-up for standalone use: WIA check, power-down, fuse-ROM ASA read,
    /// power-down, 16-bit continuous mode. Returns ASAX, ASAY, ASAZ.
    pub fn init(
        &mut self,
        delay: &mut impl DelayNs,
        rate: MagRate,
    ) -> Result<[u8; 3], Error<I2C::Error>> {
        self.check_wia()?;
        self.power_down()?;
        delay.delay_us(MODE_CHANGE_WAIT_US);
        let asa = self.read_fuse_asa()?;
        self.power_down()?;
        delay.delay_us(MODE_CHANGE_WAIT_US);
        self.start_continuous(rate)?;
        Ok(asa)
    }

    /// Reads ST1, HXL..HZH and ST2 in one 8-byte transaction, in that order. Reading ST2
    /// last releases the data lock taken when the data registers are read (datasheet
    /// 8.3.5; without it the chip stops updating them). When DRDY is clear the data
    /// registers hold the previous measurement and [`MagReading::data_ready`] is false.
    pub fn read(&mut self) -> Result<MagReading, Error<I2C::Error>> {
        let mut buf = [0u8; READ_LEN];
        self.i2c
            .write_read(self.address, &[reg::ST1], &mut buf)
            .map_err(Error::I2c)?;
        Ok(MagReading::from_bytes(&buf))
    }
}
