//! Sensor calibration: gyroscope bias, accelerometer six-orientation fit, magnetometer ellipsoid fit.
//!
//! Pure math and small incremental state machines, no I/O: the interactive CLI pushes
//! samples, asks for progress, and finally calls `finish()`, which returns a result or a
//! refusal saying what to do. Results are plain serde structs (arrays, SI units) meant to
//! be written to a human-readable file. Derivations: docs/calibration.md.

use nalgebra::{Matrix3, SMatrix, SVector, SymmetricEigen, Vector3};
use serde::{Deserialize, Serialize};

use crate::ekf::ImuSample;

/// Standard gravity (m/s^2): the six-orientation fit scales each axis to it.
pub const GRAVITY_M_S2: f64 = 9.80665;

/// Why a calibration was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibrationError {
    #[error(
        "not enough still samples ({got} of {needed}): keep the sensor still on the table longer"
    )]
    TooFewSamples { got: usize, needed: usize },
    #[error(
        "the sensor moved during the recording (gyro spread {spread_dps:.2} dps): put it on a table and do not touch it"
    )]
    NotStill { spread_dps: f64 },
    #[error(
        "faces not covered: {missing}; hold the sensor still with each of these axes pointing up"
    )]
    FacesMissing { missing: String },
    #[error(
        "axis {axis} reads {plus:.3} up and {minus:.3} down (m/s^2): the two faces are not opposite; repeat that axis"
    )]
    InconsistentAxis { axis: char, plus: f64, minus: f64 },
    #[error(
        "magnetometer coverage {coverage:.0} % of directions (need {required:.0} %): keep turning the sensor slowly through every direction, figure-eight style"
    )]
    PoorCoverage { coverage: f64, required: f64 },
    #[error(
        "magnetometer data do not fit an ellipsoid (relative residual {residual:.3}, limit {limit:.3}): move away from metal and magnets and repeat"
    )]
    PoorFit { residual: f64, limit: f64 },
    #[error(
        "magnetometer fit is degenerate ({reason}): turn the sensor through more directions and repeat"
    )]
    Degenerate { reason: String },
}

// ---------------------------------------------------------------------------------------
// Stillness

/// "Held still enough": the spread of gyroscope and accelerometer over a sliding window
/// stays below thresholds. Window statistics by exponential moving mean and variance
/// (time constant `window_s`), so it costs O(1) per sample and needs no buffer.
#[derive(Debug, Clone)]
pub struct StillnessDetector {
    /// Averaging time (s). Default 0.5 s.
    pub window_s: f64,
    /// Max gyroscope standard deviation on any axis (rad/s). Default 0.5 dps: the MPU-9250 noise is
    /// 0.1 dps rms at 92 Hz bandwidth, a hand holding the sensor shakes ~1-5 dps.
    pub gyro_sigma_max_rad_s: f64,
    /// Max accelerometer standard deviation on any axis (m/s^2). Default 0.05 (about 5 mg; the
    /// datasheet noise is ~3 mg rms at 100 Hz).
    pub accel_sigma_max_m_s2: f64,
    /// How long the spread must stay below the thresholds (s). Default 1 s.
    pub hold_s: f64,
    mean_g: Vector3<f64>,
    var_g: Vector3<f64>,
    mean_a: Vector3<f64>,
    var_a: Vector3<f64>,
    started: bool,
    still_for_s: f64,
}

impl Default for StillnessDetector {
    fn default() -> Self {
        StillnessDetector {
            window_s: 0.5,
            gyro_sigma_max_rad_s: 0.5f64.to_radians(),
            accel_sigma_max_m_s2: 0.05,
            hold_s: 1.0,
            mean_g: Vector3::zeros(),
            var_g: Vector3::zeros(),
            mean_a: Vector3::zeros(),
            var_a: Vector3::zeros(),
            started: false,
            still_for_s: 0.0,
        }
    }
}

impl StillnessDetector {
    /// Pushes one sample taken `dt_s` after the previous; returns whether the sensor has
    /// been still for at least `hold_s`.
    pub fn push(
        &mut self,
        dt_s: f64,
        gyro_rad_s: &Vector3<f64>,
        accel_m_s2: &Vector3<f64>,
    ) -> bool {
        if !self.started {
            self.mean_g = *gyro_rad_s;
            self.mean_a = *accel_m_s2;
            self.started = true;
            return false;
        }
        let alpha = (dt_s / (self.window_s + dt_s)).clamp(0.0, 1.0);
        let dg = gyro_rad_s - self.mean_g;
        let da = accel_m_s2 - self.mean_a;
        // A jump far outside the still band (the sensor was turned to another face)
        // restarts the statistics, so stillness is seen `hold_s` after it settles instead
        // of after the exponential window has forgotten the jump.
        if dg.amax() > 10.0 * self.gyro_sigma_max_rad_s
            || da.amax() > 10.0 * self.accel_sigma_max_m_s2
        {
            self.mean_g = *gyro_rad_s;
            self.mean_a = *accel_m_s2;
            self.var_g = Vector3::zeros();
            self.var_a = Vector3::zeros();
            self.still_for_s = 0.0;
            return false;
        }
        self.mean_g += alpha * dg;
        self.mean_a += alpha * da;
        // Exponentially weighted variance (West 1979 update).
        self.var_g = (1.0 - alpha) * (self.var_g + alpha * dg.component_mul(&dg));
        self.var_a = (1.0 - alpha) * (self.var_a + alpha * da.component_mul(&da));
        // Per-axis spread (the worst axis) against the thresholds.
        let still = self.var_g.max().sqrt() < self.gyro_sigma_max_rad_s
            && self.var_a.max().sqrt() < self.accel_sigma_max_m_s2;
        self.still_for_s = if still { self.still_for_s + dt_s } else { 0.0 };
        self.is_still()
    }

    pub fn is_still(&self) -> bool {
        self.still_for_s >= self.hold_s
    }
}

