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
//    session is over (and would need every sample kept). Live: lo/hi are the smallest and
//    largest smoothed values seen so far, so while the range is still growing (a first,
//    small repetition; a later, larger one) the live levels are lower than the final ones
//    and the live count can differ from the server's; a spike large enough to survive the
//    smoothing stretches the live range where the percentiles would ignore it.
// 3. A range below 15 deg has no repetitions (motion: over the session; live: so far).
//    Live, before the range reaches 15 deg, a stretch near the highest value so far counts
//    as a high excursion (see `step`): otherwise the rest before the first dip of a
//    movement below zero (shoulder extension), which motion's session levels call high,
//    would have no level yet and the live count would be one short. The price: a
//    two-sided exercise that starts on its negative side (supination first) counts its
//    first cycle live where motion does not (it needs a high excursion before the first
//    low one), so there the live count is one more than the server's.
// 4. Excursions: runs above high / below low that last at least 0.2 s (last sample minus
//    first), and not on the same side as the previous kept excursion. One repetition = a
//    high excursion followed by a low one. Live: an excursion is kept the moment it has
//    lasted 0.2 s, so a repetition counts 0.2 s (+0.1 s smoothing lag) after the angle
//    has come back below the low level.
// 5. Missing (non-finite) angles carry the last finite value over, as in motion; before
//    the first finite value they are skipped (motion fills them backwards).
//
// Memory: only the samples inside the smoothing window (+-0.1 s) are kept, whatever the
// session's length (the live view runs for hours without growing).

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
  constructor() {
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
    this.runSide = 0; // side of the current run (0: between the levels)
    this.runStartT = 0;
    this.keptSide = 0; // side of the last kept excursion
    this.count = 0;
  }

  /** Number of raw samples held (the smoothing window): does not grow with the session. */
  get held() {
    return this.qt.length;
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
    if (x < this.lo) this.lo = x;
    if (x > this.hi) this.hi = x;
    const range = this.hi - this.lo;
    let side = 0;
    if (range >= MIN_RANGE_DEG) {
      if (x > this.lo + HIGH_FRACTION * range) side = HIGH;
      else if (x < this.lo + LOW_FRACTION * range) side = LOW;
    } else if (x > this.hi - (1 - HIGH_FRACTION) * MIN_RANGE_DEG) {
      // Before there is a range: near the top so far (where the high level will be if
      // the range becomes 15 deg) is high, so that a rest before a movement downward
      // (shoulder extension) is the high excursion motion sees there with the session's
      // levels. A low excursion needs a real range, so small motion never counts.
      side = HIGH;
    }
    if (side !== this.runSide) {
      this.runSide = side;
      this.runStartT = t;
    }
    if (side !== 0 && side !== this.keptSide && t - this.runStartT >= MIN_EXCURSION_S) {
      if (side === LOW && this.keptSide === HIGH) this.count++;
      this.keptSide = side;
    }
  }
}
