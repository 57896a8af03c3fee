//! MPU-9250 accelerometer/gyroscope register model (InvenSense RM-MPU-9250A-00 rev 1.6).
//!
//! Modelled: the register file with its reset values (0x00 except PWR_MGMT_1 = 0x01 and
//! WHO_AM_I = 0x71, register map section 3), H_RESET and SLEEP, the output rate
//! (internal 1 kHz with DLPF_CFG 1..=6 divided by 1 + SMPLRT_DIV; 8 kHz with DLPF_CFG 0/7;
//! 32 kHz with FCHOICE_B != 0), GYRO_FS_SEL / ACCEL_FS_SEL scaling and clipping, the DLPF
//! settings' noise bandwidths, INT_STATUS.RAW_DATA_RDY_INT (cleared by reading
//! INT_STATUS), BYPASS_EN with I2C_MST_EN (the AK8963 is on the host bus only when
//! BYPASS_EN = 1 and I2C_MST_EN = 0), and reads/writes with auto-increment.
//!
//! Not modelled: the DLPF's delay and attenuation (only its noise bandwidth), the FIFO,
//! the I2C master, self-test, wake-on-motion, and the start-up time after H_RESET (the
//! data registers hold valid samples from the first output tick).

use super::{InertialSignal, SensorSignals};
use crate::imu::{
    accel_bandwidth_hz, gyro_bandwidth_hz, quantize_accel, quantize_gyro, quantize_temperature,
};

/// Register addresses used by the model, transcribed from the register map (RM-MPU-9250A-00 section 3) on their own, not
/// taken from the firmware's `telearm_firmware::mpu9250::reg`: this model is the firmware's
/// test oracle, so a wrong address on either side shows up as a failing firmware-on-sim
/// test instead of being shared by both.
pub mod reg {
    pub const SMPLRT_DIV: u8 = 0x19;
    pub const CONFIG: u8 = 0x1A;
    pub const GYRO_CONFIG: u8 = 0x1B;
    pub const ACCEL_CONFIG: u8 = 0x1C;
    pub const ACCEL_CONFIG2: u8 = 0x1D;
    pub const INT_PIN_CFG: u8 = 0x37;
    pub const INT_ENABLE: u8 = 0x38;
    pub const INT_STATUS: u8 = 0x3A;
    pub const ACCEL_XOUT_H: u8 = 0x3B;
    pub const TEMP_OUT_H: u8 = 0x41;
    pub const GYRO_XOUT_H: u8 = 0x43;
    pub const USER_CTRL: u8 = 0x6A;
    pub const PWR_MGMT_1: u8 = 0x6B;
    pub const PWR_MGMT_2: u8 = 0x6C;
    pub const FIFO_COUNTH: u8 = 0x72;
    pub const FIFO_R_W: u8 = 0x74;
    pub const WHO_AM_I: u8 = 0x75;
}

/// WHO_AM_I of the MPU-9250.
pub const WHO_AM_I_VALUE: u8 = 0x71;

const H_RESET: u8 = 1 << 7;
const SLEEP: u8 = 1 << 6;
const BYPASS_EN: u8 = 1 << 1;
const INT_ANYRD_2CLEAR: u8 = 1 << 4;
const I2C_MST_EN: u8 = 1 << 5;
const RAW_DATA_RDY: u8 = 1 << 0;

/// One MPU-9250 (accel/gyro die).
#[derive(Debug, Clone)]
pub struct Mpu9250Model {
    regs: [u8; 128],
    ptr: u8,
    /// Time the output sample clock (re)started (reset, wake-up, rate change), us.
    origin_us: u64,
    last_tick: Option<u64>,
    /// The last sample written to the data registers (time, values), for tests.
    last_sample: Option<(u64, InertialSignal)>,
    /// Relative error of the chip's sample clock (the output period is multiplied by
    /// 1 + this): the MPU's oscillator is not the MCU's, so over time a reader at the
    /// nominal rate sees a sample twice or misses one.
    clock_error: f64,
}

impl Default for Mpu9250Model {
    fn default() -> Self {
        Self::new(0)
    }
}

