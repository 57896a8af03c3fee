//! Validation of the movement-quality metrics (issue 16) against independent truth:
//! analytical minimum-jerk values, sums of sub-movements with a known count, noise at the
//! level of the orientation filter's output, hand-computed trunk rotations and a trunk
//! lean injected with known amplitude and timing. `cargo test -p telearm-exercise --test
//! quality_validation -- --nocapture` prints the tables quoted in docs/server.md.

use std::f64::consts::PI;
use telearm_body::Side;
use telearm_exercise::catalogue::Direction;
use telearm_exercise::quality::{
    QualityConfig, Quat, SetQuality, analyse_quality, ldlj, lowpass, movement_units,
    quat_axis_angle, quat_mul, sparc, trunk_angles,
};
use telearm_exercise::sets::count_repetitions;

const MINJERK_SPARC: f64 = -1.406;
/// -ln(720 / 1.875^2): the integral of the squared second derivative of
/// 30 tau^2 (1 - tau)^2 over [0, 1] is 0.8 x 900 = 720.
const MINJERK_LDLJ: f64 = -5.322;

fn minjerk_pos(u: f64) -> f64 {
    let u = u.clamp(0.0, 1.0);
    u * u * u * (10.0 - 15.0 * u + 6.0 * u * u)
}

fn minjerk_speed(u: f64) -> f64 {
    if (0.0..=1.0).contains(&u) {
        30.0 * u * u * (1.0 - u) * (1.0 - u)
    } else {
        0.0
    }
}

/// tau where the minimum-jerk position reaches 0.95 (bisection).
fn tau95() -> f64 {
    let (mut a, mut b) = (0.5, 1.0);
    for _ in 0..60 {
        let m = 0.5 * (a + b);
        if minjerk_pos(m) < 0.95 { a = m } else { b = m }
    }
    0.5 * (a + b)
}

struct Rng(u64);
impl Rng {
    fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    }
    fn normal(&mut self) -> f64 {
        let u1 = self.uniform().max(1e-300);
        (-2.0 * u1.ln()).sqrt() * (2.0 * PI * self.uniform()).cos()
    }
}

/// One repetition's outward movement: sub-movements (onset from the repetition's start,
/// duration, amplitude), then a hold, then one minimum-jerk return of `back_s`.
#[derive(Clone)]
struct Rep {
    subs: Vec<(f64, f64, f64)>,
    hold_s: f64,
    back_s: f64,
}

impl Rep {
    fn simple(amplitude: f64, duration_s: f64, hold_s: f64) -> Rep {
        Rep {
            subs: vec![(0.0, duration_s, amplitude)],
            hold_s,
            back_s: duration_s,
        }
    }
    fn out_end(&self) -> f64 {
        self.subs.iter().map(|s| s.0 + s.1).fold(0.0, f64::max)
    }
    fn amplitude(&self) -> f64 {
        self.subs.iter().map(|s| s.2).sum()
    }
    fn length(&self) -> f64 {
        self.out_end() + self.hold_s + self.back_s
    }
    fn angle(&self, u: f64) -> f64 {
        let out: f64 = self
            .subs
            .iter()
            .map(|s| s.2 * minjerk_pos((u - s.0) / s.1))
            .sum();
        let back0 = self.out_end() + self.hold_s;
        out - self.amplitude() * minjerk_pos((u - back0) / self.back_s)
    }
}

/// A set: 1.5 s rest, then each repetition followed by 1.5 s rest; (t, angle, rep starts).
fn set_of(reps: &[Rep], fs: f64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let rest = 1.5;
    let mut starts = Vec::new();
    let mut t0 = rest;
    for r in reps {
        starts.push(t0);
        t0 += r.length() + rest;
    }
    let n = (t0 * fs).ceil() as usize;
    let t: Vec<f64> = (0..n).map(|i| i as f64 / fs).collect();
    let x = t
        .iter()
        .map(|&ti| {
            reps.iter()
                .zip(&starts)
                .map(|(r, s)| {
                    if ti >= *s && ti <= s + r.length() {
                        r.angle(ti - s)
                    } else {
                        0.0
                    }
                })
                .sum()
        })
        .collect();
    (t, x, starts)
}

fn analyse(t: &[f64], x: &[f64], thorax: &[Quat], side: Side) -> SetQuality {
    let reps = count_repetitions(Direction::Positive, t, x);
    analyse_quality(
        Direction::Positive,
        side,
        t,
        x,
        thorax,
        &reps,
        &QualityConfig::default(),
    )
}

