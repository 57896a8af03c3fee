import test from 'node:test';
import assert from 'node:assert/strict';
import { Playout } from '../src/playout.js';

// Hand-made arrival sequences: [t (stream ms), arrival (local ms)] per sample, 100 Hz, the
// local clock 1000 ms ahead of the stream clock (any constant offset must not matter).
const OFFSET = 1000;

/** A deterministic pseudo-random sequence in [0, 1) (no Math.random: the tests must repeat). */
function lcg(seed) {
  let s = seed >>> 0;
  return () => {
    s = (Math.imul(s, 1664525) + 1013904223) >>> 0;
    return s / 2 ** 32;
  };
}

/**
 * 100 Hz samples sent in batches of `batchMs` (a batch leaves when its last sample is
 * taken), each batch delayed by `transport(b)` ms more.
 */
function batched(seconds, batchMs, transport = () => 2) {
  const out = [];
  const perBatch = batchMs / 10;
  for (let b = 0; b * batchMs < seconds * 1000; b++) {
    const sendAt = b * batchMs + (perBatch - 1) * 10;
    const arrival = sendAt + OFFSET + transport(b);
    for (let k = 0; k < perBatch; k++) out.push([b * batchMs + k * 10, arrival]);
  }
  return out;
}

/**
 * Plays a sequence like the live view: frames every `frameMs`; before each frame every
 * sample that has arrived by then is pushed. Returns per frame the shown sample's t and the
 * delay above the smallest lag, and how many samples came after their play-out time.
 */
function play(p, samples, { frameMs = 1000 / 60, fromMs = OFFSET, toMs } = {}) {
  const end = toMs ?? samples.at(-1)[1] + 500;
  const frames = [];
  let i = 0;
  for (let now = fromMs; now <= end; now += frameMs) {
    while (i < samples.length && samples[i][1] <= now) {
      p.push(samples[i][0], samples[i][0], samples[i][1]);
      i++;
    }
    frames.push({ now, shown: p.at(now), spread: p.spreadMs, late: p.late });
  }
  return frames;
}

const lateAfter = (frames, ms) => frames.at(-1).late - (frames.find((f) => f.now >= OFFSET + ms) || frames.at(-1)).late;
const spreadAt = (frames, ms) => frames.find((f) => f.now >= OFFSET + ms).spread;

test('steady single-sample arrivals: a delay of the jitter plus the margin, no underruns', () => {
  const jitter = lcg(1);
  const seq = [];
  for (let k = 0; k < 1000; k++) seq.push([k * 10, k * 10 + OFFSET + 3 + 2 * jitter()]); // 0-2 ms of jitter
  const frames = play(new Playout(256, 300), seq);
  const spread = spreadAt(frames, 9000);
  assert.ok(spread >= 5 && spread <= 8, `delay above the fastest sample ${spread} ms (jitter 2 + margin 5)`);
  assert.equal(frames.at(-1).late, 0, 'samples arrived after their play-out time');
});

test("the agent's 20 ms batches: about half a batch plus the margin", () => {
  const frames = play(new Playout(256, 300), batched(10, 20));
  const spread = spreadAt(frames, 9000);
  // the first sample of a batch waits 10 ms for the second: jitter 10, + 5 ms
  assert.ok(spread >= 14 && spread <= 16, `delay above the fastest sample ${spread} ms`);
  assert.equal(lateAfter(frames, 500), 0, 'underruns after the first half second');
});

test('bursty arrivals (100 ms batches, 0-40 ms of extra transport): a larger delay, few underruns; none at the 99th percentile', () => {
  const rnd = lcg(7);
  const seq = batched(10, 100, () => 2 + 40 * rnd());
  const p = new Playout(256, 300);
  const frames = play(p, seq);
  const spread = spreadAt(frames, 9000);
  assert.ok(spread >= 110 && spread <= 130, `delay above the fastest sample ${spread} ms (batch 90 + the jitter's 95th percentile, + 5 ms)`);
  const late = lateAfter(frames, 2000);
  assert.ok(late <= 0.02 * p.pushed, `${late} of ${p.pushed} samples late after the first 2 s`);
  // once started, every frame has a sample to show
  for (const f of frames.filter((x) => x.now > OFFSET + 2000 && x.now < OFFSET + 9500)) {
    assert.ok(f.shown !== null, `nothing shown at ${f.now}`);
  }
  // covering the 99th percentile instead: a longer delay and no sample late on the same arrivals
  const p99 = new Playout(256, 300, { quantile: 0.99 });
  const f99 = play(p99, seq);
  assert.ok(spreadAt(f99, 9000) > spread, `q99 delay ${spreadAt(f99, 9000)} ms`);
  assert.equal(lateAfter(f99, 2000), 0, 'q99: samples late after the first 2 s');
});

