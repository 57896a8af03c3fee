//! Movement quality of a set's repetitions: kinematics, smoothness and trunk compensation
//! (issue 16). One implementation for agent and server; the equations and their sources
//! are in docs/server.md ("Movement quality and compensation").
//!
//! Pipeline, per set (`t_s` the set's sample times, `values` its primary joint angle):
//!
//! 1. **Signal.** The angle is turned so that the exercise's direction is up (negated for
//!    [`Direction::Negative`]), sampled at `fs = 1 / median(dt)` (gaps are not
//!    resampled), and low-passed with a zero-lag Butterworth filter: a 2nd-order section
//!    run forward and backward (4th order overall), each pass at `lowpass_hz / 0.802` so
//!    that the pair is -3 dB at `lowpass_hz` (Winter, *Biomechanics and Motor Control of
//!    Human Movement*, 4th ed. 2009, ch. 3); default 6 Hz. The ends are padded with an odd
//!    reflection so the filter does not ring there.
//! 2. **Velocity** by central differences `v_i = (x_(i+1) - x_(i-1)) / (t_(i+1) - t_(i-1))`
//!    (one-sided at the ends), deg/s.
//! 3. **Phases.** Each repetition of [`crate::sets::count_repetitions`] gives an end-range
//!    index `p_k` (largest filtered angle within the repetition's span); `m_k` is the
//!    smallest angle between `p_k` and `p_(k+1)` (or the set's end), `m_(-1)` the smallest
//!    before `p_0`. The *outward* phase of repetition k lies in `[m_(k-1), p_k]` (speed =
//!    positive velocity), the *return* phase in `[p_k, m_k]` (speed = minus the
//!    velocity). Within a phase window the movement is the run of samples around the
//!    speed's maximum where the speed exceeds `onset_fraction` (5 %) of it, extended on
//!    both sides down to the adjacent local minima of the speed (so a clean movement is
//!    kept whole, down to zero speed, and rest noise is not taken in).
//! 4. **Per phase**: duration, peak and mean speed, time from onset to peak speed, SPARC,
//!    LDLJ and movement units of the phase's speed profile ([`sparc`], [`ldlj`],
//!    [`movement_units`]).
//! 5. **Per repetition**: outward and return phase, duration (outward onset to return
//!    offset), hold time at end range (the contiguous time around `p_k` that the angle
//!    stays within `hold_fraction` = 5 % of the repetition's amplitude below its peak),
//!    SPARC and LDLJ = mean of the two phases, movement units = their sum (2 for a smooth
//!    out-and-back repetition), and the trunk's peak angles.
//! 6. **Trunk** ([`trunk_angles`]): the thorax orientation relative to its mean over the
//!    set's first `reference_s` (0.5 s), decomposed as Z-X'-Y'' (ISB, Wu et al. 2005,
//!    thorax relative to the global frame) into flexion (+ forward), lateral lean (+
//!    towards the exercised arm) and axial rotation (+ the exercised arm's shoulder
//!    forward). The three series are low-passed like the angle; their signed peaks
//!    (largest magnitude) over the repetition's span are reported, and the repetition is
//!    flagged when one reaches `trunk_threshold_deg` (10 deg by default) less the
//!    measurement margin `trunk_margin_deg` (1 deg: the chain reads trunk peaks within 0.6
//!    deg on the simulator, so a lean of the threshold itself is flagged). The set's start
//!    is the reference rather than the calibration pose: the patient sits or stands as the
//!    exercise asks (the calibration pose is upright), the heading drifts slowly between
//!    calibration and a late set (only the magnetometer corrects it), and compensation is
//!    the trunk moving *during* the repetitions, which the set start isolates.
//!
//! Depends on nothing but `std`: the FFT (radix-2) and quaternion algebra are written out
//! here and tested against hand-computed values.

use serde::{Deserialize, Serialize};
use std::f64::consts::PI;
use telearm_body::Side;

use crate::catalogue::Direction;
use crate::sets::{SetRepetition, median};