#[test]
fn fft_matches_a_direct_dft() {
    let mut rng = Rng(3);
    let x: Vec<f64> = (0..64).map(|_| rng.normal()).collect();
    let mut re = x.clone();
    let mut im = vec![0.0; 64];
    telearm_exercise::quality::fft(&mut re, &mut im);
    for k in 0..64 {
        let (mut a, mut b) = (0.0, 0.0);
        for (n, v) in x.iter().enumerate() {
            let w = -2.0 * PI * (k * n) as f64 / 64.0;
            a += v * w.cos();
            b += v * w.sin();
        }
        assert!(
            (re[k] - a).abs() < 1e-9 && (im[k] - b).abs() < 1e-9,
            "bin {k}"
        );
    }
}

#[test]
fn minimum_jerk_speed_profile_gives_the_reference_sparc_and_ldlj() {
    println!("\nSPARC / LDLJ of the sampled minimum-jerk speed profile (truth -1.406 / -5.322)");
    println!("| duration s | fs Hz | SPARC | LDLJ |");
    for fs in [50.0f64, 100.0, 200.0] {
        for duration in [0.5, 1.0, 2.0, 4.0, 8.0] {
            let n = (duration * fs).round() as usize;
            let v: Vec<f64> = (0..=n)
                .map(|i| minjerk_speed(i as f64 / n as f64))
                .collect();
            let s = sparc(&v, fs).unwrap();
            let l = ldlj(&v, fs).unwrap();
            println!("| {duration} | {fs} | {s:.4} | {l:.4} |");
            assert!(
                (s - MINJERK_SPARC).abs() < 0.01,
                "T {duration} fs {fs}: {s}"
            );
            // The jerk jumps at both ends, which the second difference resolves to within
            // about 5 / n (n samples).
            let tol = 0.01 + 6.0 / n as f64;
            assert!((l - MINJERK_LDLJ).abs() < tol, "T {duration} fs {fs}: {l}");
            // Scaling the amplitude changes neither.
            let v3: Vec<f64> = v.iter().map(|x| 3.0 * x).collect();
            assert!((sparc(&v3, fs).unwrap() - s).abs() < 1e-9);
            assert_eq!(movement_units(&v, 0.1), 1);
        }
    }
}

#[test]
fn minimum_jerk_repetitions_through_the_whole_pipeline() {
    println!("\nMinimum-jerk repetitions from the angle (90 deg, hold 0.5 s), median over 5 reps");
    println!(
        "| T s | fs Hz | SPARC out/back | LDLJ | peak vel truth / measured | mean vel truth / measured | t to peak truth / measured | hold truth / measured | units |"
    );
    let amp = 90.0;
    let hold = 0.5;
    let t95 = tau95();
    for fs in [50.0f64, 100.0, 200.0] {
        for duration in [1.0, 1.5, 2.0, 3.0] {
            let reps = vec![Rep::simple(amp, duration, hold); 5];
            let (t, x, _) = set_of(&reps, fs);
            let q = analyse(&t, &x, &[], Side::Right);
            assert_eq!(q.repetitions.len(), 5);
            let peak_truth = 1.875 * amp / duration;
            let hold_truth = hold + 2.0 * (1.0 - t95) * duration;
            for r in &q.repetitions {
                let (o, b) = (r.outward.unwrap(), r.back.unwrap());
                for p in [o, b] {
                    let s = p.sparc.unwrap();
                    assert!(
                        (s - MINJERK_SPARC).abs() < 0.01,
                        "T {duration} fs {fs}: {p:?}"
                    );
                    assert!(
                        (p.peak_velocity_deg_s / peak_truth - 1.0).abs() < 0.01,
                        "{p:?}"
                    );
                    assert!(
                        (p.time_to_peak_velocity_s - duration / 2.0).abs() < 0.03 + 1.0 / fs,
                        "{p:?}"
                    );
                    assert!((p.duration_s - duration).abs() < 0.05 + 2.0 / fs, "{p:?}");
                    // The movement found includes the zero-speed sample at either end.
                    assert!(
                        (p.mean_velocity_deg_s / (amp / duration) - 1.0).abs() < 0.05,
                        "{p:?}"
                    );
                    assert_eq!(p.movement_units, 1);
                }
                assert!(
                    (r.hold_s - hold_truth).abs() < 0.05,
                    "{r:?} vs {hold_truth}"
                );
                assert!(
                    (r.duration_s - (2.0 * duration + hold)).abs() < 0.1,
                    "{r:?}"
                );
                assert_eq!(r.movement_units, 2);
            }
            let r = &q.repetitions[2];
            let (o, b) = (r.outward.unwrap(), r.back.unwrap());
            println!(
                "| {duration} | {fs} | {:.3} / {:.3} | {:.2} | {peak_truth:.1} / {:.1} | {:.1} / {:.1} | {:.2} / {:.2} | {hold_truth:.2} / {:.2} | {} |",
                o.sparc.unwrap(),
                b.sparc.unwrap(),
                r.ldlj.unwrap(),
                o.peak_velocity_deg_s,
                amp / duration,
                o.mean_velocity_deg_s,
                duration / 2.0,
                o.time_to_peak_velocity_s,
                r.hold_s,
                r.movement_units
            );
        }
    }
}

