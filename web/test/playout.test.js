import test from 'node:test';
import assert from 'node:assert/strict';
import { Playout } from '../src/playout.js';

test('batched samples are shown at their own times, delayed by the batch lag', () => {
  const p = new Playout(64, 50);
  // stream clock = local clock; batches of 10 samples (10 ms apart) arrive 100 ms after
  // their first sample, i.e. lags 100, 90, ..., 10 ms; 30 lags, the 95th percentile by
  // nearest rank is the 29th smallest = 100 ms.
  for (let b = 0; b < 3; b++) {
    const arrival = b * 100 + 100;
    for (let k = 0; k < 10; k++) p.push(b * 100 + k * 10, `s${b * 10 + k}`, arrival);
  }
  assert.equal(p.lagMs, 100);
  assert.equal(p.spreadMs, 90); // the fastest sample (last of a batch) waited 10 ms
  // at local 350 ms the due stream time is 250 ms: sample 25
  assert.equal(p.at(350), 's25');
  assert.equal(p.at(355), 's25');
  assert.equal(p.at(360), 's26');
  // nothing due before the first sample's time + delay
  assert.equal(p.at(99), null);
  assert.equal(p.at(100), 's0');
});

test('single samples with small jitter play with that jitter only', () => {
  const p = new Playout(64, 20);
  for (let k = 0; k < 20; k++) p.push(k * 10, k, k * 10 + (k % 2 ? 3 : 1));
  assert.equal(p.lagMs, 3);
  assert.equal(p.at(193), 19);
});

test('one stalled arrival does not raise the delay (95th percentile, not maximum)', () => {
  const p = new Playout(256, 100);
  for (let k = 0; k < 100; k++) p.push(k * 10, k, k * 10 + (k === 50 ? 400 : 5));
  assert.equal(p.lagMs, 5);
});

test('old and duplicate samples are ignored; a restarted stream resets', () => {
  const p = new Playout(8, 8);
  p.push(5000, 'a', 5000);
  p.push(5000, 'dup', 5000);
  p.push(4990, 'old', 5001);
  assert.equal(p.at(6000), 'a');
  p.push(10, 'new session', 6000);
  assert.equal(p.lagMs, 5990);
  assert.equal(p.at(6000), 'new session');
});

test('capacity is fixed: an hour at 100 Hz keeps the same arrays', () => {
  const p = new Playout(16, 8);
  const t = p.t;
  for (let k = 0; k < 360000; k++) p.push(k * 10, k, k * 10 + 20);
  assert.equal(p.t, t);
  assert.equal(p.len, 16);
  assert.equal(p.at(3600000 + 10), 359999);
});
