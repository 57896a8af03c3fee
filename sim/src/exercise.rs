//! Joint-angle trajectories: the calibration prefix of BRIEF.md, then an exercise of the
//! thesis table (or a daily-life motion) as smooth repetitions with known counts and
//! amplitudes, plus small natural co-movement of the other joints and trunk sway.

use crate::kinematics::{JointAngles, joint};
use crate::rng::SimRng;
use nalgebra::{UnitQuaternion, Vector3};

/// Seconds still in the calibration pose at the start of every recording (BRIEF: >= 2 s).
pub const CALIBRATION_STILL_S: f64 = 3.0;
/// The forward raise (to [`CALIBRATION_RAISE_DEG`] and back) runs from
/// [`CALIBRATION_STILL_S`] to this time (BRIEF: within the next 5 s). It also ends before
/// 7 s, so that a reader taking "the next 5 s" as 2..7 s after its first sample finds it
/// even when it starts reading up to 0.5 s late.
pub const CALIBRATION_RAISE_END_S: f64 = 6.4;
/// Peak shoulder flexion of the calibration raise.
pub const CALIBRATION_RAISE_DEG: f64 = 90.0;
/// The exercise part starts here (after a short rest in the calibration pose).
pub const EXERCISE_START_S: f64 = 8.0;

const RAISE_UP_S: f64 = 1.5;
const RAISE_HOLD_S: f64 = 0.4;
const SETUP_RAMP_S: f64 = 1.5;
const FINAL_REST_S: f64 = 1.0;
/// Free sensor motions (calibration): rest at the start, then the motion.
pub const FREE_REST_S: f64 = 2.0;
/// Six-face calibration: turn to the next face, then hold it.
pub const FACE_TURN_S: f64 = 1.5;
pub const FACE_HOLD_S: f64 = 5.0;

/// Exercises the simulator can perform.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Exercise {
    /// Calibration prefix, then standing still.
    Still,
    ShoulderFlexion,
    ShoulderExtension,
    ShoulderAbduction,
    ShoulderRotation,
    ElbowFlexion,
    ForearmPronation,
    WristFlexion,
    WristDeviation,
    Reach,
    Drink,
    CombHair,
    /// Sensor calibration, sensors off the body: each sensor rests 2 s, then is turned
    /// slowly through every orientation (magnetometer ellipsoid fit, gyro bias).
    SensorTumble,
    /// Sensor calibration, sensors off the body: each sensor rests on each of its six
    /// faces in turn (accelerometer offsets and scale).
    SensorSixFace,
}

/// What one exercise does, for documentation and tests.
#[derive(Debug, Clone)]
pub struct ExerciseSpec {
    /// Posture held during the repetitions (reached from the calibration pose).
    pub setup_deg: [f64; 7],
    /// One repetition: (duration s, target angles deg) pieces, from and back to setup.
    pub rep: Vec<(f64, [f64; 7])>,
    /// Joint whose repetitions are counted (None for `still` and daily-life motions,
    /// whose repetitions are still counted in `ExerciseTruth::rep_windows_s`).
    pub primary: Option<usize>,
    /// Co-movement: other joint j moves by `coupling[j] * (primary - setup[primary])`.
    pub coupling: [f64; 7],
}

const Z: [f64; 7] = [0.0; 7];

fn with(base: [f64; 7], changes: &[(usize, f64)]) -> [f64; 7] {
    let mut a = base;
    for &(i, v) in changes {
        a[i] = v;
    }
    a
}

impl Exercise {
    pub const ALL: [Exercise; 14] = [
        Exercise::Still,
        Exercise::ShoulderFlexion,
        Exercise::ShoulderExtension,
        Exercise::ShoulderAbduction,
        Exercise::ShoulderRotation,
        Exercise::ElbowFlexion,
        Exercise::ForearmPronation,
        Exercise::WristFlexion,
        Exercise::WristDeviation,
        Exercise::Reach,
        Exercise::Drink,
        Exercise::CombHair,
        Exercise::SensorTumble,
        Exercise::SensorSixFace,
    ];

    /// The sensors move freely (held in the hand, off the body) instead of following the
    /// arm; the joint angles of the truth are then meaningless (zero).
    pub fn is_free_motion(self) -> bool {
        matches!(self, Exercise::SensorTumble | Exercise::SensorSixFace)
    }

