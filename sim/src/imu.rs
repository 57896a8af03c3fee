//! Environment (gravity, Earth field, magnetic disturbances), MPU-9250 / AK8963 error
//! models, quantisation to register values, and the agent-side conversion back to SI.
//!
//! Sources: InvenSense MPU-9250 Product Specification PS-MPU-9250A-01 rev 1.1 (section
//! 3.1 gyroscope, 3.2 accelerometer, 3.3 magnetometer), MPU-9250 Register Map RM-MPU-9250A-00
//! rev 1.6, AKM AK8963 datasheet MS1356-E-02 (8.3 register descriptions).

use crate::rng::SimRng;
use nalgebra::{Matrix3, Vector3};

/// Standard gravity: the accelerometer's sensitivity is specified in g (LSB/g), and the
/// agent converts LSB to m/s^2 with this value.
pub const STANDARD_GRAVITY_MPS2: f64 = 9.806_65;

/// AK8963 16-bit output sensitivity, uT/LSB (datasheet 8.3.4, table 8.3).
pub const MAG_UT_PER_LSB_16: f64 = 0.15;
/// AK8963 14-bit output sensitivity, uT/LSB.
pub const MAG_UT_PER_LSB_14: f64 = 0.6;
/// AK8963 sensor overflow: |X| + |Y| + |Z| >= 4912 uT sets ST2.HOFL (datasheet 6.4.3.6).
pub const MAG_OVERFLOW_UT: f64 = 4912.0;

/// A temporary magnetic field added in the world frame (a fridge door, a steel table, a
/// loudspeaker): ramps in and out over `ramp_s` (raised cosine).
#[derive(Debug, Clone, PartialEq)]
pub struct MagDisturbance {
    pub start_s: f64,
    pub duration_s: f64,
    pub ramp_s: f64,
    /// Added field at full strength, world frame (ENU), uT.
    pub field_world_ut: Vector3<f64>,
    /// The segments whose sensors feel it (a steel table under the forearm and hand
    /// disturbs those, not the thorax); empty: every sensor.
    pub segments: Vec<crate::kinematics::Segment>,
}

impl MagDisturbance {
    fn weight(&self, t: f64) -> f64 {
        let (a, b) = (self.start_s, self.start_s + self.duration_s);
        if t <= a || t >= b {
            return 0.0;
        }
        let r = self.ramp_s.max(1e-9).min(0.5 * self.duration_s);
        let edge = ((t - a).min(b - t) / r).min(1.0);
        0.5 * (1.0 - (core::f64::consts::PI * edge).cos())
    }

    /// A steel table under the forearm and hand from `start_s` for `duration_s`: the
    /// field there is `earth_ut` turned by 40 deg about the vertical, norm and dip kept (a
    /// soft-iron table bends the field's direction: nothing in its magnitude or
    /// inclination tells a filter that it is disturbed), with 3 s ramps.
    pub fn steel_table(earth_ut: Vector3<f64>, start_s: f64, duration_s: f64) -> Self {
        let turned =
            nalgebra::UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 40f64.to_radians())
                * earth_ut;
        MagDisturbance {
            start_s,
            duration_s,
            ramp_s: 3.0,
            field_world_ut: turned - earth_ut,
            segments: vec![
                crate::kinematics::Segment::Forearm,
                crate::kinematics::Segment::Hand,
            ],
        }
    }

    /// `count` random episodes of 2-6 s and 15-40 uT inside [t_from, t_to].
    pub fn random_episodes(seed: u64, count: usize, t_from: f64, t_to: f64) -> Vec<Self> {
        let mut rng = SimRng::new(seed, 0x6469_7374);
        let span = (t_to - t_from).max(0.0);
        (0..count)
            .map(|i| {
                let slot = span / count as f64;
                let duration_s = rng.range(2.0, 6.0).min(0.8 * slot);
                let start_s = t_from + i as f64 * slot + rng.range(0.0, slot - duration_s);
                let dir = rng.normal3().normalize();
                MagDisturbance {
                    segments: Vec::new(),
                    start_s,
                    duration_s,
                    ramp_s: 0.5,
                    field_world_ut: dir * rng.range(15.0, 40.0),
                }
            })
            .collect()
    }
}

