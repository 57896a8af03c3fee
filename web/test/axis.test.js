import test from 'node:test';
import assert from 'node:assert/strict';
import { ticks, rangeForJoint, DEFAULT_Y_RANGE } from '../src/axis.js';

test('strip chart axis: the elbow range reaches 150 with ticks to the top', () => {
  const r = rangeForJoint('elbow_flexion');
  assert.ok(r[0] <= 0 && r[1] >= 150, String(r));
  const t = ticks(r);
  assert.ok(t.at(-1) >= 140, String(t));
  assert.ok(t.includes(0));
  const d = ticks(DEFAULT_Y_RANGE);
  assert.equal(d[0], -90);
  assert.equal(d.at(-1), 180);
  for (const j of ['shoulder_flexion', 'shoulder_abduction', 'shoulder_rotation', 'forearm_pronation', 'wrist_flexion', 'wrist_deviation']) {
    const [lo, hi] = rangeForJoint(j);
    assert.ok(lo < hi && ticks([lo, hi]).length >= 3, j);
  }
});

test('strip chart axis: no "-0" tick', () => {
  const t = ticks([-20, 190]);
  assert.ok(t.includes(0) && !t.some((v) => Object.is(v, -0)), String(t));
});
