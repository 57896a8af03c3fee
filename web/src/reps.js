// Repetitions, exactly as the server counts them (server/src/rom.rs, module doc): with
// lo/hi the session's robust extremes of a joint, the movement direction is the side of
// zero with the larger extreme; a repetition starts when the angle rises above
// lo + 0.6 (hi - lo) and ends when it falls back below lo + 0.3 (hi - lo); its peak is the
// extreme between. A joint whose range is below 10 deg has none. The server reports the
// count and the peaks; the app needs the *times* too (to mark them on the session chart),
// so it reruns the same detector on the samples with the server's lo/hi.

export const MIN_REPETITION_RANGE_DEG = 10;
export const REP_ENTER = 0.6;
export const REP_EXIT = 0.3;

/**
 * @param {ArrayLike<number>} values angles of one joint, in time order
 * @param {number} lo robust minimum (server's min_deg)
 * @param {number} hi robust maximum (server's max_deg)
 * @returns {{peakDeg:number, peakIndex:number, startIndex:number, endIndex:number}[]}
 */
export function repetitions(values, lo, hi) {
  const out = [];
  if (!(hi - lo >= MIN_REPETITION_RANGE_DEG)) return out;
  const dir = Math.abs(hi) >= Math.abs(lo) ? 1 : -1;
  const [base, top] = dir > 0 ? [lo, hi] : [-hi, -lo];
  const enter = base + REP_ENTER * (top - base);
  const exit = base + REP_EXIT * (top - base);
  let inRep = false, peak = -Infinity, peakIndex = -1, startIndex = -1;
  for (let i = 0; i < values.length; i++) {
    const s = dir * values[i];
    if (inRep) {
      if (s > peak) {
        peak = s;
        peakIndex = i;
      }
      if (s < exit) {
        out.push({ peakDeg: dir * peak, peakIndex, startIndex, endIndex: i });
        inRep = false;
      }
    } else if (s > enter) {
      inRep = true;
      peak = s;
      peakIndex = i;
      startIndex = i;
    }
  }
  return out;
}

/**
 * Live repetition counter for the exercise joint: the same hysteresis, with lo/hi the
 * extremes seen so far in this session (the server's robust extremes are only known at
 * the end), so the live count can differ from the final one by a repetition while the
 * range is still growing.
 */
export class LiveRepCounter {
  constructor() {
    this.reset();
  }
  reset() {
    this.lo = Infinity;
    this.hi = -Infinity;
    this.inRep = false;
    this.count = 0;
  }
  /** Feeds one angle; returns the count so far. */
  push(x) {
    if (typeof x !== 'number' || !Number.isFinite(x)) return this.count;
    if (x < this.lo) this.lo = x;
    if (x > this.hi) this.hi = x;
    if (this.hi - this.lo < MIN_REPETITION_RANGE_DEG) return this.count;
    const dir = Math.abs(this.hi) >= Math.abs(this.lo) ? 1 : -1;
    const [base, top] = dir > 0 ? [this.lo, this.hi] : [-this.hi, -this.lo];
    const s = dir * x;
    if (this.inRep) {
      if (s < base + REP_EXIT * (top - base)) {
        this.inRep = false;
        this.count++;
      }
    } else if (s > base + REP_ENTER * (top - base)) {
      this.inRep = true;
    }
    return this.count;
  }
}