// ---------------------------------------------------------------------------------------
// Gyroscope bias

/// Gyroscope bias from a still recording (thesis 3.2.2.1): the mean rate.
#[derive(Debug, Clone, Default)]
pub struct GyroBiasCalibrator {
    n: usize,
    mean: Vector3<f64>,
    m2: Vector3<f64>,
}

/// Result of the gyroscope calibration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GyroCalibration {
    /// Bias to subtract (rad/s, sensor frame).
    pub bias_rad_s: [f64; 3],
    /// Standard deviation of the readings (rad/s), a check of the sensor noise.
    pub noise_rad_s: [f64; 3],
    pub samples: usize,
}

impl GyroBiasCalibrator {
    /// Minimum number of samples for a result.
    pub const MIN_SAMPLES: usize = 200;
    /// Largest per-axis spread accepted (rad/s): 1 dps (ten times the datasheet noise).
    pub const MAX_SPREAD_RAD_S: f64 = 1.0 * std::f64::consts::PI / 180.0;

    pub fn new() -> Self {
        Self::default()
    }

    /// Adds one reading (rad/s). Welford's running mean and variance.
    pub fn push(&mut self, gyro_rad_s: &Vector3<f64>) {
        self.n += 1;
        let d = gyro_rad_s - self.mean;
        self.mean += d / self.n as f64;
        self.m2 += d.component_mul(&(gyro_rad_s - self.mean));
    }

    pub fn samples(&self) -> usize {
        self.n
    }

    pub fn finish(&self) -> Result<GyroCalibration, CalibrationError> {
        if self.n < Self::MIN_SAMPLES {
            return Err(CalibrationError::TooFewSamples {
                got: self.n,
                needed: Self::MIN_SAMPLES,
            });
        }
        let sd = (self.m2 / (self.n - 1) as f64).map(f64::sqrt);
        let spread = sd.max();
        if spread > Self::MAX_SPREAD_RAD_S {
            return Err(CalibrationError::NotStill {
                spread_dps: spread.to_degrees(),
            });
        }
        Ok(GyroCalibration {
            bias_rad_s: self.mean.into(),
            noise_rad_s: sd.into(),
            samples: self.n,
        })
    }
}

// ---------------------------------------------------------------------------------------
// Accelerometer six-orientation

/// One of the six faces: the sensor axis pointing up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Face {
    XUp,
    XDown,
    YUp,
    YDown,
    ZUp,
    ZDown,
}

impl Face {
    pub const ALL: [Face; 6] = [
        Face::XUp,
        Face::XDown,
        Face::YUp,
        Face::YDown,
        Face::ZUp,
        Face::ZDown,
    ];

    fn index(self) -> usize {
        self as usize
    }

    /// The face whose axis is closest to the measured up direction (within 25 deg).
    pub fn from_accel(a: &Vector3<f64>) -> Option<Face> {
        let n = a.norm();
        if n < 1e-6 {
            return None;
        }
        let (axis, v) = a
            .iter()
            .enumerate()
            .max_by(|x, y| x.1.abs().total_cmp(&y.1.abs()))?;
        if v.abs() / n < 25f64.to_radians().cos() {
            return None;
        }
        Some(match (axis, *v > 0.0) {
            (0, true) => Face::XUp,
            (0, false) => Face::XDown,
            (1, true) => Face::YUp,
            (1, false) => Face::YDown,
            (2, true) => Face::ZUp,
            _ => Face::ZDown,
        })
    }

    /// The side facing up, as shown to the patient ("+X up").
    pub fn name(self) -> &'static str {
        match self {
            Face::XUp => "+X up",
            Face::XDown => "-X up",
            Face::YUp => "+Y up",
            Face::YDown => "-Y up",
            Face::ZUp => "+Z up",
            Face::ZDown => "-Z up",
        }
    }
}

/// Progress of the six-orientation procedure.
#[derive(Debug, Clone, PartialEq)]
pub struct SixFaceProgress {
    /// Faces with enough still samples, in `Face::ALL` order.
    pub covered: [bool; 6],
    /// The face the sensor rests on now, if any.
    pub current: Option<Face>,
    /// Whether the sensor is held still now.
    pub still: bool,
}

/// Accelerometer offsets and scales from six static orientations (thesis 3.2.2.1, 4.2):
/// per axis, with `m+` and `m-` the mean readings with the axis up and down,
/// offset = (m+ + m-)/2 and scale = (m+ - m-)/(2 g).
#[derive(Debug, Clone)]
pub struct AccelSixFaceCalibrator {
    pub stillness: StillnessDetector,
    /// Still samples needed per face. Default 100.
    pub samples_per_face: usize,
    sums: [Vector3<f64>; 6],
    counts: [usize; 6],
    current: Option<Face>,
}

/// Accelerometer calibration: `a = (raw - offset) / scale` per axis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AccelCalibration {
    pub offset_m_s2: [f64; 3],
    pub scale: [f64; 3],
}

impl AccelCalibration {
    pub fn apply(&self, raw_m_s2: &Vector3<f64>) -> Vector3<f64> {
        Vector3::from_fn(|i, _| (raw_m_s2[i] - self.offset_m_s2[i]) / self.scale[i])
    }
}

impl Default for AccelSixFaceCalibrator {
    fn default() -> Self {
        AccelSixFaceCalibrator {
            stillness: StillnessDetector::default(),
            samples_per_face: 100,
            sums: [Vector3::zeros(); 6],
            counts: [0; 6],
            current: None,
        }
    }
}

impl AccelSixFaceCalibrator {
    pub fn new() -> Self {
        Self::default()
    }

    /// Pushes one reading (`dt_s` after the previous); only still samples are used.
    pub fn push(&mut self, dt_s: f64, gyro_rad_s: &Vector3<f64>, accel_m_s2: &Vector3<f64>) {
        let still = self.stillness.push(dt_s, gyro_rad_s, accel_m_s2);
        self.current = Face::from_accel(accel_m_s2);
        if let (true, Some(face)) = (still, self.current) {
            self.sums[face.index()] += accel_m_s2;
            self.counts[face.index()] += 1;
        }
    }