/// What the sensors are immersed in.
#[derive(Debug, Clone, PartialEq)]
pub struct Environment {
    /// Local gravity magnitude (m/s^2); g_W = (0, 0, -gravity).
    pub gravity_mps2: f64,
    /// Earth field magnitude, uT.
    pub field_ut: f64,
    /// Dip (inclination), degrees, positive = field points down (northern hemisphere).
    /// The horizontal part points to magnetic north = world +y.
    pub dip_deg: f64,
    pub disturbances: Vec<MagDisturbance>,
}

impl Default for Environment {
    fn default() -> Self {
        Self {
            gravity_mps2: 9.81,
            field_ut: 48.0,
            dip_deg: 60.0,
            disturbances: Vec::new(),
        }
    }
}

impl Environment {
    /// Undisturbed Earth field in the world frame (ENU), uT.
    pub fn earth_field_ut(&self) -> Vector3<f64> {
        let d = self.dip_deg.to_radians();
        Vector3::new(0.0, d.cos(), -d.sin()) * self.field_ut
    }

    /// Field at time t including the disturbances every sensor feels.
    pub fn field_world_ut(&self, t: f64) -> Vector3<f64> {
        self.disturbances
            .iter()
            .filter(|d| d.segments.is_empty())
            .fold(self.earth_field_ut(), |m, d| {
                m + d.field_world_ut * d.weight(t)
            })
    }

    /// Field at time t at a sensor on `segment`, including the disturbances local to it.
    pub fn field_at_ut(&self, t: f64, segment: crate::kinematics::Segment) -> Vector3<f64> {
        self.disturbances
            .iter()
            .filter(|d| d.segments.is_empty() || d.segments.contains(&segment))
            .fold(self.earth_field_ut(), |m, d| {
                m + d.field_world_ut * d.weight(t)
            })
    }
}

/// Ranges from which each sensor's errors are drawn (uniformly, per axis).
#[derive(Debug, Clone, PartialEq)]
pub struct ErrorModel {
    /// Initial gyro bias, |b| <= this per axis, dps (datasheet ZRO tolerance +-5 dps;
    /// typical parts are within 1-3 dps).
    pub gyro_bias_dps: f64,
    /// Gyro bias random walk, dps/sqrt(s).
    pub gyro_bias_walk_dps_per_sqrt_s: f64,
    /// Gyro rate noise spectral density, dps/sqrt(Hz) (datasheet 0.01).
    pub gyro_noise_dps_per_sqrt_hz: f64,
    /// Gyro sensitivity error, |s - 1| <= this (datasheet +-3 %).
    pub gyro_scale_error: f64,
    /// Accelerometer zero-g offset per axis, mg (datasheet +-60 X/Y, +-80 Z).
    pub accel_offset_mg: [f64; 3],
    /// Accelerometer sensitivity error (datasheet initial tolerance +-3 %; we use 2 %).
    pub accel_scale_error: f64,
    /// Accelerometer noise density, ug/sqrt(Hz) (datasheet 300).
    pub accel_noise_ug_per_sqrt_hz: f64,
    /// Magnetometer hard iron (initial offset), |b| <= this per axis, 16-bit LSB
    /// (AK8963 datasheet: +-500 LSB).
    pub mag_hard_iron_lsb: f64,
    /// Soft iron: A = I + E, E symmetric, |E_ii| <= diag, |E_ij| <= off_diag.
    pub mag_soft_iron_diag: f64,
    pub mag_soft_iron_off_diag: f64,
    /// Magnetometer noise, uT rms per axis (~0.3-0.6 uT at 16-bit).
    pub mag_noise_ut_rms: f64,
    /// AK8963 fuse-ROM sensitivity adjustment values are drawn from this range.
    pub mag_asa_range: (u8, u8),
    /// Delay the gyro and accelerometer signals by the DLPF's group delay (register map,
    /// CONFIG and ACCEL_CONFIG2 tables: 5.9 ms gyro / 4.88 ms accel at 41/44.8 Hz). Off
    /// by default: the truth is then aligned with the samples.
    pub dlpf_group_delay: bool,
}