/// Outward movement of `k` overlapping minimum-jerk sub-movements of 0.8 s, onsets 0.56 s
/// apart (70 % of a sub-movement: the speed dips to about half between peaks), equal
/// amplitudes summing to 90 deg.
fn submovements(k: usize) -> Rep {
    Rep {
        subs: (0..k)
            .map(|i| (0.56 * i as f64, 0.8, 90.0 / k as f64))
            .collect(),
        hold_s: 0.5,
        back_s: 1.2,
    }
}

#[test]
fn sub_movements_are_counted_exactly_and_lower_sparc() {
    println!("\nOutward phase made of k overlapping sub-movements (100 Hz)");
    println!("| k | units truth / measured | SPARC | LDLJ |");
    let mut previous = (0.0f64, 0.0f64);
    for k in 1..=5 {
        let (t, x, _) = set_of(&vec![submovements(k); 4], 100.0);
        let q = analyse(&t, &x, &[], Side::Right);
        assert_eq!(q.repetitions.len(), 4, "k {k}");
        let o = q.repetitions[1].outward.unwrap();
        println!(
            "| {k} | {k} / {} | {:.3} | {:.2} |",
            o.movement_units,
            o.sparc.unwrap(),
            o.ldlj.unwrap()
        );
        for r in &q.repetitions {
            let o = r.outward.unwrap();
            assert_eq!(o.movement_units, k, "k {k}: {o:?}");
            assert_eq!(r.back.unwrap().movement_units, 1);
        }
        if k > 1 {
            assert!(o.sparc.unwrap() < previous.0, "k {k}: {o:?}");
            assert!(o.ldlj.unwrap() < previous.1, "k {k}: {o:?}");
        }
        previous = (o.sparc.unwrap(), o.ldlj.unwrap());
    }
}

/// Noise of `sigma` deg rms: `kind` 0 white (sample-to-sample jitter), 1 drift-like
/// (white noise through a first-order low-pass at 0.5 Hz, rescaled to `sigma`: most of the
/// orientation filter's error is slow), 2 correlated at 2 Hz (a pessimistic case: its
/// power lies in the movement's own band, where no filter can remove it).
fn noise(rng: &mut Rng, n: usize, sigma: f64, kind: u8, fs: f64) -> Vec<f64> {
    let w: Vec<f64> = (0..n).map(|_| rng.normal()).collect();
    if kind == 0 {
        return w.iter().map(|v| sigma * v).collect();
    }
    let corner = if kind == 1 { 0.5 } else { 2.0 };
    let alpha = 1.0 - (-2.0 * PI * corner / fs).exp();
    let mut y = 0.0;
    let c: Vec<f64> = w
        .iter()
        .map(|v| {
            y += alpha * (v - y);
            y
        })
        .collect();
    let rms = (c.iter().map(|v| v * v).sum::<f64>() / n as f64).sqrt();
    c.iter().map(|v| sigma * v / rms).collect()
}

