// The patient's own page: their arm live with the current exercise's target zone and
// repetition count, and their progress in plain words. Large type, high contrast.
import * as api from '../api.js';
import { mountLive } from '../live.js';
import { h } from '../dom.js';
import { jointLabel } from '../joints.js';
import { exerciseFromPrescription, sessionStartResolver } from './live.js';

/** One joint's progress in plain words for the patient. */
export function plainProgress(j) {
  const name = jointLabel(j.key).toLowerCase();
  if (j.latest === null) return `No ${name} exercises recorded yet.`;
  let s = `Your ${name} moved through ${Math.round(j.latest)} degrees last time`;
  if (j.first !== null && j.t.length > 1) {
    const c = Math.round(j.latest - j.first);
    s += c > 0 ? `, ${c} degrees more than at the start.` : c < 0 ? `, ${-c} degrees less than at the start.` : ', the same as at the start.';
  } else s += '.';
  if (j.targetReached === true) s += ' You reached your goal!';
  else if (j.target) s += ` Your goal: from ${Math.round(j.target[0])} to ${Math.round(j.target[1])} degrees.`;
  return s;
}

export async function selfPage(main, params, ctx) {
  document.body.classList.add('patient-mode');
  const pid = params.id || ctx.user.patientId;
  document.title = 'My exercises · telearm';
  if (params.id) main.append(h('p.no-print', h('a', { href: `#/patients/${encodeURIComponent(params.id)}` }, '← Back to the physician view')));
  main.append(h('h1', params.id ? 'Your exercises' : `Hello, ${ctx.user.name}`));
  if (!pid) {
    main.append(h('p.big', 'This account is not linked to a patient record. Please ask your clinic.'));
    return () => document.body.classList.remove('patient-mode');
  }
  const [pres, progress, sessions] = await Promise.all([
    api.getPrescription(pid).catch(() => null),
    api.getProgress(pid).catch(() => null),
    api.listSessions(pid).catch(() => []),
  ]);
  const side = (sessions[0] && sessions[0].side) || 'right';
  const root = h('section.self-live', { 'aria-label': 'Your arm now' });
  main.append(root);
  const live = mountLive(root, {
    patientId: pid, side, mode: 'patient', exercise: exerciseFromPrescription(pres), resolveSessionStart: sessionStartResolver(pid),
  });
  const words = h('section.self-progress', { 'aria-labelledby': 'h-myprog' }, h('h2', { id: 'h-myprog' }, 'How you are doing'));
  if (progress) {
    const a = progress.adherence;
    if (a.prescribed) {
      words.append(h('p.big', `This week you exercised ${a.done} ${a.done === 1 ? 'time' : 'times'} out of ${a.prescribed}.`));
    }
    const js = progress.joints.filter((j) => j.latest !== null);
    for (const j of js) words.append(h('p.big', plainProgress(j)));
    if (!js.length) words.append(h('p.big', 'Your first session will appear here.'));
  }
  main.append(words);
  return () => {
    live.dispose();
    document.body.classList.remove('patient-mode');
  };
}