impl ErrorModel {
    /// Datasheet-level errors of an MPU-9250 (the default).
    pub fn mpu9250() -> Self {
        Self {
            gyro_bias_dps: 3.0,
            gyro_bias_walk_dps_per_sqrt_s: 0.005,
            gyro_noise_dps_per_sqrt_hz: 0.01,
            gyro_scale_error: 0.01,
            accel_offset_mg: [60.0, 60.0, 80.0],
            accel_scale_error: 0.02,
            accel_noise_ug_per_sqrt_hz: 300.0,
            mag_hard_iron_lsb: 500.0,
            mag_soft_iron_diag: 0.05,
            mag_soft_iron_off_diag: 0.03,
            mag_noise_ut_rms: 0.4,
            mag_asa_range: (160, 200),
            dlpf_group_delay: false,
        }
    }

    /// The input BRIEF.md describes for `telearm-agent angles` and `fuse` ("scaled but
    /// not calibrated: gyroscope bias is present"): the MPU-9250's gyroscope errors (bias,
    /// its random walk, noise, scale), an accelerometer and a magnetometer with their noise
    /// only (no offsets, scale errors, hard or soft iron).
    pub fn gyro_errors_only() -> Self {
        Self {
            accel_offset_mg: [0.0; 3],
            accel_scale_error: 0.0,
            mag_hard_iron_lsb: 0.0,
            mag_soft_iron_diag: 0.0,
            mag_soft_iron_off_diag: 0.0,
            ..Self::mpu9250()
        }
    }

    /// No errors and no noise (quantisation and clipping remain; ASA still varies).
    pub fn ideal() -> Self {
        Self {
            gyro_bias_dps: 0.0,
            gyro_bias_walk_dps_per_sqrt_s: 0.0,
            gyro_noise_dps_per_sqrt_hz: 0.0,
            gyro_scale_error: 0.0,
            accel_offset_mg: [0.0; 3],
            accel_scale_error: 0.0,
            accel_noise_ug_per_sqrt_hz: 0.0,
            mag_hard_iron_lsb: 0.0,
            mag_soft_iron_diag: 0.0,
            mag_soft_iron_off_diag: 0.0,
            mag_noise_ut_rms: 0.0,
            mag_asa_range: (160, 200),
            dlpf_group_delay: false,
        }
    }

    /// The same errors without magnetometer hard and soft iron (as if the magnetometer had
    /// been calibrated): for tests of the orientation filter alone.
    pub fn without_mag_iron(mut self) -> Self {
        self.mag_hard_iron_lsb = 0.0;
        self.mag_soft_iron_diag = 0.0;
        self.mag_soft_iron_off_diag = 0.0;
        self
    }

    /// Draw one sensor's errors.
    pub fn draw(&self, rng: &mut SimRng) -> SensorErrors {
        let g = self.gyro_bias_dps;
        let mg = self.accel_offset_mg;
        let hi = self.mag_hard_iron_lsb * MAG_UT_PER_LSB_16;
        let (d, o) = (self.mag_soft_iron_diag, self.mag_soft_iron_off_diag);
        let (e01, e02, e12) = (rng.symmetric(o), rng.symmetric(o), rng.symmetric(o));
        let soft = Matrix3::new(
            1.0 + rng.symmetric(d),
            e01,
            e02,
            e01,
            1.0 + rng.symmetric(d),
            e12,
            e02,
            e12,
            1.0 + rng.symmetric(d),
        );
        let (lo, hi_asa) = self.mag_asa_range;
        let asa = [0; 3].map(|_: u8| {
            let span = f64::from(hi_asa.saturating_sub(lo)) + 1.0;
            lo.saturating_add((rng.uniform() * span).floor().min(span - 1.0) as u8)
        });
        SensorErrors {
            gyro_bias_dps: rng.symmetric3([g; 3]),
            gyro_scale: Vector3::from_element(1.0) + rng.symmetric3([self.gyro_scale_error; 3]),
            accel_offset_mps2: rng.symmetric3(mg) * 1e-3 * STANDARD_GRAVITY_MPS2,
            accel_scale: Vector3::from_element(1.0) + rng.symmetric3([self.accel_scale_error; 3]),
            mag_hard_iron_ut: rng.symmetric3([hi; 3]),
            mag_soft_iron: soft,
            mag_asa: asa,
            gyro_bias_walk_dps_per_sqrt_s: self.gyro_bias_walk_dps_per_sqrt_s,
            gyro_noise_dps_per_sqrt_hz: self.gyro_noise_dps_per_sqrt_hz,
            accel_noise_ug_per_sqrt_hz: self.accel_noise_ug_per_sqrt_hz,
            mag_noise_ut_rms: self.mag_noise_ut_rms,
        }
    }
}

