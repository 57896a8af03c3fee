import test from 'node:test';
import assert from 'node:assert/strict';
import { matchRoute, hashQuery } from '../src/router.js';

test('routes match with parameters and refuse other shapes', () => {
  assert.deepEqual(matchRoute('/patients/:id/live', '/patients/7/live'), { id: '7' });
  assert.deepEqual(matchRoute('/patients/:id', '/patients/a%20b'), { id: 'a b' });
  assert.equal(matchRoute('/patients/:id', '/patients/7/live'), null);
  assert.equal(matchRoute('/patients', '/sessions'), null);
  assert.deepEqual(matchRoute('/me', '/me?token=x'), {});
  assert.deepEqual(hashQuery('/me?token=abc&x=1'), { token: 'abc', x: '1' });
  assert.deepEqual(hashQuery('/me'), {});
});
