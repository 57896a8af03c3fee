// The patient's own page: their arm live with the current exercise's target zone and
// repetition count, and their progress in plain words. Large type, high contrast.
import * as api from '../api.js';
import { mountLive } from '../live.js';
import { h } from '../dom.js';
import { jointLabel, formatPercent } from '../joints.js';
import { exerciseFromPrescription } from './live.js';

export function plainProgress(j) {
  const vals = j.rom.filter(Number.isFinite);
  const name = jointLabel(j.key).toLowerCase();
  if (!vals.length) return `No ${name} exercises recorded yet.`;
  const first = vals[0], last = vals.at(-1);
  const change = Math.round(last - first);
  let s = `Your ${name} reached ${Math.round(last)} degrees last time`;
  if (vals.length > 1) s += change > 0 ? `, ${change} degrees more than at the start.` : change < 0 ? `, ${-change} degrees less than at the start.` : ', the same as at the start.';
  else s += '.';
  if (j.target !== null) s += last >= j.target ? ' You have reached your goal!' : ` Your goal is ${Math.round(j.target)} degrees.`;
  return s;
}

export async function selfPage(main, _params, ctx) {
  document.body.classList.add('patient-mode');
  const pid = ctx.user.patientId;
  document.title = 'My exercises · telearm';
  main.append(h('h1', `Hello, ${ctx.user.name}`));
  if (!pid) {
    main.append(h('p.big', 'This account is not linked to a patient record. Please ask your clinic.'));
    return () => document.body.classList.remove('patient-mode');
  }
  const [p, pres, progress] = await Promise.all([
    api.getPatient(pid).catch(() => null),
    api.getPrescription(pid).catch(() => null),
    api.getProgress(pid).catch(() => null),
  ]);
  const root = h('section.self-live', { 'aria-label': 'Your arm now' });
  main.append(root);
  const live = mountLive(root, { patientId: pid, side: (p && p.side) || 'right', mode: 'patient', exercise: exerciseFromPrescription(pres) });
  const words = h('section.self-progress', { 'aria-labelledby': 'h-myprog' }, h('h2', { id: 'h-myprog' }, 'How you are doing'));
  if (progress) {
    if (progress.adherence && progress.adherence.week !== null) {
      words.append(h('p.big', `This week you did ${formatPercent(progress.adherence.week)} of your planned exercise sessions.`));
    }
    const js = progress.joints.filter((j) => j.rom.some(Number.isFinite));
    for (const j of js) words.append(h('p.big', plainProgress(j)));
    if (!js.length) words.append(h('p.big', 'Your first session will appear here.'));
  }
  main.append(words);
  return () => {
    live.dispose();
    document.body.classList.remove('patient-mode');
  };
}
