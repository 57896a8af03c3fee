// The live repetition counter (src/reps.js), an incremental port of telearm-motion's
// detector, on generated signals whose repetition counts are known by construction, and
// on the fixture stream the server's test counts too (server/src/rom.rs,
// `fixture_shared_with_the_web_app`).
import test from 'node:test';
import assert from 'node:assert/strict';
import fs from 'node:fs';
import path from 'node:path';
import { fileURLToPath } from 'node:url';
import { LiveRepCounter, MIN_RANGE_DEG } from '../src/reps.js';

const FIXTURE = path.join(path.dirname(fileURLToPath(import.meta.url)), 'fixtures', 'reps-agreement.csv');

/** Raised cosine 0 -> 1 over [t0, t1]. */
const ramp = (t, t0, t1) => {
  const u = Math.min(1, Math.max(0, (t - t0) / (t1 - t0)));
  return 0.5 - 0.5 * Math.cos(Math.PI * u);
};

/** mulberry32: a small seeded generator, uniform in [0, 1). */
function mulberry32(seed) {
  let a = seed >>> 0;
  return () => {
    a = (a + 0x6d2b79f5) >>> 0;
    let t = a;
    t = Math.imul(t ^ (t >>> 15), t | 1);
    t ^= t + Math.imul(t ^ (t >>> 7), t | 61);
    return ((t ^ (t >>> 14)) >>> 0) / 4294967296;
  };
}
const normalFrom = (rnd) => () => Math.sqrt(-2 * Math.log(Math.max(1e-300, rnd()))) * Math.cos(2 * Math.PI * rnd());

/** Feeds f(t) at `hz` for `seconds` (t_us integer like the wire, t = t_us / 1e6); returns the counter. */
function feed(f, seconds, hz = 100, counter = new LiveRepCounter()) {
  const stepUs = Math.round(1e6 / hz);
  for (let k = 0; k * stepUs <= seconds * 1e6; k++) {
    const t = (k * stepUs) / 1e6;
    counter.push(t, f(t));
  }
  counter.finish();
  return counter;
}

/** One-sided repetitions: rest 0 -> amplitude -> 0, `period` s each, after 1 s of rest. */
const oneSided = (amplitudes, period) => (t) => {
  const k = Math.floor((t - 1) / period);
  if (k < 0 || k >= amplitudes.length) return 0;
  const t0 = 1 + k * period, up = 0.4 * period;
  return amplitudes[k] * (ramp(t, t0, t0 + up) - ramp(t, t0 + up + 0.1, t0 + 2 * up + 0.1));
};

test('one-sided repetitions are counted exactly, each once it is back down', () => {
  const amps = [90, 86, 93, 88, 91, 89, 87, 92];
  assert.equal(feed(oneSided(amps, 3), 2 + 8 * 3).count, 8);
  // counted only after the return: at the first repetition's top (t = 1 + 1.25) none yet
  const c = new LiveRepCounter();
  const f = oneSided(amps, 3);
  for (let k = 0; k <= 225; k++) c.push(k / 100, f(k / 100));
  assert.equal(c.count, 0);
  for (let k = 226; k <= 400; k++) c.push(k / 100, f(k / 100));
  assert.equal(c.count, 1);
});

test('two-sided repetitions (+85 / -85 around the setup posture) count once per cycle', () => {
  const f = (t) => (t < 1 || t >= 29 ? 0 : 85 * Math.sin((2 * Math.PI * (t - 1)) / 4));
  assert.equal(feed(f, 30).count, 7);
});

test('negative-direction movement (extension from rest) counts each dip', () => {
  // rest 0 -> -40 -> 0 in 2 s, 1 s of rest, 8 times (the server's
  // `extension_exercise_counts_downward_from_rest` stream)
  const f = (t) => {
    const k = Math.floor((t - 1) / 3);
    if (k < 0 || k >= 8) return 0;
    const u = t - 1 - 3 * k;
    return u < 2 ? -20 + 20 * Math.cos(Math.PI * u) : 0;
  };
  assert.equal(feed(f, 26).count, 8);
});

