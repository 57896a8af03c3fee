import * as api from '../api.js';
import { mountLive } from '../live.js';
import { patientHeader } from './patient.js';
import { h } from '../dom.js';
import { hashQuery, currentPath } from '../router.js';

/** The current exercise's target zone: the first prescribed exercise's joint target. */
export function exerciseFromPrescription(pres) {
  if (!pres) return null;
  for (const ex of pres.exercises) {
    const t = pres.targets[ex];
    if (t) return { joint: ex, min: t.min, max: t.max };
  }
  const [joint, t] = Object.entries(pres.targets)[0] || [];
  return joint ? { joint, min: t.min, max: t.max } : null;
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
  document.title = `Live: ${p.name} · telearm`;
  const [pres, sessions] = await Promise.all([api.getPrescription(id).catch(() => null), api.listSessions(id).catch(() => [])]);
  const side = (sessions[0] && sessions[0].side) || 'right';
  main.append(patientHeader(p, 'live'));
  const root = h('div.live');
  main.append(root);
  const live = mountLive(root, {
    patientId: id, side, mode: 'physician', exercise: exerciseFromPrescription(pres), resolveSessionStart: sessionStartResolver(id),
    quality: hashQuery(currentPath()).quality, // 'full': MSAA and 20 Hz chart even on a software renderer
  });
  return () => live.dispose();
}
