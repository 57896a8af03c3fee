//! Shared by the BROAD tests, the `broad` example and the throughput bench: loading the
//! BROAD trials (Laidig, Caruso, Cereatti, Seel 2021, CC BY 4.0), running our filter and
//! the peers (VQF via vqf-rs, a textbook Madgwick) on the same input.
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};

use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use telearm_motion::ekf::{FilterSettings, ImuSample, OrientationFilter};
use telearm_motion::metrics::{RmseAccumulator, RmseDeg};

/// The BROAD folder: `TELEARM_BROAD_DIR`, else `../shared/data/broad` beside the repo.
pub fn broad_dir() -> Option<PathBuf> {
    if let Ok(d) = std::env::var("TELEARM_BROAD_DIR") {
        let p = PathBuf::from(d);
        if p.is_dir() {
            return Some(p);
        }
    }
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/broad");
    p.is_dir().then_some(p)
}

/// Trial names present in the folder, sorted.
pub fn trial_names(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok())
                .filter_map(|e| {
                    let n = e.file_name().to_string_lossy().to_string();
                    n.strip_suffix(".imu.csv.gz").map(str::to_string)
                })
                .collect()
        })
        .unwrap_or_default();
    names.sort();
    names
}

pub struct Trial {
    pub name: String,
    /// Nominal sampling period (s).
    pub dt_s: f64,
    pub imu: Vec<ImuSample>,
    pub truth: Vec<UnitQuaternion<f64>>,
    pub movement: Vec<bool>,
}

fn read_gz_lines(path: &Path) -> Vec<String> {
    let f = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    BufReader::new(flate2::read::GzDecoder::new(f))
        .lines()
        .skip(1)
        .map(|l| l.unwrap())
        .collect()
}

fn parse(s: &str) -> f64 {
    let s = s.trim();
    if s.is_empty() {
        f64::NAN
    } else {
        s.parse().unwrap_or(f64::NAN)
    }
}

pub fn load_trial(dir: &Path, name: &str) -> Trial {
    let imu: Vec<ImuSample> = read_gz_lines(&dir.join(format!("{name}.imu.csv.gz")))
        .iter()
        .map(|l| {
            let v: Vec<f64> = l.split(',').map(parse).collect();
            let mag = Vector3::new(v[7], v[8], v[9]);
            ImuSample {
                t_s: v[0],
                gyro_rad_s: Vector3::new(v[1], v[2], v[3]),
                accel_m_s2: Vector3::new(v[4], v[5], v[6]),
                mag: mag.iter().all(|x| x.is_finite()).then_some(mag),
            }
        })
        .collect();
    let mut truth = Vec::with_capacity(imu.len());
    let mut movement = Vec::with_capacity(imu.len());
    for l in read_gz_lines(&dir.join(format!("{name}.truth.csv.gz"))) {
        let v: Vec<f64> = l.split(',').map(parse).collect();
        truth.push(UnitQuaternion::new_unchecked(Quaternion::new(
            v[1], v[2], v[3], v[4],
        )));
        movement.push(v[5] == 1.0);
    }
    assert_eq!(
        imu.len(),
        truth.len(),
        "{name}: imu and truth lengths differ"
    );
    let dt_s = (imu[imu.len() - 1].t_s - imu[0].t_s) / (imu.len() - 1) as f64;
    Trial {
        name: name.to_string(),
        dt_s,
        imu,
        truth,
        movement,
    }
}

/// MPU-9250-like version of a trial: gyro/accel averaged over `factor` samples (the
/// sensor's own decimation filter), magnetometer kept only when a `mag_hz` clock ticks
/// (empty in between), truth taken at the last sample of each block.
pub fn downsample(trial: &Trial, factor: usize, mag_hz: f64) -> Trial {
    let mut imu = Vec::new();
    let mut truth = Vec::new();
    let mut movement = Vec::new();
    let mut last_mag_tick = -1i64;
    for chunk_start in (0..trial.imu.len() + 1 - factor).step_by(factor) {
        let block = &trial.imu[chunk_start..chunk_start + factor];
        let last = chunk_start + factor - 1;
        let n = factor as f64;
        let gyro = block.iter().map(|s| s.gyro_rad_s).sum::<Vector3<f64>>() / n;
        let accel = block.iter().map(|s| s.accel_m_s2).sum::<Vector3<f64>>() / n;
        let t_s = trial.imu[last].t_s;
        let tick = (t_s * mag_hz).floor() as i64;
        let mag = if tick != last_mag_tick {
            last_mag_tick = tick;
            trial.imu[last].mag
        } else {
            None
        };
        imu.push(ImuSample {
            t_s,
            gyro_rad_s: gyro,
            accel_m_s2: accel,
            mag,
        });
        truth.push(trial.truth[last]);
        movement.push(trial.movement[last]);
    }
    Trial {
        name: trial.name.clone(),
        dt_s: trial.dt_s * factor as f64,
        imu,
        truth,
        movement,
    }
}

