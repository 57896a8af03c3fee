//! InvenSense MPU-9250 (and MPU-9255) 6-axis motion part over I2C.
//!
//! Register addresses and bit fields from the MPU-9250 Register Map and Descriptions
//! (RM-MPU-9250A-00 rev 1.6); timing from the Product Specification (PS-MPU-9250A-01
//! rev 1.1). The AK8963 magnetometer inside the package is a separate die on the MPU's
//! auxiliary bus; [`Mpu9250::configure`] sets INT_PIN_CFG.BYPASS_EN so the host reaches it
//! directly at 0x0C (see [`crate::ak8963`]).

use embedded_hal::delay::DelayNs;
use embedded_hal::i2c::I2c;

/// Address with AD0 low.
pub const ADDRESS_AD0_LOW: u8 = 0x68;
/// Address with AD0 high.
pub const ADDRESS_AD0_HIGH: u8 = 0x69;

/// WHO_AM_I of the MPU-9250 (register 117).
pub const WHO_AM_I_MPU9250: u8 = 0x71;
/// WHO_AM_I of the MPU-9255 (same register map, same AK8963).
pub const WHO_AM_I_MPU9255: u8 = 0x73;

/// Wait after PWR_MGMT_1.H_RESET before the registers accept writes: the product
/// specification gives 100 ms maximum "start-up time for register read/write" (A.C.
/// electrical characteristics).
pub const RESET_WAIT_US: u32 = 100_000;

/// Bytes of one accel + temperature + gyro burst (ACCEL_XOUT_H 0x3B ..= GYRO_ZOUT_L 0x48).
pub const BURST_LEN: usize = 14;

/// Register addresses (register map section 3).
pub mod reg {
    /// Sample rate divider: rate = internal rate / (1 + SMPLRT_DIV) (register 25).
    pub const SMPLRT_DIV: u8 = 0x19;
    /// FIFO_MODE, EXT_SYNC_SET, `DLPF_CFG[2:0]` (register 26).
    pub const CONFIG: u8 = 0x1A;
    /// XGYRO_Cten.., `GYRO_FS_SEL[4:3]`, `FCHOICE_B[1:0]` (register 27).
    pub const GYRO_CONFIG: u8 = 0x1B;
    /// ax/ay/az_st_en, `ACCEL_FS_SEL[4:3]` (register 28).
    pub const ACCEL_CONFIG: u8 = 0x1C;
    /// `ACCEL_FCHOICE_B[3]`, `A_DLPFCFG[2:0]` (register 29).
    pub const ACCEL_CONFIG2: u8 = 0x1D;
    /// Interrupt pin / bypass configuration (register 55).
    pub const INT_PIN_CFG: u8 = 0x37;
    /// First byte of the accel/temp/gyro block (registers 59..=72).
    pub const ACCEL_XOUT_H: u8 = 0x3B;
    /// I2C_MST_EN etc. (register 106).
    pub const USER_CTRL: u8 = 0x6A;
    /// H_RESET, SLEEP, CLKSEL (register 107).
    pub const PWR_MGMT_1: u8 = 0x6B;
    /// Per-axis disable bits (register 108).
    pub const PWR_MGMT_2: u8 = 0x6C;
    /// Device identity (register 117).
    pub const WHO_AM_I: u8 = 0x75;
}

/// Bit fields.
pub mod bits {
    /// PWR_MGMT_1: reset the internal registers to their defaults; self-clearing.
    pub const H_RESET: u8 = 1 << 7;
    /// PWR_MGMT_1.CLKSEL = 1: auto-select the gyro PLL when ready, else the 20 MHz
    /// oscillator (register 107: the recommended setting for full performance).
    pub const CLKSEL_PLL: u8 = 0x01;
    /// INT_PIN_CFG: the auxiliary bus (AK8963) is joined to the host bus when the MPU's
    /// own I2C master is disabled (USER_CTRL.I2C_MST_EN = 0, its reset value).
    pub const BYPASS_EN: u8 = 1 << 1;
    /// Position of GYRO_FS_SEL and ACCEL_FS_SEL in their registers.
    pub const FS_SEL_SHIFT: u8 = 3;
}