#[test]
fn robustness_to_filter_level_noise() {
    println!(
        "\nNoise on the angle (100 Hz, 90 deg min-jerk reps of 1.5 s, and k = 3 sub-movements), 20 seeds x 5 reps"
    );
    println!(
        "| noise | SPARC clean / mean / max err | LDLJ clean / mean err | peak vel max err % | units (1 sub) exact % | units (3 subs) exact % | hold mean err s |"
    );
    let fs = 100.0;
    let clean_reps = vec![Rep::simple(90.0, 1.5, 0.5); 5];
    let (t, clean, _) = set_of(&clean_reps, fs);
    let base = analyse(&t, &clean, &[], Side::Right);
    let (t3, clean3, _) = set_of(&vec![submovements(3); 5], fs);
    let base_s = base.repetitions[0].outward.unwrap().sparc.unwrap();
    let base_l = base.repetitions[0].outward.unwrap().ldlj.unwrap();
    let base_v = 1.875 * 90.0 / 1.5;
    let base_h = base.repetitions[0].hold_s;
    let mut results = Vec::new();
    for (sigma, kind) in [
        (0.5f64, 0u8),
        (1.0, 0),
        (0.5, 1),
        (1.0, 1),
        (0.5, 2),
        (1.0, 2),
    ] {
        let mut rng = Rng(0x5EED ^ (sigma * 10.0) as u64 ^ u64::from(kind));
        let (mut s_err, mut s_max, mut l_err, mut v_max, mut h_err) =
            (0.0, 0.0f64, 0.0, 0.0f64, 0.0);
        let (mut units1, mut units3, mut count, mut count3) = (0, 0, 0, 0);
        for _ in 0..20 {
            let e = noise(&mut rng, t.len(), sigma, kind, fs);
            let x: Vec<f64> = clean.iter().zip(&e).map(|(a, b)| a + b).collect();
            let q = analyse(&t, &x, &[], Side::Right);
            assert_eq!(q.repetitions.len(), 5);
            for r in &q.repetitions {
                let o = r.outward.unwrap();
                let ds = o.sparc.unwrap() - base_s;
                s_err += ds;
                s_max = s_max.max(ds.abs());
                l_err += o.ldlj.unwrap() - base_l;
                v_max = v_max.max((o.peak_velocity_deg_s / base_v - 1.0).abs());
                h_err += r.hold_s - base_h;
                units1 += usize::from(o.movement_units == 1);
                count += 1;
            }
            let e3 = noise(&mut rng, t3.len(), sigma, kind, fs);
            let x3: Vec<f64> = clean3.iter().zip(&e3).map(|(a, b)| a + b).collect();
            let q3 = analyse(&t3, &x3, &[], Side::Right);
            for r in &q3.repetitions {
                units3 += usize::from(r.outward.unwrap().movement_units == 3);
                count3 += 1;
            }
        }
        let label = format!(
            "{sigma} deg {}",
            ["white", "drift-like 0.5 Hz", "correlated 2 Hz"][kind as usize]
        );
        println!(
            "| {label} | {base_s:.3} / {:+.3} / {s_max:.3} | {base_l:.2} / {:+.2} | {:.1} | {:.0} | {:.0} | {:+.3} |",
            s_err / count as f64,
            l_err / count as f64,
            100.0 * v_max,
            100.0 * units1 as f64 / count as f64,
            100.0 * units3 as f64 / count3.max(1) as f64,
            h_err / count as f64,
        );
        results.push((sigma, kind, s_max, v_max, units1 == count));
    }
    // Bounds asserted (docs/server.md): at 0.5 deg white or drift-like noise SPARC within
    // 0.15, peak velocity within 10 %, movement units exact; at every level but 1 deg
    // correlated noise the units of a single movement are exact.
    for (sigma, kind, s_max, v_max, units_exact) in results {
        if sigma <= 0.5 && kind < 2 {
            assert!(
                s_max < 0.15 && v_max < 0.10,
                "{sigma} {kind}: {s_max} {v_max}"
            );
        }
        if sigma <= 0.5 || kind < 2 {
            assert!(units_exact, "{sigma} {kind}");
        }
    }
}

fn deg(a: f64) -> f64 {
    a.to_radians()
}

