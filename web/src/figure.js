// The human figure both 3D views draw (the patient's app and the physician's live view,
// through src/arm3d.js): head with a nose (which way the face looks), neck, a torso with
// shoulders and hips, BOTH arms (the measured one driven by the data, the other resting in
// the calibration pose) and hands with a thumb and four fingers. Limbs are capsules whose
// rounded ends are centred ON the joints, plus a ball at each joint, so the elbow and the
// wrist stay closed at every angle.
//
// Also the pure parts the views and tests share: which camera shows each exercise's plane
// of movement (EXERCISE_VIEW, cameraFor) and the demonstration's joint-angle path
// (demoAngles). Coordinates are three.js world ones after arm3d's heading correction: the
// body faces +z, y is up, and the patient's right is -x (frames.js).
import * as THREE from 'three';
import { RoundedBoxGeometry } from 'three/addons/geometries/RoundedBoxGeometry.js';
import { BODY } from './frames.js';

export const COLOURS = Object.freeze({
  skin: 0xe8b894,
  shirt: 0x3b6ea5,
  trousers: 0x3a3f4b,
  sensedSleeve: 0xf28c28, // the measured arm stands out from the body
  restSleeve: 0x6f86a6,
  hair: 0x4a3b2c,
});

// ---- the camera per exercise (pure) -----------------------------------------------------

/**
 * Which view shows each exercise's movement in its plane:
 * - `side` (from the measured arm's side): movements in the sagittal plane, forward and
 *   back (shoulder flexion and extension, elbow flexion with the arm at the side, hand to
 *   mouth, reach forward);
 * - `front`: the frontal plane (abduction) and turning about an axis that points at the
 *   viewer (pronation/supination with the elbow bent: the forearm points forward);
 * - `above` (high front): the transverse plane (shoulder rotation with the elbow at 90,
 *   wrist movements with the elbow bent, where the hand swings horizontally).
 * test/figure.test.js derives each plane from fk.js and checks the camera looks across it.
 */
export const EXERCISE_VIEW = Object.freeze({
  shoulder_flexion: 'side',
  shoulder_extension: 'side',
  shoulder_abduction: 'front',
  shoulder_rotation: 'above',
  elbow_flexion: 'side',
  forearm_pronation: 'front',
  wrist_flexion: 'above',
  wrist_deviation: 'above',
  hand_to_mouth: 'side',
  reach_forward: 'side',
});

export const VIEWS = Object.freeze(['three_quarter', 'front', 'side', 'above']);

/** The view for an exercise id; `three_quarter` (the physician's default) when unknown. */
export function viewForExercise(exercise) {
  return EXERCISE_VIEW[exercise] || 'three_quarter';
}

/**
 * Camera position and look-at target for a view, in the three.js world of arm3d.js.
 * @param {'three_quarter'|'front'|'side'|'above'} view
 * @param {'right'|'left'} side the measured arm: the side view looks from that side
 */
export function cameraFor(view, side = 'right') {
  const out = side === 'left' ? 1 : -1; // x of the measured arm's side (right = -x)
  switch (view) {
    case 'front':
      return { position: [0, 1.35, 2.3], target: [0, 1.25, 0] };
    case 'side':
      return { position: [out * 2.3, 1.4, 0.3], target: [0, 1.25, 0.2] };
    case 'above':
      return { position: [out * 0.2, 3.0, 1.0], target: [out * 0.1, 1.15, 0.15] };
    default:
      return { position: [0.55, 1.45, 2.5], target: [0, 1.2, 0] };
  }
}

// ---- the demonstration's movement (pure) ------------------------------------------------

const ZERO = Object.freeze({
  shoulder_flexion: 0, shoulder_abduction: 0, shoulder_rotation: 0, elbow_flexion: 0,
  forearm_pronation: 0, wrist_flexion: 0, wrist_deviation: 0,
});

/** Start postures of the catalogue (exercise/src/catalogue.rs StartPosition). */
const ELBOW_BENT = { elbow_flexion: 90 };
const ELBOW_BENT_PALM_DOWN = { elbow_flexion: 90, forearm_pronation: 80 };

/**
 * Each exercise's demonstration: the start posture and the joints that move, as
 * [joint, from, to] with `g` the goal in degrees (for two-sided exercises the goal is the
 * whole arc, so the movement swings g/2 each way).
 */