test('noisy repetitions: exact count over 20 noise realisations; a half-hearted attempt does not count', () => {
  // 3 deg rms noise, a slow 5 deg wander; the 20 deg attempt is below the high level
  const amps = [95, 65, 80, 20, 90, 75, 85, 70, 92, 68];
  const clean = oneSided(amps, 2.5);
  for (let seed = 1; seed <= 20; seed++) {
    const rnd = mulberry32(seed);
    const normal = normalFrom(rnd);
    const phase = rnd() * 6;
    const c = feed((t) => clean(t) + 3 * normal() + 5 * Math.sin(0.2 * t + phase), 2 + 10 * 2.5);
    assert.equal(c.count, 9, `seed ${seed}`);
  }
});

/** Centred moving average over +-0.1 s of f sampled at 100 Hz, at sample k (brute force). */
const smoothedAt = (f, k) => {
  let sum = 0;
  for (let j = k - 10; j <= k + 10; j++) sum += f(j / 100);
  return sum / 21;
};

test('excursions shorter than 0.2 s do not count; a range below 15 deg has none', () => {
  // Two repetitions to 90 set the range (high level 49.5 deg), then four 0.3 s flicks to
  // 90 (raised cosine up and down), then a third repetition.
  const reps = oneSided([90, 90], 3);
  const flickAt = [8, 9, 10, 11];
  const flick = (t) => flickAt.reduce((a, t0) => a + 90 * (ramp(t, t0, t0 + 0.15) - ramp(t, t0 + 0.15, t0 + 0.3)), 0);
  const third = (t) => (t >= 13 ? oneSided([90], 3)(t - 12) : 0);
  const f = (t) => reps(t) + flick(t) + third(t);
  // the flicks do cross both levels once smoothed, but stay above the high one < 0.2 s
  let above = 0, top = 0;
  for (let k = 790; k < 840; k++) {
    const x = smoothedAt(f, k);
    top = Math.max(top, x);
    if (x > 49.5) above++;
  }
  assert.ok(top > 55 && above > 5 && above < 20, `flick: top ${top}, ${above} samples above`);
  assert.ok(smoothedAt(f, 850) < 27);
  assert.equal(feed(f, 17).count, 3);
  // slow 0..14 deg cycles: below the minimum range
  const small = (t) => 7 - 7 * Math.cos((2 * Math.PI * t) / 3);
  assert.ok(14 < MIN_RANGE_DEG);
  assert.equal(feed(small, 30).count, 0);
});

test('the range so far: a two-sided exercise that starts on its negative side counts its first cycle live', () => {
  // -85 first, then +85, 7 cycles: motion counts 6 on the whole session (a repetition is
  // a high excursion followed by a low one, and the last +85 has no low one after it);
  // live, the setup posture before the first -85 is high while there is no range yet.
  const f = (t) => (t < 1 || t >= 29 ? 0 : -85 * Math.sin((2 * Math.PI * (t - 1)) / 4));
  assert.equal(feed(f, 30).count, 7);
});

test('missing angles are carried over; older samples are ignored; reset starts again', () => {
  const f = oneSided([90, 90, 90], 3);
  const c = new LiveRepCounter();
  for (let k = 0; k <= 1100; k++) {
    const t = k / 100;
    c.push(t, k % 7 === 3 ? NaN : f(t));
    if (k % 50 === 0) c.push(t - 0.5, 500); // out of order: dropped
  }
  assert.equal(c.finish(), 3);
  c.reset();
  assert.equal(c.count, 0);
  assert.equal(feed(f, 11, 100, c).count, 3);
});

test('memory: an hour at 100 Hz holds only the smoothing window', () => {
  const c = new LiveRepCounter();
  const f = (t) => 45 - 45 * Math.cos((2 * Math.PI * t) / 5);
  let most = 0;
  for (let k = 0; k < 3600 * 100; k++) {
    c.push(k / 100, f(k / 100));
    if (c.held > most) most = c.held;
  }
  // at 100 Hz: the +-0.1 s smoothing window (21 samples and the one that closes it) and
  // two 0.2 s windows of smoothed values (21 each)
  assert.ok(most <= 22 + 2 * 21, `held up to ${most} values`);
  assert.equal(c.finish(), 720);
});