/// Gyroscope full scale (GYRO_FS_SEL).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum GyroRange {
    /// +-250 dps, 131 LSB/dps.
    Dps250 = 0,
    /// +-500 dps, 65.5 LSB/dps.
    Dps500 = 1,
    /// +-1000 dps, 32.8 LSB/dps.
    Dps1000 = 2,
    /// +-2000 dps, 16.4 LSB/dps. Default: arm motion reaches ~1450 dps.
    Dps2000 = 3,
}

impl GyroRange {
    /// Full scale in degrees per second (as announced in the hello frame).
    pub const fn full_scale_dps(self) -> u16 {
        match self {
            GyroRange::Dps250 => 250,
            GyroRange::Dps500 => 500,
            GyroRange::Dps1000 => 1000,
            GyroRange::Dps2000 => 2000,
        }
    }
}

/// Accelerometer full scale (ACCEL_FS_SEL).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum AccelRange {
    /// +-2 g, 16384 LSB/g.
    G2 = 0,
    /// +-4 g, 8192 LSB/g.
    G4 = 1,
    /// +-8 g, 4096 LSB/g.
    G8 = 2,
    /// +-16 g, 2048 LSB/g. Default: arm motion reaches ~15 g.
    G16 = 3,
}

impl AccelRange {
    /// Full scale in g (as announced in the hello frame).
    pub const fn full_scale_g(self) -> u8 {
        match self {
            AccelRange::G2 => 2,
            AccelRange::G4 => 4,
            AccelRange::G8 => 8,
            AccelRange::G16 => 16,
        }
    }
}

/// Gyroscope and temperature low-pass filter, CONFIG.DLPF_CFG with FCHOICE_B = 00
/// (table under register 26). Only the settings with a 1 kHz internal rate are offered,
/// because only with those does SMPLRT_DIV set the output rate (register 25).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum GyroDlpf {
    /// 184 Hz bandwidth, 2.9 ms delay.
    Hz184 = 1,
    /// 92 Hz bandwidth, 3.9 ms delay.
    Hz92 = 2,
    /// 41 Hz bandwidth, 5.9 ms delay. Default: below the 50 Hz Nyquist limit at 100 Hz.
    Hz41 = 3,
    /// 20 Hz bandwidth, 9.9 ms delay.
    Hz20 = 4,
    /// 10 Hz bandwidth, 17.85 ms delay.
    Hz10 = 5,
    /// 5 Hz bandwidth, 33.48 ms delay.
    Hz5 = 6,
}

/// Accelerometer low-pass filter, ACCEL_CONFIG2.A_DLPFCFG with ACCEL_FCHOICE_B = 0
/// (table under register 29), 1 kHz output rate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum AccelDlpf {
    /// 218.1 Hz bandwidth, 1.88 ms delay.
    Hz218 = 1,
    /// 99 Hz bandwidth, 2.88 ms delay.
    Hz99 = 2,
    /// 44.8 Hz bandwidth, 4.88 ms delay. Default, matches [`GyroDlpf::Hz41`].
    Hz45 = 3,
    /// 21.2 Hz bandwidth, 8.87 ms delay.
    Hz21 = 4,
    /// 10.2 Hz bandwidth, 16.83 ms delay.
    Hz10 = 5,
    /// 5.05 Hz bandwidth, 32.48 ms delay.
    Hz5 = 6,
}

/// Internal sample rate with the DLPF enabled (DLPF_CFG 1..=6), register 25.
pub const INTERNAL_RATE_HZ: u16 = 1000;

/// Everything [`Mpu9250::configure`] writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImuConfig {
    pub gyro_range: GyroRange,
    pub accel_range: AccelRange,
    pub gyro_dlpf: GyroDlpf,
    pub accel_dlpf: AccelDlpf,
    /// SMPLRT_DIV: output rate = 1000 Hz / (1 + divider).
    pub sample_rate_divider: u8,
    /// INT_PIN_CFG.BYPASS_EN: expose the AK8963 on the host bus.
    pub bypass: bool,
}