/// SPARC amplitude threshold (Balasubramanian et al. 2015).
pub const SPARC_AMPLITUDE_THRESHOLD: f64 = 0.05;
/// SPARC cut-off frequency, Hz.
pub const SPARC_CUTOFF_HZ: f64 = 10.0;
/// SPARC zero-padding level: the FFT length is `2^(ceil(log2 N) + 4)`.
pub const SPARC_PAD_LEVEL: u32 = 4;

/// Parameters of the quality analysis ([`QualityConfig::default`] everywhere for now; the
/// trunk threshold is the one a physician will set per exercise).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QualityConfig {
    /// Cut-off of the zero-lag low-pass on the angle (and the trunk angles), Hz.
    pub lowpass_hz: f64,
    /// A phase's movement is where the speed exceeds this fraction of its peak.
    pub onset_fraction: f64,
    /// A speed peak is a movement unit when its prominence is at least this fraction of
    /// the phase's peak speed.
    pub unit_prominence_fraction: f64,
    /// End-range hold: within this fraction of the repetition's amplitude below its peak.
    pub hold_fraction: f64,
    /// A trunk angle beyond this flags compensation, degrees.
    pub trunk_threshold_deg: f64,
    /// The flag is raised from `trunk_threshold_deg - trunk_margin_deg` on: the margin is
    /// the trunk peak's measurement uncertainty (the full chain on the simulator reads
    /// peaks within 0.6 deg of truth: motion/tests/trunk_compensation.rs), so that a lean
    /// of the threshold itself is flagged though it may be read a little low.
    pub trunk_margin_deg: f64,
    /// The trunk reference is the mean thorax orientation over the set's first seconds.
    pub reference_s: f64,
}

impl Default for QualityConfig {
    fn default() -> Self {
        QualityConfig {
            lowpass_hz: 4.0,
            onset_fraction: 0.05,
            unit_prominence_fraction: 0.2,
            hold_fraction: 0.05,
            trunk_threshold_deg: 10.0,
            trunk_margin_deg: 1.0,
            reference_s: 0.5,
        }
    }
}

// ---------------------------------------------------------------------------------------
// Signal processing

/// In-place radix-2 decimation-in-time FFT, `X_k = sum_n x_n exp(-2 pi i k n / N)`.
/// `re.len()` must be a power of two equal to `im.len()` (otherwise nothing is done).
pub fn fft(re: &mut [f64], im: &mut [f64]) {
    let n = re.len();
    if n < 2 || !n.is_power_of_two() || im.len() != n {
        return;
    }
    let mut j = 0usize;
    for i in 1..n {
        let mut bit = n >> 1;
        while j & bit != 0 {
            j ^= bit;
            bit >>= 1;
        }
        j |= bit;
        if i < j {
            re.swap(i, j);
            im.swap(i, j);
        }
    }
    let mut len = 2;
    while len <= n {
        let half = len / 2;
        let step = -2.0 * PI / len as f64;
        for k in 0..half {
            let (wi, wr) = (step * k as f64).sin_cos();
            let mut a = k;
            while a < n {
                let b = a + half;
                let tr = re[b] * wr - im[b] * wi;
                let ti = re[b] * wi + im[b] * wr;
                re[b] = re[a] - tr;
                im[b] = im[a] - ti;
                re[a] += tr;
                im[a] += ti;
                a += len;
            }
        }
        len <<= 1;
    }
}