impl Mpu9250Model {
    /// Power-on state at time `t_us`.
    pub fn new(t_us: u64) -> Self {
        let mut m = Self {
            regs: [0; 128],
            ptr: 0,
            origin_us: t_us,
            last_tick: None,
            last_sample: None,
            clock_error: 0.0,
        };
        m.reset(t_us);
        m
    }

    fn reset(&mut self, t_us: u64) {
        self.regs = [0; 128];
        self.regs[usize::from(reg::PWR_MGMT_1)] = 0x01;
        self.regs[usize::from(reg::WHO_AM_I)] = WHO_AM_I_VALUE;
        self.origin_us = t_us;
        self.last_tick = None;
        self.last_sample = None;
    }

    fn r(&self, a: u8) -> u8 {
        self.regs[usize::from(a & 0x7F)]
    }

    /// Register value (no side effects), for tests and the bus.
    pub fn peek(&self, a: u8) -> u8 {
        self.r(a)
    }

    /// Gyro full scale from GYRO_CONFIG.GYRO_FS_SEL.
    pub fn gyro_full_scale_dps(&self) -> u16 {
        [250, 500, 1000, 2000][usize::from((self.r(reg::GYRO_CONFIG) >> 3) & 3)]
    }

    /// Accel full scale from ACCEL_CONFIG.ACCEL_FS_SEL.
    pub fn accel_full_scale_g(&self) -> u8 {
        [2, 4, 8, 16][usize::from((self.r(reg::ACCEL_CONFIG) >> 3) & 3)]
    }

    /// Output data rate in Hz (register map, registers 25 and 26).
    pub fn output_rate_hz(&self) -> f64 {
        let fchoice_b = self.r(reg::GYRO_CONFIG) & 3;
        let dlpf = self.r(reg::CONFIG) & 7;
        if fchoice_b != 0 {
            32_000.0
        } else if (1..=6).contains(&dlpf) {
            1000.0 / (1.0 + f64::from(self.r(reg::SMPLRT_DIV)))
        } else {
            8000.0
        }
    }

    /// The AK8963 is joined to the host bus (INT_PIN_CFG.BYPASS_EN, USER_CTRL.I2C_MST_EN).
    pub fn bypass_active(&self) -> bool {
        self.r(reg::INT_PIN_CFG) & BYPASS_EN != 0 && self.r(reg::USER_CTRL) & I2C_MST_EN == 0
    }

    pub fn sleeping(&self) -> bool {
        self.r(reg::PWR_MGMT_1) & SLEEP != 0
    }

    /// Sets the sample clock's relative error in parts per million (e.g. 2000 = 0.2 %
    /// slow). Survives H_RESET (it is the oscillator, not a register).
    pub fn set_clock_error_ppm(&mut self, ppm: f64) {
        self.clock_error = ppm * 1e-6;
    }

    /// Time and physical values of the sample now in the data registers.
    pub fn last_sample(&self) -> Option<(u64, InertialSignal)> {
        self.last_sample
    }

    /// Brings the data registers up to date at time `t_us`: if an output tick passed since
    /// the last update, the latest tick's sample is measured and written (registers are
    /// only updated between transactions, so a burst read is one coherent sample).
    pub fn update(&mut self, t_us: u64, sensor: usize, signals: &mut dyn SensorSignals) {
        if self.sleeping() || t_us < self.origin_us {
            return;
        }
        let period_us = 1e6 / self.output_rate_hz() * (1.0 + self.clock_error);
        let n = ((t_us - self.origin_us) as f64 / period_us).floor() as u64;
        if self.last_tick == Some(n) {
            return;
        }
        self.last_tick = Some(n);
        let tick_us = self.origin_us + (n as f64 * period_us).round() as u64;
        let gyro_bw = gyro_bandwidth_hz(self.r(reg::CONFIG) & 7, self.r(reg::GYRO_CONFIG) & 3);
        let c2 = self.r(reg::ACCEL_CONFIG2);
        let accel_bw = accel_bandwidth_hz(c2 & 7, c2 & (1 << 3) != 0);
        let s = signals.inertial(sensor, tick_us, gyro_bw, accel_bw);
        self.last_sample = Some((tick_us, s));
        let a = quantize_accel(&s.accel_g, self.accel_full_scale_g());
        let g = quantize_gyro(&s.gyro_dps, self.gyro_full_scale_dps());
        let temp = quantize_temperature(s.temperature_c);
        let mut put = |at: u8, v: i16| {
            let [h, l] = v.to_be_bytes();
            self.regs[usize::from(at)] = h;
            self.regs[usize::from(at) + 1] = l;
        };
        for i in 0..3 {
            put(reg::ACCEL_XOUT_H + 2 * i as u8, a[i]);
            put(reg::GYRO_XOUT_H + 2 * i as u8, g[i]);
        }
        put(reg::TEMP_OUT_H, temp);
        self.regs[usize::from(reg::INT_STATUS)] |= RAW_DATA_RDY;
    }