    pub fn progress(&self) -> SixFaceProgress {
        let mut covered = [false; 6];
        for (c, n) in covered.iter_mut().zip(self.counts) {
            *c = n >= self.samples_per_face;
        }
        SixFaceProgress {
            covered,
            current: self.current,
            still: self.stillness.is_still(),
        }
    }

    pub fn finish(&self) -> Result<AccelCalibration, CalibrationError> {
        let progress = self.progress();
        let missing: Vec<&str> = Face::ALL
            .iter()
            .zip(progress.covered)
            .filter(|(_, c)| !c)
            .map(|(f, _)| f.name())
            .collect();
        if !missing.is_empty() {
            return Err(CalibrationError::FacesMissing {
                missing: missing.join(", "),
            });
        }
        let mean = |f: Face| self.sums[f.index()] / self.counts[f.index()] as f64;
        let mut offset = [0.0; 3];
        let mut scale = [0.0; 3];
        for (axis, (up, down)) in [
            (Face::XUp, Face::XDown),
            (Face::YUp, Face::YDown),
            (Face::ZUp, Face::ZDown),
        ]
        .into_iter()
        .enumerate()
        {
            let plus = mean(up)[axis];
            let minus = mean(down)[axis];
            let s = (plus - minus) / (2.0 * GRAVITY_M_S2);
            // The datasheet allows +-3 % sensitivity and +-80 mg offsets; a scale outside
            // 0.8..1.2 means the faces were not really opposite.
            if !(0.8..=1.2).contains(&s) {
                return Err(CalibrationError::InconsistentAxis {
                    axis: ['X', 'Y', 'Z'][axis],
                    plus,
                    minus,
                });
            }
            offset[axis] = (plus + minus) / 2.0;
            scale[axis] = s;
        }
        Ok(AccelCalibration {
            offset_m_s2: offset,
            scale,
        })
    }
}

// ---------------------------------------------------------------------------------------
// Magnetometer ellipsoid fit

/// Directions of a once-subdivided icosahedron (12 vertices + 30 edge midpoints = 42
/// nearly equal-area bins); coverage is the fraction of bins whose nearest direction
/// received a sample.
fn icosphere_42() -> Vec<Vector3<f64>> {
    let p = (1.0 + 5f64.sqrt()) / 2.0;
    let mut v: Vec<Vector3<f64>> = Vec::with_capacity(42);
    for &(a, b) in &[(1.0, p), (-1.0, p), (1.0, -p), (-1.0, -p)] {
        v.push(Vector3::new(0.0, a, b).normalize());
        v.push(Vector3::new(a, b, 0.0).normalize());
        v.push(Vector3::new(b, 0.0, a).normalize());
    }
    // Edge midpoints: the 30 vertex pairs at the (minimal) edge length.
    let mut edge = f64::INFINITY;
    for i in 0..12 {
        for j in (i + 1)..12 {
            edge = edge.min((v[i] - v[j]).norm());
        }
    }
    let mut mids = Vec::with_capacity(30);
    for i in 0..12 {
        for j in (i + 1)..12 {
            if ((v[i] - v[j]).norm() - edge).abs() < 1e-9 {
                mids.push((v[i] + v[j]).normalize());
            }
        }
    }
    v.extend(mids);
    v
}

/// Quality of a magnetometer fit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MagQuality {
    /// Fraction of the 42 icosphere bins that received a sample (0..1).
    pub coverage: f64,
    /// RMS of (|calibrated| - 1) over the samples: 0 for a perfect ellipsoid.
    pub residual_rms: f64,
    /// Field strength in the input unit (radius of the sphere the fit maps onto).
    pub field_strength: f64,
    pub samples: usize,
}

/// Magnetometer calibration `h = A^-1 (h_m - b)` (BRIEF.md model), giving a unit-norm
/// field; multiply by `quality.field_strength` for the input unit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MagCalibration {
    /// Hard-iron offset b (input unit).
    pub hard_iron: [f64; 3],
    /// Soft-iron correction A^-1, row-major (symmetric; per input unit).
    pub soft_iron_inv: [[f64; 3]; 3],
    pub quality: MagQuality,
}

impl MagCalibration {
    /// Calibrated, unit-norm field.
    pub fn apply(&self, raw: &Vector3<f64>) -> Vector3<f64> {
        let a = Matrix3::from_fn(|r, c| self.soft_iron_inv[r][c]);
        a * (raw - Vector3::from(self.hard_iron))
    }
}

/// Progress of the magnetometer procedure.
#[derive(Debug, Clone, PartialEq)]
pub struct MagProgress {
    /// Fraction of directions covered so far (0..1), around the running centre estimate.
    pub coverage: f64,
    pub samples: usize,
}

/// Incremental magnetometer calibrator: keeps the normal equations of the quadric fit
/// (10x10, no sample buffer) and a bounded set of samples for the coverage and residual.
#[derive(Debug, Clone)]
pub struct MagEllipsoidCalibrator {
    /// Required coverage (0..1). Default 0.7.
    pub min_coverage: f64,
    /// Largest accepted relative residual. Default 0.05.
    pub max_residual: f64,
    /// Minimum number of samples. Default 200.
    pub min_samples: usize,
    dtd: SMatrix<f64, 10, 10>,
    kept: Vec<Vector3<f64>>,
    min: Vector3<f64>,
    max: Vector3<f64>,
    n: usize,
    bins: Vec<Vector3<f64>>,
}

impl Default for MagEllipsoidCalibrator {
    fn default() -> Self {
        MagEllipsoidCalibrator {
            min_coverage: 0.7,
            max_residual: 0.05,
            min_samples: 200,
            dtd: SMatrix::zeros(),
            kept: Vec::new(),
            min: Vector3::repeat(f64::INFINITY),
            max: Vector3::repeat(f64::NEG_INFINITY),
            n: 0,
            bins: icosphere_42(),
        }
    }
}