/// SPARC, the spectral arc length of a speed profile sampled at `fs` Hz (Balasubramanian,
/// Melendez-Calderon, Roby-Brami & Burdet, "On the analysis of movement smoothness",
/// J NeuroEng Rehabil 12:112, 2015, and their reference code): the magnitude spectrum
/// `M(f) = |FFT(v, nfft)|` with `nfft = 2^(ceil(log2 N) + 4)`, normalised by its maximum;
/// kept on `0 <= f <= 10 Hz` and then from the first to the last frequency where
/// `M >= 0.05` (the adaptive cut-off `f_c`); `SPARC = -sum sqrt((df / f_c)^2 + dM^2)`
/// over that range (`f_c` = its width). 0 > SPARC; closer to 0 is smoother; a
/// minimum-jerk profile gives -1.406 at any duration. None for fewer than 3 samples or a
/// zero profile.
pub fn sparc(speed: &[f64], fs: f64) -> Option<f64> {
    let n = speed.len();
    if n < 3
        || fs.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater)
        || speed.iter().any(|v| !v.is_finite())
    {
        return None;
    }
    let nfft = n.next_power_of_two() << SPARC_PAD_LEVEL;
    let mut re = vec![0.0; nfft];
    let mut im = vec![0.0; nfft];
    re[..n].copy_from_slice(speed);
    fft(&mut re, &mut im);
    // Real input: the spectrum is symmetric, its maximum is within 0..=nfft/2.
    let mag: Vec<f64> = (0..=nfft / 2).map(|k| re[k].hypot(im[k])).collect();
    let max = mag.iter().copied().fold(0.0, f64::max);
    if max.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
        return None;
    }
    let df = fs / nfft as f64;
    let last_bin = ((SPARC_CUTOFF_HZ / df).floor() as usize).min(nfft / 2);
    let sel: Vec<f64> = mag[..=last_bin].iter().map(|m| m / max).collect();
    let first = sel.iter().position(|m| *m >= SPARC_AMPLITUDE_THRESHOLD)?;
    let last = sel.iter().rposition(|m| *m >= SPARC_AMPLITUDE_THRESHOLD)?;
    if last <= first {
        return Some(0.0);
    }
    let width = (last - first) as f64 * df;
    let arc: f64 = sel[first..=last]
        .windows(2)
        .map(|w| (df / width).hypot(w[1] - w[0]))
        .sum();
    Some(-arc)
}

/// Log dimensionless jerk of a speed profile sampled at `fs` Hz, the speed-based form of
/// Balasubramanian et al. 2015 (after Hogan & Sternad, "Sensitivity of smoothness
/// measures to movement duration, amplitude, and arrests", J Mot Behav 41(6), 2009):
/// `LDLJ = -ln( (T^3 / v_peak^2) * integral (d^2 v / dt^2)^2 dt )`, `T` the duration. The
/// second derivative is the central second difference, the integral a sum times `dt`.
/// Minimum jerk: `-ln(720 / 1.875^2) = -ln 204.8 = -5.322`; more negative is less smooth.
pub fn ldlj(speed: &[f64], fs: f64) -> Option<f64> {
    let n = speed.len();
    if n < 5 || fs.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
        return None;
    }
    let dt = 1.0 / fs;
    let peak = speed.iter().copied().fold(0.0, f64::max);
    if peak.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
        return None;
    }
    let integral: f64 = speed
        .windows(3)
        .map(|w| ((w[2] - 2.0 * w[1] + w[0]) / (dt * dt)).powi(2) * dt)
        .sum();
    let duration = (n - 1) as f64 * dt;
    let dlj = duration.powi(3) / (peak * peak) * integral;
    (dlj > 0.0 && dlj.is_finite()).then(|| -dlj.ln())
}

/// Movement units: local maxima of the speed whose prominence (height above the higher
/// of the two lowest points separating it from a higher sample, or from the profile's
/// ends) is at least `min_prominence`. The profile's own maximum always counts (its
/// prominence is its height above the higher end).
pub fn movement_units(speed: &[f64], min_prominence: f64) -> usize {
    let n = speed.len();
    let mut count = 0;
    let mut i = 1;
    while i + 1 < n {
        if speed[i] > speed[i - 1] {
            // Skip a plateau.
            let mut j = i;
            while j + 1 < n && speed[j + 1] == speed[i] {
                j += 1;
            }
            if j + 1 < n && speed[j + 1] < speed[i] || j + 1 == n {
                let h = speed[i];
                let mut left_min = h;
                for k in (0..i).rev() {
                    if speed[k] > h {
                        break;
                    }
                    left_min = left_min.min(speed[k]);
                }
                let mut right_min = h;
                for &s in &speed[j + 1..] {
                    if s > h {
                        break;
                    }
                    right_min = right_min.min(s);
                }
                if h - left_min.max(right_min) >= min_prominence {
                    count += 1;
                }
            }
            i = j + 1;
        } else {
            i += 1;
        }
    }
    count.max(usize::from(n > 0 && speed.iter().any(|s| *s > 0.0)))
}