impl Default for ErrorModel {
    fn default() -> Self {
        Self::mpu9250()
    }
}

/// One sensor's drawn errors (ground truth for calibration tests).
#[derive(Debug, Clone, PartialEq)]
pub struct SensorErrors {
    /// Initial gyro bias, dps, MPU axes (it then random-walks).
    pub gyro_bias_dps: Vector3<f64>,
    /// Gyro sensitivity per axis (measured = scale * true + bias).
    pub gyro_scale: Vector3<f64>,
    /// Accelerometer offset, m/s^2, MPU axes (measured = scale * true + offset).
    pub accel_offset_mps2: Vector3<f64>,
    pub accel_scale: Vector3<f64>,
    /// Hard iron, uT, on the MPU axes (after the agent's axis/ASA conversion).
    pub mag_hard_iron_ut: Vector3<f64>,
    /// Soft iron matrix (symmetric, near identity), MPU axes: m = A m_true + b.
    pub mag_soft_iron: Matrix3<f64>,
    /// AK8963 fuse-ROM ASAX, ASAY, ASAZ.
    pub mag_asa: [u8; 3],
    pub gyro_bias_walk_dps_per_sqrt_s: f64,
    pub gyro_noise_dps_per_sqrt_hz: f64,
    pub accel_noise_ug_per_sqrt_hz: f64,
    pub mag_noise_ut_rms: f64,
}

/// Measured (error-laden, not yet quantised) physical values of one sensor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measured {
    /// Angular rate, dps, MPU axes.
    pub gyro_dps: Vector3<f64>,
    /// Specific force, g, MPU axes.
    pub accel_g: Vector3<f64>,
    /// Field, uT, MPU axes.
    pub mag_ut: Vector3<f64>,
}

/// Evolving error state of one sensor (bias random walk, noise draws).
#[derive(Debug, Clone)]
pub struct ErrorState {
    pub errors: SensorErrors,
    bias_dps: Vector3<f64>,
    t_last_s: Option<f64>,
    rng: SimRng,
}

impl ErrorState {
    pub fn new(errors: SensorErrors, seed: u64, stream: u64) -> Self {
        Self {
            bias_dps: errors.gyro_bias_dps,
            errors,
            t_last_s: None,
            rng: SimRng::new(seed, stream),
        }
    }

    /// Current gyro bias, dps.
    pub fn gyro_bias_dps(&self) -> Vector3<f64> {
        self.bias_dps
    }

    /// Gyro and accel measurement at t (must not decrease between calls), with white
    /// noise of the given noise bandwidths (sigma = density * sqrt(bandwidth)).
    pub fn inertial(
        &mut self,
        t: f64,
        gyro_rad_s: &Vector3<f64>,
        specific_force_mps2: &Vector3<f64>,
        gyro_bw_hz: f64,
        accel_bw_hz: f64,
    ) -> (Vector3<f64>, Vector3<f64>) {
        let e = &self.errors;
        if let Some(t0) = self.t_last_s {
            let dt = (t - t0).max(0.0);
            self.bias_dps += self.rng.normal3() * (e.gyro_bias_walk_dps_per_sqrt_s * dt.sqrt());
        }
        self.t_last_s = Some(t);
        let gyro_dps = gyro_rad_s.map(f64::to_degrees).component_mul(&e.gyro_scale)
            + self.bias_dps
            + self.rng.normal3() * (e.gyro_noise_dps_per_sqrt_hz * gyro_bw_hz.sqrt());
        let accel_g = (specific_force_mps2.component_mul(&e.accel_scale) + e.accel_offset_mps2)
            / STANDARD_GRAVITY_MPS2
            + self.rng.normal3() * (e.accel_noise_ug_per_sqrt_hz * 1e-6 * accel_bw_hz.sqrt());
        (gyro_dps, accel_g)
    }

