// Frame conversion tests: truth is hand-computed from the definitions in
// docs/joint-angles.md (segment frames, ENU world) and the mapping documented in
// src/frames.js; the three.js check uses three's own quaternion code, independently.
import test from 'node:test';
import assert from 'node:assert/strict';
import * as THREE from 'three';
import {
  Q_THREE_FROM_ENU, quatMul, rotateVec, enuToThreeVec, enuToThreeQuat,
  headingCorrection, armPose, BODY, toThreeOrder, quatNormalize,
} from '../src/frames.js';

const close = (a, b, eps = 1e-9, msg = '') => {
  assert.equal(a.length, b.length, msg);
  for (let i = 0; i < a.length; i++) assert.ok(Math.abs(a[i] - b[i]) < eps, `${msg} [${i}] ${a} vs ${b}`);
};

// Segment frame = body frame B of a patient facing north in the calibration pose:
// X -> north (0,1,0), Y -> up (0,0,1), Z = X x Y -> east (1,0,0). That matrix is the
// cyclic permutation x->y->z->x, a 120 deg turn about (1,1,1)/sqrt3: q = (1/2,1/2,1/2,1/2).
const Q_FACING_NORTH = [0.5, 0.5, 0.5, 0.5];
// Facing east: X -> east, Y -> up, Z -> east x up = south (0,-1,0): that is Rx(+90 deg).
const Q_FACING_EAST = [Math.SQRT1_2, Math.SQRT1_2, 0, 0];

test('ENU axes land on three.js axes: east = +x, up = +y, north = -z', () => {
  close(rotateVec(Q_THREE_FROM_ENU, [1, 0, 0]), [1, 0, 0]);
  close(rotateVec(Q_THREE_FROM_ENU, [0, 0, 1]), [0, 1, 0]);
  close(rotateVec(Q_THREE_FROM_ENU, [0, 1, 0]), [0, 0, -1]);
  for (const v of [[0.3, -2, 5], [1, 1, 0], [-4, 0.5, 0.25]]) {
    close(rotateVec(Q_THREE_FROM_ENU, v), enuToThreeVec(v), 1e-12, 'quaternion and vector maps agree');
  }
});

test('facing-north calibration quaternion maps segment axes as the definition says', () => {
  close(rotateVec(Q_FACING_NORTH, [1, 0, 0]), [0, 1, 0]); // anterior -> north
  close(rotateVec(Q_FACING_NORTH, [0, 1, 0]), [0, 0, 1]); // up -> up
  close(rotateVec(Q_FACING_NORTH, [0, 0, 1]), [1, 0, 0]); // right -> east
});

test('three.js agrees with our quaternion product and the (x,y,z,w) argument order', () => {
  const q3 = enuToThreeQuat(Q_FACING_NORTH);
  const tq = new THREE.Quaternion(...toThreeOrder(q3));
  // segment -Y (the direction a distal segment hangs) must point down in three.js
  const down = new THREE.Vector3(0, -1, 0).applyQuaternion(tq);
  close([down.x, down.y, down.z], [0, -1, 0], 1e-12);
  // segment +X (anterior) points north = three.js -z
  const ant = new THREE.Vector3(1, 0, 0).applyQuaternion(tq);
  close([ant.x, ant.y, ant.z], [0, 0, -1], 1e-12);
  // three's multiply is the Hamilton product too
  const a = [0.1, 0.7, -0.3, 0.2], b = [0.9, -0.1, 0.4, 0.3];
  const ta = new THREE.Quaternion(...toThreeOrder(a)), tb = new THREE.Quaternion(...toThreeOrder(b));
  ta.multiply(tb);
  close([ta.w, ta.x, ta.y, ta.z], quatMul(a, b), 1e-12);
});

test('facing east the thorax is the identity in three.js and heading turns it -90 deg about y', () => {
  const q3 = enuToThreeQuat(Q_FACING_EAST);
  close(q3, [1, 0, 0, 0], 1e-12);
  const h = headingCorrection(q3);
  close(h, [Math.cos(-Math.PI / 4), 0, Math.sin(-Math.PI / 4), 0], 1e-12);
  close(rotateVec(quatMul(h, q3), [1, 0, 0]), [0, 0, 1], 1e-12, 'anterior now +z');
});

test('calibration pose: right arm hangs straight down on screen-left of a camera on +z', () => {
  const segs = { thorax: Q_FACING_NORTH, upper_arm: Q_FACING_NORTH, forearm: Q_FACING_NORTH, hand: Q_FACING_NORTH };
  const h = headingCorrection(enuToThreeQuat(Q_FACING_NORTH));
  const pose = armPose(segs, 'right', h);
  const x = -BODY.shoulderHalfWidth; // patient's right = three.js -x when facing +z
  close(pose.upper_arm.p, [x, BODY.shoulderHeight, 0], 1e-12);
  close(pose.forearm.p, [x, BODY.shoulderHeight - BODY.upperArm, 0], 1e-12);
  close(pose.hand.p, [x, BODY.shoulderHeight - BODY.upperArm - BODY.forearm, 0], 1e-12);
  const left = armPose(segs, 'left', h);
  close(left.upper_arm.p, [BODY.shoulderHalfWidth, BODY.shoulderHeight, 0], 1e-12);
});

test('shoulder flexion 90 (Rz(90) in the thorax frame) puts the elbow straight in front', () => {
  // R_W,humerus = R_W,thorax * exp([(-abd, 0, flex)]x) with flex = 90 deg: Rz(90 deg).
  const hum = quatMul(Q_FACING_NORTH, [Math.SQRT1_2, 0, 0, Math.SQRT1_2]);
  const segs = { thorax: Q_FACING_NORTH, upper_arm: hum, forearm: hum, hand: hum };
  const h = headingCorrection(enuToThreeQuat(Q_FACING_NORTH));
  const pose = armPose(segs, 'right', h);
  const s = pose.upper_arm.p;
  close(pose.forearm.p, [s[0], s[1], s[2] + BODY.upperArm], 1e-12);
  close(pose.hand.p, [s[0], s[1], s[2] + BODY.upperArm + BODY.forearm], 1e-12);
});

test('abduction 90 (Rx(-90) in the thorax frame) moves the right elbow out to the right', () => {
  const hum = quatMul(Q_FACING_NORTH, [Math.SQRT1_2, -Math.SQRT1_2, 0, 0]);
  const segs = { thorax: Q_FACING_NORTH, upper_arm: hum, forearm: hum, hand: hum };
  const pose = armPose(segs, 'right', headingCorrection(enuToThreeQuat(Q_FACING_NORTH)));
  const s = pose.upper_arm.p;
  close(pose.forearm.p, [s[0] - BODY.upperArm, s[1], s[2]], 1e-12); // right = -x on screen
});

test('bad quaternions are refused instead of drawn', () => {
  assert.equal(quatNormalize([0, 0, 0, 0]), null);
  assert.equal(quatNormalize([NaN, 1, 0, 0]), null);
  assert.equal(armPose({ thorax: [1, 0, 0, 0], upper_arm: [1, 0, 0], forearm: [1, 0, 0, 0], hand: [1, 0, 0, 0] }, 'right'), null);
  close(quatNormalize([2, 0, 0, 0]), [1, 0, 0, 0]);
});