/// Zero-lag low-pass: a 2nd-order Butterworth section (bilinear transform, pre-warped)
/// run forward then backward, each pass at `fc / 0.802` so that the pair is -3 dB at
/// `fc`. Padded at both ends by an odd reflection of up to `3 fs / fc` samples. Returns
/// the input unchanged when `fc` is not below 0.4 `fs` or there are fewer than 4 samples.
pub fn lowpass(x: &[f64], fs: f64, fc: f64) -> Vec<f64> {
    let n = x.len();
    let pass_fc = fc / 0.802;
    if n < 4 || fc.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) || pass_fc >= 0.4 * fs {
        return x.to_vec();
    }
    let k = (PI * pass_fc / fs).tan();
    let norm = 1.0 / (1.0 + std::f64::consts::SQRT_2 * k + k * k);
    let b0 = k * k * norm;
    let (b1, b2) = (2.0 * b0, b0);
    let a1 = 2.0 * (k * k - 1.0) * norm;
    let a2 = (1.0 - std::f64::consts::SQRT_2 * k + k * k) * norm;
    let pad = ((3.0 * fs / fc).ceil() as usize).min(n - 1);
    let mut y = Vec::with_capacity(n + 2 * pad);
    y.extend((1..=pad).rev().map(|i| 2.0 * x[0] - x[i]));
    y.extend_from_slice(x);
    y.extend((1..=pad).map(|i| 2.0 * x[n - 1] - x[n - 1 - i]));
    let run = |s: &mut Vec<f64>| {
        let (mut x1, mut x2, mut y1, mut y2) = (s[0], s[0], s[0], s[0]);
        for v in s.iter_mut() {
            let x0 = *v;
            let y0 = b0 * x0 + b1 * x1 + b2 * x2 - a1 * y1 - a2 * y2;
            (x2, x1, y2, y1) = (x1, x0, y1, y0);
            *v = y0;
        }
    };
    run(&mut y);
    y.reverse();
    run(&mut y);
    y.reverse();
    y[pad..pad + n].to_vec()
}

/// Central-difference derivative (one-sided at the ends), units of x per second.
pub fn derivative(t_s: &[f64], x: &[f64]) -> Vec<f64> {
    let n = t_s.len().min(x.len());
    (0..n)
        .map(|i| {
            let (a, b) = (i.saturating_sub(1), (i + 1).min(n.saturating_sub(1)));
            let dt = t_s[b] - t_s[a];
            if dt > 0.0 { (x[b] - x[a]) / dt } else { 0.0 }
        })
        .collect()
}

/// Nominal sample rate: 1 / median interval (None for fewer than 2 samples).
pub fn sample_rate_hz(t_s: &[f64]) -> Option<f64> {
    let dts: Vec<f64> = t_s.windows(2).map(|w| w[1] - w[0]).collect();
    let m = median(&dts);
    (m > 0.0).then(|| 1.0 / m)
}

// ---------------------------------------------------------------------------------------
// Quaternions and trunk angles

/// A unit quaternion `[w, x, y, z]` (Hamilton, scalar first).
pub type Quat = [f64; 4];

/// Hamilton product `a b`.
pub fn quat_mul(a: Quat, b: Quat) -> Quat {
    [
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    ]
}

/// Conjugate (the inverse of a unit quaternion).
pub fn quat_conj(q: Quat) -> Quat {
    [q[0], -q[1], -q[2], -q[3]]
}

/// `q / |q|` (identity for a zero or non-finite quaternion).
pub fn quat_normalize(q: Quat) -> Quat {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    if n > 0.0 && n.is_finite() {
        [q[0] / n, q[1] / n, q[2] / n, q[3] / n]
    } else {
        [1.0, 0.0, 0.0, 0.0]
    }
}

