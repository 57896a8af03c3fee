// Frame conversions between the telearm world frame and three.js, and the arm's pose.
//
// telearm (docs/joint-angles.md): orientation quaternions q = (w, x, y, z), Hamilton, map
// segment-frame vectors to the ENU world frame W (x east, y north, z up):
// v_W = q v_seg q*. Segment frames: X anterior, Y up along the segment (pointing
// proximally), Z = X x Y (to the patient's right); each distal segment hangs along its
// own -Y from its proximal joint.
//
// three.js is y-up and right-handed. We map ENU to three.js by the proper rotation
//   v_three = M v_W,  M = Rx(-90 deg) = [[1,0,0],[0,0,1],[0,-1,0]]
// i.e. three.x = east, three.y = up, three.z = south. Because M is a rotation (det +1)
// and not a reflection, an orientation converts by one quaternion product:
//   q_three = q_M (x) q_W,  q_M = (cos(-45 deg), sin(-45 deg), 0, 0).
// The segment meshes are modelled in their own segment frame (X anterior, Y along the
// segment, Z right), so q_three is exactly the three.js Object3D quaternion.
//
// Display heading: the patient may face any compass direction. The view turns the whole
// body about the vertical so that the thorax's anterior axis points to three.js +Z (the
// default camera sits on +Z, so the physician faces the patient and sees the patient's
// right arm on the left of the screen, as across a consultation desk).

/** q_M: ENU world -> three.js world, a -90 deg turn about x. (w, x, y, z). */
export const Q_THREE_FROM_ENU = Object.freeze([Math.SQRT1_2, -Math.SQRT1_2, 0, 0]);

/** Hamilton product a (x) b of quaternions given as [w, x, y, z]. */
export function quatMul(a, b) {
  const [aw, ax, ay, az] = a;
  const [bw, bx, by, bz] = b;
  return [
    aw * bw - ax * bx - ay * by - az * bz,
    aw * bx + ax * bw + ay * bz - az * by,
    aw * by - ax * bz + ay * bw + az * bx,
    aw * bz + ax * by - ay * bx + az * bw,
  ];
}

/** Unit quaternion (w, x, y, z); null if the input is not a finite, non-zero 4-vector. */
export function quatNormalize(q) {
  if (!q || q.length !== 4) return null;
  const n = Math.hypot(q[0], q[1], q[2], q[3]);
  if (!Number.isFinite(n) || n < 1e-9) return null;
  return [q[0] / n, q[1] / n, q[2] / n, q[3] / n];
}

/** Rotates vector v by unit quaternion q: q v q*. */
export function rotateVec(q, v) {
  const [w, x, y, z] = q;
  // t = 2 (q_vec x v); v' = v + w t + q_vec x t (the standard expansion of q v q*)
  const tx = 2 * (y * v[2] - z * v[1]);
  const ty = 2 * (z * v[0] - x * v[2]);
  const tz = 2 * (x * v[1] - y * v[0]);
  return [
    v[0] + w * tx + (y * tz - z * ty),
    v[1] + w * ty + (z * tx - x * tz),
    v[2] + w * tz + (x * ty - y * tx),
  ];
}

/** ENU vector -> three.js vector: (east, up, south). */
export function enuToThreeVec(v) {
  return [v[0], v[2], -v[1]];
}

/** ENU orientation quaternion (segment -> W) -> three.js orientation (segment -> three world). */
export function enuToThreeQuat(q) {
  return quatMul(Q_THREE_FROM_ENU, q);
}

/**
 * Turn about three.js +y (as a quaternion [w, x, y, z]) that brings the horizontal part of
 * the thorax's anterior axis onto +z. Identity if the anterior axis is (nearly) vertical.
 */
export function headingCorrection(qThoraxThree) {
  const a = rotateVec(qThoraxThree, [1, 0, 0]);
  if (Math.hypot(a[0], a[2]) < 1e-6) return [1, 0, 0, 0];
  // Ry(psi) (0,0,1) = (sin psi, 0, cos psi): heading phi = atan2(a.x, a.z); undo it.
  const psi = -Math.atan2(a[0], a[2]);
  return [Math.cos(psi / 2), 0, Math.sin(psi / 2), 0];
}

/** Default body dimensions in metres (adult, roughly 50th percentile; display only). */
export const BODY = Object.freeze({
  thoraxHeight: 0.5,
  shoulderHalfWidth: 0.19,
  shoulderHeight: 1.45, // shoulder joint centre above the floor
  upperArm: 0.3,
  forearm: 0.26,
  hand: 0.18,
});

export const SEGMENTS = Object.freeze(['thorax', 'upper_arm', 'forearm', 'hand']);

/**
 * Pose of each segment in the three.js world for the display: position of the segment
 * origin (thorax: mid-point between the shoulders; upper arm: shoulder joint centre;
 * forearm: elbow; hand: wrist) and orientation.
 *
 * @param {{thorax:number[],upper_arm:number[],forearm:number[],hand:number[]}} segmentsEnu
 *   orientation quaternions (w, x, y, z) segment -> ENU world, as streamed.
 * @param {'right'|'left'} side which arm carries the sensors.
 * @param {number[]} heading a three.js-frame turn applied to the whole body
 *   (see headingCorrection), [1,0,0,0] for none.
 * @returns {{[seg:string]: {p:number[], q:number[]}} | null} null if a quaternion is bad.
 */
export function armPose(segmentsEnu, side, heading = [1, 0, 0, 0], body = BODY) {
  const q = {};
  for (const s of SEGMENTS) {
    const n = quatNormalize(segmentsEnu[s]);
    if (!n) return null;
    q[s] = quatMul(heading, enuToThreeQuat(n));
  }
  const sideSign = side === 'left' ? -1 : 1; // segment Z points to the patient's right
  const thoraxOrigin = [0, body.shoulderHeight, 0];
  const shoulder = add(thoraxOrigin, rotateVec(q.thorax, [0, 0, sideSign * body.shoulderHalfWidth]));
  const elbow = add(shoulder, rotateVec(q.upper_arm, [0, -body.upperArm, 0]));
  const wrist = add(elbow, rotateVec(q.forearm, [0, -body.forearm, 0]));
  return {
    thorax: { p: thoraxOrigin, q: q.thorax },
    upper_arm: { p: shoulder, q: q.upper_arm },
    forearm: { p: elbow, q: q.forearm },
    hand: { p: wrist, q: q.hand },
  };
}

function add(a, b) {
  return [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
}

/** [w, x, y, z] -> [x, y, z, w], the argument order of THREE.Quaternion.set. */
export function toThreeOrder(q) {
  return [q[1], q[2], q[3], q[0]];
}
