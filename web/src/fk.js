// Forward kinematics from the seven joint angles to segment orientations, exactly as
// docs/joint-angles.md "Forward kinematics (simulator)" states, for replaying a stored
// session (or a live stream) that carries angles but no segment orientations:
//   R_W,humerus = R_W,thorax · exp([(-abduction, 0, flexion)]x) · Ry(rotation)
//   R_W,forearm = R_W,humerus · Rz(elbow_flexion) · Rx(carrying) · Ry(forearm_pronation)
//   R_W,hand    = R_W,forearm · Rx(wrist_flexion) · Rz(-wrist_deviation) · Ry(twist)
// with carrying = twist = 0 (not reported) and, for the left arm, every joint rotation
// mirrored by (w, x, y, z) -> (w, -x, -y, z).
import { quatMul } from './frames.js';

const D2R = Math.PI / 180;

/** Thorax upright, facing north, in the ENU world: X -> north, Y -> up, Z -> east. */
export const THORAX_FACING_NORTH = Object.freeze([0.5, 0.5, 0.5, 0.5]);

function axisAngle(ax, ay, az, rad) {
  const s = Math.sin(rad / 2);
  return [Math.cos(rad / 2), ax * s, ay * s, az * s];
}

/** exp of the rotation vector (vx, 0, vz) in radians as a quaternion. */
function expXZ(vx, vz) {
  const a = Math.hypot(vx, vz);
  if (a < 1e-12) return [1, 0, 0, 0];
  return axisAngle(vx / a, 0, vz / a, a);
}

const mirror = (q) => [q[0], -q[1], -q[2], q[3]];

/**
 * @param {Object<string, number>} anglesDeg the seven joint angles (missing -> 0)
 * @param {'right'|'left'} side
 * @param {number[]} thorax orientation of the thorax, segment -> ENU (w, x, y, z)
 * @returns {{thorax:number[], upper_arm:number[], forearm:number[], hand:number[]}}
 */
export function segmentsFromAngles(anglesDeg, side = 'right', thorax = THORAX_FACING_NORTH) {
  const a = (k) => (Number.isFinite(anglesDeg[k]) ? anglesDeg[k] * D2R : 0);
  let shoulder = quatMul(expXZ(-a('shoulder_abduction'), a('shoulder_flexion')), axisAngle(0, 1, 0, a('shoulder_rotation')));
  let elbow = quatMul(axisAngle(0, 0, 1, a('elbow_flexion')), axisAngle(0, 1, 0, a('forearm_pronation')));
  let wrist = quatMul(axisAngle(1, 0, 0, a('wrist_flexion')), axisAngle(0, 0, 1, -a('wrist_deviation')));
  if (side === 'left') {
    shoulder = mirror(shoulder);
    elbow = mirror(elbow);
    wrist = mirror(wrist);
  }
  const upper = quatMul(thorax, shoulder);
  const fore = quatMul(upper, elbow);
  const hand = quatMul(fore, wrist);
  return { thorax: [...thorax], upper_arm: upper, forearm: fore, hand };
}
