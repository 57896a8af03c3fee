// The app's pictures, drawn as inline SVG (no image files, nothing from elsewhere): the
// sensor's six sides and the turning for the calibration, where the four sensors go, the
// calibration pose, the forward raise, and one picture per problem. Each returns an
// element with role="img" and the given accessible name.

const NS = 'http://www.w3.org/2000/svg';
const FG = '#ffffff';
const MARK = '#ffd166';
const SKIN = '#e8b894';
const SENSOR = '#f28c28';
const BAD = '#ff8a8a';

function svg(viewBox, label, body, cls = 'pic') {
  const wrap = document.createElement('div');
  // static markup only (no text from outside is ever interpolated)
  wrap.innerHTML = `<svg xmlns="${NS}" viewBox="${viewBox}" class="${cls}" role="img" aria-label="${label.replace(/"/g, '&quot;')}" focusable="false">${body}</svg>`;
  return wrap.firstElementChild;
}

// ---- the sensor's six sides ----------------------------------------------------------------

/** Face ids in the order of the API's SensorCal.faces. */
export const FACES = Object.freeze(['x_up', 'x_down', 'y_up', 'y_down', 'z_up', 'z_down']);

/**
 * A sensor box on a table with one side up: the marked side (its letter) on top with an
 * arrow up, or, for a "down" side, underneath with an arrow down.
 */
export function sensorSide(face, label) {
  const axis = face[0].toUpperCase();
  const up = face.endsWith('_up');
  // an isometric box: top face, front-left and front-right faces
  const top = 'M60 40 L100 60 L60 80 L20 60 Z';
  const left = 'M20 60 L60 80 L60 120 L20 100 Z';
  const right = 'M60 80 L100 60 L100 100 L60 120 Z';
  const marked = up
    ? `<path d="${top}" fill="${MARK}" stroke="${FG}" stroke-width="2"/><text x="60" y="67" font-size="20" font-weight="700" text-anchor="middle" fill="#000">${axis}</text>
       <path d="M60 34 L60 6 M50 16 L60 4 L70 16" stroke="${MARK}" stroke-width="5" fill="none" stroke-linecap="round"/>`
    : `<path d="${top}" fill="#5a6472" stroke="${FG}" stroke-width="2"/>
       <path d="M20 100 L60 120 L100 100" stroke="${MARK}" stroke-width="4" stroke-dasharray="6 4" fill="none"/>
       <text x="60" y="106" font-size="18" font-weight="700" text-anchor="middle" fill="${MARK}">${axis}</text>
       <path d="M112 40 L112 112 M104 102 L112 114 L120 102" stroke="${MARK}" stroke-width="5" fill="none" stroke-linecap="round"/>`;
  return svg('0 0 130 140', label, `
    <path d="${left}" fill="#3d4652" stroke="${FG}" stroke-width="2"/>
    <path d="${right}" fill="#2b323b" stroke="${FG}" stroke-width="2"/>
    ${marked}
    <path d="M4 128 L126 128" stroke="${FG}" stroke-width="4" stroke-linecap="round"/>`, 'pic pic-side');
}

/** The sensors turned slowly in every direction (step 2 of the calibration). */
export function turning(label) {
  return svg('0 0 160 140', label, `
    <g transform="rotate(-20 80 70)">
      <rect x="55" y="50" width="50" height="40" rx="6" fill="${SENSOR}" stroke="${FG}" stroke-width="3"/>
    </g>
    <path d="M30 70 A50 50 0 0 1 120 30" stroke="${MARK}" stroke-width="5" fill="none"/>
    <path d="M112 20 L122 30 L108 36" stroke="${MARK}" stroke-width="5" fill="none" stroke-linecap="round"/>
    <path d="M130 70 A50 50 0 0 1 40 110" stroke="${MARK}" stroke-width="5" fill="none"/>
    <path d="M48 120 L38 110 L52 104" stroke="${MARK}" stroke-width="5" fill="none" stroke-linecap="round"/>`, 'pic');
}

// ---- people ----------------------------------------------------------------------------------

function person({ arms, extra = '' }) {
  return `
    <circle cx="100" cy="34" r="20" fill="${SKIN}" stroke="${FG}" stroke-width="2"/>
    <path d="M70 62 Q100 54 130 62 L126 150 L74 150 Z" fill="#3b6ea5" stroke="${FG}" stroke-width="2"/>
    <path d="M78 150 L76 232 M122 150 L124 232" stroke="#8a94a3" stroke-width="16" stroke-linecap="round"/>
    ${arms}
    ${extra}`;
}

/**
 * Where the four sensors go, seen from the front: 1 on the chest, 2 on the upper arm,
 * 3 on the forearm, 4 on the back of the hand of the measured arm (`side`).
 */
