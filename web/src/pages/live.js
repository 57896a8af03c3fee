import * as api from '../api.js';
import { mountLive } from '../live.js';
import { patientHeader } from './patient.js';
import { h } from '../dom.js';

/** The current exercise's target zone from the prescription (first exercise), or null. */
export function exerciseFromPrescription(pres) {
  if (!pres || !pres.exercises || !pres.exercises.length) return null;
  const e = pres.exercises[0];
  const lo = Math.min(0, e.targetDeg), hi = Math.max(0, e.targetDeg);
  // The zone to reach: from 90% of the target to the target (or beyond, up to 20 deg past).
  return e.targetDeg >= 0
    ? { joint: e.joint, min: Math.round(hi * 0.9), max: Math.round(hi + 20) }
    : { joint: e.joint, min: Math.round(lo - 20), max: Math.round(lo * 0.9) };
}

export async function livePage(main, { id }) {
  const p = await api.getPatient(id);
  document.title = `Live: ${p.name} · telearm`;
  const pres = await api.getPrescription(id).catch(() => null);
  main.append(patientHeader(p, 'live'));
  const root = h('div.live');
  main.append(root);
  const live = mountLive(root, { patientId: id, side: p.side, mode: 'physician', exercise: exerciseFromPrescription(pres) });
  return () => live.dispose();
}