pub fn score(trial: &Trial, est: &[UnitQuaternion<f64>]) -> RmseDeg {
    let mut acc = RmseAccumulator::new();
    for ((e, t), &m) in est.iter().zip(&trial.truth).zip(&trial.movement) {
        if m {
            acc.add(e, t);
        }
    }
    acc.finish()
}

pub fn run_ours(trial: &Trial, settings: &FilterSettings) -> Vec<UnitQuaternion<f64>> {
    let mut f = OrientationFilter::new(*settings);
    trial.imu.iter().map(|s| f.update(s)).collect()
}

/// VQF (vqf-rs 0.3, default parameters), 9D or 6D output; magnetometer period given
/// separately for data where it runs slower than the gyroscope.
pub fn run_vqf(trial: &Trial, use_mag: bool, mag_dt_s: f64) -> Vec<UnitQuaternion<f64>> {
    let mut v = vqf_rs::VQF::new(trial.dt_s, None, Some(mag_dt_s), None);
    trial
        .imu
        .iter()
        .map(|s| {
            let g = [s.gyro_rad_s.x, s.gyro_rad_s.y, s.gyro_rad_s.z];
            let a = [s.accel_m_s2.x, s.accel_m_s2.y, s.accel_m_s2.z];
            let m = if use_mag {
                s.mag.map(|m| [m.x, m.y, m.z])
            } else {
                None
            };
            v.update(g, a, m);
            let q = if use_mag { v.quat_9d() } else { v.quat_6d() };
            UnitQuaternion::new_normalize(Quaternion::new(q.0, q.1, q.2, q.3))
        })
        .collect()
}

/// Textbook Madgwick MARG filter (Madgwick, Harrison, Vaidyanathan 2011, "Estimation of
/// IMU and MARG orientation using a gradient descent algorithm", eqs. 25-33), written out
/// here instead of the `ahrs` crate, which pulls nalgebra 0.34 beside our 0.35.
/// Earth frame of the paper: x = magnetic north, z up (NWU); converted to ENU on output.
pub struct Madgwick {
    /// q = (w, x, y, z), sensor -> NWU earth.
    q: [f64; 4],
    pub beta: f64,
}

impl Madgwick {
    /// Starts at `initial` (ENU), so it is compared from the same first-sample state.
    pub fn new(initial_enu: UnitQuaternion<f64>, beta: f64) -> Self {
        let q = enu_to_nwu() * initial_enu;
        Madgwick {
            q: [q.w, q.i, q.j, q.k],
            beta,
        }
    }