const DEMO = {
  shoulder_flexion: { base: {}, moves: (g) => [['shoulder_flexion', 0, g]] },
  shoulder_extension: { base: {}, moves: (g) => [['shoulder_flexion', 0, -g]] },
  shoulder_abduction: { base: {}, moves: (g) => [['shoulder_abduction', 0, g]] },
  shoulder_rotation: { base: ELBOW_BENT, moves: (g) => [['shoulder_rotation', -g / 2, g / 2]] },
  elbow_flexion: { base: {}, moves: (g) => [['elbow_flexion', 0, g]] },
  forearm_pronation: { base: ELBOW_BENT, moves: (g) => [['forearm_pronation', -g / 2, g / 2]] },
  wrist_flexion: { base: ELBOW_BENT, moves: (g) => [['wrist_flexion', -g / 2, g / 2]] },
  wrist_deviation: { base: ELBOW_BENT_PALM_DOWN, moves: (g) => [['wrist_deviation', -g / 2, g / 2]] },
  hand_to_mouth: { base: {}, moves: (g) => [['elbow_flexion', 0, g], ['shoulder_flexion', 0, 0.3 * g]] },
  reach_forward: { base: { elbow_flexion: 10 }, moves: (g) => [['shoulder_flexion', 0, g]] },
};

/** Default goals when a plan gives none (the catalogue's defaults). */
const DEFAULT_GOAL = {
  shoulder_flexion: 90, shoulder_extension: 45, shoulder_abduction: 90, shoulder_rotation: 180,
  elbow_flexion: 140, forearm_pronation: 170, wrist_flexion: 105, wrist_deviation: 45,
  hand_to_mouth: 130, reach_forward: 80,
};

/**
 * The demonstration's seven joint angles at phase `s` (0 = start posture, 1 = goal).
 * @param {string} exercise catalogue id
 * @param {number|null} goalDeg the plan's goal (the catalogue default when null)
 * @param {number} s 0..1
 * @returns {Object<string, number>} angles in degrees (every joint present)
 */
export function demoAngles(exercise, goalDeg, s) {
  const d = DEMO[exercise];
  const out = { ...ZERO };
  if (!d) return out;
  Object.assign(out, d.base);
  const g = Number.isFinite(goalDeg) && goalDeg > 0 ? goalDeg : DEFAULT_GOAL[exercise];
  const k = Math.min(1, Math.max(0, s));
  for (const [joint, from, to] of d.moves(g)) out[joint] = from + (to - from) * k;
  return out;
}

/** Demonstration phase at time `tS`: a smooth out-and-back every `periodS` seconds. */
export function demoPhase(tS, periodS = 4) {
  return (1 - Math.cos((2 * Math.PI * tS) / periodS)) / 2;
}

// ---- the meshes ------------------------------------------------------------------------

/**
 * A limb segment along its group's -Y from the origin (the proximal joint) to
 * `length`: a cylinder with hemispherical ends centred on both joints (CapsuleGeometry's
 * `length` is the straight part), tapering is faked with a second, thinner capsule.
 */
function limb(length, radius, material) {
  const g = new THREE.Group();
  const m = new THREE.Mesh(new THREE.CapsuleGeometry(radius, length, 8, 16), material);
  m.position.y = -length / 2;
  g.add(m);
  return g;
}

/**
 * A hand in its segment frame (origin at the wrist, fingers along -Y, thumb towards +X,
 * anterior in the calibration pose; the palm faces the body's midline, which is -Z for a
 * right hand and +Z for a left one).
 */
function hand(side, skin) {
  const g = new THREE.Group();
  const medial = side === 'left' ? 1 : -1;
  const L = BODY.hand;
  const palm = new THREE.Mesh(new RoundedBoxGeometry(0.085, L * 0.5, 0.03, 3, 0.012), skin);
  palm.position.set(0, -L * 0.27, 0);
  g.add(palm);
  // four fingers, slightly curled towards the palm, the middle one longest
  const lengths = [0.07, 0.08, 0.075, 0.06];
  for (let i = 0; i < 4; i++) {
    const len = lengths[i];
    const f = new THREE.Mesh(new THREE.CapsuleGeometry(0.009, len - 0.018, 4, 8), skin);
    const finger = new THREE.Group();
    finger.position.set(0.03 - i * 0.02, -L * 0.52, 0);
    f.position.y = -len / 2;
    finger.add(f);
    finger.rotation.x = medial * -0.25; // curl: the tips move towards the palm side
    g.add(finger);
  }
  // the thumb, from the palm's anterior edge, pointing down and forward
  const thumb = new THREE.Group();
  thumb.position.set(0.04, -L * 0.12, medial * 0.008);
  const tm = new THREE.Mesh(new THREE.CapsuleGeometry(0.011, 0.045, 4, 8), skin);
  tm.position.y = -0.03;
  thumb.add(tm);
  thumb.rotation.z = 0.55;
  g.add(thumb);
  return g;
}

function ball(radius, material) {
  return new THREE.Mesh(new THREE.SphereGeometry(radius, 20, 14), material);
}

