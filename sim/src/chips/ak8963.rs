//! AK8963 magnetometer register model (AKM MS1356-E-02).
//!
//! Modelled: WIA 0x48; CNTL1 MODE (power-down, single, continuous 1 = 8 Hz and 2 = 100 Hz,
//! self-test, fuse-ROM access) and BIT (14/16-bit); CNTL2.SRST; measurements completing
//! 7.2 ms (typical measurement time) after the mode is set and then every period of
//! simulated time; ST1.DRDY / ST1.DOR; HXL..HZH little-endian; ST2.HOFL (|X|+|Y|+|Z| >=
//! 4912 uT) and ST2.BITM; ASAX..ASAZ readable in fuse-ROM mode only (0x00 otherwise);
//! address auto-increment 0x00..=0x0C (then back to 0x00) and 0x10..=0x12 (back to 0x10),
//! datasheet 7.2.3.
//!
//! Data protection (datasheet 6.4.3.2): reading a data register (HXL..HZH) starts a data
//! read and clears DRDY and DOR; the data registers are then not updated until ST2 is read.
//! A measurement that completes meanwhile is kept and transferred when ST2 is read (with
//! DOR set if it replaced another unread one). Reading ST1 alone (polling) does not lock,
//! so a driver may poll DRDY. A measurement that completes while DRDY is still set (the
//! previous one was never read) sets DOR.
//!
//! The raw value of each axis is what the chip reports: raw = H / ((ASA - 128)/256 + 1) /
//! sensitivity, so the datasheet's adjustment (8.3.11) recovers H. Axes are the AK8963's
//! (x = MPU y, y = MPU x, z = -MPU z): the signal source gives the field on the MPU axes.

use super::SensorSignals;
use crate::imu::quantize_mag;
use nalgebra::Vector3;

/// Register addresses used by the model, transcribed from the MPU-9250 register map (section 5, the AK8963) on their own, not
/// taken from the firmware's `telearm_firmware::ak8963::reg`: this model is the firmware's
/// test oracle, so a wrong address on either side shows up as a failing firmware-on-sim
/// test instead of being shared by both.
pub mod reg {
    pub const WIA: u8 = 0x00;
    pub const INFO: u8 = 0x01;
    pub const ST1: u8 = 0x02;
    pub const HXL: u8 = 0x03;
    pub const HZH: u8 = 0x08;
    pub const ST2: u8 = 0x09;
    pub const CNTL1: u8 = 0x0A;
    pub const CNTL2: u8 = 0x0B;
    pub const ASTC: u8 = 0x0C;
    pub const I2CDIS: u8 = 0x0F;
    pub const ASAX: u8 = 0x10;
    pub const ASAZ: u8 = 0x12;
}

pub const WIA_VALUE: u8 = 0x48;
/// Typical single measurement time (datasheet 5.3, tSM typ 7.2 ms).
pub const MEASUREMENT_US: u64 = 7_200;

const DRDY: u8 = 1 << 0;
const DOR: u8 = 1 << 1;
const HOFL: u8 = 1 << 3;
const BITM: u8 = 1 << 4;

const MODE_SINGLE: u8 = 0x1;
const MODE_CONT1: u8 = 0x2;
const MODE_CONT2: u8 = 0x6;
const MODE_SELF_TEST: u8 = 0x8;
const MODE_FUSE_ROM: u8 = 0xF;

/// One AK8963.
#[derive(Debug, Clone)]
pub struct Ak8963Model {
    asa: [u8; 3],
    cntl1: u8,
    astc: u8,
    i2cdis: u8,
    data: [i16; 3],
    st1: u8,
    hofl: bool,
    locked: bool,
    pending: Option<([i16; 3], bool)>,
    pending_overrun: bool,
    mode_start_us: u64,
    last_measurement: Option<u64>,
    ptr: u8,
    /// Time and field (uT, MPU axes, errors included) of the latest measurement.
    last_field: Option<(u64, Vector3<f64>)>,
}

impl Ak8963Model {
    /// Power-on state, with the chip's fuse-ROM sensitivity adjustment values.
    pub fn new(asa: [u8; 3]) -> Self {
        Self {
            asa,
            cntl1: 0,
            astc: 0,
            i2cdis: 0,
            data: [0; 3],
            st1: 0,
            hofl: false,
            locked: false,
            pending: None,
            pending_overrun: false,
            mode_start_us: 0,
            last_measurement: None,
            ptr: 0,
            last_field: None,
        }
    }

    fn soft_reset(&mut self) {
        *self = Self::new(self.asa);
    }