    pub fn name(self) -> &'static str {
        match self {
            Exercise::Still => "still",
            Exercise::ShoulderFlexion => "shoulder_flexion",
            Exercise::ShoulderExtension => "shoulder_extension",
            Exercise::ShoulderAbduction => "shoulder_abduction",
            Exercise::ShoulderRotation => "shoulder_rotation",
            Exercise::ElbowFlexion => "elbow_flexion",
            Exercise::ForearmPronation => "forearm_pronation",
            Exercise::WristFlexion => "wrist_flexion",
            Exercise::WristDeviation => "wrist_deviation",
            Exercise::Reach => "reach",
            Exercise::Drink => "drink",
            Exercise::CombHair => "comb_hair",
            Exercise::SensorTumble => "sensor_tumble",
            Exercise::SensorSixFace => "sensor_six_face",
        }
    }

    /// The exercise named `s`: the simulator's names, and the exercise catalogue's ids of
    /// the functional tasks (`hand_to_mouth` is `drink`, `reach_forward` is `reach`).
    pub fn from_name(s: &str) -> Option<Exercise> {
        match s {
            "hand_to_mouth" => Some(Exercise::Drink),
            "reach_forward" => Some(Exercise::Reach),
            _ => Exercise::ALL.into_iter().find(|e| e.name() == s),
        }
    }

    /// One line for `telearm-sim list`.
    pub fn description(self) -> &'static str {
        match self {
            Exercise::Still => "calibration prefix, then standing still in the calibration pose",
            Exercise::ShoulderFlexion => "arm raised forward to 90 deg and lowered",
            Exercise::ShoulderExtension => "arm moved backward to -45 deg (extension) and back",
            Exercise::ShoulderAbduction => "arm raised sideways to 90 deg and lowered",
            Exercise::ShoulderRotation => {
                "elbow at 90, arm at the side: internal rotation +90, external rotation -90"
            }
            Exercise::ElbowFlexion => "elbow flexed from straight to 140 deg and back",
            Exercise::ForearmPronation => "elbow at 90: pronation +85, supination -85",
            Exercise::WristFlexion => "elbow at 90: wrist flexion +60, extension -45",
            Exercise::WristDeviation => {
                "elbow at 90, palm down: ulnar deviation +30, radial deviation -15"
            }
            Exercise::Reach => "reach forward to a shelf and back",
            Exercise::Drink => "bring a cup from the table to the mouth and back",
            Exercise::CombHair => "raise the hand to the head and comb the hair",
            Exercise::SensorTumble => {
                "sensors off the body: 2 s at rest, then turned through every orientation"
            }
            Exercise::SensorSixFace => {
                "sensors off the body: 2 s at rest, then 5 s on each of the six faces"
            }
        }
    }

    /// The exercise's definition (angles in degrees, BRIEF.md signs).
    pub fn spec(self) -> ExerciseSpec {
        use joint::*;
        let single = |j: usize, hi: f64, up: f64, hold: f64, rest: f64| {
            vec![
                (up, with(Z, &[(j, hi)])),
                (hold, with(Z, &[(j, hi)])),
                (up, Z),
                (rest, Z),
            ]
        };
        // Two-sided repetition around a setup posture: setup -> hi -> setup -> lo -> setup.
        let two_sided = |setup: [f64; 7], j: usize, hi: f64, lo: f64, t: f64| {
            vec![
                (t, with(setup, &[(j, hi)])),
                (0.3, with(setup, &[(j, hi)])),
                (t, setup),
                (t, with(setup, &[(j, lo)])),
                (0.3, with(setup, &[(j, lo)])),
                (t, setup),
                (0.5, setup),
            ]
        };
        let elbow90 = with(Z, &[(ELBOW_FLEXION, 90.0)]);
        let mut c = Z;
        match self {
            Exercise::Still | Exercise::SensorTumble | Exercise::SensorSixFace => ExerciseSpec {
                setup_deg: Z,
                rep: Vec::new(),
                primary: None,
                coupling: Z,
            },
            Exercise::ShoulderFlexion => {
                c[SHOULDER_ABDUCTION] = 0.05;
                c[SHOULDER_ROTATION] = 0.06;
                c[ELBOW_FLEXION] = 0.07;
                c[WRIST_FLEXION] = -0.04;
                ExerciseSpec {
                    setup_deg: Z,
                    rep: single(SHOULDER_FLEXION, 90.0, 2.0, 0.5, 0.8),
                    primary: Some(SHOULDER_FLEXION),
                    coupling: c,
                }
            }
            Exercise::ShoulderExtension => {
                c[SHOULDER_ABDUCTION] = -0.06;
                c[ELBOW_FLEXION] = -0.08;
                ExerciseSpec {
                    setup_deg: Z,
                    rep: single(SHOULDER_FLEXION, -45.0, 1.5, 0.5, 0.8),
                    primary: Some(SHOULDER_FLEXION),
                    coupling: c,
                }
            }
            Exercise::ShoulderAbduction => {
                c[SHOULDER_FLEXION] = 0.08;
                c[SHOULDER_ROTATION] = -0.10;
                c[ELBOW_FLEXION] = 0.05;
                ExerciseSpec {
                    setup_deg: Z,
                    rep: single(SHOULDER_ABDUCTION, 90.0, 2.0, 0.5, 0.8),
                    primary: Some(SHOULDER_ABDUCTION),
                    coupling: c,
                }
            }
            Exercise::ShoulderRotation => {
                c[SHOULDER_ABDUCTION] = 0.05;
                c[FOREARM_PRONATION] = 0.05;
                ExerciseSpec {
                    setup_deg: elbow90,
                    rep: two_sided(elbow90, SHOULDER_ROTATION, 90.0, -90.0, 1.5),
                    primary: Some(SHOULDER_ROTATION),
                    coupling: c,
                }
            }
            Exercise::ElbowFlexion => {
                c[SHOULDER_FLEXION] = 0.06;
                c[FOREARM_PRONATION] = -0.08;
                c[WRIST_FLEXION] = 0.03;
                ExerciseSpec {
                    setup_deg: Z,
                    rep: single(ELBOW_FLEXION, 140.0, 1.8, 0.4, 0.8),
                    primary: Some(ELBOW_FLEXION),
                    coupling: c,
                }
            }
            Exercise::ForearmPronation => {
                c[SHOULDER_ROTATION] = 0.06;
                c[SHOULDER_ABDUCTION] = 0.04;
                ExerciseSpec {
                    setup_deg: elbow90,
                    rep: two_sided(elbow90, FOREARM_PRONATION, 85.0, -85.0, 1.3),
                    primary: Some(FOREARM_PRONATION),
                    coupling: c,
                }
            }
            Exercise::WristFlexion => {
                c[WRIST_DEVIATION] = 0.06;
                c[FOREARM_PRONATION] = 0.03;
                ExerciseSpec {
                    setup_deg: elbow90,
                    rep: two_sided(elbow90, WRIST_FLEXION, 60.0, -45.0, 1.0),
                    primary: Some(WRIST_FLEXION),
                    coupling: c,
                }
            }
            Exercise::WristDeviation => {
                let palm_down = with(elbow90, &[(FOREARM_PRONATION, 80.0)]);
                c[WRIST_FLEXION] = 0.08;
                ExerciseSpec {
                    setup_deg: palm_down,
                    rep: two_sided(palm_down, WRIST_DEVIATION, 30.0, -15.0, 0.9),
                    primary: Some(WRIST_DEVIATION),
                    coupling: c,
                }
            }
            Exercise::Reach => {
                let lift = [35.0, 10.0, 10.0, 95.0, 10.0, -10.0, 0.0];
                let reach = [85.0, 5.0, 0.0, 15.0, 30.0, -20.0, 5.0];
                ExerciseSpec {
                    setup_deg: Z,
                    rep: vec![
                        (1.0, lift),
                        (1.2, reach),
                        (0.5, reach),
                        (1.2, lift),
                        (1.0, Z),
                        (0.6, Z),
                    ],
                    primary: None,
                    coupling: Z,
                }
            }
            Exercise::Drink => {
                let grasp = [25.0, 5.0, 5.0, 70.0, 0.0, -15.0, 0.0];
                let mouth = [45.0, 25.0, 20.0, 135.0, -20.0, 10.0, -5.0];
                let sip = [48.0, 28.0, 20.0, 135.0, -25.0, 25.0, -5.0];
                ExerciseSpec {
                    setup_deg: Z,
                    rep: vec![
                        (1.2, grasp),
                        (0.3, grasp),
                        (1.3, mouth),
                        (0.4, sip),
                        (0.4, mouth),
                        (1.3, grasp),
                        (1.0, Z),
                        (0.5, Z),
                    ],
                    primary: None,
                    coupling: Z,
                }
            }
            Exercise::CombHair => {
                let head = [60.0, 90.0, -40.0, 125.0, 20.0, -10.0, 10.0];
                let back = [55.0, 95.0, -50.0, 115.0, 20.0, -20.0, 15.0];
                ExerciseSpec {
                    setup_deg: Z,
                    rep: vec![
                        (1.5, head),
                        (0.6, back),
                        (0.6, head),
                        (0.6, back),
                        (0.6, head),
                        (1.5, Z),
                        (0.6, Z),
                    ],
                    primary: None,
                    coupling: Z,
                }
            }
        }
    }
}

