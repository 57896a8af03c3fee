// The patient app's pure logic: which screen a State shows, the texts built from numbers,
// the problems list, the summary's rows. No DOM (test/app.test.js).
import { JOINT_KEYS } from '../joints.js';

export const SESSION_PHASES = Object.freeze(['connecting', 'pose', 'raise', 'get_ready', 'rest', 'set', 'recording', 'pain_after', 'finishing']);

/**
 * The screen for the agent's State and the app's own steps before a session starts
 * (`local.step`: 'pain_before' then 'placement'; the agent knows nothing of them).
 * @returns {string} 'loading' (no State yet), pairing, home, pain_before, placement,
 *   calibration, summary, or a session phase (SESSION_PHASES; an unknown one shows as
 *   finishing, a neutral "please wait")
 */
export function screenFor(state, local = {}) {
  if (!state) return 'loading';
  const a = state.activity;
  if (a && a.kind === 'calibration') return 'calibration';
  if (a && a.kind === 'summary') return 'summary';
  if (a && a.kind === 'session') {
    // the contract's phases, and the engine's own: waiting for the board (connecting), a
    // session without a plan (recording), the end being saved (finishing)
    if (SESSION_PHASES.includes(a.phase)) return a.phase;
    return 'finishing';
  }
  if (!state.paired) return 'pairing';
  if (local.step === 'pain_before' || local.step === 'placement') return local.step;
  return 'home';
}

/**
 * A key that changes when the screen must be built again (a new screen, language, or set),
 * and stays while only numbers change (the count, the seconds, the stillness).
 */
export function screenKey(state, local = {}) {
  const screen = screenFor(state, local);
  const a = state && state.activity;
  let detail = '';
  if (a && a.kind === 'session') {
    const set = a.set || a.next;
    if (set) detail = `${set.item_index}/${set.set_number}`;
  }
  if (a && a.kind === 'calibration') detail = a.phase || '';
  return `${state ? state.language : ''}:${screen}:${detail}`;
}

/** Seconds left as the whole number a countdown shows (3.1 s -> 4, 0 or less -> 0). */
export function wholeSeconds(s) {
  if (!Number.isFinite(s) || s <= 0) return 0;
  return Math.ceil(s - 1e-9);
}

/** 0..1 -> whole percent 0..100. */
export function percent(x) {
  if (!Number.isFinite(x)) return 0;
  return Math.round(Math.min(1, Math.max(0, x)) * 100);
}

/** "4 of 10" in the language of `t` (the count never shown above the plan's number). */
export function countText(t, count, repetitions) {
  const n = Number.isFinite(count) ? Math.max(0, count) : 0;
  return t('set.count', { count: n, reps: repetitions });
}

/** "Set 1 of 2". */
export function setOfText(t, set) {
  return t('set.of', { n: set.set_number, total: set.sets });
}

/** The angle, in degrees, that the exercise counts, oriented so that "more" is positive. */
export function exerciseAngle(anglesDeg, set) {
  if (!set || !Array.isArray(anglesDeg)) return null;
  const i = JOINT_KEYS.indexOf(set.joint);
  if (i < 0 || !Number.isFinite(anglesDeg[i])) return null;
  const x = anglesDeg[i];
  if (set.direction === 'negative') return -x;
  return x;
}

/**
 * The goal gauge: where the needle sits and the goal zone on a 0..1 scale. For a one-sided
 * exercise the scale runs 0 .. goal + 30 deg; for a two-sided one (goal = the whole arc)
 * it runs -goal/2 - 20 .. goal/2 + 20 and the zone marks both ends.
 */
export function gauge(angleDeg, set) {
  const goal = set.goal_deg, tol = set.tolerance_deg || 0;
  if (set.direction === 'both') {
    const half = goal / 2, lo = -half - 20, hi = half + 20;
    const at = (x) => Math.min(1, Math.max(0, (x - lo) / (hi - lo)));
    const reached = angleDeg !== null && Math.abs(angleDeg) >= half - tol / 2;
    return { needle: angleDeg === null ? null : at(angleDeg), zones: [[0, at(-half + tol / 2)], [at(half - tol / 2), 1]], reached };
  }
  const hi = goal + 30;
  const at = (x) => Math.min(1, Math.max(0, x / hi));
  const reached = angleDeg !== null && angleDeg >= goal - tol;
  return { needle: angleDeg === null ? null : at(angleDeg), zones: [[at(goal - tol), 1]], reached };
}

/** The four segments of an `angles` event as the object arm3d's setSegments takes. */
export function segmentsOf(ev) {
  const s = ev && ev.segments;
  if (!Array.isArray(s) || s.length !== 4) return null;
  return { thorax: s[0], upper_arm: s[1], forearm: s[2], hand: s[3] };
}

