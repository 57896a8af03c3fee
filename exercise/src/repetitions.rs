//! Repetition detection and per-repetition peaks on one joint-angle stream: the one
//! detector of telearm (the agent's live count, the server's stored count; the web app's
//! live counter is a port of it, checked on a shared fixture).
//!
//! Method: the angle is smoothed with a centred moving average (`smoothing_s`), its range
//! is taken between robust percentiles (2nd and 98th, so spikes do not stretch it), and a
//! two-level hysteresis relative to that range (`low_fraction`, `high_fraction`) turns it
//! into high and low excursions. One repetition = one excursion above the high level
//! followed by a return below the low level. This counts one-sided exercises
//! (rest -> peak -> rest) and two-sided ones (setup -> +peak -> setup -> -peak -> setup)
//! alike, once per cycle. Excursions shorter than `min_excursion_s` are ignored (noise
//! that crosses both levels), and a stream whose range is below `min_range_deg` has no
//! repetitions (standing still: the range is noise).
//!
//! Pass only the exercise part of a session: the calibration's forward raise is itself a
//! shoulder-flexion excursion.

/// The detector's parameters ([`RepetitionConfig::default`] everywhere in telearm).
#[derive(Debug, Clone, PartialEq)]
pub struct RepetitionConfig {
    /// Width of the centred moving average, s.
    pub smoothing_s: f64,
    /// Below this robust range (deg) there are no repetitions.
    pub min_range_deg: f64,
    /// Hysteresis levels as fractions of the range above its low end.
    pub low_fraction: f64,
    /// See `low_fraction`.
    pub high_fraction: f64,
    /// Shortest excursion above the high level (and below the low level) that counts, s.
    pub min_excursion_s: f64,
}

impl Default for RepetitionConfig {
    fn default() -> Self {
        RepetitionConfig {
            smoothing_s: 0.2,
            min_range_deg: 15.0,
            low_fraction: 0.3,
            high_fraction: 0.55,
            min_excursion_s: 0.2,
        }
    }
}

/// One repetition: its time span and the extreme angles within it (smoothed), degrees.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Repetition {
    /// When the angle last rose through the low level before the high excursion (or the
    /// first sample), s.
    pub start_s: f64,
    /// The sample before the next repetition's start (or the last sample), s.
    pub end_s: f64,
    /// Largest smoothed angle within the span, deg.
    pub peak_deg: f64,
    /// When it is reached, s.
    pub peak_t_s: f64,
    /// Smallest smoothed angle within the span, deg.
    pub trough_deg: f64,
    /// When it is reached, s.
    pub trough_t_s: f64,
}

impl Repetition {
    /// Range of motion of this repetition, deg.
    pub fn range_deg(&self) -> f64 {
        self.peak_deg - self.trough_deg
    }
}

/// Centred moving average over +-half_s (time-based: works for non-uniform t).
fn smooth(t_s: &[f64], x: &[f64], half_s: f64) -> Vec<f64> {
    let n = t_s.len().min(x.len());
    let mut out = Vec::with_capacity(n);
    let (mut lo, mut hi, mut sum) = (0usize, 0usize, 0.0);
    for i in 0..n {
        while hi < n && t_s[hi] <= t_s[i] + half_s {
            sum += x[hi];
            hi += 1;
        }
        while t_s[lo] < t_s[i] - half_s {
            sum -= x[lo];
            lo += 1;
        }
        out.push(sum / (hi - lo) as f64);
    }
    out
}

/// The p-quantile (0..1) of finite values, nearest rank.
fn quantile(values: &[f64], p: f64) -> Option<f64> {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let idx = ((v.len() - 1) as f64 * p).round() as usize;
    v.get(idx).copied()
}

/// Robust range of an angle stream: 98th minus 2nd percentile, deg.
pub fn robust_range_deg(angle_deg: &[f64]) -> f64 {
    match (quantile(angle_deg, 0.02), quantile(angle_deg, 0.98)) {
        (Some(lo), Some(hi)) => hi - lo,
        _ => 0.0,
    }
}