/// One smooth piece: from `from` at t0 to `to` at t1 with a raised-cosine profile (zero
/// angular velocity at both ends, so the gyro signal is continuous).
#[derive(Debug, Clone)]
struct Piece {
    t0: f64,
    t1: f64,
    from: [f64; 7],
    to: [f64; 7],
}

pub(crate) fn ramp(u: f64) -> f64 {
    let u = u.clamp(0.0, 1.0);
    0.5 * (1.0 - (core::f64::consts::PI * u).cos())
}

/// A sum of sinusoids: smooth, seeded, zero-mean "natural" wander.
#[derive(Debug, Clone)]
struct Wander {
    /// (amplitude, angular frequency rad/s, phase rad)
    terms: Vec<(f64, f64, f64)>,
}

impl Wander {
    fn new(rng: &mut SimRng, amplitude: f64, n: usize, f_lo_hz: f64, f_hi_hz: f64) -> Self {
        let terms = (0..n)
            .map(|_| {
                (
                    amplitude * rng.range(0.5, 1.0),
                    2.0 * core::f64::consts::PI * rng.range(f_lo_hz, f_hi_hz),
                    rng.range(0.0, 2.0 * core::f64::consts::PI),
                )
            })
            .collect();
        Self { terms }
    }

    fn at(&self, t: f64) -> f64 {
        self.terms
            .iter()
            .map(|&(a, w, p)| a * (w * t + p).sin())
            .sum()
    }
}