/// Rotation matrix of a unit quaternion (`v' = R v`), row-major.
pub fn quat_to_matrix(q: Quat) -> [[f64; 3]; 3] {
    let [w, x, y, z] = quat_normalize(q);
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

/// Quaternion of a rotation by `angle_rad` about a unit `axis`.
pub fn quat_axis_angle(axis: [f64; 3], angle_rad: f64) -> Quat {
    let (s, c) = (0.5 * angle_rad).sin_cos();
    quat_normalize([c, s * axis[0], s * axis[1], s * axis[2]])
}

/// Mean of nearby unit quaternions: each is sign-aligned with the first, summed and
/// normalised (a good approximation of the rotation mean for spreads of a few degrees).
pub fn quat_mean(qs: &[Quat]) -> Option<Quat> {
    let first = *qs.first()?;
    let mut s = [0.0; 4];
    for q in qs {
        let dot: f64 = (0..4).map(|i| q[i] * first[i]).sum();
        let sign = if dot < 0.0 { -1.0 } else { 1.0 };
        for i in 0..4 {
            s[i] += sign * q[i];
        }
    }
    Some(quat_normalize(s))
}

/// Trunk angles of one sample, degrees.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct TrunkAngles {
    /// Flexion (+ forward lean) / extension (- leaning back).
    pub flexion_deg: f64,
    /// Lateral lean, + towards the exercised arm's side.
    pub lateral_deg: f64,
    /// Axial rotation, + the exercised arm's shoulder moving forward.
    pub axial_deg: f64,
}

/// Trunk angles of the thorax orientation `q` (segment -> world) relative to `reference`:
/// `R = R_ref^T R` in the reference thorax frame (X anterior, Y superior, Z right,
/// docs/joint-angles.md), decomposed as `R = Rz(a) Rx(b) Ry(c)` (Z-X'-Y'', the ISB order
/// for the thorax, Wu et al. 2005): `b = asin(R21)`, `a = atan2(-R01, R11)`,
/// `c = atan2(-R20, R22)`. Flexion = `-a` (a positive rotation about Z tilts the trunk
/// back), lateral = `side * b` (about X, + tilts the superior axis to the right), axial =
/// `side * c` (about Y, + brings the right shoulder forward). Singular only at 90 deg of
/// lateral lean.
pub fn trunk_angles(reference: Quat, q: Quat, side: Side) -> TrunkAngles {
    let r = quat_to_matrix(quat_mul(quat_conj(quat_normalize(reference)), q));
    let b = r[2][1].clamp(-1.0, 1.0).asin();
    let a = (-r[0][1]).atan2(r[1][1]);
    let c = (-r[2][0]).atan2(r[2][2]);
    TrunkAngles {
        flexion_deg: -a.to_degrees(),
        lateral_deg: side.sign() * b.to_degrees(),
        axial_deg: side.sign() * c.to_degrees(),
    }
}

// ---------------------------------------------------------------------------------------
// Per repetition

/// One movement phase (outward to end range, or the return).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PhaseQuality {
    /// Onset, s (session clock).
    pub start_s: f64,
    /// Offset, s.
    pub end_s: f64,
    /// `end_s - start_s`.
    pub duration_s: f64,
    /// Peak angular speed, deg/s.
    pub peak_velocity_deg_s: f64,
    /// Mean angular speed over the phase (angle travelled / duration), deg/s.
    pub mean_velocity_deg_s: f64,
    /// Onset to peak speed, s.
    pub time_to_peak_velocity_s: f64,
    /// SPARC of the phase's speed (None: too short).
    pub sparc: Option<f64>,
    /// Log dimensionless jerk (None: too short).
    pub ldlj: Option<f64>,
    /// Speed peaks with the stated prominence.
    pub movement_units: usize,
}

/// Peak trunk angles within a repetition (signed: the value of largest magnitude).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrunkPeaks {
    /// Flexion (+ forward), degrees.
    pub flexion_deg: f64,
    /// Lateral lean (+ towards the arm), degrees.
    pub lateral_deg: f64,
    /// Axial rotation, degrees.
    pub axial_deg: f64,
    /// `max(|flexion|, |lateral|, |axial|)`.
    pub max_abs_deg: f64,
    /// `max_abs_deg > threshold`.
    pub compensation: bool,
}