    /// Read-only registers: INT_STATUS, the sensor and external-sensor data (0x3B..=0x60),
    /// FIFO_COUNT, WHO_AM_I. FIFO_R_W writes go to the (unmodelled) FIFO.
    fn writable(a: u8) -> bool {
        !matches!(a, reg::INT_STATUS..=0x60 | reg::FIFO_COUNTH..=reg::WHO_AM_I)
    }

    /// A write transaction: `bytes[0]` sets the register pointer, further bytes are
    /// written with auto-increment.
    pub fn write(&mut self, bytes: &[u8], t_us: u64) {
        let Some((&first, data)) = bytes.split_first() else {
            return;
        };
        self.ptr = first & 0x7F;
        for &v in data {
            let a = self.ptr;
            self.ptr = (self.ptr + 1) & 0x7F;
            if !Self::writable(a) {
                continue;
            }
            if a == reg::PWR_MGMT_1 {
                if v & H_RESET != 0 {
                    self.reset(t_us);
                    continue;
                }
                let was_sleeping = self.sleeping();
                self.regs[usize::from(a)] = v;
                if was_sleeping && !self.sleeping() {
                    self.origin_us = t_us;
                    self.last_tick = None;
                }
                continue;
            }
            let old_rate = self.output_rate_hz();
            self.regs[usize::from(a)] = v;
            if self.output_rate_hz() != old_rate {
                // A new rate restarts the output sample clock.
                self.origin_us = t_us;
                self.last_tick = None;
            }
        }
    }

