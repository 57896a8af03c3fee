import test from 'node:test';
import assert from 'node:assert/strict';
import { indexAt } from '../src/timeline.js';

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
