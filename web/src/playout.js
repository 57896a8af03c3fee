// Play-out buffer for the live view. The server relays samples in batches (the agent
// sends 100 Hz samples in 20 ms batches while online, `--live-batch-ms`; the e2e client
// in 100 ms ones; after an outage the spool is resent in 1 s batches), so jumping to the
// newest sample on arrival would move the arm in steps. Instead every sample is shown at its own stream time,
// delayed by just enough that the whole batch has arrived:
//
//   lag_i   = arrival_i - t_i                 (local ms minus stream ms, per sample)
//   delay   = 95th percentile of lag over the last `windowSamples` samples
//             (a percentile, not the maximum, so one stalled frame or GC pause does not
//             add its length to the latency for the next seconds; the few samples that
//             arrive later than that are skipped, not waited for)
//   show    = the newest sample with t <= now - delay
//
// With one sample per message the delay collapses to the network jitter. Memory is a
// fixed ring; an hour of samples reuses the same slots.

export class Playout {
  constructor(capacity = 512, windowSamples = 300) {
    this.cap = capacity;
    this.t = new Float64Array(capacity);
    this.items = new Array(capacity).fill(null);
    this.head = 0;
    this.len = 0;
    this.lags = new Float64Array(windowSamples);
    this.lagN = 0;
    this.lagI = 0;
    this.sorted = new Float64Array(windowSamples);
    this.delayMs = 0;
    this.spreadMs = 0;
    this.lastT = -Infinity;
  }

  /** Adds a sample with stream time tMs (ms, any origin, increasing) that arrived at arrivalMs. */
  push(tMs, item, arrivalMs) {
    if (tMs <= this.lastT - 1000) this.reset(); // the stream restarted (new session)
    if (tMs <= this.lastT) return; // duplicate or out of order: already past it
    this.lastT = tMs;
    const i = this.head;
    this.t[i] = tMs;
    this.items[i] = item;
    this.head = (i + 1) % this.cap;
    if (this.len < this.cap) this.len++;
    this.lags[this.lagI] = arrivalMs - tMs;
    this.lagI = (this.lagI + 1) % this.lags.length;
    if (this.lagN < this.lags.length) this.lagN++;
    const view = this.sorted.subarray(0, this.lagN);
    view.set(this.lags.subarray(0, this.lagN));
    view.sort();
    this.delayMs = view[Math.min(this.lagN - 1, Math.ceil(0.95 * this.lagN) - 1)];
    this.spreadMs = this.delayMs - view[0];
  }

  /** The newest sample due at local time nowMs, or null if none is due yet. */
  at(nowMs) {
    const due = nowMs - this.delayMs;
    let best = null;
    // newest first: the due sample is near the newest end after the first batch
    for (let k = 1; k <= this.len; k++) {
      const i = (this.head - k + this.cap) % this.cap;
      if (this.t[i] <= due) {
        best = this.items[i];
        break;
      }
    }
    return best;
  }

  /**
   * The play-out delay in the local clock's terms: p95 of (arrival - stream time). Includes
   * the constant offset between the two clocks; `spreadMs` (p95 minus the smallest lag) is
   * what the buffer adds on top of the fastest sample's transport delay.
   */
  get lagMs() {
    return this.delayMs;
  }

  reset() {
    this.head = 0;
    this.len = 0;
    this.lagN = 0;
    this.lagI = 0;
    this.delayMs = 0;
    this.lastT = -Infinity;
    this.items.fill(null);
  }
}