/// Where the repetitions are, for tests of repetition counting and ROM.
#[derive(Debug, Clone, PartialEq)]
pub struct ExerciseTruth {
    pub exercise: Exercise,
    /// Complete repetitions inside the recording.
    pub repetitions: u32,
    /// (start, end) of each complete repetition, seconds.
    pub rep_windows_s: Vec<(f64, f64)>,
    /// Counted joint (index into the seven angles), if any.
    pub primary: Option<usize>,
    /// Per repetition: the primary joint's commanded extremes (max, min) in degrees,
    /// before co-movement and wander (which add at most ~2 deg).
    pub rep_extremes_deg: Vec<(f64, f64)>,
}

/// One block of a planned session ([`Trajectory::planned`]): a set.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlannedBlock {
    pub exercise: Exercise,
    pub repetitions: u32,
    /// Seconds standing in the calibration pose before the block starts.
    pub pause_before_s: f64,
}

/// One exercise block of a trajectory.
#[derive(Debug, Clone)]
struct Block {
    t0: f64,
    t1: f64,
    spec: ExerciseSpec,
}

/// A trunk compensation the simulated patient makes in every repetition: the thorax
/// leans by these angles (degrees, relative to its posture in the calibration pose) at the
/// middle of each repetition window and is back upright at its start and end, following
/// `sin^2(pi u)` over the window (u = 0..1). The angles are those of
/// `telearm_exercise::quality::trunk_angles` for a RIGHT arm: flexion + forward (-
/// leaning back), lateral + towards the right, axial + the right shoulder forward; the
/// rotation is built as `Rz(-flexion) Rx(lateral) Ry(axial)` in the thorax frame (X
/// anterior, Y superior, Z right), the decomposition that function inverts, so with no
/// sway it reads back exactly. For a left arm, lateral and axial read back negated.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TrunkLean {
    pub flexion_deg: f64,
    pub lateral_deg: f64,
    pub axial_deg: f64,
}

impl TrunkLean {
    /// The lean's rotation at `fraction` (0..1) of its amplitude.
    fn rotation(&self, fraction: f64) -> UnitQuaternion<f64> {
        let r = |deg: f64| (fraction * deg).to_radians();
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -r(self.flexion_deg))
            * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), r(self.lateral_deg))
            * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), r(self.axial_deg))
    }
}

/// The full joint-angle and trunk trajectory of one recording.
#[derive(Debug, Clone)]
pub struct Trajectory {
    lean: Option<TrunkLean>,
    pieces: Vec<Piece>,
    raise_coupling: [f64; 7],
    blocks: Vec<Block>,
    wander: Vec<Wander>,
    sway: [Wander; 3],
    duration_s: f64,
    truths: Vec<ExerciseTruth>,
}

fn push_piece(pieces: &mut Vec<Piece>, t0: f64, dur: f64, from: [f64; 7], to: [f64; 7]) -> f64 {
    pieces.push(Piece {
        t0,
        t1: t0 + dur,
        from,
        to,
    });
    t0 + dur
}

/// Appends one exercise block from `t` (setup, `reps` repetitions, back to the
/// calibration pose, rest) and returns its end and its truth (repetitions that end by
/// `limit_s`).
fn push_block(
    pieces: &mut Vec<Piece>,
    rng: &mut SimRng,
    exercise: Exercise,
    spec: &ExerciseSpec,
    reps: u32,
    mut t: f64,
    limit_s: f64,
) -> (f64, ExerciseTruth) {
    let setup = spec.setup_deg;
    let has_setup = setup.iter().any(|a| *a != 0.0);
    if has_setup {
        t = push_piece(pieces, t, SETUP_RAMP_S, Z, setup);
    }
    let mut windows = Vec::new();
    let mut extremes = Vec::new();
    for _ in 0..reps {
        // Natural variation of each repetition's amplitude, +-4 %.
        let scale = 1.0 + rng.symmetric(0.04);
        let start = t;
        let mut prev = setup;
        let (mut hi, mut lo) = (f64::NEG_INFINITY, f64::INFINITY);
        for &(dur, target) in &spec.rep {
            let mut tgt = [0.0; 7];
            for j in 0..7 {
                tgt[j] = setup[j] + (target[j] - setup[j]) * scale;
            }
            if let Some(p) = spec.primary {
                hi = hi.max(tgt[p]);
                lo = lo.min(tgt[p]);
            }
            t = push_piece(pieces, t, dur, prev, tgt);
            prev = tgt;
        }
        if t <= limit_s + 1e-9 {
            windows.push((start, t));
            if spec.primary.is_some() {
                extremes.push((hi, lo));
            }
        }
    }
    if has_setup {
        t = push_piece(pieces, t, SETUP_RAMP_S, setup, Z);
    }
    let truth = ExerciseTruth {
        exercise,
        repetitions: windows.len() as u32,
        rep_windows_s: windows,
        primary: spec.primary,
        rep_extremes_deg: extremes,
    };
    (t + FINAL_REST_S, truth)
}