/// The repetitions of one joint-angle stream (`t_s` increasing, same length as
/// `angle_deg`; non-finite angles are treated as missing and carried over).
pub fn detect_repetitions(
    t_s: &[f64],
    angle_deg: &[f64],
    config: &RepetitionConfig,
) -> Vec<Repetition> {
    let n = t_s.len().min(angle_deg.len());
    if n < 3 {
        return Vec::new();
    }
    // Carry the last finite value over gaps so smoothing and levels stay defined.
    let mut filled = Vec::with_capacity(n);
    let mut last = angle_deg[..n].iter().copied().find(|v| v.is_finite());
    let Some(first) = last else {
        return Vec::new();
    };
    last = Some(first);
    for &v in &angle_deg[..n] {
        if v.is_finite() {
            last = Some(v);
        }
        filled.push(last.unwrap_or(first));
    }
    let t = &t_s[..n];
    let x = smooth(t, &filled, 0.5 * config.smoothing_s);
    let (Some(p_lo), Some(p_hi)) = (quantile(&x, 0.02), quantile(&x, 0.98)) else {
        return Vec::new();
    };
    let range = p_hi - p_lo;
    if range < config.min_range_deg {
        return Vec::new();
    }
    let low_level = p_lo + config.low_fraction * range;
    let high_level = p_lo + config.high_fraction * range;

    // Excursions: maximal runs above high_level / below low_level, kept if long enough.
    #[derive(Clone, Copy, PartialEq)]
    enum Side {
        High,
        Low,
    }
    let mut excursions: Vec<(Side, usize)> = Vec::new(); // (side, first index)
    let mut run: Option<(Side, usize)> = None;
    let close = |run: Option<(Side, usize)>, end: usize, ex: &mut Vec<(Side, usize)>| {
        if let Some((side, start)) = run
            && t[end - 1] - t[start] >= config.min_excursion_s
            && ex.last().map(|(s, _)| *s) != Some(side)
        {
            ex.push((side, start));
        }
    };
    for (i, &xi) in x.iter().enumerate() {
        let side = if xi > high_level {
            Some(Side::High)
        } else if xi < low_level {
            Some(Side::Low)
        } else {
            None
        };
        match (run, side) {
            (Some((s, _)), Some(now)) if s == now => {}
            (_, now) => {
                close(run, i, &mut excursions);
                run = now.map(|s| (s, i));
            }
        }
    }
    close(run, n, &mut excursions);

    // Repetition k: from the last time the signal rose through the low level before
    // high excursion k (or the data start) to the start of the next one.
    let mut starts = Vec::new();
    for (k, &(side, idx)) in excursions.iter().enumerate() {
        let completed = excursions
            .get(k + 1)
            .is_some_and(|(next, _)| *next == Side::Low);
        if side == Side::High && completed {
            let mut s = idx;
            while s > 0 && x[s - 1] >= low_level {
                s -= 1;
            }
            starts.push(s);
        }
    }
    let mut reps = Vec::with_capacity(starts.len());
    for (k, &s) in starts.iter().enumerate() {
        let e = starts.get(k + 1).copied().unwrap_or(n);
        let (mut peak_i, mut trough_i) = (s, s);
        for i in s..e {
            if x[i] > x[peak_i] {
                peak_i = i;
            }
            if x[i] < x[trough_i] {
                trough_i = i;
            }
        }
        reps.push(Repetition {
            start_s: t[s],
            end_s: t[e - 1],
            peak_deg: x[peak_i],
            peak_t_s: t[peak_i],
            trough_deg: x[trough_i],
            trough_t_s: t[trough_i],
        });
    }
    reps
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Raised-cosine 0 -> 1 over [t0, t1].
    fn ramp(t: f64, t0: f64, t1: f64) -> f64 {
        let u = ((t - t0) / (t1 - t0)).clamp(0.0, 1.0);
        0.5 - 0.5 * (std::f64::consts::PI * u).cos()
    }

    struct Rng(u64);
    impl Rng {
        fn uniform(&mut self) -> f64 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
        }
        /// Standard normal (Box-Muller).
        fn normal(&mut self) -> f64 {
            let u1 = self.uniform().max(1e-300);
            let u2 = self.uniform();
            (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
        }
    }

    /// `reps` one-sided repetitions (rest 0 -> amplitude[k] -> 0), `period_s` each, starting
    /// after 1 s of rest, sampled at 100 Hz; returns (t, angle, true peaks).
    fn one_sided(amplitudes: &[f64], period_s: f64) -> (Vec<f64>, Vec<f64>) {
        let total = 2.0 + amplitudes.len() as f64 * period_s;
        let n = (total * 100.0) as usize;
        let t: Vec<f64> = (0..n).map(|k| k as f64 / 100.0).collect();
        let x = t
            .iter()
            .map(|&t| {
                let k = ((t - 1.0) / period_s).floor();
                if k < 0.0 || k as usize >= amplitudes.len() {
                    return 0.0;
                }
                let t0 = 1.0 + k * period_s;
                let up = 0.4 * period_s;
                amplitudes[k as usize]
                    * (ramp(t, t0, t0 + up) - ramp(t, t0 + up + 0.1, t0 + 2.0 * up + 0.1))
            })
            .collect();
        (t, x)
    }

    #[test]
    fn counts_clean_one_sided_repetitions_exactly() {
        let amplitudes = [90.0, 86.0, 93.0, 88.0, 91.0, 89.0, 87.0, 92.0];
        let (t, x) = one_sided(&amplitudes, 3.0);
        let reps = detect_repetitions(&t, &x, &RepetitionConfig::default());
        assert_eq!(reps.len(), amplitudes.len());
        for (k, (rep, amp)) in reps.iter().zip(amplitudes).enumerate() {
            // The 0.2 s moving average flattens the 0.1 s hold at the top a little.
            assert!((rep.peak_deg - amp).abs() < 1.0, "rep {k}: {rep:?}");
            assert!(rep.trough_deg.abs() < 1e-9, "rep {k}: {rep:?}");
            let t_peak = 1.0 + k as f64 * 3.0 + 1.25;
            assert!((rep.peak_t_s - t_peak).abs() < 0.1, "rep {k}: {rep:?}");
        }
    }

    #[test]
    fn counts_clean_two_sided_repetitions_exactly() {
        // setup 0 -> +85 -> 0 -> -85 -> 0, 4 s per repetition, 7 repetitions (like
        // pronation/supination around the elbow-at-90 posture).
        let n = 3000;
        let t: Vec<f64> = (0..n).map(|k| k as f64 / 100.0).collect();
        let x: Vec<f64> = t
            .iter()
            .map(|&t| {
                if !(1.0..29.0).contains(&t) {
                    return 0.0;
                }
                85.0 * (std::f64::consts::TAU * (t - 1.0) / 4.0).sin()
            })
            .collect();
        let reps = detect_repetitions(&t, &x, &RepetitionConfig::default());
        assert_eq!(reps.len(), 7);
        for rep in &reps {
            assert!((rep.peak_deg - 85.0).abs() < 0.5 && (rep.trough_deg + 85.0).abs() < 0.5);
        }
    }

    /// Noise 3 deg rms, a slow 5 deg wander, amplitudes 65..95 deg and one half-hearted
    /// 20 deg attempt that must not count: the count is exact and the peaks are within
    /// 3 deg of the noise-free ones over 20 random realisations.
    #[test]
    fn noisy_repetitions_are_counted_exactly() {
        let amplitudes = [95.0, 65.0, 80.0, 20.0, 90.0, 75.0, 85.0, 70.0, 92.0, 68.0];
        let counted = amplitudes.iter().filter(|a| **a > 50.0).count();
        let (t, clean) = one_sided(&amplitudes, 2.5);
        for seed in 1..=20u64 {
            let mut rng = Rng(seed * 0x9E37_79B9);
            let phase = rng.uniform() * 6.0;
            let noisy: Vec<f64> = t
                .iter()
                .zip(&clean)
                .map(|(t, x)| x + 3.0 * rng.normal() + 5.0 * (0.2 * t + phase).sin())
                .collect();
            let reps = detect_repetitions(&t, &noisy, &RepetitionConfig::default());
            assert_eq!(reps.len(), counted, "seed {seed}");
            let big: Vec<f64> = amplitudes.iter().copied().filter(|a| *a > 50.0).collect();
            for (rep, amp) in reps.iter().zip(&big) {
                let wander = 5.0 * (0.2 * rep.peak_t_s + phase).sin();
                assert!(
                    (rep.peak_deg - amp - wander).abs() < 3.0,
                    "seed {seed}: {rep:?} vs {amp}"
                );
            }
        }
    }

    #[test]
    fn still_or_tiny_motion_has_no_repetitions() {
        let t: Vec<f64> = (0..2000).map(|k| k as f64 / 100.0).collect();
        let mut rng = Rng(11);
        let x: Vec<f64> = t
            .iter()
            .map(|t| 2.0 * rng.normal() + 4.0 * (t * 2.0).sin())
            .collect();
        assert!(detect_repetitions(&t, &x, &RepetitionConfig::default()).is_empty());
        assert!(detect_repetitions(&t[..2], &x[..2], &RepetitionConfig::default()).is_empty());
        let nan = vec![f64::NAN; t.len()];
        assert!(detect_repetitions(&t, &nan, &RepetitionConfig::default()).is_empty());
    }
}