// The fixture shared with the server's test. Its generator is below; regenerate it (only
// if the description changes, and then the Rust test's count too) with
//   WRITE_REPS_FIXTURE=1 node --test test/reps.test.js
// The stream, 50 Hz with +-3 ms jitter on the sample times (a board clock is not exact):
// 2 s of rest at 5 deg, then 12 one-sided repetitions (raised-cosine rise, 0.2 s hold,
// raised-cosine return; 2.4 to 3.6 s each) of the amplitudes below, of which one (22 deg)
// is a half-hearted attempt that must not count; a 4 s pause after the sixth; a 0.1 s
// twitch of +65 deg in that pause (too short to be an excursion once smoothed); one
// single-sample spike of +55 deg at 3 s (a knocked sensor); Gaussian noise of 2.5 deg rms
// and a slow 4 deg wander. Pseudo-random numbers: mulberry32, seed 20261213.
const FIXTURE_AMPLITUDES_DEG = [88, 72, 95, 64, 22, 80, 91, 70, 85, 77, 93, 68];
const FIXTURE_REPETITIONS = 11; // the amplitudes above 40 deg

function fixtureCsv() {
  const rnd = mulberry32(20261213);
  const normal = normalFrom(rnd);
  const reps = [];
  let t = 2;
  FIXTURE_AMPLITUDES_DEG.forEach((amp, k) => {
    const dur = 2.4 + 1.2 * rnd();
    reps.push({ t0: t, dur, amp });
    t += dur;
    if (k === 5) t += 4;
  });
  const end = t + 2;
  const twitchAt = reps[5].t0 + reps[5].dur + 1.5;
  const phase = rnd() * 6;
  const rows = ['t_us,angle_deg'];
  for (let k = 0; k * 0.02 < end; k++) {
    const jitter = Math.round((rnd() - 0.5) * 6000);
    const tUs = k === 0 ? 0 : k * 20000 + jitter;
    const ts = tUs / 1e6;
    let x = 5 + 4 * Math.sin(0.15 * ts + phase) + 2.5 * normal();
    for (const r of reps) {
      if (ts < r.t0 || ts > r.t0 + r.dur) continue;
      const up = (r.dur - 0.2) / 2;
      x += r.amp * (ramp(ts, r.t0, r.t0 + up) - ramp(ts, r.t0 + up + 0.2, r.t0 + r.dur));
    }
    if (ts >= twitchAt && ts < twitchAt + 0.1) x += 65;
    if (k === 150) x += 55;
    rows.push(`${tUs},${x.toFixed(3)}`);
  }
  return rows.join('\n') + '\n';
}

if (process.env.WRITE_REPS_FIXTURE === '1') fs.writeFileSync(FIXTURE, fixtureCsv());

test('fixture stream: the live counter counts what the server counts (11)', () => {
  const lines = fs.readFileSync(FIXTURE, 'utf8').trim().split('\n').slice(1);
  assert.ok(lines.length > 2000);
  const c = new LiveRepCounter();
  for (const line of lines) {
    const [tUs, x] = line.split(',').map(Number);
    c.push(tUs / 1e6, x);
  }
  assert.equal(c.finish(), FIXTURE_REPETITIONS);
});

test('set counter: oriented for the exercise direction, repetitions under 15 deg of amplitude not counted', async () => {
  const { setCounter, orientedAngle } = await import('../src/reps.js');
  const run = (dir, f, seconds = 20) => {
    const c = setCounter(dir);
    for (let i = 0; i < seconds * 100; i++) c.push(i / 100, orientedAngle(dir, f(i / 100)));
    return c.finish();
  };
  const cyc = (t) => 0.5 * (1 - Math.cos((2 * Math.PI * t) / 4)); // 0..1, period 4 s
  assert.equal(run('positive', (t) => 90 * cyc(t)), 5);
  // shoulder extension: dips to -40 from rest, negated: five repetitions
  assert.equal(run('negative', (t) => -40 * cyc(t)), 5);
  // the wrong way for a positive exercise: the peak (10 deg) is below 15, nothing counts
  assert.equal(run('positive', (t) => 10 - 40 * cyc(t)), 0);
  const plain = new LiveRepCounter();
  for (let i = 0; i < 2000; i++) plain.push(i / 100, 10 - 40 * cyc(i / 100));
  assert.ok(plain.finish() >= 4, 'the plain detector counts that motion (which is why sets filter it)');
  // two-sided: the arc counts (+-85 around the setup posture)
  assert.equal(run('both', (t) => 85 * Math.sin((2 * Math.PI * t) / 4) ), 5);
});