fn block_fixed_s(spec: &ExerciseSpec) -> f64 {
    let has_setup = spec.setup_deg.iter().any(|a| *a != 0.0);
    2.0 * if has_setup { SETUP_RAMP_S } else { 0.0 } + FINAL_REST_S
}

impl Trajectory {
    /// Build the trajectory. `repetitions`: None = as many as fit in `duration_s`, or 5
    /// when no duration is given. `duration_s`: None = calibration + repetitions + rest.
    pub fn new(
        exercise: Exercise,
        seed: u64,
        repetitions: Option<u32>,
        duration_s: Option<f64>,
    ) -> Self {
        Self::session(&[exercise], seed, repetitions, duration_s)
    }

    /// A session: the calibration prefix, then the exercises one after the other (each:
    /// setup, `repetitions` (default 5) repetitions, back, 1 s rest). With a single
    /// exercise and a duration but no repetition count, as many repetitions as fit. With
    /// several exercises and a duration, the list is repeated while whole blocks fit
    /// (a long demo session); then the patient stands still.
    pub fn session(
        exercises: &[Exercise],
        seed: u64,
        repetitions: Option<u32>,
        duration_s: Option<f64>,
    ) -> Self {
        let exercises = if exercises.is_empty() {
            &[Exercise::Still][..]
        } else {
            exercises
        };
        let mut rng = SimRng::new(seed, 0x7472_616a);
        let mut pieces = Vec::new();
        if exercises[0].is_free_motion() {
            let natural_s = match exercises[0] {
                Exercise::SensorSixFace => FREE_REST_S + 6.0 * (FACE_TURN_S + FACE_HOLD_S),
                _ => 60.0,
            };
            let wander = (0..7)
                .map(|_| Wander::new(&mut rng, 0.0, 1, 0.1, 0.2))
                .collect();
            let sway = [0, 1, 2].map(|_| Wander::new(&mut rng, 0.0, 1, 0.1, 0.2));
            return Self {
                lean: None,
                pieces,
                raise_coupling: Z,
                blocks: Vec::new(),
                wander,
                sway,
                duration_s: duration_s.unwrap_or(natural_s),
                truths: vec![ExerciseTruth {
                    exercise: exercises[0],
                    repetitions: 0,
                    rep_windows_s: Vec::new(),
                    primary: None,
                    rep_extremes_deg: Vec::new(),
                }],
            };
        }
        // Calibration raise: straight forward to 90 and back.
        let raise = with(Z, &[(joint::SHOULDER_FLEXION, CALIBRATION_RAISE_DEG)]);
        let mut t = CALIBRATION_STILL_S;
        t = push_piece(&mut pieces, t, RAISE_UP_S, Z, raise);
        t = push_piece(&mut pieces, t, RAISE_HOLD_S, raise, raise);
        t = push_piece(&mut pieces, t, RAISE_UP_S, raise, Z);
        debug_assert!((t - CALIBRATION_RAISE_END_S).abs() < 1e-9);
        t = EXERCISE_START_S;
        let mut blocks = Vec::new();
        let mut truths = Vec::new();
        let limit = duration_s.unwrap_or(f64::INFINITY);
        let single = exercises.len() == 1;
        let mut i = 0usize;
        loop {
            let exercise = exercises[i % exercises.len()];
            let spec = exercise.spec();
            let rep_s: f64 = spec.rep.iter().map(|p| p.0).sum();
            let fixed_s = block_fixed_s(&spec);
            let reps = match (repetitions, duration_s) {
                _ if spec.rep.is_empty() => 0,
                (Some(n), _) => n,
                (None, Some(d)) if single => (((d - t - fixed_s) / rep_s).floor()).max(1.0) as u32,
                _ => 5,
            };
            let block_s = if spec.rep.is_empty() {
                10.0
            } else {
                fixed_s + reps as f64 * rep_s
            };
            if i > 0 && t + block_s > limit {
                break;
            }
            let t0 = t;
            let (end, truth) = if spec.rep.is_empty() {
                let tr = ExerciseTruth {
                    exercise,
                    repetitions: 0,
                    rep_windows_s: Vec::new(),
                    primary: None,
                    rep_extremes_deg: Vec::new(),
                };
                (t + block_s, tr)
            } else {
                push_block(&mut pieces, &mut rng, exercise, &spec, reps, t, limit)
            };
            blocks.push(Block { t0, t1: end, spec });
            truths.push(truth);
            t = end;
            i += 1;
            // Without a duration (or with one exercise) the list is played once.
            if (duration_s.is_none() || single) && i >= exercises.len() {
                break;
            }
        }
        Self::assemble(pieces, blocks, truths, &mut rng, duration_s.unwrap_or(t))
    }