impl ImuConfig {
    /// SMPLRT_DIV giving the output rate nearest to `rate_hz` (clamped to 4..=1000 Hz):
    /// divider = round(1000 / rate) - 1. 100 Hz -> 9, 200 Hz -> 4.
    pub const fn divider_for_rate(rate_hz: u16) -> u8 {
        let rate = if rate_hz < 4 {
            4
        } else if rate_hz > INTERNAL_RATE_HZ {
            INTERNAL_RATE_HZ
        } else {
            rate_hz
        };
        let div = (INTERNAL_RATE_HZ as u32 * 2 + rate as u32) / (2 * rate as u32);
        // div is in 1..=250 for rate in 4..=1000.
        (div - 1) as u8
    }
}

impl Default for ImuConfig {
    /// +-2000 dps, +-16 g, 41/45 Hz DLPF, 100 Hz, bypass on.
    fn default() -> Self {
        Self {
            gyro_range: GyroRange::Dps2000,
            accel_range: AccelRange::G16,
            gyro_dlpf: GyroDlpf::Hz41,
            accel_dlpf: AccelDlpf::Hz45,
            sample_rate_divider: Self::divider_for_rate(100),
            bypass: true,
        }
    }
}

/// Which chip answered WHO_AM_I.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Variant {
    Mpu9250,
    Mpu9255,
}

/// One accel/temperature/gyro reading, raw register values (big-endian on the wire).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RawMotion {
    /// ACCEL_XOUT..ACCEL_ZOUT, LSB.
    pub accel: [i16; 3],
    /// TEMP_OUT, LSB (deg C = raw / 333.87 + 21, register map, TEMP_OUT).
    pub temp: i16,
    /// GYRO_XOUT..GYRO_ZOUT, LSB.
    pub gyro: [i16; 3],
}

impl RawMotion {
    /// Decodes the 14 bytes read from ACCEL_XOUT_H (registers 59..=72: each value is
    /// high byte first).
    pub const fn from_be_bytes(b: &[u8; BURST_LEN]) -> Self {
        const fn be(h: u8, l: u8) -> i16 {
            i16::from_be_bytes([h, l])
        }
        Self {
            accel: [be(b[0], b[1]), be(b[2], b[3]), be(b[4], b[5])],
            temp: be(b[6], b[7]),
            gyro: [be(b[8], b[9]), be(b[10], b[11]), be(b[12], b[13])],
        }
    }
}

/// Errors of the MPU-9250 driver.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Error<E> {
    /// The bus transaction failed (NACK: nothing at this address, or bus fault).
    I2c(E),
    /// Something answered but WHO_AM_I is neither 0x71 nor 0x73 (e.g. 0x70 MPU-6500,
    /// which has no magnetometer): not a supported chip.
    UnexpectedWhoAmI(u8),
}

impl<E: core::fmt::Debug> core::fmt::Display for Error<E> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Error::I2c(e) => write!(f, "MPU-9250 bus error: {e:?} (check wiring and AD0)"),
            Error::UnexpectedWhoAmI(v) => write!(
                f,
                "MPU-9250 WHO_AM_I is {v:#04x}, expected 0x71 or 0x73: not an MPU-9250/9255"
            ),
        }
    }
}

impl<E: core::fmt::Debug> core::error::Error for Error<E> {}

/// One MPU-9250. `I2C` may be an owned bus or `&mut` to a shared one.
#[derive(Debug)]
pub struct Mpu9250<I2C> {
    i2c: I2C,
    address: u8,
}

impl<I2C: I2c> Mpu9250<I2C> {
    /// A driver for the chip at `address` (0x68 or 0x69). No bus traffic.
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

    fn write_reg(&mut self, reg: u8, value: u8) -> Result<(), Error<I2C::Error>> {
        self.i2c
            .write(self.address, &[reg, value])
            .map_err(Error::I2c)
    }

    fn read_reg(&mut self, reg: u8) -> Result<u8, Error<I2C::Error>> {
        let mut buf = [0u8; 1];
        self.i2c
            .write_read(self.address, &[reg], &mut buf)
            .map_err(Error::I2c)?;
        Ok(buf[0])
    }