/// Samples kept for coverage and residual (a thinning keeps memory bounded).
const MAG_KEEP_MAX: usize = 4096;

/// SplitMix64 (Steele, Lea, Flood 2014): a deterministic hash of the sample count for
/// the reservoir, so a calibration is reproducible.
fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Design row of the quadric x^T M x + n^T x + d = 0 (eq. C3 of docs/calibration.md).
fn quadric_row(x: &Vector3<f64>) -> SVector<f64, 10> {
    SVector::<f64, 10>::from_column_slice(&[
        x.x * x.x,
        x.y * x.y,
        x.z * x.z,
        2.0 * x.x * x.y,
        2.0 * x.x * x.z,
        2.0 * x.y * x.z,
        x.x,
        x.y,
        x.z,
        1.0,
    ])
}

impl MagEllipsoidCalibrator {
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds one raw reading (any consistent unit). Non-finite readings are ignored.
    pub fn push(&mut self, raw: &Vector3<f64>) {
        if !raw.iter().all(|v| v.is_finite()) {
            return;
        }
        self.n += 1;
        // Normal equations accumulate in a scaled frame for conditioning: the scale is
        // fixed from the first sample (raw LSB can be ~1e3).
        let r = quadric_row(raw);
        self.dtd += r * r.transpose();
        self.min = self.min.inf(raw);
        self.max = self.max.sup(raw);
        if self.kept.len() < MAG_KEEP_MAX {
            self.kept.push(*raw);
        } else {
            // Reservoir sampling (Vitter's algorithm R): reading n replaces a random slot
            // with probability MAX/n, so the kept set stays a uniform sample of the whole
            // recording. (Replacing slot n*k mod MAX, as before, kept only the last MAX
            // readings, ~41 s at 100 Hz: coverage then never grew past what the last 41 s
            // had turned through, 50-69 % for some simulated tumbles even after 4 min.)
            let j = (splitmix64(self.n as u64) % self.n as u64) as usize;
            if let Some(slot) = self.kept.get_mut(j) {
                *slot = *raw;
            }
        }
    }

    fn coverage_around(&self, centre: &Vector3<f64>, shape: Option<&Matrix3<f64>>) -> f64 {
        let mut hit = vec![false; self.bins.len()];
        for x in &self.kept {
            let mut d = x - centre;
            if let Some(s) = shape {
                d = s * d;
            }
            if d.norm() == 0.0 {
                continue;
            }
            let d = d.normalize();
            let (best, _) =
                self.bins
                    .iter()
                    .enumerate()
                    .fold((0, f64::NEG_INFINITY), |acc, (i, b)| {
                        let c = b.dot(&d);
                        if c > acc.1 { (i, c) } else { acc }
                    });
            hit[best] = true;
        }
        hit.iter().filter(|h| **h).count() as f64 / self.bins.len() as f64
    }

    /// Coverage so far, around the centre of the bounding box (a cheap running estimate
    /// of the hard-iron offset).
    pub fn progress(&self) -> MagProgress {
        let coverage = if self.n == 0 {
            0.0
        } else {
            self.coverage_around(&((self.min + self.max) / 2.0), None)
        };
        MagProgress {
            coverage,
            samples: self.n,
        }
    }

    /// Fits the ellipsoid and returns the calibration, or a refusal saying why.
    pub fn finish(&self) -> Result<MagCalibration, CalibrationError> {
        if self.n < self.min_samples {
            return Err(CalibrationError::TooFewSamples {
                got: self.n,
                needed: self.min_samples,
            });
        }
        // Algebraic fit: minimise |D v| subject to |v| = 1 -> v = eigenvector of D^T D with
        // the smallest eigenvalue (eq. C4). Scale and centre the data first so the 10
        // monomials have comparable magnitude (Hartley-style normalisation).
        let centre0 = (self.min + self.max) / 2.0;
        let scale0 = ((self.max - self.min).max() / 2.0).max(1e-12);
        let mut dtd: SMatrix<f64, 10, 10> = SMatrix::zeros();
        if self.n <= MAG_KEEP_MAX {
            for x in &self.kept {
                let r = quadric_row(&((x - centre0) / scale0));
                dtd += r * r.transpose();
            }
        } else {
            // Transform the accumulated normal equations: row(x') = T row(x) for the affine
            // change x' = (x - c)/s, which is linear in the monomials.
            let t = monomial_transform(&centre0, scale0);
            dtd = t * self.dtd * t.transpose();
        }
        let eig = SymmetricEigen::new(dtd);
        let (imin, _) =
            eig.eigenvalues
                .iter()
                .enumerate()
                .fold(
                    (0, f64::INFINITY),
                    |acc, (i, &l)| if l < acc.1 { (i, l) } else { acc },
                );
        let v = eig.eigenvectors.column(imin).into_owned();
        let mut m = Matrix3::new(v[0], v[3], v[4], v[3], v[1], v[5], v[4], v[5], v[2]);
        let mut nvec = Vector3::new(v[6], v[7], v[8]);
        let mut d = v[9];
        // The sign of v is arbitrary; choose the one with M positive (semi)definite.
        if m.trace() < 0.0 {
            m = -m;
            nvec = -nvec;
            d = -d;
        }
        let me = SymmetricEigen::new(m);
        if me.eigenvalues.min() <= 0.0 {
            return Err(CalibrationError::Degenerate {
                reason: "the fitted quadric is not an ellipsoid".into(),
            });
        }
        let m_inv = me.eigenvectors
            * Matrix3::from_diagonal(&me.eigenvalues.map(|l| 1.0 / l))
            * me.eigenvectors.transpose();
        // Centre b = -M^-1 n / 2 and k = b^T M b - d (eqs. C6, C7), in the scaled frame.
        let b_s = -(m_inv * nvec) / 2.0;
        let k = b_s.dot(&(m * b_s)) - d;
        if k <= 0.0 {
            return Err(CalibrationError::Degenerate {
                reason: "negative ellipsoid scale".into(),
            });
        }
        // A^-1 = (M / k)^(1/2), symmetric square root (eq. C8).
        let sqrt_q = me.eigenvectors
            * Matrix3::from_diagonal(&me.eigenvalues.map(|l| (l / k).sqrt()))
            * me.eigenvectors.transpose();
        // Back to input units: x' = (x - c)/s, so h = sqrt_q ((x - c)/s - b_s)
        //  = (sqrt_q / s) (x - (c + s b_s)).
        let hard = centre0 + b_s * scale0;
        let soft = sqrt_q / scale0;
        let axis_ratio = me.eigenvalues.max() / me.eigenvalues.min();
        if axis_ratio > 9.0 {
            // Semi-axes differ by more than 3x: not soft iron, a bad recording.
            return Err(CalibrationError::Degenerate {
                reason: format!("semi-axis ratio {:.1}", axis_ratio.sqrt()),
            });
        }
        let mut sum_sq = 0.0;
        for x in &self.kept {
            let r = (soft * (x - hard)).norm() - 1.0;
            sum_sq += r * r;
        }
        let residual_rms = (sum_sq / self.kept.len() as f64).sqrt();
        let coverage = self.coverage_around(&hard, Some(&soft));
        let field_strength = 1.0 / soft.determinant().abs().cbrt();
        let quality = MagQuality {
            coverage,
            residual_rms,
            field_strength,
            samples: self.n,
        };
        if coverage < self.min_coverage {
            return Err(CalibrationError::PoorCoverage {
                coverage: coverage * 100.0,
                required: self.min_coverage * 100.0,
            });
        }
        if residual_rms > self.max_residual {
            return Err(CalibrationError::PoorFit {
                residual: residual_rms,
                limit: self.max_residual,
            });
        }
        Ok(MagCalibration {
            hard_iron: hard.into(),
            soft_iron_inv: [
                [soft[(0, 0)], soft[(0, 1)], soft[(0, 2)]],
                [soft[(1, 0)], soft[(1, 1)], soft[(1, 2)]],
                [soft[(2, 0)], soft[(2, 1)], soft[(2, 2)]],
            ],
            quality,
        })
    }
}