    /// A session that follows a plan: the calibration prefix, then each block after its
    /// pause (the patient stands in the calibration pose, e.g. resting between sets or
    /// listening to the next exercise's instructions), then standing still until
    /// `duration_s`. The guided agent marks the sets; the pauses make its set starts fall
    /// before the patient's first repetition.
    pub fn planned(blocks_in: &[PlannedBlock], seed: u64, duration_s: f64) -> Self {
        let mut rng = SimRng::new(seed, 0x7472_616a);
        let mut pieces = Vec::new();
        let raise = with(Z, &[(joint::SHOULDER_FLEXION, CALIBRATION_RAISE_DEG)]);
        let mut t = CALIBRATION_STILL_S;
        t = push_piece(&mut pieces, t, RAISE_UP_S, Z, raise);
        t = push_piece(&mut pieces, t, RAISE_HOLD_S, raise, raise);
        t = push_piece(&mut pieces, t, RAISE_UP_S, raise, Z);
        debug_assert!((t - CALIBRATION_RAISE_END_S).abs() < 1e-9);
        t = EXERCISE_START_S;
        let mut blocks = Vec::new();
        let mut truths = Vec::new();
        for b in blocks_in {
            t += b.pause_before_s.max(0.0);
            let spec = b.exercise.spec();
            let t0 = t;
            let (end, truth) = push_block(
                &mut pieces,
                &mut rng,
                b.exercise,
                &spec,
                b.repetitions,
                t,
                f64::INFINITY,
            );
            blocks.push(Block { t0, t1: end, spec });
            truths.push(truth);
            t = end;
        }
        Self::assemble(pieces, blocks, truths, &mut rng, duration_s.max(t))
    }

    /// The common end of [`Trajectory::session`] and [`Trajectory::planned`].
    fn assemble(
        pieces: Vec<Piece>,
        blocks: Vec<Block>,
        truths: Vec<ExerciseTruth>,
        rng: &mut SimRng,
        duration_s: f64,
    ) -> Self {
        // The calibration raise is "straight forward" (BRIEF.md): it defines forward for
        // the agent, so it stays in the sagittal plane (no abduction co-movement; the
        // wander still adds a few tenths of a degree). Rotation, elbow and wrist drag
        // along as in the flexion exercise, at half strength.
        let mut raise_coupling = Exercise::ShoulderFlexion.spec().coupling;
        for c in &mut raise_coupling {
            *c *= 0.5;
        }
        raise_coupling[joint::SHOULDER_ABDUCTION] = 0.0;
        let wander = (0..7)
            .map(|_| Wander::new(rng, 0.5, 3, 0.05, 0.4))
            .collect();
        // Trunk sway, degrees about X_B (lateral lean), Y_B (yaw), Z_B (forward lean).
        let sway = [
            Wander::new(rng, 0.5, 2, 0.05, 0.3),
            Wander::new(rng, 0.8, 2, 0.05, 0.3),
            Wander::new(rng, 0.8, 2, 0.05, 0.3),
        ];
        Self {
            lean: None,
            pieces,
            raise_coupling,
            blocks,
            wander,
            sway,
            duration_s,
            truths,
        }
    }

    /// The same session by a patient who reaches only `scale` of the exercises' range of
    /// motion (0.6: 60 %), e.g. weeks into a recovery: every commanded exercise angle
    /// (setup and repetitions) is scaled about the calibration pose; the calibration prefix
    /// (the 90 deg forward raise the agent needs) is kept, and so are the timing and the
    /// repetition count. The truths' extremes are scaled alike.
    pub fn with_amplitude_scale(mut self, scale: f64) -> Self {
        for p in self
            .pieces
            .iter_mut()
            .filter(|p| p.t0 >= EXERCISE_START_S - 1e-9)
        {
            for j in 0..7 {
                p.from[j] *= scale;
                p.to[j] *= scale;
            }
        }
        for truth in &mut self.truths {
            for (hi, lo) in &mut truth.rep_extremes_deg {
                *hi *= scale;
                *lo *= scale;
            }
        }
        self
    }

    /// The same session by a patient who compensates with the trunk in every repetition
    /// of every exercise block ([`TrunkLean`]); the joint angles are unchanged.
    pub fn with_trunk_lean(mut self, lean: TrunkLean) -> Self {
        self.lean = Some(lean);
        self
    }