/// Quality of one repetition.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RepetitionQuality {
    /// Outward onset to return offset, s.
    pub duration_s: f64,
    /// Outward phase.
    pub outward: Option<PhaseQuality>,
    /// Return phase.
    pub back: Option<PhaseQuality>,
    /// Time at end range (within 5 % of the amplitude below the peak), s.
    pub hold_s: f64,
    /// Peak speed of the outward phase, deg/s.
    pub peak_velocity_deg_s: Option<f64>,
    /// Mean of the phases' SPARC.
    pub sparc: Option<f64>,
    /// Mean of the phases' LDLJ.
    pub ldlj: Option<f64>,
    /// Sum of the phases' movement units (2 = one smooth movement out and one back).
    pub movement_units: usize,
    /// Trunk peaks (None without thorax data).
    pub trunk: Option<TrunkPeaks>,
}

/// Per-set summary: medians over the repetitions, trunk maxima and the flag count.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct QualitySummary {
    /// Median SPARC.
    pub median_sparc: Option<f64>,
    /// Median LDLJ.
    pub median_ldlj: Option<f64>,
    /// Median movement units per repetition.
    pub median_movement_units: Option<f64>,
    /// Median outward peak speed, deg/s.
    pub median_peak_velocity_deg_s: Option<f64>,
    /// Median repetition duration, s.
    pub median_duration_s: Option<f64>,
    /// Median end-range hold, s.
    pub median_hold_s: Option<f64>,
    /// Largest-magnitude trunk flexion over the repetitions, degrees.
    pub peak_trunk_flexion_deg: Option<f64>,
    /// Largest-magnitude lateral lean, degrees.
    pub peak_trunk_lateral_deg: Option<f64>,
    /// Largest-magnitude axial rotation, degrees.
    pub peak_trunk_axial_deg: Option<f64>,
    /// Repetitions flagged for trunk compensation.
    pub compensation_count: usize,
    /// The threshold used, degrees.
    pub trunk_threshold_deg: f64,
}

/// Movement quality of a set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SetQuality {
    /// One per repetition of the set's analysis, same order.
    pub repetitions: Vec<RepetitionQuality>,
    /// Summary.
    pub summary: QualitySummary,
}

fn argmax(x: &[f64], a: usize, b: usize) -> usize {
    (a..=b).fold(a, |best, i| if x[i] > x[best] { i } else { best })
}

fn argmin(x: &[f64], a: usize, b: usize) -> usize {
    (a..=b).fold(a, |best, i| if x[i] < x[best] { i } else { best })
}

fn signed_peak(values: impl Iterator<Item = f64>) -> f64 {
    values.fold(
        0.0,
        |best: f64, v| if v.abs() > best.abs() { v } else { best },
    )
}

/// The movement within phase window `[a, b]` of velocity `v` taken with `sign`, and its
/// metrics.
fn phase(
    t: &[f64],
    v: &[f64],
    a: usize,
    b: usize,
    sign: f64,
    fs: f64,
    config: &QualityConfig,
) -> Option<PhaseQuality> {
    if b <= a + 2 {
        return None;
    }
    let s: Vec<f64> = (a..=b).map(|i| (sign * v[i]).max(0.0)).collect();
    let j = argmax(&s, 0, s.len() - 1);
    let peak = s[j];
    if peak.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
        return None;
    }
    let thr = config.onset_fraction * peak;
    let mut on = j;
    while on > 0 && s[on - 1] > thr {
        on -= 1;
    }
    while on > 0 && s[on - 1] < s[on] {
        on -= 1;
    }
    let mut off = j;
    while off + 1 < s.len() && s[off + 1] > thr {
        off += 1;
    }
    while off + 1 < s.len() && s[off + 1] < s[off] {
        off += 1;
    }
    let seg = &s[on..=off];
    let (start_s, end_s) = (t[a + on], t[a + off]);
    // Mean speed: the angle travelled (trapezoidal integral of the speed) over the time.
    let travelled: f64 = seg.windows(2).map(|w| 0.5 * (w[0] + w[1])).sum::<f64>() / fs;
    let mean = if end_s > start_s {
        travelled / (end_s - start_s)
    } else {
        0.0
    };
    Some(PhaseQuality {
        start_s,
        end_s,
        duration_s: end_s - start_s,
        peak_velocity_deg_s: peak,
        mean_velocity_deg_s: mean,
        time_to_peak_velocity_s: t[a + j] - start_s,
        sparc: sparc(seg, fs),
        ldlj: ldlj(seg, fs),
        movement_units: movement_units(seg, config.unit_prominence_fraction * peak),
    })
}

