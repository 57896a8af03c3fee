// Play-out buffer for the live view. The server relays samples in batches (the agent
// sends 100 Hz samples in 20 ms batches while online, `--live-batch-ms`; the e2e client
// in 20 or 100 ms ones; after an outage the spool is resent in 1 s batches), so jumping to
// the newest sample on arrival would move the arm in steps. Instead every sample is shown
// at its own stream time, delayed by just enough that its batch has arrived:
//
//   lag_i    = arrival_i - t_i        (local ms minus stream ms, per sample: the constant
//                                      offset between the two clocks plus the transport)
//   jitter_i = lag_i - min(lag)       (over the window: what the fastest sample did not wait)
//   target   = min(lag) + min(q95(jitter), maxJitterMs) + marginMs
//   delay    -> target, smoothly: rising at most `riseRate` ms per ms (the arm slows
//               down, never steps back), falling exponentially with `fallTauMs` (the arm
//               speeds up a little until the latency is back down)
//   show     = the newest sample with t <= now - delay
//
// So the delay is sized to the jitter measured on this connection: on a steady link the
// batch interval less one sample period, plus 5 ms (15 ms for the agent's 20 ms batches,
// 95 ms for 100 ms ones), more on a bursty link (fewer late samples for more latency), never
// more than `maxJitterMs` (a spool resend after an outage is shown late rather than
// making the live view lag by a second for the next seconds). The high percentile, not
// the maximum, keeps one stalled frame or GC pause from adding its length to the latency.
// The 95th, not the 99th: the live view's goal is its latency at the 99th percentile
// (issue 14), and a delay that covers the jitter's 99th percentile puts that tail into
// every frame's latency (measured: docs/benchmarks.md); `quantile: 0.99` leaves no sample
// late on a bursty link for that price.
// Samples of the relay's catch-up (`measure = false`) are old by design and are not
// jitter. `mode: 'p95'` is the earlier rule (delay = 95th percentile of the lag, recomputed
// at every sample, unsmoothed), kept for the side-by-side measurement
// (`#/patients/:id/live?playout=p95`, docs/web.md).
//
// Memory is a fixed ring; an hour of samples reuses the same slots.

export const PLAYOUT_DEFAULTS = Object.freeze({
  mode: 'adaptive',
  /** The jitter percentile the delay covers (0.95: about 5 % of a bursty link's samples come late). */
  quantile: 0.95,
  /** Added to the percentile: the scheduling noise of the page's own frames. */
  marginMs: 5,
  /** Upper bound of the jitter allowance. */
  maxJitterMs: 300,
  /** How fast the delay may grow, in ms per ms (0.5: the arm moves at half speed meanwhile). */
  riseRate: 0.5,
  /** Time constant of the delay's fall towards a lower target. */
  fallTauMs: 1000,
});

export class Playout {
  /**
   * @param {number} capacity samples kept for play-out (must exceed the delay's worth)
   * @param {number} windowSamples samples whose lags size the delay
   * @param {Partial<typeof PLAYOUT_DEFAULTS>} options
   */
  constructor(capacity = 512, windowSamples = 300, options = {}) {
    this.opts = { ...PLAYOUT_DEFAULTS, ...options };
    this.cap = capacity;
    this.t = new Float64Array(capacity);
    this.items = new Array(capacity).fill(null);
    this.head = 0;
    this.len = 0;
    this.lags = new Float64Array(windowSamples);
    this.sorted = new Float64Array(windowSamples);
    this.lagN = 0;
    this.lagI = 0;
    this.dirty = false;
    this.reset();
  }