/**
 * Builds the figure. Returns `thorax` (the torso, head and the resting arm, origin between
 * the shoulders, axes X anterior, Y up, Z to the patient's right) and the measured arm's
 * `upper_arm`, `forearm` and `hand` groups (origins at shoulder, elbow and wrist), which
 * src/arm3d.js places from each sample (frames.js armPose).
 * @param {'right'|'left'} side the measured arm
 */
export function buildFigure(side = 'right') {
  const mat = (c) => new THREE.MeshStandardMaterial({ color: c, roughness: 0.75 });
  const skin = mat(COLOURS.skin), shirt = mat(COLOURS.shirt), trousers = mat(COLOURS.trousers);
  const sensed = mat(COLOURS.sensedSleeve), rest = mat(COLOURS.restSleeve), hair = mat(COLOURS.hair);
  const s = side === 'left' ? -1 : 1; // the measured arm's Z sign in the thorax frame
  const W = BODY.shoulderHalfWidth;
  const H = BODY.thoraxHeight;

  const thorax = new THREE.Group();
  // torso: a capsule flattened front to back, wide across the shoulders
  const torso = new THREE.Mesh(new THREE.CapsuleGeometry(0.13, H - 0.2, 8, 24), shirt);
  torso.scale.set(0.78, 1, 1.3);
  torso.position.set(0, -H / 2 + 0.02, 0);
  thorax.add(torso);
  // shoulders: a rounded bar between the two joints
  const yoke = new THREE.Mesh(new THREE.CapsuleGeometry(0.06, 2 * W - 0.06, 6, 16), shirt);
  yoke.rotation.x = Math.PI / 2; // capsule axis Y -> Z (across)
  yoke.position.set(-0.005, -0.02, 0);
  thorax.add(yoke);
  for (const z of [W, -W]) {
    const b = ball(0.062, z * s > 0 ? sensed : rest);
    b.position.set(0, 0, z);
    thorax.add(b);
  }
  // hips
  const hips = new THREE.Mesh(new THREE.CapsuleGeometry(0.12, 0.1, 6, 20), trousers);
  hips.scale.set(0.85, 1, 1.3);
  hips.position.set(0, -H - 0.05, 0);
  thorax.add(hips);
  // neck and head (a nose shows where the face looks)
  const neck = new THREE.Mesh(new THREE.CylinderGeometry(0.045, 0.052, 0.12, 14), skin);
  neck.position.set(0, 0.08, 0);
  thorax.add(neck);
  const head = ball(0.1, skin);
  head.scale.set(1, 1.18, 0.92);
  head.position.set(0.01, 0.24, 0);
  thorax.add(head);
  const hairCap = new THREE.Mesh(new THREE.SphereGeometry(0.104, 20, 10, 0, Math.PI * 2, 0, Math.PI / 2.2), hair);
  hairCap.scale.set(1, 1.18, 0.94);
  hairCap.position.set(-0.005, 0.255, 0);
  hairCap.rotation.z = 0.35; // back of the head
  thorax.add(hairCap);
  const nose = new THREE.Mesh(new THREE.ConeGeometry(0.018, 0.045, 10), skin);
  nose.rotation.z = -Math.PI / 2; // cone tip along +X (forward)
  nose.position.set(0.11, 0.235, 0);
  thorax.add(nose);

  // the resting arm: hangs in the calibration pose, part of the thorax group
  const rz = -s * W;
  const restUpper = limb(BODY.upperArm, 0.045, rest);
  restUpper.position.set(0, 0, rz);
  const restElbow = ball(0.043, rest);
  restElbow.position.set(0, -BODY.upperArm, rz);
  const restFore = limb(BODY.forearm, 0.037, rest);
  restFore.position.set(0, -BODY.upperArm, rz);
  const restWrist = ball(0.03, skin);
  restWrist.position.set(0, -BODY.upperArm - BODY.forearm, rz);
  const restHand = hand(side === 'left' ? 'right' : 'left', skin);
  restHand.position.set(0, -BODY.upperArm - BODY.forearm, rz);
  thorax.add(restUpper, restElbow, restFore, restWrist, restHand);

  // the measured arm: three groups placed from each sample
  const upper = limb(BODY.upperArm, 0.047, sensed);
  const elbow = ball(0.045, sensed);
  elbow.position.y = -BODY.upperArm;
  upper.add(elbow);
  const fore = limb(BODY.forearm, 0.039, sensed);
  const wrist = ball(0.031, skin);
  wrist.position.y = -BODY.forearm;
  fore.add(wrist);
  const handG = hand(side, skin);
  return { thorax, upper_arm: upper, forearm: fore, hand: handG };
}