// ---------------------------------------------------------------------------------------
// The whole procedure for a board's sensors

/// One sensor's three calibrations, as the agent stores them per board (one JSON file,
/// `telearm-agent calibrate`) and applies them before the orientation filter.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SensorCalibration {
    /// Position of the sensor in the board's hello order (multiplexer channel order).
    pub sensor_index: u8,
    pub gyro: GyroCalibration,
    pub accel: AccelCalibration,
    pub mag: MagCalibration,
}

impl SensorCalibration {
    /// The filter's input from a scaled but uncalibrated reading: gyro bias removed (the
    /// filter keeps tracking what is left), accelerometer offsets and scales corrected,
    /// magnetometer hard and soft iron corrected and scaled back to the input unit (the
    /// fitted field strength), so the filter's disturbance check sees the usual field.
    pub fn apply(&self, raw: &ImuSample) -> ImuSample {
        ImuSample {
            t_s: raw.t_s,
            gyro_rad_s: raw.gyro_rad_s - Vector3::from(self.gyro.bias_rad_s),
            accel_m_s2: self.accel.apply(&raw.accel_m_s2),
            mag: raw
                .mag
                .map(|m| self.mag.apply(&m) * self.mag.quality.field_strength),
        }
    }
}

/// Step of the board procedure.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProcedurePhase {
    /// Step 1: every sensor rests on each of its six faces (accelerometer; the still
    /// periods also give the gyroscope bias).
    SixFaces,
    /// Step 2: every sensor is turned slowly through every direction (magnetometer).
    Turning,
}

/// What [`CalibrationProcedure::check`] found.
#[derive(Debug, Clone, PartialEq)]
pub enum ProcedureStatus {
    Continue,
    /// Step 1 is done for every sensor: tell the patient to start turning the sensors.
    StartTurning,
    /// Every sensor passed all three fits.
    Done(Vec<SensorCalibration>),
}

#[derive(Debug, Clone)]
struct SensorProcedure {
    accel: AccelSixFaceCalibrator,
    gyro: GyroBiasCalibrator,
    mag: MagEllipsoidCalibrator,
    last_t_s: Option<f64>,
}

/// Magnetometer data collected in step 2 at least, s: beyond the coverage goal, more
/// turning averages the AK8963 noise and quantisation out of the fit.
pub const TURNING_MIN_S: f64 = 20.0;

/// The two-step sensor calibration of a board (docs/calibration.md, "For the patient"),
/// fed reading by reading, no I/O: the `telearm-agent calibrate` command and the
/// simulator tests both drive it.
///
/// 1. Six faces: each reading goes to the six-face fit; the readings the stillness
///    detector accepts also go to the gyroscope bias.
/// 2. Turning: magnetometer readings go to the ellipsoid fit. The procedure finishes once
///    every sensor has the coverage goal and enough samples, [`TURNING_MIN_S`] of turning
///    have passed, and all three fits of every sensor pass.
#[derive(Debug, Clone)]
pub struct CalibrationProcedure {
    sensors: Vec<SensorProcedure>,
    phase: ProcedurePhase,
    latest_t_s: f64,
    turning_started_t_s: f64,
}

impl CalibrationProcedure {
    pub fn new(sensor_count: usize) -> Self {
        CalibrationProcedure {
            sensors: (0..sensor_count)
                .map(|_| SensorProcedure {
                    accel: AccelSixFaceCalibrator::new(),
                    gyro: GyroBiasCalibrator::new(),
                    mag: MagEllipsoidCalibrator::new(),
                    last_t_s: None,
                })
                .collect(),
            phase: ProcedurePhase::SixFaces,
            latest_t_s: 0.0,
            turning_started_t_s: 0.0,
        }
    }

