// The patient's progress in plain words (pure; unit-tested in test/plainwords.test.js), in
// the patient's language (src/i18n.js). Input: the summary of api.getPatientViewSummary() /
// api.viewSummaryFromPhysicianData(). "Last time" is the last completed session: the server
// never counts a live one, and a live session is said to be live, not reported.
import { translator } from './i18n.js';
import { exerciseName } from './exercises.js';

const r = Math.round;

/** One exercise: "Last time, your elbow flexion reached 100 degrees, 30 degrees more than at the start." */
export function exerciseSentence(e, t = translator('en'), lang = 'en') {
  const name = exerciseName(e.exercise, lang).toLowerCase();
  if (e.latest === null) {
    return e.goal !== null ? t('ex.goal.only', { name, goal: r(e.goal) }) : t('ex.none', { name });
  }
  let s = t('ex.last', { name, latest: r(e.latest) });
  if (e.first !== null && e.sessions > 1) {
    const c = r(e.latest - e.first);
    s += c > 0 ? t('ex.more', { n: c }) : c < 0 ? t('ex.less', { n: -c }) : t('ex.same');
  } else s += t('ex.end');
  if (e.latestReachedGoal === true) s += ` ${t('ex.reached')}`;
  else if (e.goal !== null) s += ` ${t('ex.goal', { goal: r(e.goal) })}`;
  if (e.lastTimeRepetitions && e.lastTimeRepetitions.length) s += ` ${t('ex.reps', { reps: e.lastTimeRepetitions.join(' + ') })}`;
  return s;
}

/** This week's sessions against the plan, or null when none is prescribed. */
export function weekSentence(summary, t = translator('en')) {
  const { sessionsThisWeek: done, sessionsPerWeek: goal } = summary;
  if (!goal) return null;
  if (done >= goal) return t('week.done', { done, goal });
  if (done === 1) return t('week.one', { goal });
  return t('week.some', { done, goal });
}

/** All sentences of the "How you are doing" section, in order. */
export function progressSentences(summary, lang = summary.language || 'en') {
  const t = translator(lang);
  const out = [];
  const w = weekSentence(summary, t);
  if (w) out.push(w);
  if (summary.live) out.push(t('live.now'));
  const shown = summary.exercises.filter((e) => e.latest !== null || e.prescribed);
  for (const e of shown) out.push(exerciseSentence(e, t, lang));
  if (!summary.exercises.some((e) => e.latest !== null)) out.push(t('first.session'));
  return out;
}

/** The repetition counter's goal line: "of 12" (null without a plan). */
export function repetitionGoal(target, t = translator('en')) {
  return Number.isFinite(target) && target > 0 ? t('reps.of', { n: target }) : null;
}

/**
 * Whether the current angle is in the goal zone (pure): the goal is an amplitude in the
 * exercise's direction, reached at goal - tolerance or beyond; for a two-sided exercise
 * the arc of the current movement (`arc`, max - min over the last seconds). Rest is never
 * in the zone: the amplitude must also be at least 15 degrees (the smallest repetition).
 */
export const MIN_ZONE_DEG = 15;
export function inGoalZone(direction, goal, tolerance, angle, arc) {
  if (!Number.isFinite(goal)) return false;
  const need = Math.max(goal - Math.abs(tolerance || 0), MIN_ZONE_DEG);
  if (direction === 'both') return Number.isFinite(arc) && arc >= need;
  if (!Number.isFinite(angle)) return false;
  const amp = direction === 'negative' ? -angle : angle;
  return amp >= need;
}