fn mean_of(a: Option<f64>, b: Option<f64>) -> Option<f64> {
    match (a, b) {
        (Some(x), Some(y)) => Some(0.5 * (x + y)),
        (x, None) => x,
        (None, y) => y,
    }
}

/// Movement quality of a set: `t_s` its sample times, `values` its primary joint angle
/// (degrees, same length), `thorax` the thorax orientations (segment -> world, same length,
/// or empty), `repetitions` from [`crate::sets::count_repetitions`] on the same samples.
pub fn analyse_quality(
    direction: Direction,
    side: Side,
    t_s: &[f64],
    values: &[f64],
    thorax: &[Quat],
    repetitions: &[SetRepetition],
    config: &QualityConfig,
) -> SetQuality {
    let n = t_s.len().min(values.len());
    let fs = sample_rate_hz(&t_s[..n]).unwrap_or(100.0);
    let summary_of = |reps: &[RepetitionQuality]| summarize(reps, config.trunk_threshold_deg);
    if n < 5 || repetitions.is_empty() {
        return SetQuality {
            repetitions: Vec::new(),
            summary: summary_of(&[]),
        };
    }
    let t = &t_s[..n];
    // Oriented, gap-filled angle.
    let sign = if direction == Direction::Negative {
        -1.0
    } else {
        1.0
    };
    let mut last = values[..n]
        .iter()
        .copied()
        .find(|v| v.is_finite())
        .unwrap_or(0.0);
    let raw: Vec<f64> = values[..n]
        .iter()
        .map(|v| {
            if v.is_finite() {
                last = *v;
            }
            sign * last
        })
        .collect();
    let x = lowpass(&raw, fs, config.lowpass_hz);
    let v = derivative(t, &x);

    // Trunk series (relative to the set's first reference_s), low-passed.
    let trunk: Option<[Vec<f64>; 3]> = (thorax.len() >= n).then(|| {
        let m = t
            .partition_point(|ti| *ti < t[0] + config.reference_s)
            .max(1);
        let reference = quat_mean(&thorax[..m]).unwrap_or([1.0, 0.0, 0.0, 0.0]);
        let angles: Vec<TrunkAngles> = thorax[..n]
            .iter()
            .map(|q| trunk_angles(reference, *q, side))
            .collect();
        [
            lowpass(
                &angles.iter().map(|a| a.flexion_deg).collect::<Vec<_>>(),
                fs,
                config.lowpass_hz,
            ),
            lowpass(
                &angles.iter().map(|a| a.lateral_deg).collect::<Vec<_>>(),
                fs,
                config.lowpass_hz,
            ),
            lowpass(
                &angles.iter().map(|a| a.axial_deg).collect::<Vec<_>>(),
                fs,
                config.lowpass_hz,
            ),
        ]
    });

    // End-range indices and the minima between them.
    let peaks: Vec<usize> = repetitions
        .iter()
        .map(|r| {
            let a = t.partition_point(|ti| *ti < r.start_s).min(n - 1);
            let b = t.partition_point(|ti| *ti <= r.end_s).clamp(a + 1, n) - 1;
            argmax(&x, a, b)
        })
        .collect();
    let mut minima = Vec::with_capacity(peaks.len() + 1);
    minima.push(argmin(&x, 0, peaks[0]));
    for (k, &p) in peaks.iter().enumerate() {
        let next = peaks.get(k + 1).copied().unwrap_or(n - 1).max(p);
        minima.push(argmin(&x, p, next));
    }

    let reps: Vec<RepetitionQuality> = peaks
        .iter()
        .enumerate()
        .map(|(k, &p)| {
            let (m0, m1) = (minima[k], minima[k + 1]);
            let outward = phase(t, &v, m0, p, 1.0, fs, config);
            let back = phase(t, &v, p, m1, -1.0, fs, config);
            let start = outward.map_or(t[m0], |o| o.start_s);
            let end = back.map_or(t[m1], |b| b.end_s);
            // Hold: contiguous run around p within hold_fraction of the amplitude.
            let amplitude = x[p] - x[m0].min(x[m1]);
            let level = x[p] - config.hold_fraction * amplitude.max(0.0);
            let (mut h0, mut h1) = (p, p);
            while h0 > m0 && x[h0 - 1] >= level {
                h0 -= 1;
            }
            while h1 < m1 && x[h1 + 1] >= level {
                h1 += 1;
            }
            let trunk = trunk.as_ref().map(|series| {
                let a = t.partition_point(|ti| *ti < start);
                let b = t.partition_point(|ti| *ti <= end).max(a + 1).min(n);
                let [f, l, ax] = series
                    .each_ref()
                    .map(|s| signed_peak(s[a..b].iter().copied()));
                let max_abs = f.abs().max(l.abs()).max(ax.abs());
                TrunkPeaks {
                    flexion_deg: f,
                    lateral_deg: l,
                    axial_deg: ax,
                    max_abs_deg: max_abs,
                    compensation: max_abs >= config.trunk_threshold_deg - config.trunk_margin_deg,
                }
            });
            RepetitionQuality {
                duration_s: end - start,
                hold_s: t[h1] - t[h0],
                peak_velocity_deg_s: outward.map(|o| o.peak_velocity_deg_s),
                sparc: mean_of(outward.and_then(|o| o.sparc), back.and_then(|b| b.sparc)),
                ldlj: mean_of(outward.and_then(|o| o.ldlj), back.and_then(|b| b.ldlj)),
                movement_units: outward.map_or(0, |o| o.movement_units)
                    + back.map_or(0, |b| b.movement_units),
                outward,
                back,
                trunk,
            }
        })
        .collect();
    SetQuality {
        summary: summary_of(&reps),
        repetitions: reps,
    }
}

