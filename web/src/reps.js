// Live repetition counter: an incremental port of telearm-motion's detector
// (motion/src/repetitions.rs, `detect_repetitions` with `RepetitionConfig::default()`),
// which the patient's agent runs and the server uses for the session's count
// (server/src/rom.rs). The session page does not count: it marks the server's
// `repetition_list`.
//
// Motion's method, step by step, and what the live port changes:
// 1. The angle is smoothed with a centred moving average over +-0.1 s (time-based). Live:
//    the same sums in the same order, so each smoothed value is available 0.1 s after its
//    sample arrived; `finish()` smooths the last 0.1 s with the truncated window, as motion
//    does at the end of a stream.
// 2. Levels: low = lo + 0.3 (hi - lo), high = lo + 0.55 (hi - lo). Motion takes lo/hi as
//    the 2nd/98th percentiles of the whole smoothed session, which only exist once the
//    session is over (and would need every sample kept). Live: hi is the highest level
//    the smoothed angle has stayed above for 0.2 s so far (the running maximum of its
//    0.2 s trailing minimum), lo the lowest it has stayed below for 0.2 s: the range seen
//    so far, where a transient or spike shorter than an excursion does not count (the
//    agent's first samples settle from up to 20 deg off in about 0.3 s). While the range
//    is still growing (a first, small repetition; a later, larger one) the live levels are
//    lower than the final ones and the live count can differ from the server's.
// 3. A range below 15 deg has no repetitions (motion: over the session; live: so far).
//    Live, before the range reaches 15 deg, every value is high: motion's session levels
//    put the rest before a movement below zero (shoulder extension) above the high level,
//    and the live count would otherwise miss that first repetition. A low excursion needs
//    a real range, so small motion never counts. The price: a two-sided exercise that
//    starts on its negative side (supination first) counts its first cycle live where
//    motion does not (it needs a high excursion before the first low one), so there the
//    live count is one more than the server's.
// 4. Excursions: runs above high / below low that last at least 0.2 s (last sample minus
//    first), and not on the same side as the previous kept excursion. One repetition = a
//    high excursion followed by a low one. Live: an excursion is kept the moment it has
//    lasted 0.2 s, so a repetition counts 0.2 s (+0.1 s smoothing lag) after the angle
//    has come back below the low level.
// 5. Missing (non-finite) angles carry the last finite value over, as in motion; before
//    the first finite value they are skipped (motion fills them backwards).
//
// Memory: only the samples inside the smoothing window (+-0.1 s) and two 0.2 s windows of
// smoothed values are kept, whatever the session's length (the live view runs for hours
// without growing).

/** Width of the centred moving average, s (motion's `smoothing_s`). */
export const SMOOTHING_S = 0.2;
/** Below this range (deg) there are no repetitions (motion's `min_range_deg`). */
export const MIN_RANGE_DEG = 15;
/** Hysteresis levels as fractions of the range above its low end. */
export const LOW_FRACTION = 0.3;
export const HIGH_FRACTION = 0.55;
/** Shortest excursion that counts, s (motion's `min_excursion_s`). */
export const MIN_EXCURSION_S = 0.2;

const HALF_S = 0.5 * SMOOTHING_S; // the same f64 as motion's `0.5 * config.smoothing_s`
const HIGH = 1;
const LOW = -1;

export class LiveRepCounter {
  /**
   * opts.minAmplitudeDeg: a repetition whose amplitude is below this is not counted
   * (exercise/src/sets.rs: 15 deg; 0, the default, counts as motion's detector does).
   * opts.twoSided: the amplitude is the arc (peak - trough), else the peak itself (feed
   * the angle negated for a negative-direction exercise).
   */
  constructor(opts = {}) {
    this.minAmplitudeDeg = opts.minAmplitudeDeg ?? 0;
    this.twoSided = !!opts.twoSided;
    this.reset();
  }

  reset() {
    // Raw samples from the smoothing window's low edge to the newest (motion's x[lo..]).
    this.qt = [];
    this.qx = [];
    this.next = 0; // index in qt of the next sample to smooth (motion's i - lo)
    this.added = 0; // samples of qt already in `sum` (motion's hi - lo)
    this.sum = 0;
    this.lastT = -Infinity;
    this.lastX = NaN;
    this.lo = Infinity;
    this.hi = -Infinity;
    // Smoothed values of the last 0.2 s as monotonic queues: minX[0] is their minimum
    // (minX increasing), maxX[0] their maximum (maxX decreasing).
    this.minT = [];
    this.minX = [];
    this.maxT = [];
    this.maxX = [];
    this.firstT = NaN;
    this.runSide = 0; // side of the current run (0: between the levels)
    this.runStartT = 0;
    this.keptSide = 0; // side of the last kept excursion
    this.count = 0;
    this.repMax = -Infinity; // extremes of the smoothed angle since the last repetition
    this.repMin = Infinity;
  }