#[test]
fn trunk_angles_of_known_rotations() {
    let x = [1.0, 0.0, 0.0];
    let y = [0.0, 1.0, 0.0];
    let z = [0.0, 0.0, 1.0];
    // Any reference: a heading of 37 deg about world up and a 5 deg static tilt.
    let reference = quat_mul(
        quat_axis_angle([0.0, 0.0, 1.0], deg(37.0)),
        quat_mul(
            quat_axis_angle([0.0, 0.0, 1.0], deg(5.0)),
            quat_axis_angle([1.0, 0.0, 0.0], deg(90.0)),
        ),
    );
    let rel = |q: Quat| quat_mul(reference, q);
    let close = |a: f64, b: f64| (a - b).abs() < 1e-9;
    // Forward lean 20: the superior axis Y tilts towards anterior X, a rotation of -20
    // about the right axis Z.
    let a = trunk_angles(reference, rel(quat_axis_angle(z, deg(-20.0))), Side::Right);
    assert!(
        close(a.flexion_deg, 20.0) && close(a.lateral_deg, 0.0) && close(a.axial_deg, 0.0),
        "{a:?}"
    );
    // Lean 15 to the right: Y tilts towards Z, +15 about anterior X. Right arm: +15;
    // left arm: the lean is away from the arm, -15.
    let q = rel(quat_axis_angle(x, deg(15.0)));
    let r = trunk_angles(reference, q, Side::Right);
    let l = trunk_angles(reference, q, Side::Left);
    assert!(
        close(r.lateral_deg, 15.0) && close(l.lateral_deg, -15.0) && close(r.flexion_deg, 0.0),
        "{r:?} {l:?}"
    );
    // Axial rotation 25 about the superior axis: the right shoulder (Z) comes forward.
    let a = trunk_angles(reference, rel(quat_axis_angle(y, deg(25.0))), Side::Right);
    assert!(
        close(a.axial_deg, 25.0) && close(a.flexion_deg, 0.0),
        "{a:?}"
    );
    // A composition in the decomposition's own order, Rz(-12) Rx(8) Ry(-30): 12 / 8 / -30.
    let q = quat_mul(
        quat_axis_angle(z, deg(-12.0)),
        quat_mul(quat_axis_angle(x, deg(8.0)), quat_axis_angle(y, deg(-30.0))),
    );
    let a = trunk_angles(reference, rel(q), Side::Right);
    assert!(
        close(a.flexion_deg, 12.0) && close(a.lateral_deg, 8.0) && close(a.axial_deg, -30.0),
        "{a:?}"
    );
    // Hand-computed vector: a lean of 15 deg forward and 10 deg to the right puts the
    // superior axis at R Y = (sin 15 cos 10, cos 15 cos 10, sin 10) in the reference frame:
    // with R = Rz(-15) Rx(10), R Y = Rz(-15) (0, cos 10, sin 10).
    let q = quat_mul(
        quat_axis_angle(z, deg(-15.0)),
        quat_axis_angle(x, deg(10.0)),
    );
    let m = telearm_exercise::quality::quat_to_matrix(q);
    let up = [m[0][1], m[1][1], m[2][1]];
    let want = [
        deg(15.0).sin() * deg(10.0).cos(),
        deg(15.0).cos() * deg(10.0).cos(),
        deg(10.0).sin(),
    ];
    for i in 0..3 {
        assert!(close(up[i], want[i]), "{up:?} vs {want:?}");
    }
    let a = trunk_angles(reference, rel(q), Side::Right);
    assert!(
        close(a.flexion_deg, 15.0) && close(a.lateral_deg, 10.0),
        "{a:?}"
    );
}

