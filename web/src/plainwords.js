// The patient's progress in plain words (pure; unit-tested in test/plainwords.test.js).
// Input: the summary of api.getPatientViewSummary() / api.viewSummaryFromPhysicianData().
import { jointLabel } from './joints.js';

const times = (n) => `${n} ${n === 1 ? 'time' : 'times'}`;
const degrees = (n) => `${n} ${n === 1 ? 'degree' : 'degrees'}`;

/** One joint's progress: "Your elbow flexion moved through 90 degrees last time, ...". */
export function jointSentence(j) {
  const name = jointLabel(j.key).toLowerCase();
  if (j.latest === null) {
    return j.target ? `Your goal for ${name}: from ${Math.round(j.target[0])} to ${Math.round(j.target[1])} degrees.` : `No ${name} exercises recorded yet.`;
  }
  let s = `Your ${name} moved through ${Math.round(j.latest)} degrees last time`;
  if (j.first !== null && j.sessions > 1) {
    const c = Math.round(j.latest - j.first);
    s += c > 0 ? `, ${degrees(c)} more than at the start.` : c < 0 ? `, ${degrees(-c)} less than at the start.` : ', the same as at the start.';
  } else s += '.';
  if (j.targetReached === true) s += ' You reached your goal!';
  else if (j.target) s += ` Your goal: from ${Math.round(j.target[0])} to ${Math.round(j.target[1])} degrees.`;
  return s;
}

/** This week's sessions against the prescription, or null when none is prescribed. */
export function weekSentence(summary) {
  const { sessionsThisWeek: done, sessionsPerWeek: goal } = summary;
  if (!goal) return null;
  if (done >= goal) return `This week you exercised ${times(done)}: all ${goal} sessions done. Well done!`;
  return `This week you exercised ${times(done)} out of ${goal}.`;
}

/** Joints that never moved this much (and have no goal) are left out: "0 degrees" is noise. */
export const MIN_MENTIONED_RANGE_DEG = 10;

/** All sentences of the "How you are doing" section, in order. */
export function progressSentences(summary) {
  const out = [];
  const w = weekSentence(summary);
  if (w) out.push(w);
  const joints = summary.joints.filter((j) => j.latest !== null && (j.target || (j.best ?? 0) >= MIN_MENTIONED_RANGE_DEG));
  for (const j of joints) out.push(jointSentence(j));
  if (!summary.joints.some((j) => j.latest !== null)) out.push('Your first session will appear here.');
  return out;
}

/** The repetition counter's goal line: "of 12" (null without a prescription). */
export function repetitionGoal(target) {
  return Number.isFinite(target) && target > 0 ? `of ${target}` : null;
}
