import * as api from '../api.js';
import { h, errorBox } from '../dom.js';
import { formatDeg, formatPercent, daysAgo, jointLabel } from '../joints.js';

export async function patientsPage(main) {
  document.title = 'Patients · telearm';
  main.append(h('h1', 'Patients'));
  let patients;
  try {
    patients = await api.listPatients();
  } catch (e) {
    main.append(errorBox(e));
    return;
  }
  if (!patients.length) {
    main.append(h('p', 'No patients yet.'));
  } else {
    main.append(
      h('table.patients',
        h('caption.sr-only', 'Your patients with their latest range of motion against target'),
        h('thead', h('tr', h('th', { scope: 'col' }, 'Patient'), h('th', { scope: 'col' }, 'Last session'),
          h('th', { scope: 'col' }, 'Adherence this week'), h('th', { scope: 'col' }, 'Latest ROM vs target'),
          h('th', { scope: 'col' }, 'Flags'))),
        h('tbody', patients.map(row))),
    );
  }
  main.append(newPatientForm());
}

/** "0° to 90°" for a target range. */
export function rangeText(r) {
  return r ? `${formatDeg(r[0])} to ${formatDeg(r[1])}` : '–';
}

function row(p) {
  // the joints the physician cares about: those with a target, or that moved >= 10 deg
  const joints = Object.entries(p.joints || {}).filter(([, v]) => v.target || (v.rom !== null && v.rom >= 10));
  return h('tr', { 'data-patient': p.id },
    h('th', { scope: 'row' }, h('a', { href: `#/patients/${encodeURIComponent(p.id)}` }, p.name)),
    h('td', p.lastSessionAt ? daysAgo(p.lastSessionAt) : 'never'),
    h('td.num', { 'data-adherence': p.adherenceWeek ?? '' }, formatPercent(p.adherenceWeek)),
    h('td', joints.length
      ? h('ul.romlist', joints.map(([k, v]) => h('li', { 'data-joint': k, 'data-rom': v.rom ?? '' },
        h('span', jointLabel(k)), ' ',
        h('b', formatDeg(v.rom)),
        v.min !== null ? ` (${formatDeg(v.min)} to ${formatDeg(v.max)})` : '',
        v.target ? ` · target ${rangeText(v.target)}` : '',
        v.reached === true ? h('span.ok', ' ✓ reached') : v.reached === false ? h('span.muted', ' not yet') : '')))
      : h('span.muted', 'no data')),
    h('td', p.flags.length ? p.flags.map((f) => h('span.flag', { 'data-flag': f.kind }, f.text)) : h('span.muted', 'none')),
  );
}

function newPatientForm() {
  const name = h('input', { id: 'np-name', required: true, autocomplete: 'off' });
  const year = h('input', { id: 'np-year', type: 'number', min: 1900, max: 2030, step: 1 });
  const err = h('p.error', { role: 'alert', hidden: true });
  return h('details.card',
    h('summary', 'Add a patient'),
    h('form', {
      onsubmit: async (ev) => {
        ev.preventDefault();
        err.hidden = true;
        try {
          const p = await api.createPatient({ name: name.value.trim(), birthYear: year.value ? Number(year.value) : null });
          location.hash = `#/patients/${encodeURIComponent(p.id)}`;
        } catch (e) {
          err.textContent = e.message;
          err.hidden = false;
        }
      },
    },
    h('label', { for: 'np-name' }, 'Name'), name,
    h('label', { for: 'np-year' }, 'Year of birth (optional)'), year,
    err, h('button', { type: 'submit' }, 'Add patient')));
}