    /// The board's clock restarted (re-plugged): keep the data, forget the times.
    pub fn restart_clock(&mut self) {
        for s in &mut self.sensors {
            s.last_t_s = None;
        }
        self.latest_t_s = 0.0;
        self.turning_started_t_s = 0.0;
    }

    pub fn sensor_count(&self) -> usize {
        self.sensors.len()
    }

    pub fn phase(&self) -> ProcedurePhase {
        self.phase
    }

    /// Latest reading time seen (s, board clock).
    pub fn latest_t_s(&self) -> f64 {
        self.latest_t_s
    }

    /// Six-face progress of sensor `k` (None if there is no such sensor).
    pub fn six_face_progress(&self, k: usize) -> Option<SixFaceProgress> {
        self.sensors.get(k).map(|s| s.accel.progress())
    }

    /// Magnetometer progress of sensor `k` and its coverage goal (0..1).
    pub fn mag_progress(&self, k: usize) -> Option<(MagProgress, f64)> {
        self.sensors
            .get(k)
            .map(|s| (s.mag.progress(), s.mag.min_coverage))
    }

    /// One reading of sensor `sensor_index` (scaled to SI, uncalibrated); `mag` is None
    /// when the magnetometer had no new reading. Readings of unknown sensors are ignored.
    pub fn push(
        &mut self,
        sensor_index: usize,
        t_s: f64,
        gyro_rad_s: &Vector3<f64>,
        accel_m_s2: &Vector3<f64>,
        mag: Option<&Vector3<f64>>,
    ) {
        self.latest_t_s = self.latest_t_s.max(t_s);
        let Some(s) = self.sensors.get_mut(sensor_index) else {
            return;
        };
        let dt = s.last_t_s.map(|t| (t_s - t).max(0.0)).unwrap_or(0.0);
        s.last_t_s = Some(t_s);
        match self.phase {
            ProcedurePhase::SixFaces => {
                s.accel.push(dt, gyro_rad_s, accel_m_s2);
                if s.accel.progress().still {
                    s.gyro.push(gyro_rad_s);
                }
            }
            ProcedurePhase::Turning => {
                if let Some(m) = mag {
                    s.mag.push(m);
                }
            }
        }
    }

    /// Advances the phases; call every few dozen readings (the magnetometer checks cost
    /// O(samples)).
    pub fn check(&mut self) -> ProcedureStatus {
        if self.sensors.is_empty() {
            return ProcedureStatus::Continue;
        }
        match self.phase {
            ProcedurePhase::SixFaces => {
                let done = self.sensors.iter().all(|s| {
                    s.accel.progress().covered.iter().all(|c| *c)
                        && s.gyro.samples() >= GyroBiasCalibrator::MIN_SAMPLES
                });
                if done {
                    self.phase = ProcedurePhase::Turning;
                    self.turning_started_t_s = self.latest_t_s;
                    return ProcedureStatus::StartTurning;
                }
                ProcedureStatus::Continue
            }
            ProcedurePhase::Turning => {
                let ready = self.sensors.iter().all(|s| {
                    let p = s.mag.progress();
                    p.coverage >= s.mag.min_coverage && p.samples >= s.mag.min_samples
                });
                if !ready || self.latest_t_s - self.turning_started_t_s < TURNING_MIN_S {
                    return ProcedureStatus::Continue;
                }
                let mut out = Vec::new();
                for (k, s) in self.sensors.iter().enumerate() {
                    let (Ok(mag), Ok(accel), Ok(gyro)) =
                        (s.mag.finish(), s.accel.finish(), s.gyro.finish())
                    else {
                        return ProcedureStatus::Continue;
                    };
                    out.push(SensorCalibration {
                        sensor_index: u8::try_from(k).unwrap_or(u8::MAX),
                        gyro,
                        accel,
                        mag,
                    });
                }
                ProcedureStatus::Done(out)
            }
        }
    }

    /// Why the procedure is not done, per sensor ("sensor 2: faces not covered: ...").
    pub fn pending_reasons(&self) -> String {
        let reasons: Vec<String> = self
            .sensors
            .iter()
            .enumerate()
            .filter_map(|(k, s)| {
                let err = match self.phase {
                    ProcedurePhase::SixFaces => s
                        .accel
                        .finish()
                        .err()
                        .map(|e| e.to_string())
                        .or_else(|| s.gyro.finish().err().map(|e| e.to_string())),
                    ProcedurePhase::Turning => s.mag.finish().err().map(|e| e.to_string()),
                };
                err.map(|e| format!("sensor {}: {e}", k + 1))
            })
            .collect();
        if reasons.is_empty() {
            "no data from the sensors".into()
        } else {
            reasons.join("; ")
        }
    }
}