export function placement(label, side = 'right', names = ['1', '2', '3', '4']) {
  // seen from the front the patient's right arm is on the picture's left
  const x = side === 'left' ? 1 : -1;
  const sx = 100 + x * 36, ex = 100 + x * 44, wx = 100 + x * 48;
  const arm = (dx) => `<path d="M${100 + dx * 36} 66 L${100 + dx * 44} 120 L${100 + dx * 48} 172" stroke="${SKIN}" stroke-width="14" fill="none" stroke-linecap="round" stroke-linejoin="round"/>
    <ellipse cx="${100 + dx * 49}" cy="186" rx="8" ry="14" fill="${SKIN}"/>`;
  const dot = (cx, cy, n) => `<rect x="${cx - 11}" y="${cy - 11}" width="22" height="22" rx="4" fill="${SENSOR}" stroke="#000" stroke-width="2"/>
    <text x="${cx}" y="${cy + 6}" font-size="16" font-weight="700" text-anchor="middle" fill="#000">${n}</text>`;
  return svg('0 0 200 240', label, person({
    arms: arm(x) + arm(-x),
    extra: dot(100, 92, names[0]) + dot((sx + ex) / 2, 92, names[1]) + dot((ex + wx) / 2, 146, names[2]) + dot(wx + x, 188, names[3]),
  }), 'pic pic-body');
}

/** The calibration pose: upright, arms hanging, palms to the thighs, thumbs forward. */
export function pose(label) {
  const arm = (dx) => `<path d="M${100 + dx * 36} 66 L${100 + dx * 42} 120 L${100 + dx * 44} 170" stroke="${SKIN}" stroke-width="14" fill="none" stroke-linecap="round"/>
    <ellipse cx="${100 + dx * 44}" cy="184" rx="7" ry="14" fill="${SKIN}"/>`;
  return svg('0 0 200 240', label, person({
    arms: arm(1) + arm(-1),
    extra: `<path d="M40 20 L40 220 M160 20 L160 220" stroke="${MARK}" stroke-width="3" stroke-dasharray="8 6"/>`,
  }), 'pic pic-body');
}

/** The forward raise, seen from the side: the straight arm up to shoulder height and down. */
export function raise(label) {
  return svg('0 0 220 240', label, `
    <circle cx="80" cy="34" r="20" fill="${SKIN}" stroke="${FG}" stroke-width="2"/>
    <path d="M64 60 L96 60 L98 150 L62 150 Z" fill="#3b6ea5" stroke="${FG}" stroke-width="2"/>
    <path d="M70 150 L70 232 M90 150 L90 232" stroke="#8a94a3" stroke-width="14" stroke-linecap="round"/>
    <path d="M80 70 L80 170" stroke="${SKIN}" stroke-width="12" stroke-linecap="round" opacity="0.45"/>
    <path d="M80 70 L190 70" stroke="${SKIN}" stroke-width="12" stroke-linecap="round"/>
    <path d="M96 168 A100 100 0 0 0 186 86" stroke="${MARK}" stroke-width="5" fill="none" stroke-dasharray="10 6"/>
    <path d="M176 84 L188 82 L190 96" stroke="${MARK}" stroke-width="5" fill="none" stroke-linecap="round"/>`, 'pic pic-body');
}

// ---- problems --------------------------------------------------------------------------------

const PROBLEM_PICTURES = {
  board_unplugged: `
    <rect x="10" y="40" width="46" height="40" rx="5" fill="#3d4652" stroke="${FG}" stroke-width="3"/>
    <rect x="56" y="52" width="12" height="16" fill="${FG}"/>
    <path d="M150 60 L110 60" stroke="${FG}" stroke-width="6"/>
    <rect x="92" y="50" width="18" height="20" rx="3" fill="${FG}"/>
    <path d="M74 44 L86 76 M86 44 L74 76" stroke="${BAD}" stroke-width="5"/>`,
  sensor_lost: `
    <rect x="40" y="30" width="70" height="56" rx="8" fill="${SENSOR}" stroke="${FG}" stroke-width="3"/>
    <path d="M60 44 L90 72 M90 44 L60 72" stroke="#000" stroke-width="7"/>`,
  offline: `
    <path d="M40 86 A22 22 0 0 1 44 44 A30 30 0 0 1 100 38 A22 22 0 0 1 118 86 Z" fill="#3d4652" stroke="${FG}" stroke-width="3"/>
    <path d="M30 104 L130 20" stroke="${BAD}" stroke-width="6" stroke-linecap="round"/>`,
  calibration: `
    <rect x="20" y="40" width="56" height="44" rx="6" fill="${SENSOR}" stroke="${FG}" stroke-width="3"/>
    <circle cx="112" cy="60" r="28" fill="none" stroke="${MARK}" stroke-width="5"/>
    <path d="M112 42 L112 60 L126 68" stroke="${MARK}" stroke-width="5" fill="none" stroke-linecap="round"/>`,
  resumed: `
    <path d="M110 40 A36 36 0 1 0 114 80" stroke="${MARK}" stroke-width="7" fill="none"/>
    <path d="M96 30 L112 40 L100 56" stroke="${MARK}" stroke-width="7" fill="none" stroke-linecap="round"/>`,
  spool_nearly_full: `
    <rect x="40" y="24" width="70" height="76" rx="6" fill="none" stroke="${FG}" stroke-width="4"/>
    <rect x="46" y="40" width="58" height="54" fill="${MARK}"/>`,
};

/** The picture for a problem key (calibration_missing and _old share one). */
export function problemPicture(key, label) {
  const body = PROBLEM_PICTURES[key] || PROBLEM_PICTURES[key.startsWith('calibration') ? 'calibration' : 'resumed'];
  return svg('0 0 150 120', label, body, 'pic pic-problem');
}
