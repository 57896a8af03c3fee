import test from 'node:test';
import assert from 'node:assert/strict';
import { pairingLink } from '../src/router.js';

test('the pairing link names this server and the code, percent-encoded', () => {
  const link = pairingLink('https://clinic.example:8443', 'K7QM-2XPA');
  assert.equal(link, 'telearm://pair?server=https%3A%2F%2Fclinic.example%3A8443&code=K7QM-2XPA');
  // read back as the patient's app does (a URL query: values percent-decoded)
  const q = new URLSearchParams(link.slice(link.indexOf('?') + 1));
  assert.equal(q.get('server'), 'https://clinic.example:8443');
  assert.equal(q.get('code'), 'K7QM-2XPA');
  assert.ok(link.startsWith('telearm://pair?'));
});