/// Matrix T with quadric_row((x - c)/s) = T quadric_row(x) for all x.
fn monomial_transform(c: &Vector3<f64>, s: f64) -> SMatrix<f64, 10, 10> {
    // Each output monomial is a polynomial in x; recover T column by column by evaluating
    // at enough points would be costly; instead expand symbolically.
    // u_i = (x_i - c_i)/s. u_i u_j = (x_i x_j - c_j x_i - c_i x_j + c_i c_j)/s^2.
    let mut t: SMatrix<f64, 10, 10> = SMatrix::zeros();
    // index of monomials in quadric_row: xx yy zz 2xy 2xz 2yz x y z 1
    let sq = |i: usize| i; // x_i^2 at index i
    let cross = |i: usize, j: usize| match (i.min(j), i.max(j)) {
        (0, 1) => 3,
        (0, 2) => 4,
        _ => 5,
    };
    let lin = |i: usize| 6 + i;
    let s2 = s * s;
    for i in 0..3 {
        // u_i^2 = (x_i^2 - 2 c_i x_i + c_i^2)/s^2
        t[(sq(i), sq(i))] = 1.0 / s2;
        t[(sq(i), lin(i))] = -2.0 * c[i] / s2;
        t[(sq(i), 9)] = c[i] * c[i] / s2;
        // u_i = (x_i - c_i)/s
        t[(lin(i), lin(i))] = 1.0 / s;
        t[(lin(i), 9)] = -c[i] / s;
    }
    for (i, j) in [(0, 1), (0, 2), (1, 2)] {
        // 2 u_i u_j = (2 x_i x_j - 2 c_j x_i - 2 c_i x_j + 2 c_i c_j)/s^2
        let r = cross(i, j);
        t[(r, cross(i, j))] = 1.0 / s2;
        t[(r, lin(i))] = -2.0 * c[j] / s2;
        t[(r, lin(j))] = -2.0 * c[i] / s2;
        t[(r, 9)] = 2.0 * c[i] * c[j] / s2;
    }
    t[(9, 9)] = 1.0;
    t
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Small deterministic generator (xorshift) so tests need no rand crate.
    struct Rng(u64);
    impl Rng {
        fn uniform(&mut self) -> f64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            (self.0 >> 11) as f64 / (1u64 << 53) as f64
        }
        fn normal(&mut self) -> f64 {
            let u1 = self.uniform().max(1e-300);
            let u2 = self.uniform();
            (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
        }
        fn unit(&mut self) -> Vector3<f64> {
            loop {
                let v = Vector3::new(self.normal(), self.normal(), self.normal());
                if v.norm() > 1e-9 {
                    return v.normalize();
                }
            }
        }
    }

    #[test]
    fn icosphere_has_42_distinct_directions() {
        let b = icosphere_42();
        assert_eq!(b.len(), 42);
        for i in 0..42 {
            for j in (i + 1)..42 {
                assert!((b[i] - b[j]).norm() > 0.3);
            }
        }
    }

    #[test]
    fn gyro_bias_recovered_and_motion_refused() {
        let mut rng = Rng(7);
        let bias = Vector3::new(0.01, -0.02, 0.005);
        let mut c = GyroBiasCalibrator::new();
        for _ in 0..2000 {
            // 0.1 dps rms noise (datasheet at 92 Hz).
            c.push(
                &(bias
                    + Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.1f64.to_radians()),
            );
        }
        let r = c.finish().unwrap();
        // Standard error 0.1 dps / sqrt(2000) = 0.0022 dps; allow 5 sigma.
        for i in 0..3 {
            assert!(
                (r.bias_rad_s[i] - bias[i]).abs() < 0.011f64.to_radians(),
                "{:?}",
                r
            );
            assert!((r.noise_rad_s[i].to_degrees() - 0.1).abs() < 0.01);
        }
        let mut moving = GyroBiasCalibrator::new();
        for i in 0..300 {
            moving.push(&Vector3::new((i as f64 * 0.1).sin() * 0.5, 0.0, 0.0));
        }
        assert!(matches!(
            moving.finish(),
            Err(CalibrationError::NotStill { .. })
        ));
        assert!(matches!(
            GyroBiasCalibrator::new().finish(),
            Err(CalibrationError::TooFewSamples { .. })
        ));
    }

    #[test]
    fn six_faces_recover_offsets_and_scales() {
        let mut rng = Rng(11);
        // Thesis-like offsets (AcX -342.87 LSB at 16384 LSB/g ~ -0.205 m/s^2) and scales
        // within the +-3 % datasheet tolerance.
        let offset = Vector3::new(-0.205, 0.118, -0.3);
        let scale = Vector3::new(0.967, 1.012, 1.025);
        let mut c = AccelSixFaceCalibrator::new();
        let dt = 0.01;
        let orientations = [
            Vector3::x(),
            -Vector3::x(),
            Vector3::y(),
            -Vector3::y(),
            Vector3::z(),
            -Vector3::z(),
        ];
        for (k, up) in orientations.iter().enumerate() {
            // A slight tilt of a few degrees on the table and a move between faces.
            let tilt = Vector3::new(0.03, -0.02, 0.025) * (k as f64 - 2.5);
            let true_up = (up + tilt - up * up.dot(&tilt)).normalize();
            // 1 s of handling, then 7 s on the table (the thesis held each face 60 s).
            for i in 0..800 {
                let moving = i < 100;
                let g = if moving {
                    Vector3::new(0.5, -0.3, 0.2) * (i as f64 * 0.3).sin()
                } else {
                    Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.1f64.to_radians()
                };
                let f = true_up * GRAVITY_M_S2
                    + if moving {
                        Vector3::new(1.0, 0.5, -0.5) * (i as f64 * 0.2).sin()
                    } else {
                        Vector3::zeros()
                    };
                let raw = f.component_mul(&scale)
                    + offset
                    + Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.03;
                c.push(dt, &g, &raw);
            }
            assert!(c.progress().covered[k], "face {k} not covered");
        }
        let r = c.finish().unwrap();
        // A tilt of t rad changes the axis reading by g (1 - cos t) (~1e-3 g for 2.5 deg):
        // tolerance 0.02 m/s^2 on offsets and 0.3 % on scales.
        for i in 0..3 {
            assert!((r.offset_m_s2[i] - offset[i]).abs() < 0.02, "{:?}", r);
            assert!((r.scale[i] - scale[i]).abs() < 0.003, "{:?}", r);
        }
        // The calibrated reading of +Z up is 1 g.
        let raw_z_up = (Vector3::z() * GRAVITY_M_S2).component_mul(&scale) + offset;
        assert!((r.apply(&raw_z_up).norm() - GRAVITY_M_S2).abs() < 0.03);
    }

    #[test]
    fn missing_faces_are_named() {
        let mut c = AccelSixFaceCalibrator::new();
        for _ in 0..400 {
            c.push(
                0.01,
                &Vector3::zeros(),
                &Vector3::new(0.0, 0.0, GRAVITY_M_S2),
            );
        }
        let p = c.progress();
        assert_eq!(p.covered, [false, false, false, false, true, false]);
        assert_eq!(p.current, Some(Face::ZUp));
        match c.finish() {
            Err(CalibrationError::FacesMissing { missing }) => {
                assert_eq!(missing, "+X up, -X up, +Y up, -Y up, -Z up")
            }
            other => panic!("{other:?}"),
        }
    }

    fn distorted_field(
        rng: &mut Rng,
        n: usize,
        dirs: impl Fn(&mut Rng) -> Vector3<f64>,
    ) -> (Vec<Vector3<f64>>, Matrix3<f64>, Vector3<f64>) {
        // Soft iron: symmetric, axis scales 0.85..1.2 with ~5 % cross terms; hard iron
        // like the thesis's (-9.81, -137.75, 207.66) LSB; field 300 LSB (~45 uT at 0.15).
        let a = Matrix3::new(1.15, 0.05, -0.03, 0.05, 0.9, 0.04, -0.03, 0.04, 1.02);
        let b = Vector3::new(-9.81, -137.75, 207.66);
        let samples = (0..n)
            .map(|_| {
                a * (dirs(rng) * 300.0)
                    + b
                    + Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 1.0
            })
            .collect();
        (samples, a, b)
    }

    #[test]
    fn ellipsoid_fit_recovers_hard_and_soft_iron() {
        let mut rng = Rng(3);
        let (samples, a, b) = distorted_field(&mut rng, 3000, |r| r.unit());
        let mut c = MagEllipsoidCalibrator::new();
        for s in &samples {
            c.push(s);
        }
        assert!(c.progress().coverage > 0.95);
        let r = c.finish().unwrap();
        // Hard iron within 1 LSB (noise 1 LSB per axis over 3000 samples).
        for i in 0..3 {
            assert!((r.hard_iron[i] - b[i]).abs() < 1.0, "{:?}", r.hard_iron);
        }
        // A^-1 A = I / 300 up to a rotation; the model's A is symmetric, so the symmetric
        // root recovers it exactly: check A^-1 * A * 300 = I within 0.5 %.
        let inv = Matrix3::from_fn(|i, j| r.soft_iron_inv[i][j]);
        let prod = inv * a * 300.0;
        assert!((prod - Matrix3::identity()).abs().max() < 0.005, "{prod}");
        assert!((r.quality.field_strength - 300.0 * a.determinant().cbrt()).abs() < 3.0);
        assert!(r.quality.residual_rms < 0.01);
        // Calibrated samples are unit norm.
        let worst = samples
            .iter()
            .map(|s| (r.apply(s).norm() - 1.0).abs())
            .fold(0.0, f64::max);
        assert!(worst < 0.02, "{worst}");
    }

    /// Coverage counts the whole recording, not only its last few thousand readings:
    /// one hemisphere first, then the other, 6000 readings each (60 s at 100 Hz).
    #[test]
    fn coverage_remembers_the_start_of_a_long_recording() {
        let mut rng = Rng(13);
        let upper = |r: &mut Rng| {
            let v = r.unit();
            Vector3::new(v.x, v.y, v.z.abs())
        };
        let lower = |r: &mut Rng| {
            let v = r.unit();
            Vector3::new(v.x, v.y, -v.z.abs())
        };
        let (first, _, _) = distorted_field(&mut rng, 6000, upper);
        let (second, _, _) = distorted_field(&mut rng, 6000, lower);
        let mut c = MagEllipsoidCalibrator::new();
        for s in first.iter().chain(&second) {
            c.push(s);
        }
        let p = c.progress();
        assert!(p.coverage > 0.95, "{p:?}");
        assert!(c.finish().unwrap().quality.coverage > 0.95);
    }

    #[test]
    fn large_recordings_use_the_accumulated_normal_equations() {
        let mut rng = Rng(5);
        let (samples, _, b) = distorted_field(&mut rng, 10_000, |r| r.unit());
        let mut c = MagEllipsoidCalibrator::new();
        for s in &samples {
            c.push(s);
        }
        let r = c.finish().unwrap();
        for i in 0..3 {
            assert!((r.hard_iron[i] - b[i]).abs() < 1.0, "{:?}", r.hard_iron);
        }
    }

    #[test]
    fn poor_coverage_and_poor_fit_are_refused() {
        let mut rng = Rng(9);
        // Only a 40-degree cap of directions: the fit cannot be trusted.
        let (cap, _, _) = distorted_field(&mut rng, 2000, |r| {
            let v = r.unit();
            let v = Vector3::new(v.x * 0.3, v.y * 0.3, v.z.abs() + 1.0);
            v.normalize()
        });
        let mut c = MagEllipsoidCalibrator::new();
        for s in &cap {
            c.push(s);
        }
        assert!(matches!(
            c.finish(),
            Err(CalibrationError::PoorCoverage { .. } | CalibrationError::Degenerate { .. })
        ));
        // Full coverage but a field that changes along the way (walking past a magnet):
        // radius varies by +-20 %, so the residual is large.
        let (wobbly, _, _) = distorted_field(&mut rng, 3000, |r| {
            r.unit() * (1.0 + 0.2 * (r.uniform() * 6.0).sin())
        });
        let mut c = MagEllipsoidCalibrator::new();
        for s in &wobbly {
            c.push(s);
        }
        match c.finish() {
            Err(CalibrationError::PoorFit { residual, .. }) => assert!(residual > 0.05),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn results_serialise() {
        let g = GyroCalibration {
            bias_rad_s: [0.1, 0.2, 0.3],
            noise_rad_s: [0.0; 3],
            samples: 5,
        };
        let text = serde_json::to_string_pretty(&g).unwrap();
        assert!(text.contains("bias_rad_s"));
        let back: GyroCalibration = serde_json::from_str(&text).unwrap();
        assert_eq!(back, g);
    }
}
