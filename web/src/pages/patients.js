import * as api from '../api.js';
import { h, errorBox } from '../dom.js';
import { formatDeg, formatPercent, daysAgo } from '../joints.js';
import { exerciseName } from '../exercises.js';
import { signed } from './patient.js';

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
    main.append(h('section.card', { 'aria-label': 'Patients' }, h('div.table-scroll',
      h('table.patients',
        h('caption.sr-only', 'Your patients with each exercise\'s latest completed session against its goal'),
        h('thead', h('tr', h('th', { scope: 'col' }, 'Patient'), h('th', { scope: 'col' }, 'Last completed session'),
          h('th', { scope: 'col' }, 'Adherence this week'), h('th', { scope: 'col' }, 'Per exercise: latest vs goal'),
          h('th', { scope: 'col' }, 'Flags'))),
        h('tbody', patients.map(row))))));
  }
  main.append(newPatientForm());
}

/** "0° to 90°" for a target range. */
export function rangeText(r) {
  return r ? `${formatDeg(r[0])} to ${formatDeg(r[1])}` : '–';
}

function row(p) {
  const ex = (p.exercises || []).filter((e) => e.sessions > 0 || e.prescribed);
  return h('tr', { 'data-patient': p.id },
    h('th', { scope: 'row' }, h('a', { href: `#/patients/${encodeURIComponent(p.id)}` }, p.name)),
    h('td', p.lastSessionAt ? daysAgo(p.lastSessionAt) : 'never', p.liveSince ? h('span.chip', { 'data-live': 'yes' }, 'live now') : ''),
    h('td.num', { 'data-adherence': p.adherenceWeek ?? '' }, formatPercent(p.adherenceWeek)),
    h('td', ex.length
      ? h('ul.romlist', ex.map((e) => h('li', { 'data-exercise': e.exercise, 'data-latest': e.latest ?? '' },
        h('span', exerciseName(e.exercise)), ' ',
        e.latest === null ? h('span.muted', 'no completed set yet') : h('b', formatDeg(e.latest)),
        e.latest !== null && e.sessions > 1 ? ` (${signed(e.change)} since the first)` : '',
        e.goal !== null ? ` · goal ${formatDeg(e.goal)}` : '',
        e.latestReachedGoal === true ? h('span.ok', ' ✓ reached') : e.latestReachedGoal === false ? h('span.muted', ' not yet') : '',
        e.goalShare !== null ? h('span.muted', ` · ${formatPercent(e.goalShare)} of sets`) : '')))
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
