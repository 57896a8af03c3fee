// The detector must agree with the server's (server/src/rom.rs); the cases are worked by
// hand from its definition.
import test from 'node:test';
import assert from 'node:assert/strict';
import { repetitions, LiveRepCounter } from '../src/reps.js';

test('hysteresis 60 % / 30 % of the range: two repetitions with their peaks and times', () => {
  // lo 0, hi 100: enter above 60, end below 30.
  const v = [0, 50, 70, 90, 40, 20, 65, 80, 61, 29, 0];
  const r = repetitions(v, 0, 100);
  assert.equal(r.length, 2);
  assert.deepEqual(r.map((x) => x.peakDeg), [90, 80]);
  assert.deepEqual(r.map((x) => x.peakIndex), [3, 7]);
  assert.deepEqual(r.map((x) => [x.startIndex, x.endIndex]), [[2, 5], [6, 9]]);
});

test('noise below the hysteresis band does not count twice; an unfinished repetition does not count', () => {
  const v = [0, 65, 35, 65, 35, 62]; // never falls below 30
  assert.equal(repetitions(v, 0, 100).length, 0);
});

test('negative-dominant movement (extension) counts in the negative direction', () => {
  // lo -80, hi 5: |lo| > |hi| so dir = -1; base = -5, top = 80: enter s > 46, exit s < 20.5
  const v = [0, -30, -50, -70, -10, 0, -60, -20];
  const r = repetitions(v, -80, 5);
  assert.deepEqual(r.map((x) => x.peakDeg), [-70, -60]);
});

test('a range below 10 degrees has no repetitions', () => {
  assert.equal(repetitions([0, 9, 0, 9, 0], 0, 9.9).length, 0);
});

test('live counter counts full cycles once the range is known', () => {
  const c = new LiveRepCounter();
  const cycle = [0, 20, 40, 60, 80, 100, 80, 60, 40, 20, 0];
  for (let k = 0; k < 3; k++) for (const x of cycle) c.push(x);
  assert.equal(c.count, 3);
  c.push(NaN);
  assert.equal(c.count, 3);
  c.reset();
  assert.equal(c.count, 0);
});
