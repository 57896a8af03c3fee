import test from 'node:test';
import assert from 'node:assert/strict';
import { indexAt, fieldMarks } from '../src/timeline.js';

test('indexAt finds the last sample at or before t', () => {
  const ts = [0, 0.01, 0.02, 0.5, 1.0];
  assert.equal(indexAt(ts, -1), 0);
  assert.equal(indexAt(ts, 0), 0);
  assert.equal(indexAt(ts, 0.015), 1);
  assert.equal(indexAt(ts, 0.02), 2);
  assert.equal(indexAt(ts, 0.7), 3);
  assert.equal(indexAt(ts, 5), 4);
  assert.equal(indexAt([], 1), 0);
});

test('fieldMarks puts each sensor in its lane on the chart clock, clipped to the samples', () => {
  const spans = [
    { segment: 'hand', kind: 'bent', startS: 138.1, endS: 225.7 },
    { segment: 'forearm', kind: 'bent', startS: 138.2, endS: 227.8 },
    { segment: 'upper_arm', kind: 'rejected', startS: 95, endS: 110 }, // before the samples begin
    { segment: 'thorax', kind: 'rejected', startS: 300, endS: 320 }, // after they end
  ];
  const marks = fieldMarks(spans, 100, 120, (s) => `${s.segment} ${s.kind}`);
  assert.deepEqual(marks.map((m) => [m.lane, m.kind, m.label]), [[3, 'bent', 'hand bent'], [2, 'bent', 'forearm bent'], [1, 'rejected', 'upper_arm rejected']]);
  assert.ok(Math.abs(marks[0].start - 38.1) < 1e-9 && marks[0].end === 120, 'shifted by t0, clipped at the last sample');
  assert.deepEqual([marks[2].start, marks[2].end], [0, 10], 'clipped at the first sample');
  assert.deepEqual(fieldMarks(undefined, 0, 10, String), []);
});
