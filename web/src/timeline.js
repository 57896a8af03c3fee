// Pure helpers for the session replay's timeline.

/** Index of the last sample at or before time t (samples sorted by t); 0 if t is before all. */
export function indexAt(ts, t) {
  let lo = 0, hi = ts.length - 1;
  if (hi < 0 || t <= ts[0]) return 0;
  if (t >= ts[hi]) return hi;
  while (hi - lo > 1) {
    const mid = (lo + hi) >> 1;
    if (ts[mid] <= t) lo = mid;
    else hi = mid;
  }
  return lo;
}

