// The live strip chart's y axis (pure; test/axis.test.js).

/** Every joint's normal range fits (shoulder rotation -90, flexion 180). */
export const DEFAULT_Y_RANGE = [-90, 180];

/** Ticks every 30 deg (20 deg for a span up to 200 deg) covering [lo, hi] (pure). */
export function ticks([lo, hi]) {
  const step = hi - lo <= 200 ? 20 : 30;
  const out = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + 1e-9; v += step) out.push(v === 0 ? 0 : v); // no -0
  return out;
}

/** The y range for a joint: its normal range (server/src/progress.rs, AAOS) padded to ticks. */
const NORMAL = { shoulder_flexion: [-60, 180], shoulder_abduction: [0, 180], shoulder_rotation: [-90, 70], elbow_flexion: [0, 150], forearm_pronation: [-80, 80], wrist_flexion: [-70, 80], wrist_deviation: [-20, 30] };
export function rangeForJoint(joint) {
  const n = NORMAL[joint];
  if (!n) return DEFAULT_Y_RANGE;
  return [Math.floor((n[0] - 15) / 10) * 10, Math.ceil((n[1] + 10) / 10) * 10];
}