    pub fn asa(&self) -> [u8; 3] {
        self.asa
    }

    pub fn mode(&self) -> u8 {
        self.cntl1 & 0x0F
    }

    pub fn bits16(&self) -> bool {
        self.cntl1 & BITM != 0
    }

    /// Time and field of the latest completed measurement.
    pub fn last_field(&self) -> Option<(u64, Vector3<f64>)> {
        self.last_field
    }

    fn complete(&mut self, raw: [i16; 3], hofl: bool, skipped: bool) {
        if self.locked {
            self.pending_overrun |= self.pending.is_some() || skipped;
            self.pending = Some((raw, hofl));
            return;
        }
        if self.st1 & DRDY != 0 || skipped {
            self.st1 |= DOR;
        }
        self.data = raw;
        self.hofl = hofl;
        self.st1 |= DRDY;
    }

    fn measure(
        &mut self,
        t_us: u64,
        sensor: usize,
        signals: &mut dyn SensorSignals,
        skipped: bool,
    ) {
        let field = signals.magnetic(sensor, t_us);
        self.last_field = Some((t_us, field));
        let (raw, hofl) = quantize_mag(&field, self.asa, self.bits16());
        self.complete(raw, hofl, skipped);
    }

    /// Completes the measurements due by `t_us`.
    pub fn update(&mut self, t_us: u64, sensor: usize, signals: &mut dyn SensorSignals) {
        let first_done = self.mode_start_us + MEASUREMENT_US;
        if t_us < first_done {
            return;
        }
        match self.mode() {
            MODE_CONT1 | MODE_CONT2 => {
                let period = if self.mode() == MODE_CONT1 {
                    125_000
                } else {
                    10_000
                };
                let n = (t_us - first_done) / period;
                let new = match self.last_measurement {
                    Some(last) if last >= n => return,
                    Some(last) => n - last,
                    None => n + 1,
                };
                self.last_measurement = Some(n);
                self.measure(first_done + n * period, sensor, signals, new >= 2);
            }
            MODE_SINGLE => {
                self.measure(first_done, sensor, signals, false);
                // Single measurement mode returns to power-down by itself (6.4.2).
                self.cntl1 &= !0x0F;
            }
            MODE_SELF_TEST => {
                // Internal field within the datasheet's self-test limits (16-bit: HX, HY
                // in -200..=200, HZ in -3200..=-800 LSB after adjustment).
                let f = |lsb: f64, asa: u8| (lsb / crate::imu::asa_factor(asa)).round() as i16;
                let raw = [
                    f(-40.0, self.asa[0]),
                    f(60.0, self.asa[1]),
                    f(-1600.0, self.asa[2]),
                ];
                self.complete(raw, false, false);
                self.cntl1 &= !0x0F;
            }
            _ => {}
        }
    }

    /// A write transaction: `bytes[0]` sets the register pointer.
    pub fn write(&mut self, bytes: &[u8], t_us: u64) {
        let Some((&first, data)) = bytes.split_first() else {
            return;
        };
        self.ptr = first;
        for &v in data {
            let a = self.ptr;
            self.advance_ptr();
            match a {
                reg::CNTL1 => {
                    self.cntl1 = v & 0x1F;
                    self.mode_start_us = t_us;
                    self.last_measurement = None;
                }
                reg::CNTL2 if v & 1 != 0 => {
                    self.soft_reset();
                    return;
                }
                reg::ASTC => self.astc = v & 0x40,
                reg::I2CDIS => self.i2cdis = v,
                _ => {}
            }
        }
    }

    fn advance_ptr(&mut self) {
        self.ptr = match self.ptr {
            reg::ASTC => reg::WIA,
            reg::ASAZ => reg::ASAX,
            p => p.wrapping_add(1),
        };
    }