/// The per-set summary of repetitions' quality.
pub fn summarize(reps: &[RepetitionQuality], trunk_threshold_deg: f64) -> QualitySummary {
    let med = |f: &dyn Fn(&RepetitionQuality) -> Option<f64>| {
        let v: Vec<f64> = reps.iter().filter_map(f).collect();
        (!v.is_empty()).then(|| median(&v))
    };
    let trunk_peak = |f: &dyn Fn(&TrunkPeaks) -> f64| {
        let v: Vec<f64> = reps
            .iter()
            .filter_map(|r| r.trunk.as_ref().map(f))
            .collect();
        (!v.is_empty()).then(|| signed_peak(v.into_iter()))
    };
    QualitySummary {
        median_sparc: med(&|r| r.sparc),
        median_ldlj: med(&|r| r.ldlj),
        median_movement_units: med(&|r| Some(r.movement_units as f64)),
        median_peak_velocity_deg_s: med(&|r| r.peak_velocity_deg_s),
        median_duration_s: med(&|r| Some(r.duration_s)),
        median_hold_s: med(&|r| Some(r.hold_s)),
        peak_trunk_flexion_deg: trunk_peak(&|t| t.flexion_deg),
        peak_trunk_lateral_deg: trunk_peak(&|t| t.lateral_deg),
        peak_trunk_axial_deg: trunk_peak(&|t| t.axial_deg),
        compensation_count: reps
            .iter()
            .filter(|r| r.trunk.is_some_and(|t| t.compensation))
            .count(),
        trunk_threshold_deg,
    }
}