    /// Reads WHO_AM_I and accepts the MPU-9250 (0x71) and MPU-9255 (0x73).
    pub fn check_who_am_i(&mut self) -> Result<Variant, Error<I2C::Error>> {
        match self.read_reg(reg::WHO_AM_I)? {
            WHO_AM_I_MPU9250 => Ok(Variant::Mpu9250),
            WHO_AM_I_MPU9255 => Ok(Variant::Mpu9255),
            other => Err(Error::UnexpectedWhoAmI(other)),
        }
    }

    /// Writes PWR_MGMT_1.H_RESET. The caller waits [`RESET_WAIT_US`] before
    /// [`Mpu9250::configure`] (the scheduler does other sensors' work meanwhile).
    /// The reset also clears INT_PIN_CFG, so BYPASS_EN is off afterwards.
    pub fn reset(&mut self) -> Result<(), Error<I2C::Error>> {
        self.write_reg(reg::PWR_MGMT_1, bits::H_RESET)
    }

    /// Configures a freshly reset chip, one register write each, in this order:
    /// PWR_MGMT_1 (CLKSEL = PLL, SLEEP = 0), PWR_MGMT_2 (all axes on), CONFIG (DLPF_CFG),
    /// SMPLRT_DIV, GYRO_CONFIG (FS_SEL, FCHOICE_B = 00), ACCEL_CONFIG (FS_SEL),
    /// ACCEL_CONFIG2 (ACCEL_FCHOICE_B = 0, A_DLPFCFG), INT_PIN_CFG (BYPASS_EN).
    /// Relies on USER_CTRL.I2C_MST_EN = 0 (its reset value) for the bypass.
    pub fn configure(&mut self, config: &ImuConfig) -> Result<(), Error<I2C::Error>> {
        self.write_reg(reg::PWR_MGMT_1, bits::CLKSEL_PLL)?;
        self.write_reg(reg::PWR_MGMT_2, 0x00)?;
        self.write_reg(reg::CONFIG, config.gyro_dlpf as u8)?;
        self.write_reg(reg::SMPLRT_DIV, config.sample_rate_divider)?;
        self.write_reg(
            reg::GYRO_CONFIG,
            (config.gyro_range as u8) << bits::FS_SEL_SHIFT,
        )?;
        self.write_reg(
            reg::ACCEL_CONFIG,
            (config.accel_range as u8) << bits::FS_SEL_SHIFT,
        )?;
        self.write_reg(reg::ACCEL_CONFIG2, config.accel_dlpf as u8)?;
        self.set_bypass(config.bypass)
    }

    /// Sets or clears INT_PIN_CFG.BYPASS_EN (other INT_PIN_CFG bits are written 0).
    pub fn set_bypass(&mut self, enabled: bool) -> Result<(), Error<I2C::Error>> {
        let value = if enabled { bits::BYPASS_EN } else { 0 };
        self.write_reg(reg::INT_PIN_CFG, value)
    }

    /// Blocking bring-up for standalone use: WHO_AM_I check, reset, wait
    /// [`RESET_WAIT_US`], configure. The scheduler does the same steps without blocking.
    pub fn init(
        &mut self,
        delay: &mut impl DelayNs,
        config: &ImuConfig,
    ) -> Result<Variant, Error<I2C::Error>> {
        let variant = self.check_who_am_i()?;
        self.reset()?;
        delay.delay_us(RESET_WAIT_US);
        self.configure(config)?;
        Ok(variant)
    }

    /// One burst read of accel, temperature and gyro: 14 bytes from ACCEL_XOUT_H in a
    /// single write-read transaction: the chip updates its output registers only while the
    /// serial interface is idle, so one burst returns one sampling instant.
    pub fn read_motion(&mut self) -> Result<RawMotion, Error<I2C::Error>> {
        let mut buf = [0u8; BURST_LEN];
        self.i2c
            .write_read(self.address, &[reg::ACCEL_XOUT_H], &mut buf)
            .map_err(Error::I2c)?;
        Ok(RawMotion::from_be_bytes(&buf))
    }
}
