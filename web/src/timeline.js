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


/**
 * The magnetic-field spans (normaliseField's spans, session clock) as marks on the session
 * chart, whose x is seconds from the first sample t0: each {start, end, lane, kind, label},
 * clipped to [0, lastT] (a span the samples do not reach is left out), one lane per
 * sensor (thorax 0 .. hand 3) so that overlapping spans of two sensors stay apart.
 * `label(span)` words it ("Forearm: field bent").
 */
export function fieldMarks(spans, t0, lastT, label) {
  const LANE = { thorax: 0, upper_arm: 1, forearm: 2, hand: 3 };
  return (spans || [])
    .map((s) => ({ start: Math.max(0, s.startS - t0), end: Math.min(lastT, s.endS - t0), lane: LANE[s.segment] ?? 0, kind: s.kind, label: label(s) }))
    .filter((m) => Number.isFinite(m.start) && Number.isFinite(m.end) && m.end > m.start);
}
