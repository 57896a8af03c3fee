// Fixed-capacity ring buffer of multichannel samples for the live strip chart.
// Memory is allocated once: an hour of 100 Hz samples overwrites the same arrays, so the
// live view does not grow (issue 7: "no memory growth over an hour").

export class SampleRing {
  /**
   * @param {number} capacity samples kept (e.g. 10 s x 100 Hz = 1000)
   * @param {number} channels values per sample
   */
  constructor(capacity, channels) {
    if (!(capacity > 0) || !(channels > 0)) throw new RangeError('capacity and channels must be > 0');
    this.capacity = capacity;
    this.channels = channels;
    this.t = new Float64Array(capacity);
    this.v = Array.from({ length: channels }, () => new Float64Array(capacity));
    this.head = 0; // next write index
    this.length = 0;
  }

  /** Appends one sample; `values[i]` may be NaN (shown as a gap). */
  push(t, values) {
    const i = this.head;
    this.t[i] = t;
    for (let c = 0; c < this.channels; c++) {
      const x = values[c];
      this.v[c][i] = typeof x === 'number' ? x : NaN;
    }
    this.head = (i + 1) % this.capacity;
    if (this.length < this.capacity) this.length++;
  }

  clear() {
    this.head = 0;
    this.length = 0;
  }

  /** Oldest sample time, or NaN when empty. */
  oldestT() {
    if (this.length === 0) return NaN;
    return this.t[(this.head - this.length + this.capacity) % this.capacity];
  }

  /** Newest sample time, or NaN when empty. */
  newestT() {
    if (this.length === 0) return NaN;
    return this.t[(this.head - 1 + this.capacity) % this.capacity];
  }

  /**
   * Copies the samples oldest-first into caller-owned arrays (no allocation).
   * @param {Float64Array} outT length >= capacity
   * @param {Float64Array[]} outV one per channel, each length >= capacity
   * @returns {number} samples copied
   */
  copyOrdered(outT, outV) {
    const n = this.length;
    const start = (this.head - n + this.capacity) % this.capacity;
    const first = Math.min(n, this.capacity - start); // run up to the end of the arrays
    outT.set(this.t.subarray(start, start + first), 0);
    outT.set(this.t.subarray(0, n - first), first);
    for (let c = 0; c < this.channels; c++) {
      outV[c].set(this.v[c].subarray(start, start + first), 0);
      outV[c].set(this.v[c].subarray(0, n - first), first);
    }
    return n;
  }
}

/** Running percentile summary of numbers in a fixed window (latency, frame times). */
export class StatWindow {
  constructor(capacity) {
    this.buf = new Float64Array(capacity);
    this.n = 0;
    this.i = 0;
  }
  add(x) {
    this.buf[this.i] = x;
    this.i = (this.i + 1) % this.buf.length;
    if (this.n < this.buf.length) this.n++;
  }
  /** p in [0, 100]; nearest-rank percentile; NaN when empty. */
  percentile(p) {
    if (this.n === 0) return NaN;
    const sorted = Array.from(this.buf.subarray(0, this.n)).sort((a, b) => a - b);
    const rank = Math.min(this.n - 1, Math.max(0, Math.ceil((p / 100) * this.n) - 1));
    return sorted[rank];
  }
}