    /// A read transaction from the register pointer.
    pub fn read(&mut self, buf: &mut [u8]) {
        for b in buf.iter_mut() {
            let a = self.ptr;
            self.advance_ptr();
            *b = match a {
                reg::WIA => WIA_VALUE,
                reg::INFO => 0x9A,
                reg::ST1 => self.st1,
                reg::HXL..=reg::HZH => {
                    let i = usize::from(a - reg::HXL);
                    let v = self.data[i / 2].to_le_bytes()[i % 2];
                    self.locked = true;
                    self.st1 = 0;
                    v
                }
                reg::ST2 => {
                    let v = if self.hofl { HOFL } else { 0 } | (self.cntl1 & BITM);
                    self.st1 = 0;
                    self.locked = false;
                    if let Some((raw, hofl)) = self.pending.take() {
                        self.data = raw;
                        self.hofl = hofl;
                        self.st1 = DRDY | if self.pending_overrun { DOR } else { 0 };
                        self.pending_overrun = false;
                    }
                    v
                }
                reg::CNTL1 => self.cntl1,
                reg::ASTC => self.astc,
                reg::I2CDIS => self.i2cdis,
                reg::ASAX..=reg::ASAZ if self.mode() == MODE_FUSE_ROM => {
                    self.asa[usize::from(a - reg::ASAX)]
                }
                _ => 0,
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::chips::ConstantSignals;

    fn read_at(m: &mut Ak8963Model, a: u8, n: usize) -> Vec<u8> {
        m.write(&[a], 0);
        let mut b = vec![0u8; n];
        m.read(&mut b);
        b
    }

    #[test]
    fn fuse_rom_gives_asa_only_in_fuse_mode() {
        let mut m = Ak8963Model::new([176, 177, 165]);
        assert_eq!(read_at(&mut m, reg::WIA, 1), vec![0x48]);
        assert_eq!(read_at(&mut m, reg::ASAX, 3), vec![0, 0, 0]);
        m.write(&[reg::CNTL1, 0x0F], 0);
        assert_eq!(
            read_at(&mut m, reg::ASAX, 4),
            vec![176, 177, 165, 176],
            "wraps at 0x12"
        );
    }

    #[test]
    fn continuous_100_hz_drdy_data_little_endian_and_st2_unlocks() {
        let mut sig = ConstantSignals {
            mag_ut: Vector3::new(0.0, 30.0, 15.0),
            ..Default::default()
        };
        let mut m = Ak8963Model::new([128, 128, 128]);
        m.write(&[reg::CNTL1, 0x16], 1_000);
        m.update(8_300, 0, &mut sig);
        // First measurement at 1.0 + 7.2 ms: AK x = MPU y = 30 uT = 200 LSB, z = -100.
        let b = read_at(&mut m, reg::ST1, 8);
        assert_eq!(b[0] & DRDY, DRDY);
        assert_eq!(i16::from_le_bytes([b[1], b[2]]), 200);
        assert_eq!(i16::from_le_bytes([b[5], b[6]]), -100);
        assert_eq!(b[7], BITM, "16-bit mirror, no overflow");
        // Next read before the next measurement: DRDY clear.
        m.update(12_000, 0, &mut sig);
        assert_eq!(read_at(&mut m, reg::ST1, 1)[0], 0);
        // Two measurements unread (18.2 and 28.2 ms): DOR.
        m.update(18_300, 0, &mut sig);
        m.update(28_300, 0, &mut sig);
        assert_eq!(read_at(&mut m, reg::ST1, 1)[0], DRDY | DOR);
    }

    #[test]
    fn data_lock_holds_new_data_until_st2_is_read() {
        let mut sig = ConstantSignals {
            mag_ut: Vector3::new(0.0, 15.0, 0.0),
            ..Default::default()
        };
        let mut m = Ak8963Model::new([128, 128, 128]);
        m.write(&[reg::CNTL1, 0x16], 0);
        m.update(7_200, 0, &mut sig);
        // Start a data read (HXL..HZH), not finished with ST2.
        assert_eq!(
            i16::from_le_bytes(read_at(&mut m, reg::HXL, 2)[..2].try_into().unwrap()),
            100
        );
        sig.mag_ut = Vector3::new(0.0, 30.0, 0.0);
        m.update(17_200, 0, &mut sig);
        assert_eq!(
            i16::from_le_bytes(read_at(&mut m, reg::HXL, 2)[..2].try_into().unwrap()),
            100,
            "locked"
        );
        read_at(&mut m, reg::ST2, 1);
        let b = read_at(&mut m, reg::ST1, 3);
        assert_eq!(b[0] & DRDY, DRDY);
        assert_eq!(i16::from_le_bytes([b[1], b[2]]), 200, "transferred at ST2");
    }

    #[test]
    fn overflow_and_14_bit_mode() {
        let mut sig = ConstantSignals {
            mag_ut: Vector3::new(3000.0, 3000.0, 0.0),
            ..Default::default()
        };
        let mut m = Ak8963Model::new([128, 128, 128]);
        m.write(&[reg::CNTL1, 0x01], 0); // single, 14-bit
        m.update(10_000, 0, &mut sig);
        assert_eq!(m.mode(), 0, "back to power-down");
        let b = read_at(&mut m, reg::ST1, 8);
        assert_eq!(i16::from_le_bytes([b[1], b[2]]), 5000, "3000 uT / 0.6");
        assert_eq!(b[7], HOFL);
    }
}