    /// A read transaction from the register pointer, with auto-increment.
    pub fn read(&mut self, buf: &mut [u8]) {
        let any_read_clears = self.r(reg::INT_PIN_CFG) & INT_ANYRD_2CLEAR != 0;
        for b in buf.iter_mut() {
            let a = self.ptr;
            self.ptr = (self.ptr + 1) & 0x7F;
            *b = match a {
                reg::FIFO_COUNTH..=reg::FIFO_R_W => 0,
                _ => self.r(a),
            };
            if a == reg::INT_STATUS || any_read_clears {
                self.regs[usize::from(reg::INT_STATUS)] &= !RAW_DATA_RDY;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::chips::ConstantSignals;
    use nalgebra::Vector3;

    fn burst(m: &mut Mpu9250Model) -> [i16; 7] {
        m.write(&[reg::ACCEL_XOUT_H], 0);
        let mut b = [0u8; 14];
        m.read(&mut b);
        [0, 1, 2, 3, 4, 5, 6].map(|i| i16::from_be_bytes([b[2 * i], b[2 * i + 1]]))
    }

    #[test]
    fn reset_values_and_who_am_i() {
        let mut m = Mpu9250Model::new(0);
        m.write(&[reg::WHO_AM_I], 0);
        let mut b = [0u8; 1];
        m.read(&mut b);
        assert_eq!(b[0], 0x71);
        assert_eq!(m.peek(reg::PWR_MGMT_1), 0x01);
        m.write(&[reg::WHO_AM_I, 0x12], 0);
        assert_eq!(m.peek(reg::WHO_AM_I), 0x71, "read-only");
        m.write(&[reg::GYRO_CONFIG, 3 << 3, 2 << 3], 0);
        assert_eq!(m.gyro_full_scale_dps(), 2000);
        assert_eq!(
            m.accel_full_scale_g(),
            8,
            "auto-increment wrote ACCEL_CONFIG"
        );
        m.write(&[reg::PWR_MGMT_1, 0x80], 5);
        assert_eq!(m.gyro_full_scale_dps(), 250);
        assert_eq!(m.peek(reg::PWR_MGMT_1), 0x01, "H_RESET self-clears");
    }

    #[test]
    fn full_scale_bits_change_the_output_scale() {
        let mut sig = ConstantSignals::default();
        sig.inertial.gyro_dps = Vector3::new(100.0, -20.0, 300.0);
        sig.inertial.accel_g = Vector3::new(0.5, -1.0, 3.0);
        let mut m = Mpu9250Model::new(0);
        m.update(0, 0, &mut sig);
        let v = burst(&mut m);
        // Reset: +-2 g (16384 LSB/g, 3 g clips) and +-250 dps (131 LSB/dps, 300 clips).
        assert_eq!(&v[..3], &[8192, -16384, 32767]);
        assert_eq!(&v[4..], &[13100, -2620, 32767]);
        // Temperature 25 C: (25 - 21) * 333.87 = 1335.48.
        assert_eq!(v[3], 1335);
        m.write(&[reg::GYRO_CONFIG, 2 << 3, 1 << 3], 0);
        m.update(1000, 0, &mut sig);
        let v = burst(&mut m);
        assert_eq!(&v[..3], &[4096, -8192, 24576]);
        assert_eq!(&v[4..], &[3280, -656, 9840]);
    }

    #[test]
    fn output_rate_follows_smplrt_div_and_sleep_freezes_data() {
        struct Ramp(u64);
        impl SensorSignals for Ramp {
            fn inertial(&mut self, _: usize, t: u64, _: f64, _: f64) -> InertialSignal {
                self.0 += 1;
                InertialSignal {
                    gyro_dps: Vector3::new(t as f64 * 1e-3, 0.0, 0.0),
                    accel_g: Vector3::zeros(),
                    temperature_c: 21.0,
                }
            }
            fn magnetic(&mut self, _: usize, _: u64) -> Vector3<f64> {
                Vector3::zeros()
            }
        }
        let mut m = Mpu9250Model::new(0);
        // DLPF_CFG 3 (1 kHz internal), SMPLRT_DIV 9: 100 Hz.
        m.write(&[reg::SMPLRT_DIV, 9, 3], 0);
        assert_eq!(m.output_rate_hz(), 100.0);
        let mut s = Ramp(0);
        m.update(25_000, 0, &mut s);
        // Latest tick before 25 ms is 20 ms: gyro x = 20 dps -> 2620 LSB at 131 LSB/dps.
        assert_eq!(burst(&mut m)[4], 2620);
        m.update(29_999, 0, &mut s);
        assert_eq!(s.0, 1, "same tick, no new sample");
        m.update(30_000, 0, &mut s);
        assert_eq!(burst(&mut m)[4], 3930);
        assert_eq!(m.peek(reg::INT_STATUS) & 1, 1);
        m.write(&[reg::INT_STATUS], 0);
        m.read(&mut [0u8; 1]);
        assert_eq!(m.peek(reg::INT_STATUS) & 1, 0, "read clears RAW_DATA_RDY");
        m.write(&[reg::PWR_MGMT_1, 0x41], 30_000);
        m.update(80_000, 0, &mut s);
        assert_eq!(burst(&mut m)[4], 3930, "asleep: frozen");
    }

    #[test]
    fn bypass_needs_bypass_en_and_no_i2c_master() {
        let mut m = Mpu9250Model::new(0);
        assert!(!m.bypass_active());
        m.write(&[reg::INT_PIN_CFG, 0x02], 0);
        assert!(m.bypass_active());
        m.write(&[reg::USER_CTRL, 0x20], 0);
        assert!(!m.bypass_active());
    }
}
