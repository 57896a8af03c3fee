import test from 'node:test';
import assert from 'node:assert/strict';
import { SampleRing, StatWindow } from '../src/ring.js';

test('ring keeps the newest samples oldest-first across the wrap', () => {
  const r = new SampleRing(4, 2);
  for (let i = 1; i <= 6; i++) r.push(i, [10 * i, -i]);
  assert.equal(r.length, 4);
  const t = new Float64Array(4), v = [new Float64Array(4), new Float64Array(4)];
  assert.equal(r.copyOrdered(t, v), 4);
  assert.deepEqual([...t], [3, 4, 5, 6]);
  assert.deepEqual([...v[0]], [30, 40, 50, 60]);
  assert.deepEqual([...v[1]], [-3, -4, -5, -6]);
  assert.equal(r.oldestT(), 3);
  assert.equal(r.newestT(), 6);
});

test('ring before the first wrap, missing values become NaN, clear empties', () => {
  const r = new SampleRing(5, 2);
  r.push(0.5, [1]);
  r.push(0.6, [2, 3]);
  const t = new Float64Array(5), v = [new Float64Array(5), new Float64Array(5)];
  assert.equal(r.copyOrdered(t, v), 2);
  assert.deepEqual([...t.subarray(0, 2)], [0.5, 0.6]);
  assert.ok(Number.isNaN(v[1][0]));
  assert.equal(v[1][1], 3);
  r.clear();
  assert.equal(r.copyOrdered(t, v), 0);
  assert.ok(Number.isNaN(r.newestT()));
});

test('ring storage does not grow with the number of pushes', () => {
  const r = new SampleRing(100, 7);
  const before = r.t;
  for (let i = 0; i < 360000; i++) r.push(i, [1, 2, 3, 4, 5, 6, 7]); // one hour at 100 Hz
  assert.equal(r.t, before);
  assert.equal(r.t.length, 100);
  assert.equal(r.newestT(), 359999);
  assert.equal(r.oldestT(), 359900);
});

test('nearest-rank percentiles', () => {
  const s = new StatWindow(10);
  for (const x of [15, 20, 35, 40, 50]) s.add(x);
  // nearest rank: p30 -> ceil(1.5)=2nd = 20; p50 -> 3rd = 35; p100 -> 50
  assert.equal(s.percentile(30), 20);
  assert.equal(s.percentile(50), 35);
  assert.equal(s.percentile(100), 50);
  assert.ok(Number.isNaN(new StatWindow(3).percentile(50)));
});
