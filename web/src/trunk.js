// Trunk compensation, live (issue 16): the thorax orientation relative to its mean over the
// set's first 0.5 s, decomposed as telearm-exercise's quality::trunk_angles does
// (R = R_ref^T R in the reference thorax frame, X anterior, Y up, Z right;
// R = Rz(a) Rx(b) Ry(c): flexion = -a (+ forward), lateral = side * b (+ towards the arm),
// axial = side * c), and the same rule as the agent's live cue (agent/src/engine/trunk.rs):
// beyond the threshold less a 1 deg margin for 50 ms. Quaternions [w, x, y, z].

export const PERSIST_S = 0.05;
export const REFERENCE_S = 0.5;
export const MARGIN_DEG = 1;

function mul(a, b) {
  return [
    a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
    a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
    a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
    a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
  ];
}
const conj = (q) => [q[0], -q[1], -q[2], -q[3]];
function normalize(q) {
  const n = Math.hypot(q[0], q[1], q[2], q[3]) || 1;
  return q.map((v) => v / n);
}

/** Mean of unit quaternions (sign-aligned to the first, normalised sum). */
export function quatMean(qs) {
  if (!qs.length) return null;
  const s = [0, 0, 0, 0];
  for (const q of qs) {
    const dot = q[0] * qs[0][0] + q[1] * qs[0][1] + q[2] * qs[0][2] + q[3] * qs[0][3];
    const k = dot < 0 ? -1 : 1;
    for (let i = 0; i < 4; i++) s[i] += k * q[i];
  }
  return normalize(s);
}

/** Trunk angles (deg) of `q` relative to `reference`, for the arm `side` ('right'|'left'). */
export function trunkAngles(reference, q, side = 'right') {
  const [w, x, y, z] = normalize(mul(conj(normalize(reference)), q));
  // rotation matrix entries used by the Z-X'-Y'' decomposition
  const r01 = 2 * (x * y - w * z);
  const r11 = 1 - 2 * (x * x + z * z);
  const r21 = 2 * (y * z + w * x);
  const r20 = 2 * (x * z - w * y);
  const r22 = 1 - 2 * (x * x + y * y);
  const b = Math.asin(Math.max(-1, Math.min(1, r21)));
  const a = Math.atan2(-r01, r11);
  const c = Math.atan2(-r20, r22);
  const sign = side === 'left' ? -1 : 1;
  const deg = 180 / Math.PI;
  return { flexion: -a * deg, lateral: sign * b * deg, axial: sign * c * deg };
}

/**
 * A watch for one set: push(tSeconds, thoraxQuat) -> {active, angles, largest} where
 * `active` is true while a trunk angle has stayed at or beyond `threshold - margin` for
 * PERSIST_S; `largest` names the axis ('flexion'|'lateral'|'axial') of the largest angle.
 */
export function trunkWatch({ threshold = 10, side = 'right' } = {}) {
  let start = null;
  const collecting = [];
  let reference = null;
  let overSince = null;
  return {
    push(t, q) {
      if (!Array.isArray(q) || q.length !== 4) return { active: false, angles: null };
      if (start === null) start = t;
      if (!reference) {
        collecting.push(q);
        if (t - start >= REFERENCE_S) reference = quatMean(collecting);
        return { active: false, angles: null };
      }
      const angles = trunkAngles(reference, q, side);
      const entries = Object.entries(angles).map(([k, v]) => [k, Math.abs(v)]);
      const [largest, size] = entries.reduce((m, e) => (e[1] > m[1] ? e : m));
      if (size < threshold - MARGIN_DEG) {
        overSince = null;
        return { active: false, angles, largest };
      }
      if (overSince === null) overSince = t;
      return { active: t - overSince >= PERSIST_S, angles, largest };
    },
  };
}