/// A set of 8 smooth repetitions with trunk movement injected into some: a 12 deg forward
/// lean during repetition 2, a 15 deg lean towards the arm during 4, 11 deg axial rotation
/// during 6, and 6 deg (below the threshold) of forward lean during 7; the thorax carries
/// a heading of 50 deg and a 7 deg static forward posture throughout (the reference
/// removes it), plus optional orientation noise.
#[test]
fn injected_trunk_lean_is_measured_and_flagged() {
    let fs = 100.0;
    let reps = vec![Rep::simple(100.0, 1.5, 0.5); 8];
    let (t, x, starts) = set_of(&reps, fs);
    let len = reps[0].length();
    // (rep, axis, amplitude): axis 0 flexion (about -Z), 1 lateral (about +X), 2 axial (+Y).
    let injected = [
        (2usize, 0usize, 12.0),
        (4, 1, 15.0),
        (6, 2, 11.0),
        (7, 0, 6.0),
    ];
    let truth_of = |ti: f64| -> [f64; 3] {
        let mut a = [0.0; 3];
        for &(k, axis, amp) in &injected {
            let u = (ti - starts[k]) / len;
            if (0.0..=1.0).contains(&u) {
                a[axis] += amp * 0.5 * (1.0 - (2.0 * PI * u).cos());
            }
        }
        a
    };
    let posture = quat_mul(
        quat_axis_angle([0.0, 0.0, 1.0], deg(50.0)),
        quat_mul(
            quat_axis_angle([1.0, 0.0, 0.0], deg(90.0)),
            quat_axis_angle([0.0, 0.0, 1.0], deg(-7.0)),
        ),
    );
    println!(
        "\nInjected trunk movement (100 Hz; truth = injected peak), per noise level on the thorax orientation"
    );
    println!("| thorax noise | rep | truth flex/lat/axial | measured flex/lat/axial | flagged |");
    for (side, noise_deg) in [
        (Side::Right, 0.0f64),
        (Side::Right, 0.5),
        (Side::Right, 1.0),
        (Side::Left, 0.5),
    ] {
        let mut rng = Rng(99);
        // Noise: a slowly varying (1st-order 2 Hz) rotation vector of `noise_deg` rms per axis.
        let cols: Vec<Vec<f64>> = (0..3)
            .map(|_| noise(&mut rng, t.len(), noise_deg.max(1e-12), 2, fs))
            .collect();
        let thorax: Vec<Quat> = t
            .iter()
            .enumerate()
            .map(|(i, &ti)| {
                let a = truth_of(ti);
                let s = side.sign();
                let lean = quat_mul(
                    quat_axis_angle([0.0, 0.0, 1.0], deg(-a[0])),
                    quat_mul(
                        quat_axis_angle([1.0, 0.0, 0.0], deg(s * a[1])),
                        quat_axis_angle([0.0, 1.0, 0.0], deg(s * a[2])),
                    ),
                );
                let e = [cols[0][i], cols[1][i], cols[2][i]].map(deg);
                let ne = (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt();
                let jitter = if ne > 0.0 {
                    quat_axis_angle([e[0] / ne, e[1] / ne, e[2] / ne], ne)
                } else {
                    [1.0, 0.0, 0.0, 0.0]
                };
                quat_mul(quat_mul(posture, lean), jitter)
            })
            .collect();
        let q = analyse(&t, &x, &thorax, side);
        assert_eq!(q.repetitions.len(), 8);
        // Peaks of noise over a 4 s repetition reach 3 to 4 sigma.
        let tol = 0.3 + 4.0 * noise_deg;
        for (k, r) in q.repetitions.iter().enumerate() {
            let tr = r.trunk.unwrap();
            let mut truth = [0.0; 3];
            for &(j, axis, amp) in &injected {
                if j == k {
                    truth[axis] = amp;
                }
            }
            println!(
                "| {noise_deg} deg ({side}) | {k} | {:.0}/{:.0}/{:.0} | {:.1}/{:.1}/{:.1} | {} |",
                truth[0],
                truth[1],
                truth[2],
                tr.flexion_deg,
                tr.lateral_deg,
                tr.axial_deg,
                tr.compensation
            );
            for (m, want) in [tr.flexion_deg, tr.lateral_deg, tr.axial_deg]
                .iter()
                .zip(truth)
            {
                assert!(
                    (m - want).abs() < tol,
                    "noise {noise_deg} rep {k}: {tr:?} vs {truth:?}"
                );
            }
            if noise_deg <= 0.5 {
                assert_eq!(
                    tr.compensation,
                    truth.iter().any(|a| *a >= 10.0),
                    "rep {k}: {tr:?}"
                );
            }
        }
        if noise_deg <= 0.5 {
            assert_eq!(q.summary.compensation_count, 3);
        }
    }
}

#[test]
fn lowpass_keeps_slow_signals_and_removes_fast_ones() {
    let fs = 100.0;
    let t: Vec<f64> = (0..2000).map(|i| i as f64 / fs).collect();
    let slow: Vec<f64> = t.iter().map(|t| (2.0 * PI * 0.5 * t).sin()).collect();
    let fast: Vec<f64> = t.iter().map(|t| (2.0 * PI * 25.0 * t).sin()).collect();
    let ys = lowpass(&slow, fs, 6.0);
    let yf = lowpass(&fast, fs, 6.0);
    let max_err = ys
        .iter()
        .zip(&slow)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(max_err < 0.01, "{max_err}");
    let rms_fast = (yf[200..1800].iter().map(|v| v * v).sum::<f64>() / 1600.0).sqrt();
    assert!(rms_fast < 0.01, "{rms_fast}");
    // -3 dB at the cut-off (Winter's correction for the double pass).
    let at: Vec<f64> = t.iter().map(|t| (2.0 * PI * 6.0 * t).sin()).collect();
    let ya = lowpass(&at, fs, 6.0);
    let gain = (ya[200..1800].iter().map(|v| v * v).sum::<f64>()
        / at[200..1800].iter().map(|v| v * v).sum::<f64>())
    .sqrt();
    assert!((gain - 0.5f64.sqrt()).abs() < 0.03, "{gain}");
}