test('after a bursty period the delay comes back down, and the arm never steps back', () => {
  const rnd = lcg(3);
  // 4 s steady (2 ms), 4 s with 0-60 ms of jitter, 8 s steady again
  const seq = [];
  for (let k = 0; k < 1600; k++) {
    const t = k * 10;
    const j = t >= 4000 && t < 8000 ? 60 * rnd() : 0;
    seq.push([t, t + OFFSET + 2 + j]);
  }
  seq.sort((a, b) => a[1] - b[1]); // late samples arrive after later ones: the buffer skips those
  const p = new Playout(256, 300);
  const frames = play(p, seq);
  const calm = spreadAt(frames, 3500);
  const bursty = spreadAt(frames, 7500);
  const after = spreadAt(frames, 15500);
  assert.ok(calm <= 6, `steady delay ${calm} ms`);
  assert.ok(bursty >= 40, `bursty delay ${bursty} ms`);
  assert.ok(after <= 8, `delay 7.5 s after the burst ${after} ms`);
  let prev = -Infinity;
  let back = 0;
  for (const f of frames) {
    if (f.shown === null) continue;
    if (f.shown < prev) back++;
    prev = Math.max(prev, f.shown);
  }
  assert.equal(back, 0, 'frames showed an older sample than the frame before');
});

test('a burst on a 20 ms stream: the adaptive delay leaves fewer samples late than the earlier p95 rule', () => {
  // 6 s of 20 ms batches, 4 s with 0-60 ms of extra transport per batch, 6 s steady again
  const rnd = lcg(3);
  const seq = batched(6, 20)
    .concat(batched(4, 20, () => 2 + 60 * rnd()).map(([t, a]) => [t + 6000, a + 6000]))
    .concat(batched(6, 20).map(([t, a]) => [t + 10000, a + 10000]));
  const run = (mode) => {
    const p = new Playout(256, 300, { mode });
    play(p, seq);
    return { late: p.late };
  };
  const old = run('p95');
  const adaptive = run('adaptive');
  assert.ok(old.late >= 30, `p95 rule: ${old.late} late samples (the comparison shows nothing)`);
  assert.ok(adaptive.late <= 0.8 * old.late, `adaptive ${adaptive.late} late vs p95 ${old.late}`);
});

test('one stalled arrival does not raise the delay (a percentile, not the maximum)', () => {
  const p = new Playout(256, 300);
  const seq = [];
  for (let k = 0; k < 400; k++) seq.push([k * 10, k * 10 + OFFSET + (k === 250 ? 400 : 5)]);
  seq.sort((a, b) => a[1] - b[1]);
  const frames = play(p, seq);
  assert.ok(Math.max(...frames.filter((f) => f.now > OFFSET + 1000).map((f) => f.spread)) <= 5.5, 'the stall raised the delay');
});

test('a 1 s resend after an outage: the delay stays bounded', () => {
  const p = new Playout(512, 200);
  const seq = batched(3, 20);
  // then 1 s of samples all at once, 1 s late
  for (let k = 0; k < 100; k++) seq.push([3000 + k * 10, 4000 + OFFSET + 5]);
  const frames = play(p, seq);
  const maxSpread = Math.max(...frames.map((f) => f.spread));
  assert.ok(maxSpread <= 305 + 1e-9, `delay above the fastest sample reached ${maxSpread} ms`);
});

test('catch-up samples play at once and are not counted as jitter', () => {
  const p = new Playout(512, 50);
  // the relay's catch-up: 3 s of samples arriving together at local 4000
  for (let k = 0; k < 300; k++) p.push(k * 10, k, 4000, false);
  assert.equal(p.at(4000), 299);
  // then live samples, 1 ms of transport
  for (let k = 300; k < 400; k++) p.push(k * 10, k, k * 10 + 1001);
  assert.ok(p.targetMs !== null && p.lagMs < 1100, `delay ${p.lagMs}`);
  assert.equal(p.spreadMs <= 5 + 1e-9, true);
});

test('the p95 mode keeps the earlier rule: batched samples at their own times', () => {
  const p = new Playout(64, 50, { mode: 'p95' });
  // stream clock = local clock; batches of 10 samples (10 ms apart) arrive 100 ms after
  // their first sample, i.e. lags 100, 90, ..., 10 ms; 30 lags, the 95th percentile by
  // nearest rank is the 29th smallest = 100 ms.
  for (let b = 0; b < 3; b++) {
    const arrival = b * 100 + 100;
    for (let k = 0; k < 10; k++) p.push(b * 100 + k * 10, `s${b * 10 + k}`, arrival);
  }
  assert.equal(p.lagMs, 100);
  assert.equal(p.spreadMs, 90);
  assert.equal(p.at(350), 's25');
  assert.equal(p.at(360), 's26');
  assert.equal(p.at(99), null);
  assert.equal(p.at(100), 's0');
});

test('old and duplicate samples are ignored; a restarted stream resets', () => {
  const p = new Playout(8, 8);
  p.push(5000, 'a', 5000);
  p.push(5000, 'dup', 5000);
  p.push(4990, 'old', 5001);
  assert.equal(p.at(6000), 'a');
  p.push(10, 'new session', 6000);
  assert.equal(p.lagMs, 5990 + 5);
  assert.equal(p.at(6000), null);
  assert.equal(p.at(6005), 'new session');
});

test('capacity is fixed: an hour at 100 Hz keeps the same arrays', () => {
  const p = new Playout(16, 8);
  const t = p.t;
  const lags = p.lags;
  for (let k = 0; k < 360000; k++) {
    p.push(k * 10, k, k * 10 + 20);
    if (k % 2) p.at(k * 10 + 20);
  }
  assert.equal(p.t, t);
  assert.equal(p.lags, lags);
  assert.equal(p.len, 16);
  assert.equal(p.at(3600000 + 30), 359999);
});