    /// Share (0..1) of the trunk lean's amplitude at time t: `sin^2(pi u)` within a
    /// repetition window, 0 outside.
    pub fn lean_fraction(&self, t: f64) -> f64 {
        self.truths
            .iter()
            .flat_map(|tr| tr.rep_windows_s.iter())
            .find(|(a, b)| t >= *a && t < *b)
            .map_or(0.0, |(a, b)| {
                (core::f64::consts::PI * (t - a) / (b - a).max(1e-9))
                    .sin()
                    .powi(2)
            })
    }

    pub fn duration_s(&self) -> f64 {
        self.duration_s
    }

    /// Truth of the first (or only) exercise.
    pub fn truth(&self) -> &ExerciseTruth {
        &self.truths[0]
    }

    /// Truth of every exercise block of a session, in order.
    pub fn truths(&self) -> &[ExerciseTruth] {
        &self.truths
    }

    fn commanded(&self, t: f64) -> [f64; 7] {
        let i = self.pieces.partition_point(|p| p.t1 <= t);
        match self.pieces.get(i) {
            Some(p) if t >= p.t0 => {
                let u = ramp((t - p.t0) / (p.t1 - p.t0).max(1e-12));
                let mut a = [0.0; 7];
                for j in 0..7 {
                    a[j] = p.from[j] + (p.to[j] - p.from[j]) * u;
                }
                a
            }
            Some(_) => {
                if i == 0 {
                    Z
                } else {
                    self.pieces[i - 1].to
                }
            }
            None => self.pieces.last().map(|p| p.to).unwrap_or(Z),
        }
    }

    /// Joint angles at time t (seconds), degrees.
    pub fn angles(&self, t: f64) -> JointAngles {
        let base = self.commanded(t);
        let mut a = base;
        // Co-movement proportional to the excursion of the moving joint.
        let block = self.blocks.iter().find(|b| t >= b.t0 && t < b.t1);
        let (primary, coupling, setup) = match block {
            _ if t < EXERCISE_START_S => (joint::SHOULDER_FLEXION, &self.raise_coupling, 0.0),
            Some(Block { spec, .. }) => match spec.primary {
                Some(p) => (p, &spec.coupling, spec.setup_deg[p]),
                None => (0, &Z, 0.0),
            },
            None => (0, &Z, 0.0),
        };
        let excursion = base[primary] - setup;
        // Wander is smaller while the patient stands still for calibration.
        let envelope = 0.3 + 0.7 * ramp((t - (CALIBRATION_STILL_S - 0.3)) / 0.3);
        for j in 0..7 {
            if j != primary {
                a[j] += coupling[j] * excursion;
            }
            a[j] += envelope * self.wander[j].at(t);
        }
        JointAngles::from_deg(a)
    }