  /**
   * Adds a sample with stream time tMs (ms, any origin, increasing) that arrived at local
   * time arrivalMs. `measure = false`: a catch-up sample, played but not counted as jitter.
   */
  push(tMs, item, arrivalMs, measure = true) {
    if (tMs <= this.lastT - 1000) this.reset(); // the stream restarted (new session)
    if (tMs <= this.lastT) return; // duplicate or out of order: already past it
    this.lastT = tMs;
    const i = this.head;
    this.t[i] = tMs;
    this.items[i] = item;
    this.head = (i + 1) % this.cap;
    if (this.len < this.cap) this.len++;
    const lag = arrivalMs - tMs;
    if (!measure) {
      // nothing measured yet: play from the catch-up's newest sample, so it shows at once
      if (!this.lagN) this.delayMs = lag;
      return;
    }
    this.pushed++;
    // an underrun: the sample came after its own play-out time (shown late or skipped)
    if (this.delayMs !== null && lag > this.delayMs) this.late++;
    this.lags[this.lagI] = lag;
    this.lagI = (this.lagI + 1) % this.lags.length;
    if (this.lagN < this.lags.length) this.lagN++;
    if (this.opts.mode === 'p95') {
      this.#retarget();
      this.delayMs = this.targetMs;
    } else {
      this.dirty = true;
      if (this.delayMs === null || this.lagN === 1) {
        this.#retarget();
        this.delayMs = this.targetMs;
      }
    }
  }

  /** Recomputes the target delay and the smallest lag from the window. */
  #retarget() {
    this.dirty = false;
    const n = this.lagN;
    const view = this.sorted.subarray(0, n);
    view.set(this.lags.subarray(0, n));
    view.sort();
    this.minLagMs = view[0];
    if (this.opts.mode === 'p95') {
      this.targetMs = view[Math.min(n - 1, Math.ceil(0.95 * n) - 1)];
      return;
    }
    const q = view[Math.min(n - 1, Math.max(0, Math.ceil(this.opts.quantile * n) - 1))];
    this.targetMs = this.minLagMs + Math.min(q - this.minLagMs, this.opts.maxJitterMs) + this.opts.marginMs;
  }

  /** Moves the delay towards the target for the time elapsed since the last frame. */
  #slew(nowMs) {
    if (this.opts.mode === 'p95' || this.delayMs === null) return;
    if (this.dirty) this.#retarget();
    if (this.targetMs === null) return; // catch-up only so far: nothing measured
    const dt = this.lastNow === null ? 0 : Math.max(0, nowMs - this.lastNow);
    if (this.lastNow === null || nowMs > this.lastNow) this.lastNow = nowMs;
    const gap = this.targetMs - this.delayMs;
    if (gap > 0) this.delayMs += Math.min(gap, this.opts.riseRate * dt);
    else if (gap < 0) this.delayMs += gap * (1 - Math.exp(-dt / this.opts.fallTauMs));
  }

  /** The newest sample due at local time nowMs (called once per frame), or null if none is due yet. */
  at(nowMs) {
    if (this.delayMs === null) return null;
    this.#slew(nowMs);
    const due = nowMs - this.delayMs;
    // newest first: the due sample is near the newest end after the first batch
    for (let k = 1; k <= this.len; k++) {
      const i = (this.head - k + this.cap) % this.cap;
      if (this.t[i] <= due) return this.items[i];
    }
    return null;
  }

  /**
   * The play-out delay in the local clock's terms (includes the constant offset between
   * the two clocks); `spreadMs` (the delay minus the smallest lag in the window) is what
   * the buffer adds on top of the fastest sample's transport delay.
   */
  get lagMs() {
    return this.delayMs ?? 0;
  }

  get spreadMs() {
    return this.delayMs === null || this.minLagMs === null ? 0 : this.delayMs - this.minLagMs;
  }

  reset() {
    this.head = 0;
    this.len = 0;
    this.lagN = 0;
    this.lagI = 0;
    this.dirty = false;
    this.delayMs = null;
    this.targetMs = null;
    this.minLagMs = null;
    this.lastNow = null;
    this.lastT = -Infinity;
    this.pushed = 0;
    this.late = 0;
    this.items.fill(null);
  }
}
