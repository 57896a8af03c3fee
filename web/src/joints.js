// The seven joint angles: names and signs are fixed by shared/BRIEF.md ("Joint angles,
// names and signs") and docs/joint-angles.md; the labels here are the UI's words.

export const JOINTS = Object.freeze([
  { key: 'shoulder_flexion', label: 'Shoulder flexion', pos: 'flexion', neg: 'extension' },
  { key: 'shoulder_abduction', label: 'Shoulder abduction', pos: 'abduction', neg: 'adduction' },
  { key: 'shoulder_rotation', label: 'Shoulder rotation', pos: 'internal', neg: 'external' },
  { key: 'elbow_flexion', label: 'Elbow flexion', pos: 'flexion', neg: 'hyperextension' },
  { key: 'forearm_pronation', label: 'Forearm pronation', pos: 'pronation', neg: 'supination' },
  { key: 'wrist_flexion', label: 'Wrist flexion', pos: 'flexion', neg: 'extension' },
  { key: 'wrist_deviation', label: 'Wrist deviation', pos: 'ulnar', neg: 'radial' },
]);

export const JOINT_KEYS = Object.freeze(JOINTS.map((j) => j.key));

/**
 * Normal ranges of motion drawn on the progress charts when the server sends none:
 * the thesis' table 4 ("Movements measured", shared/BRIEF.md). Where the thesis gives a
 * total only (rotation 180, pronation/supination 170, wrist 105 and 45) it is split
 * evenly between the two directions; the server's values win where present.
 */
export const NORMAL_RANGE_DEG = Object.freeze({
  shoulder_flexion: [-45, 90],
  shoulder_abduction: [0, 90],
  shoulder_rotation: [-90, 90],
  elbow_flexion: [0, 140],
  forearm_pronation: [-85, 85],
  wrist_flexion: [-52.5, 52.5],
  wrist_deviation: [-22.5, 22.5],
});

export function jointLabel(key) {
  const j = JOINTS.find((x) => x.key === key);
  return j ? j.label : key.replace(/_/g, ' ');
}

/** Degrees for display: rounded to whole degrees, a true minus sign, "–" when unknown. */
export function formatDeg(x, digits = 0) {
  if (typeof x !== 'number' || !Number.isFinite(x)) return '–';
  const r = Number(x.toFixed(digits));
  const s = Math.abs(r).toFixed(digits);
  return (r < 0 ? '\u2212' : '') + s + '\u00b0';
}

/** Parses what formatDeg printed (used by tests and by copy/paste); NaN if none. */
export function parseDeg(text) {
  const m = String(text).replace('\u2212', '-').match(/-?\d+(\.\d+)?/);
  return m ? Number(m[0]) : NaN;
}

/** Signed angle in words, e.g. "35° flexion" / "10° extension". */
export function describeAngle(key, x) {
  const j = JOINTS.find((k) => k.key === key);
  if (!j || typeof x !== 'number' || !Number.isFinite(x)) return formatDeg(x);
  const r = Math.round(x);
  if (r === 0) return '0\u00b0';
  return `${Math.abs(r)}\u00b0 ${r > 0 ? j.pos : j.neg}`;
}

/** Percentage text for adherence fractions in [0, 1]. */
export function formatPercent(f) {
  if (typeof f !== 'number' || !Number.isFinite(f)) return '–';
  return `${Math.round(f * 100)}%`;
}

/** "3 days ago", "today" from an ISO date and a reference time (ms). */
export function daysAgo(iso, nowMs = Date.now()) {
  const t = Date.parse(iso);
  if (!Number.isFinite(t)) return 'never';
  const d = Math.floor((nowMs - t) / 86400000);
  if (d <= 0) return 'today';
  if (d === 1) return 'yesterday';
  return `${d} days ago`;
}

/** A change in degrees with its sign: "+30°", "−5°", "±0°"; "–" when unknown. */
export function signed(x) {
  if (typeof x !== 'number' || !Number.isFinite(x)) return '–';
  const r = Math.round(x);
  return `${r > 0 ? '+' : r < 0 ? '\u2212' : '\u00b1'}${formatDeg(Math.abs(x))}`;
}

/** A trend: "+4.3°/week". */
export function perWeek(x) {
  if (typeof x !== 'number' || !Number.isFinite(x)) return '–';
  return `${x >= 0 ? '+' : '\u2212'}${Math.abs(x).toFixed(1)}°/week`;
}