    /// Magnetometer measurement (MPU axes, uT): A m + b + noise.
    pub fn magnetic(&mut self, mag_ut: &Vector3<f64>) -> Vector3<f64> {
        let e = &self.errors;
        e.mag_soft_iron * mag_ut + e.mag_hard_iron_ut + self.rng.normal3() * e.mag_noise_ut_rms
    }
}

/// Gyro LSB per dps for a full scale (register map, GYRO_FS_SEL).
pub fn gyro_lsb_per_dps(full_scale_dps: u16) -> f64 {
    match full_scale_dps {
        250 => 131.0,
        500 => 65.5,
        1000 => 32.8,
        _ => 16.4,
    }
}

/// Accelerometer LSB per g for a full scale (ACCEL_FS_SEL).
pub fn accel_lsb_per_g(full_scale_g: u8) -> f64 {
    match full_scale_g {
        2 => 16384.0,
        4 => 8192.0,
        8 => 4096.0,
        _ => 2048.0,
    }
}

/// Gyro noise bandwidth (Hz) for DLPF_CFG with FCHOICE_B = 00 (register map, CONFIG).
pub fn gyro_bandwidth_hz(dlpf_cfg: u8, fchoice_b: u8) -> f64 {
    if fchoice_b & 0b01 != 0 {
        return 8800.0;
    }
    if fchoice_b & 0b10 != 0 {
        return 3600.0;
    }
    [250.0, 184.0, 92.0, 41.0, 20.0, 10.0, 5.0, 3600.0][usize::from(dlpf_cfg & 7)]
}

/// DLPF group delay (s) for a noise bandwidth from [`gyro_bandwidth_hz`] or
/// [`accel_bandwidth_hz`] (register map tables under registers 26 and 29).
pub fn dlpf_delay_s(bandwidth_hz: f64) -> f64 {
    const TABLE: [(f64, f64); 17] = [
        (250.0, 0.97),
        (184.0, 2.9),
        (92.0, 3.9),
        (41.0, 5.9),
        (20.0, 9.9),
        (10.0, 17.85),
        (5.0, 33.48),
        (3600.0, 0.17),
        (8800.0, 0.064),
        (218.1, 1.88),
        (99.0, 2.88),
        (44.8, 4.88),
        (21.2, 8.87),
        (10.2, 16.83),
        (5.05, 32.48),
        (420.0, 1.38),
        (1046.0, 0.503),
    ];
    TABLE
        .iter()
        .min_by(|a, b| {
            (a.0 - bandwidth_hz)
                .abs()
                .total_cmp(&(b.0 - bandwidth_hz).abs())
        })
        .map_or(0.0, |e| e.1 * 1e-3)
}

/// Accelerometer noise bandwidth (Hz) for A_DLPF_CFG / ACCEL_FCHOICE_B (ACCEL_CONFIG2).
pub fn accel_bandwidth_hz(a_dlpf_cfg: u8, fchoice_b: bool) -> f64 {
    if fchoice_b {
        return 1046.0;
    }
    [218.1, 218.1, 99.0, 44.8, 21.2, 10.2, 5.05, 420.0][usize::from(a_dlpf_cfg & 7)]
}

fn sat16(x: f64) -> i16 {
    x.round().clamp(f64::from(i16::MIN), f64::from(i16::MAX)) as i16
}