  /** Number of values held (the three windows): does not grow with the session. */
  get held() {
    return this.qt.length + this.minT.length + this.maxT.length;
  }

  /**
   * Feeds one sample: `tS` seconds on the session clock (non-decreasing; an older sample
   * is ignored), `x` the angle in degrees. Returns the count so far.
   */
  push(tS, x) {
    if (typeof tS !== 'number' || !Number.isFinite(tS) || tS < this.lastT) return this.count;
    if (typeof x === 'number' && Number.isFinite(x)) this.lastX = x;
    if (!Number.isFinite(this.lastX)) return this.count;
    this.lastT = tS;
    this.qt.push(tS);
    this.qx.push(this.lastX);
    this.drain(false);
    return this.count;
  }

  /** The stream ended: smooths its last samples with the truncated window. Returns the count. */
  finish() {
    this.drain(true);
    return this.count;
  }

  /** Smooths every sample whose window is complete (all of them when `final`). */
  drain(final) {
    const { qt, qx } = this;
    while (this.next < qt.length) {
      const ti = qt[this.next];
      while (this.added < qt.length && qt[this.added] <= ti + HALF_S) {
        this.sum += qx[this.added];
        this.added++;
      }
      // Every sample so far is inside the window: a later one may still be.
      if (this.added === qt.length && !final) return;
      while (qt[0] < ti - HALF_S) {
        this.sum -= qx[0];
        qt.shift();
        qx.shift();
        this.next--;
        this.added--;
      }
      this.step(ti, this.sum / this.added);
      this.next++;
    }
  }

  /** One smoothed value: levels from the range so far, then motion's excursion rules. */
  step(t, x) {
    this.holdExtremes(t, x);
    if (x > this.repMax) this.repMax = x;
    if (x < this.repMin) this.repMin = x;
    const range = this.hi - this.lo; // -Infinity until 0.2 s of values
    let side = HIGH; // no range yet: see 3. above
    if (range >= MIN_RANGE_DEG) {
      if (x > this.lo + HIGH_FRACTION * range) side = HIGH;
      else if (x < this.lo + LOW_FRACTION * range) side = LOW;
      else side = 0;
    }
    if (side !== this.runSide) {
      this.runSide = side;
      this.runStartT = t;
    }
    if (side !== 0 && side !== this.keptSide && t - this.runStartT >= MIN_EXCURSION_S) {
      if (side === LOW && this.keptSide === HIGH) {
        const amplitude = this.twoSided ? this.repMax - this.repMin : this.repMax;
        if (!(this.minAmplitudeDeg > 0) || amplitude >= this.minAmplitudeDeg) this.count++;
        this.repMax = x;
        this.repMin = x;
      }
      this.keptSide = side;
    }
  }

  /** Updates hi/lo with the extremes the smoothed angle has held for 0.2 s (see 2. above). */
  holdExtremes(t, x) {
    if (Number.isNaN(this.firstT)) this.firstT = t;
    const { minT, minX, maxT, maxX } = this;
    while (minX.length && minX[minX.length - 1] >= x) {
      minX.pop();
      minT.pop();
    }
    minX.push(x);
    minT.push(t);
    while (maxX.length && maxX[maxX.length - 1] <= x) {
      maxX.pop();
      maxT.pop();
    }
    maxX.push(x);
    maxT.push(t);
    while (minT[0] < t - MIN_EXCURSION_S) {
      minT.shift();
      minX.shift();
    }
    while (maxT[0] < t - MIN_EXCURSION_S) {
      maxT.shift();
      maxX.shift();
    }
    if (t - this.firstT >= MIN_EXCURSION_S) {
      if (minX[0] > this.hi) this.hi = minX[0];
      if (maxX[0] < this.lo) this.lo = maxX[0];
    }
  }
}

/**
 * A counter for an exercise's sets (exercise/src/sets.rs count_repetitions): feed it
 * orientedAngle(direction, angle) of the primary measure; repetitions whose amplitude (the
 * peak; for a two-sided exercise the arc) is below 15 deg are not counted.
 */
export function setCounter(direction) {
  return new LiveRepCounter({ minAmplitudeDeg: MIN_RANGE_DEG, twoSided: direction === 'both' });
}

/** The angle as the counter takes it: negated for a negative-direction exercise. */
export function orientedAngle(direction, x) {
  return direction === 'negative' && typeof x === 'number' ? -x : x;
}
