import test from 'node:test';
import assert from 'node:assert/strict';
import { JOINT_KEYS, formatDeg, parseDeg, describeAngle, formatPercent, daysAgo } from '../src/joints.js';

test('the seven joint names of the brief, in its order', () => {
  assert.deepEqual(JOINT_KEYS, [
    'shoulder_flexion', 'shoulder_abduction', 'shoulder_rotation', 'elbow_flexion',
    'forearm_pronation', 'wrist_flexion', 'wrist_deviation',
  ]);
});

test('degrees are rounded, negative with a true minus, unknown as a dash', () => {
  assert.equal(formatDeg(42.4), '42°');
  assert.equal(formatDeg(-5.6), '\u22126°');
  assert.equal(formatDeg(-0.2), '0°');
  assert.equal(formatDeg(12.345, 1), '12.3°');
  assert.equal(formatDeg(NaN), '–');
  assert.equal(formatDeg(undefined), '–');
  assert.equal(parseDeg('\u221212°'), -12);
  assert.equal(parseDeg('90.5°'), 90.5);
});

test('angles in words use the brief sign convention', () => {
  assert.equal(describeAngle('shoulder_flexion', -20), '20° extension');
  assert.equal(describeAngle('wrist_deviation', 12), '12° ulnar');
  assert.equal(describeAngle('forearm_pronation', -30.4), '30° supination');
  assert.equal(describeAngle('elbow_flexion', 0.3), '0°');
});

test('percent and days ago', () => {
  assert.equal(formatPercent(0.666), '67%');
  assert.equal(formatPercent(null), '–');
  const now = Date.parse('2026-12-13T12:00:00Z');
  assert.equal(daysAgo('2026-12-13T08:00:00Z', now), 'today');
  assert.equal(daysAgo('2026-12-12T08:00:00Z', now), 'yesterday');
  assert.equal(daysAgo('2026-12-06T12:00:00Z', now), '7 days ago');
  assert.equal(daysAgo(null, now), 'never');
});