/// Raw gyro register values (MPU axes) for a rate in dps.
pub fn quantize_gyro(gyro_dps: &Vector3<f64>, full_scale_dps: u16) -> [i16; 3] {
    let s = gyro_lsb_per_dps(full_scale_dps);
    [
        sat16(gyro_dps.x * s),
        sat16(gyro_dps.y * s),
        sat16(gyro_dps.z * s),
    ]
}

/// Raw accelerometer register values for a specific force in g.
pub fn quantize_accel(accel_g: &Vector3<f64>, full_scale_g: u8) -> [i16; 3] {
    let s = accel_lsb_per_g(full_scale_g);
    [
        sat16(accel_g.x * s),
        sat16(accel_g.y * s),
        sat16(accel_g.z * s),
    ]
}

/// AK8963 ASA adjustment factor (datasheet 8.3.11): Hadj = H ((ASA - 128) / 256 + 1).
pub fn asa_factor(asa: u8) -> f64 {
    (f64::from(asa) - 128.0) / 256.0 + 1.0
}

/// MPU-9250 axes -> AK8963 axes (MPU-9250 product specification 9.1, "orientation of
/// axes"): AK x = MPU y, AK y = MPU x, AK z = -MPU z.
pub fn mpu_to_ak(v: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(v.y, v.x, -v.z)
}

/// AK8963 axes -> MPU-9250 axes (the same swap, it is its own inverse).
pub fn ak_to_mpu(v: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(v.y, v.x, -v.z)
}

/// Raw AK8963 output (AK axes) for a field in uT on the MPU axes, and ST2.HOFL.
///
/// The chip reports raw = H / ((ASA - 128)/256 + 1) / sensitivity, so that the datasheet's
/// adjustment (8.3.11) gives back H: Hadj = raw * ((ASA - 128)/256 + 1) * sensitivity.
pub fn quantize_mag(mag_ut_mpu: &Vector3<f64>, asa: [u8; 3], bits16: bool) -> ([i16; 3], bool) {
    let h = mpu_to_ak(mag_ut_mpu);
    let (sens, lim) = if bits16 {
        (MAG_UT_PER_LSB_16, 32760.0)
    } else {
        (MAG_UT_PER_LSB_14, 8190.0)
    };
    let overflow = h.x.abs() + h.y.abs() + h.z.abs() >= MAG_OVERFLOW_UT;
    let raw = [0, 1, 2].map(|i| {
        let v = h[i] / asa_factor(asa[i]) / sens;
        v.round().clamp(-lim, lim) as i16
    });
    (raw, overflow)
}

/// MPU-9250 temperature register for a die temperature (register map 4.18):
/// TEMP_degC = TEMP_OUT / 333.87 + 21.
pub fn quantize_temperature(celsius: f64) -> i16 {
    sat16((celsius - 21.0) * 333.87)
}

/// Scaled SI values from raw registers, exactly as recordings carry them (and as the agent
/// is expected to compute them): gyro rad/s, accel m/s^2, both MPU axes.
pub fn raw_inertial_to_si(
    gyro: [i16; 3],
    accel: [i16; 3],
    gyro_full_scale_dps: u16,
    accel_full_scale_g: u8,
) -> (Vector3<f64>, Vector3<f64>) {
    let gs = gyro_lsb_per_dps(gyro_full_scale_dps);
    let a_s = accel_lsb_per_g(accel_full_scale_g);
    let g = Vector3::new(gyro[0], gyro[1], gyro[2]).map(|v| (f64::from(v) / gs).to_radians());
    let a = Vector3::new(accel[0], accel[1], accel[2])
        .map(|v| f64::from(v) / a_s * STANDARD_GRAVITY_MPS2);
    (g, a)
}