const PROBLEM_KEYS = ['board_unplugged', 'sensor_lost', 'offline', 'calibration_missing', 'calibration_old', 'resumed', 'spool_nearly_full'];

/**
 * The problems shown now, after event `ev`: a problem replaces one of the same key (and
 * sensor); `sensor_back` clears that sensor's `sensor_lost`, `back_online` clears
 * `offline`. Returns a new list, oldest first.
 */
export function applyProblem(list, ev) {
  const same = (p) => p.key === ev.key && (p.sensor ?? null) === (ev.sensor ?? null);
  if (ev.key === 'sensor_back') return list.filter((p) => !(p.key === 'sensor_lost' && p.sensor === ev.sensor));
  if (ev.key === 'back_online') return list.filter((p) => p.key !== 'offline');
  if (!PROBLEM_KEYS.includes(ev.key)) return list;
  return [...list.filter((p) => !same(p)), { key: ev.key, text: ev.text || '', sensor: ev.sensor ?? null, queued: ev.queued ?? null }];
}

/** Session phases in which the board must be connected (a problem box says when it is not). */
const BOARD_PHASES = ['pose', 'raise', 'get_ready', 'rest', 'set', 'recording'];

/**
 * Problems the State itself settles or shows. It settles: a connected board ends
 * board_unplugged, the clinic reachable again ends offline, a fresh calibration ends the
 * calibration ones. During a session it also shows the two conditions it reports when no
 * event did (the clinic unreachable; the board unplugged while the session needs it): a
 * page that (re)connects while they last has missed the one event that announced them.
 * An offline box's count of waiting items follows the State.
 */
export function settleProblems(list, state) {
  if (!state) return list;
  const kept = list.filter((p) => {
    if (p.key === 'board_unplugged') return !(state.board && state.board.connected);
    if (p.key === 'offline') return !(state.upload && state.upload.state === 'online');
    if (p.key === 'calibration_missing' || p.key === 'calibration_old') return !(state.calibration && state.calibration.status === 'fresh');
    return true;
  });
  const a = state.activity;
  if (!a || a.kind !== 'session') return kept;
  const out = [...kept];
  if (state.upload && state.upload.state === 'offline') {
    const queued = Number.isFinite(state.upload.queued) ? state.upload.queued : null;
    const i = out.findIndex((p) => p.key === 'offline');
    if (i < 0) out.push({ key: 'offline', text: '', sensor: null, queued });
    else if (queued !== null && out[i].queued !== queued) out[i] = { ...out[i], queued };
  }
  if (BOARD_PHASES.includes(a.phase) && state.board && state.board.connected === false && !out.some((p) => p.key === 'board_unplugged')) {
    out.push({ key: 'board_unplugged', text: '', sensor: null, queued: null });
  }
  return out;
}

/**
 * The summary's rows: per set, done of planned, the peak, and the change against the
 * last session's peak of the same exercise (`change` null when there is no last time).
 */
export function summaryRows(summary) {
  const last = (summary && summary.last_time) || {};
  return ((summary && summary.sets) || []).map((s) => {
    const before = last[s.exercise] && Number.isFinite(last[s.exercise].peak_deg) ? last[s.exercise].peak_deg : null;
    const peak = Number.isFinite(s.peak_deg) ? s.peak_deg : null;
    return {
      exercise: s.exercise, name: s.name, set_number: s.set_number, planned: s.planned, done: s.done,
      complete: s.done >= s.planned, peak, last: before,
      change: peak !== null && before !== null ? Math.round(peak - before) : null,
    };
  });
}

/** Sentence key and number for a change against last time. */
export function changeWords(change) {
  if (change === null) return { key: 'summary.first', n: 0 };
  if (change > 0) return { key: 'summary.more', n: change };
  if (change < 0) return { key: 'summary.less', n: -change };
  return { key: 'summary.same', n: 0 };
}

/** The pairing code as the patient may type it ("k7qm 2xpa") -> "K7QM-2XPA"; null if not 8 letters/digits. */
export function normaliseCode(input) {
  const s = String(input || '').toUpperCase().replace(/[^A-Z0-9]/g, '');
  if (s.length !== 8) return null;
  return `${s.slice(0, 4)}-${s.slice(4)}`;
}

/** The clinic address as typed: adds https:// when no scheme is given; null when empty. */
export function normaliseServer(input) {
  const s = String(input || '').trim();
  if (!s) return null;
  return /^[a-z][a-z0-9+.-]*:\/\//i.test(s) ? s : `https://${s}`;
}

/** The Web Speech API language for the app's language. */
export function speechLang(lang) {
  return lang === 'es' ? 'es-ES' : 'en-GB';
}

/** How old the calibration is, in whole days (null when unknown). */
export function calibrationDays(cal) {
  if (!cal || !Number.isFinite(cal.age_days)) return null;
  return Math.floor(cal.age_days);
}
