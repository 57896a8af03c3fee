import { test } from 'node:test';
import assert from 'node:assert/strict';
import { trunkAngles, trunkWatch, PERSIST_S } from '../src/trunk.js';

const axis = (ax, deg) => {
  const h = (deg * Math.PI) / 360;
  const s = Math.sin(h);
  return [Math.cos(h), ax[0] * s, ax[1] * s, ax[2] * s];
};
const close = (a, b, eps = 1e-9) => assert.ok(Math.abs(a - b) < eps, `${a} vs ${b}`);

test('trunk angles of known rotations (as telearm-exercise computes them)', () => {
  const I = [1, 0, 0, 0];
  // leaning back: a positive rotation about the thorax's Z (right) axis
  let a = trunkAngles(I, axis([0, 0, 1], 20));
  close(a.flexion, -20); close(a.lateral, 0); close(a.axial, 0);
  // lateral: about X (anterior), + tilts the superior axis to the right
  a = trunkAngles(I, axis([1, 0, 0], 15));
  close(a.lateral, 15); close(a.flexion, 0);
  assert.equal(Math.round(trunkAngles(I, axis([1, 0, 0], 15), 'left').lateral), -15);
  // axial: about Y (up), + brings the right shoulder forward
  a = trunkAngles(I, axis([0, 1, 0], 25));
  close(a.axial, 25);
  // relative to a reference with a heading of 50 deg
  const ref = axis([0, 1, 0], 50);
  const mul = (p, q) => [
    p[0] * q[0] - p[1] * q[1] - p[2] * q[2] - p[3] * q[3],
    p[0] * q[1] + p[1] * q[0] + p[2] * q[3] - p[3] * q[2],
    p[0] * q[2] - p[1] * q[3] + p[2] * q[0] + p[3] * q[1],
    p[0] * q[3] + p[1] * q[2] - p[2] * q[1] + p[3] * q[0],
  ];
  a = trunkAngles(ref, mul(ref, axis([0, 0, 1], -12)));
  close(a.flexion, 12);
});

test('a lean past the threshold is active after the persistence; upright never', () => {
  const w = trunkWatch({ threshold: 10 });
  let first = null;
  let crossed = null;
  for (let k = 0; k < 600; k++) {
    const t = k * 0.01;
    const u = Math.min(1, Math.max(0, (t - 2) / 2));
    const deg = 15 * (0.5 - 0.5 * Math.cos(Math.PI * u));
    if (crossed === null && deg >= 9) crossed = t;
    const r = w.push(t, axis([0, 0, 1], deg));
    if (r.active && first === null) first = t;
    if (r.active) assert.equal(r.largest, 'flexion');
  }
  assert.ok(first !== null, 'never active');
  assert.ok(Math.abs(first - crossed - PERSIST_S) <= 0.011, `${first - crossed}`);
  const still = trunkWatch({ threshold: 10 });
  for (let k = 0; k < 600; k++) {
    const r = still.push(k * 0.01, axis([1, 0, 0], 1.5 * Math.sin(k * 0.05)));
    assert.equal(r.active, false);
  }
});