    /// Trunk sway rotation (thorax relative to the body frame B) at time t.
    pub fn sway(&self, t: f64) -> UnitQuaternion<f64> {
        let envelope = 0.5 + 0.5 * ramp((t - (CALIBRATION_STILL_S - 0.3)) / 0.3);
        let v = Vector3::new(self.sway[0].at(t), self.sway[1].at(t), self.sway[2].at(t));
        let sway = UnitQuaternion::from_scaled_axis(v.map(|d| (envelope * d).to_radians()));
        match &self.lean {
            Some(lean) => sway * lean.rotation(self.lean_fraction(t)),
            None => sway,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn calibration_prefix_is_still_then_raises_forward_to_90() {
        for ex in Exercise::ALL.into_iter().filter(|e| !e.is_free_motion()) {
            let tr = Trajectory::new(ex, 5, None, None);
            for k in 0..30 {
                let a = tr.angles(k as f64 * 0.1);
                for j in 0..7 {
                    assert!(a.deg[j].abs() < 1.0, "{ex:?} t={} {:?}", k as f64 * 0.1, a);
                }
            }
            let peak = tr.angles(CALIBRATION_STILL_S + RAISE_UP_S + 0.2);
            assert!(
                (peak.deg[joint::SHOULDER_FLEXION] - 90.0).abs() < 2.0,
                "{peak:?}"
            );
            assert!(peak.deg[joint::SHOULDER_ABDUCTION].abs() < 5.0, "{peak:?}");
            let after = tr.angles(CALIBRATION_RAISE_END_S + 0.3);
            assert!(after.deg[joint::SHOULDER_FLEXION].abs() < 2.0);
        }
    }

    #[test]
    fn amplitude_scale_shrinks_the_exercise_but_not_the_calibration_raise() {
        let full = Trajectory::new(Exercise::ElbowFlexion, 3, Some(3), None);
        let part = full.clone().with_amplitude_scale(0.6);
        let peak = |tr: &Trajectory, from: f64, to: f64| {
            let mut best = f64::NEG_INFINITY;
            let mut t = from;
            while t < to {
                best = best.max(tr.commanded(t)[crate::kinematics::joint::ELBOW_FLEXION]);
                t += 0.01;
            }
            best
        };
        let end = full.duration_s();
        let (p_full, p_part) = (
            peak(&full, EXERCISE_START_S, end),
            peak(&part, EXERCISE_START_S, end),
        );
        assert!(p_full > 100.0, "{p_full}");
        assert!((p_part - 0.6 * p_full).abs() < 1e-9, "{p_part} vs {p_full}");
        let raise = |tr: &Trajectory| tr.commanded(CALIBRATION_STILL_S + RAISE_UP_S + 0.1);
        assert_eq!(raise(&full), raise(&part));
        let (hi, _) = full.truth().rep_extremes_deg[0];
        let (hi_part, _) = part.truth().rep_extremes_deg[0];
        assert!((hi_part - 0.6 * hi).abs() < 1e-9);
        assert_eq!(part.truth().repetitions, 3);
    }

    #[test]
    fn repetitions_reach_the_thesis_amplitudes() {
        let cases = [
            (
                Exercise::ShoulderFlexion,
                joint::SHOULDER_FLEXION,
                90.0,
                0.0,
            ),
            (
                Exercise::ShoulderExtension,
                joint::SHOULDER_FLEXION,
                0.0,
                -45.0,
            ),
            (
                Exercise::ShoulderAbduction,
                joint::SHOULDER_ABDUCTION,
                90.0,
                0.0,
            ),
            (
                Exercise::ShoulderRotation,
                joint::SHOULDER_ROTATION,
                90.0,
                -90.0,
            ),
            (Exercise::ElbowFlexion, joint::ELBOW_FLEXION, 140.0, 0.0),
            (
                Exercise::ForearmPronation,
                joint::FOREARM_PRONATION,
                85.0,
                -85.0,
            ),
            (Exercise::WristFlexion, joint::WRIST_FLEXION, 60.0, -45.0),
            (
                Exercise::WristDeviation,
                joint::WRIST_DEVIATION,
                30.0,
                -15.0,
            ),
        ];
        for (ex, j, hi, lo) in cases {
            let tr = Trajectory::new(ex, 9, Some(4), None);
            assert_eq!(tr.truth().repetitions, 4);
            for (w, (max, min)) in tr
                .truth()
                .rep_windows_s
                .iter()
                .zip(&tr.truth().rep_extremes_deg)
            {
                assert!((max - hi).abs() <= 0.04 * hi.abs() + 1e-9, "{ex:?} {max}");
                assert!((min - lo).abs() <= 0.04 * lo.abs() + 1e-9, "{ex:?} {min}");
                // The simulated angle reaches the commanded extremes within wander.
                let n = 200;
                let samples: Vec<f64> = (0..=n)
                    .map(|k| tr.angles(w.0 + (w.1 - w.0) * k as f64 / n as f64).deg[j])
                    .collect();
                let smax = samples.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let smin = samples.iter().cloned().fold(f64::INFINITY, f64::min);
                assert!((smax - max).abs() < 2.0, "{ex:?} {smax} vs {max}");
                assert!((smin - min).abs() < 2.0, "{ex:?} {smin} vs {min}");
            }
        }
    }

    #[test]
    fn a_session_plays_the_exercises_in_turn_and_repeats_them() {
        let list = [Exercise::ElbowFlexion, Exercise::ShoulderRotation];
        let tr = Trajectory::session(&list, 2, Some(2), Some(100.0));
        let truths = tr.truths();
        assert!(truths.len() >= 4, "{}", truths.len());
        let mut last_end = EXERCISE_START_S;
        for (i, t) in truths.iter().enumerate() {
            assert_eq!(t.exercise, list[i % 2]);
            assert_eq!(t.repetitions, 2);
            for w in &t.rep_windows_s {
                assert!(w.0 >= last_end - 1e-9 && w.1 <= 100.0, "{w:?}");
                last_end = w.1;
            }
            // The elbow reaches ~140 in its blocks, the shoulder rotation +-90 in its own.
            let j = if i % 2 == 0 {
                joint::ELBOW_FLEXION
            } else {
                joint::SHOULDER_ROTATION
            };
            let (w0, w1) = t.rep_windows_s[0];
            let peak = (0..=100)
                .map(|k| tr.angles(w0 + (w1 - w0) * k as f64 / 100.0).deg[j])
                .fold(f64::NEG_INFINITY, f64::max);
            assert!(peak > 80.0, "block {i}: {peak}");
        }
    }

    #[test]
    fn duration_fixes_the_repetition_count() {
        let tr = Trajectory::new(Exercise::ShoulderFlexion, 1, None, Some(60.0));
        assert_eq!(tr.duration_s(), 60.0);
        // 8 s prefix + 1 s rest, 5.3 s per repetition: 9 repetitions fit in 60 s.
        assert_eq!(tr.truth().repetitions, 9);
        assert!(tr.truth().rep_windows_s.last().is_some_and(|w| w.1 <= 60.0));
    }
}