    pub fn update(
        &mut self,
        dt: f64,
        g: Vector3<f64>,
        a: Vector3<f64>,
        m: Option<Vector3<f64>>,
    ) -> UnitQuaternion<f64> {
        let [q0, q1, q2, q3] = self.q;
        // Rate of change from the gyroscope: 0.5 q (x) (0, w)
        let mut qd = [
            0.5 * (-q1 * g.x - q2 * g.y - q3 * g.z),
            0.5 * (q0 * g.x + q2 * g.z - q3 * g.y),
            0.5 * (q0 * g.y - q1 * g.z + q3 * g.x),
            0.5 * (q0 * g.z + q1 * g.y - q2 * g.x),
        ];
        if a.norm() > 0.0 {
            let a = a.normalize();
            let s = match m.filter(|m| m.norm() > 0.0) {
                Some(m) => {
                    let m = m.normalize();
                    // Reference field in the earth frame: h = q m q*, b = (sqrt(hx^2+hy^2), 0, hz)
                    let qq = UnitQuaternion::new_unchecked(Quaternion::new(q0, q1, q2, q3));
                    let h = qq * m;
                    let bx = (h.x * h.x + h.y * h.y).sqrt();
                    let bz = h.z;
                    // Objective f (eq. 31) and Jacobian J (eq. 32) stacked for g and b.
                    let f = [
                        2.0 * (q1 * q3 - q0 * q2) - a.x,
                        2.0 * (q0 * q1 + q2 * q3) - a.y,
                        2.0 * (0.5 - q1 * q1 - q2 * q2) - a.z,
                        2.0 * bx * (0.5 - q2 * q2 - q3 * q3) + 2.0 * bz * (q1 * q3 - q0 * q2) - m.x,
                        2.0 * bx * (q1 * q2 - q0 * q3) + 2.0 * bz * (q0 * q1 + q2 * q3) - m.y,
                        2.0 * bx * (q0 * q2 + q1 * q3) + 2.0 * bz * (0.5 - q1 * q1 - q2 * q2) - m.z,
                    ];
                    let j = [
                        [-2.0 * q2, 2.0 * q3, -2.0 * q0, 2.0 * q1],
                        [2.0 * q1, 2.0 * q0, 2.0 * q3, 2.0 * q2],
                        [0.0, -4.0 * q1, -4.0 * q2, 0.0],
                        [
                            -2.0 * bz * q2,
                            2.0 * bz * q3,
                            -4.0 * bx * q2 - 2.0 * bz * q0,
                            -4.0 * bx * q3 + 2.0 * bz * q1,
                        ],
                        [
                            -2.0 * bx * q3 + 2.0 * bz * q1,
                            2.0 * bx * q2 + 2.0 * bz * q0,
                            2.0 * bx * q1 + 2.0 * bz * q3,
                            -2.0 * bx * q0 + 2.0 * bz * q2,
                        ],
                        [
                            2.0 * bx * q2,
                            2.0 * bx * q3 - 4.0 * bz * q1,
                            2.0 * bx * q0 - 4.0 * bz * q2,
                            2.0 * bx * q1,
                        ],
                    ];
                    grad(&j, &f)
                }
                None => {
                    let f = [
                        2.0 * (q1 * q3 - q0 * q2) - a.x,
                        2.0 * (q0 * q1 + q2 * q3) - a.y,
                        2.0 * (0.5 - q1 * q1 - q2 * q2) - a.z,
                    ];
                    let j = [
                        [-2.0 * q2, 2.0 * q3, -2.0 * q0, 2.0 * q1],
                        [2.0 * q1, 2.0 * q0, 2.0 * q3, 2.0 * q2],
                        [0.0, -4.0 * q1, -4.0 * q2, 0.0],
                    ];
                    grad(&j, &f)
                }
            };
            let n = (s[0] * s[0] + s[1] * s[1] + s[2] * s[2] + s[3] * s[3]).sqrt();
            if n > 0.0 {
                for i in 0..4 {
                    qd[i] -= self.beta * s[i] / n;
                }
            }
        }
        let mut q = [
            q0 + qd[0] * dt,
            q1 + qd[1] * dt,
            q2 + qd[2] * dt,
            q3 + qd[3] * dt,
        ];
        let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
        for v in &mut q {
            *v /= n;
        }
        self.q = q;
        enu_to_nwu().inverse()
            * UnitQuaternion::new_unchecked(Quaternion::new(q[0], q[1], q[2], q[3]))
    }
}

fn grad<const N: usize>(j: &[[f64; 4]; N], f: &[f64; N]) -> [f64; 4] {
    let mut s = [0.0; 4];
    for r in 0..N {
        for c in 0..4 {
            s[c] += j[r][c] * f[r];
        }
    }
    s
}

/// Rotation taking ENU coordinates to NWU (x north, y west, z up): -90 deg about z.
fn enu_to_nwu() -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -std::f64::consts::FRAC_PI_2)
}

pub fn run_madgwick(trial: &Trial, use_mag: bool, beta: f64) -> Vec<UnitQuaternion<f64>> {
    let settings = FilterSettings {
        use_magnetometer: use_mag,
        ..FilterSettings::default()
    };
    // Same initial orientation as ours (from the first sample).
    let mut init = OrientationFilter::new(settings);
    let q0 = init.update(&trial.imu[0]);
    let mut mw = Madgwick::new(q0, beta);
    let mut last_t = trial.imu[0].t_s;
    trial
        .imu
        .iter()
        .map(|s| {
            let dt = (s.t_s - last_t).max(0.0);
            last_t = s.t_s;
            mw.update(
                dt,
                s.gyro_rad_s,
                s.accel_m_s2,
                if use_mag { s.mag } else { None },
            )
        })
        .collect()
}