/// Field in uT on the MPU axes from raw AK8963 registers (ASA applied, axes swapped).
pub fn raw_mag_to_ut(mag: [i16; 3], asa: [u8; 3], bits16: bool) -> Vector3<f64> {
    let sens = if bits16 {
        MAG_UT_PER_LSB_16
    } else {
        MAG_UT_PER_LSB_14
    };
    let ak = Vector3::new(
        f64::from(mag[0]) * asa_factor(asa[0]),
        f64::from(mag[1]) * asa_factor(asa[1]),
        f64::from(mag[2]) * asa_factor(asa[2]),
    ) * sens;
    ak_to_mpu(&ak)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantisation_round_trips_within_half_an_lsb() {
        let g = Vector3::new(12.345, -250.0, 0.01);
        let raw = quantize_gyro(&g, 500);
        let a = Vector3::new(0.1, -0.98, 1.5);
        let araw = quantize_accel(&a, 4);
        let (gs, as_) = raw_inertial_to_si(raw, araw, 500, 4);
        for i in 0..3 {
            assert!((gs[i].to_degrees() - g[i]).abs() <= 0.5 / 65.5 + 1e-12);
            assert!((as_[i] / STANDARD_GRAVITY_MPS2 - a[i]).abs() <= 0.5 / 8192.0 + 1e-12);
        }
        // Full-scale clipping: 600 dps saturates at +-500 dps full scale.
        assert_eq!(
            quantize_gyro(&Vector3::new(600.0, -600.0, 0.0), 500)[0],
            i16::MAX
        );
        assert_eq!(
            quantize_gyro(&Vector3::new(600.0, -600.0, 0.0), 500)[1],
            i16::MIN
        );
    }

    #[test]
    fn mag_raw_applies_asa_the_way_the_chip_reports() {
        // ASA 176: factor (176 - 128)/256 + 1 = 1.1875. A true 30 uT on AK x (= MPU y)
        // reads 30 / 1.1875 / 0.15 = 168.42 -> 168 LSB.
        let (raw, hofl) = quantize_mag(&Vector3::new(0.0, 30.0, 0.0), [176, 128, 128], true);
        assert_eq!(raw, [168, 0, 0]);
        assert!(!hofl);
        let back = raw_mag_to_ut(raw, [176, 128, 128], true);
        assert!((back - Vector3::new(0.0, 30.0, 0.0)).norm() <= 0.5 * 0.15 * 1.1875 + 1e-12);
        // MPU z up = AK z down.
        let (raw, _) = quantize_mag(&Vector3::new(0.0, 0.0, 15.0), [128; 3], true);
        assert_eq!(raw, [0, 0, -100]);
        let (_, hofl) = quantize_mag(&Vector3::new(2000.0, 2000.0, 1000.0), [128; 3], true);
        assert!(hofl);
    }

    #[test]
    fn gyro_noise_matches_the_datasheet_rms_at_92_hz() {
        // Datasheet: 0.01 dps/sqrt(Hz) -> 0.1 dps rms at 92 Hz bandwidth.
        let mut errors = ErrorModel::ideal().draw(&mut SimRng::new(1, 1));
        errors.gyro_noise_dps_per_sqrt_hz = 0.01;
        let mut st = ErrorState::new(errors, 1, 2);
        let n = 20_000;
        let mut acc = 0.0;
        for i in 0..n {
            let (g, _) = st.inertial(
                i as f64 * 0.01,
                &Vector3::zeros(),
                &Vector3::zeros(),
                92.0,
                99.0,
            );
            acc += g.x * g.x;
        }
        let rms = (acc / n as f64).sqrt();
        assert!((rms - 0.01 * 92f64.sqrt()).abs() < 0.004, "{rms}");
    }

    #[test]
    fn drawn_errors_stay_in_the_datasheet_ranges() {
        let m = ErrorModel::mpu9250();
        let mut rng = SimRng::new(5, 5);
        for _ in 0..100 {
            let e = m.draw(&mut rng);
            assert!(e.gyro_bias_dps.amax() <= 3.0);
            assert!(e.accel_offset_mps2.x.abs() <= 0.060 * STANDARD_GRAVITY_MPS2);
            assert!(e.accel_offset_mps2.z.abs() <= 0.080 * STANDARD_GRAVITY_MPS2);
            assert!(e.mag_hard_iron_ut.amax() <= 500.0 * 0.15);
            assert!((e.mag_soft_iron - e.mag_soft_iron.transpose()).norm() == 0.0);
            assert!(e.mag_asa.iter().all(|a| (160..=200).contains(a)));
        }
    }
}
