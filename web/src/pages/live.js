import * as api from '../api.js';
import { mountLive } from '../live.js';
import { patientHeader } from './patient.js';
import { h } from '../dom.js';
import { hashQuery, currentPath } from '../router.js';
import { primaryMeasure } from '../exercises.js';
import { pt, physicianLanguage } from '../i18n.js';

/** The exercise the live view expects first: the plan's first item, with its goal. */
export function exerciseFromPrescription(pres) {
  if (!pres || !pres.items || !pres.items.length) return null;
  const it = pres.items[0];
  const m = primaryMeasure(it.exercise);
  if (!m) return null;
  return { exercise: it.exercise, joint: m.joint, direction: m.direction, goal: it.goalDeg, tolerance: it.toleranceDeg };
}

/** Finds a session's wall-clock start in the patient's session list (for latency). */
export function sessionStartResolver(patientId) {
  return async (sessionId) => {
    const list = await api.listSessions(patientId);
    const s = list.find((x) => x.id === sessionId);
    return s ? s.startedAtMs : null;
  };
}

export async function livePage(main, { id }) {
  const p = await api.getPatient(id);
  document.title = pt('liveview.doctitle', { name: p.name });
  const [pres, sessions] = await Promise.all([api.getPrescription(id).catch(() => null), api.listSessions(id).catch(() => []), api.getExercises().catch(() => null)]);
  const side = (pres && pres.items[0] && pres.items[0].side) || (sessions[0] && sessions[0].side) || 'right';
  main.append(patientHeader(p, 'live'));
  const root = h('div.live');
  main.append(root);
  const live = mountLive(root, {
    patientId: id, side, mode: 'physician', lang: physicianLanguage(), exercise: exerciseFromPrescription(pres), resolveSessionStart: sessionStartResolver(id),
    quality: hashQuery(currentPath()).quality, // 'full': MSAA and 20 Hz chart even on a software renderer
    playout: hashQuery(currentPath()).playout, // 'p95': the earlier play-out rule, for comparisons
  });
  return () => live.dispose();
}
