import test from 'node:test';
import assert from 'node:assert/strict';
import { backoffMs } from '../src/live-connection.js';

test('reconnect delays double from 0.5 s and stop at 5 s', () => {
  assert.deepEqual([0, 1, 2, 3, 4, 10].map(backoffMs), [500, 1000, 2000, 4000, 5000, 5000]);
});
