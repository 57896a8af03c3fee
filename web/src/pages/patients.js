import * as api from '../api.js';
import { h } from '../dom.js';
import { formatDeg, formatPercent } from '../joints.js';
import { exerciseName } from '../exercises.js';
import { signed } from './patient.js';
import { pt, ptError, ptErrorBox, ptDaysAgo, ptLanguageName, physicianLanguage } from '../i18n.js';

export async function patientsPage(main) {
  document.title = pt('patients.doctitle');
  main.append(h('h1', pt('patients.title')));
  let patients;
  try {
    patients = await api.listPatients();
  } catch (e) {
    main.append(ptErrorBox(e));
    return;
  }
  if (!patients.length) {
    main.append(h('p', pt('patients.none')));
  } else {
    const cols = ['patients.col.patient', 'patients.col.last', 'patients.col.adherence', 'patients.col.exercises', 'patients.col.language', 'patients.col.flags'];
    main.append(h('section.card', { 'aria-label': pt('patients.title') }, h('div.table-scroll',
      h('table.patients',
        h('caption.sr-only', pt('patients.caption')),
        h('thead', h('tr', cols.map((c) => h('th', { scope: 'col' }, pt(c))))),
        h('tbody', patients.map(row))))));
  }
  main.append(newPatientForm());
}

/** "0° to 90°" for a target range. */
export function rangeText(r) {
  return r ? pt('patients.range', { lo: formatDeg(r[0]), hi: formatDeg(r[1]) }) : '–';
}

/** The list's flags in the physician's language, from what the summary flagged (api.summarise). */
function flagText(f, p, nowMs = Date.now()) {
  if (f.kind === 'no_session') {
    if (!p.lastSessionAt) return p.liveSince ? pt('patients.flag.firstlive') : pt('patients.flag.never');
    return pt('patients.flag.days', { n: Math.floor((nowMs - Date.parse(p.lastSessionAt)) / 86400000) });
  }
  if (f.kind === 'range_dropping') {
    const e = (p.exercises || []).find((x) => x.exercise === f.exercise);
    return pt('patients.flag.dropping', { name: exerciseName(f.exercise, physicianLanguage()), n: e && e.slope !== null ? Math.round(e.slope) : '–' });
  }
  return f.text;
}

function row(p) {
  const lang = physicianLanguage();
  const ex = (p.exercises || []).filter((e) => e.sessions > 0 || e.prescribed);
  return h('tr', { 'data-patient': p.id },
    h('th', { scope: 'row' }, h('a', { href: `#/patients/${encodeURIComponent(p.id)}` }, p.name)),
    h('td', p.lastSessionAt ? ptDaysAgo(p.lastSessionAt) : pt('patients.never'), p.liveSince ? h('span.chip', { 'data-live': 'yes' }, pt('patients.livenow')) : ''),
    h('td.num', { 'data-adherence': p.adherenceWeek ?? '' }, formatPercent(p.adherenceWeek)),
    h('td', ex.length
      ? h('ul.romlist', ex.map((e) => h('li', { 'data-exercise': e.exercise, 'data-latest': e.latest ?? '' },
        h('span', exerciseName(e.exercise, lang)), ' ',
        e.latest === null ? h('span.muted', pt('patients.noset')) : h('b', formatDeg(e.latest)),
        e.latest !== null && e.sessions > 1 ? ` ${pt('patients.sincefirst', { change: signed(e.change) })}` : '',
        e.goal !== null ? ` · ${pt('patients.goal', { goal: formatDeg(e.goal) })}` : '',
        e.latestReachedGoal === true ? h('span.ok', ` ${pt('patients.reached')}`) : e.latestReachedGoal === false ? h('span.muted', ` ${pt('patients.notyet')}`) : '',
        e.goalShare !== null ? h('span.muted', ` · ${pt('patients.ofsets', { share: formatPercent(e.goalShare) })}`) : '')))
      : h('span.muted', pt('patients.nodata'))),
    h('td', { 'data-language': p.language || 'en' }, ptLanguageName(p.language || 'en')),
    h('td', p.flags.length ? p.flags.map((f) => h('span.flag', { 'data-flag': f.kind }, flagText(f, p))) : h('span.muted', pt('patients.noflags'))),
  );
}

function newPatientForm() {
  const name = h('input', { id: 'np-name', required: true, autocomplete: 'off' });
  const year = h('input', { id: 'np-year', type: 'number', min: 1900, max: 2030, step: 1 });
  const err = h('p.error', { role: 'alert', hidden: true });
  return h('details.card',
    h('summary', pt('patients.add.title')),
    h('form', {
      onsubmit: async (ev) => {
        ev.preventDefault();
        err.hidden = true;
        try {
          const p = await api.createPatient({ name: name.value.trim(), birthYear: year.value ? Number(year.value) : null });
          location.hash = `#/patients/${encodeURIComponent(p.id)}`;
        } catch (e) {
          err.textContent = ptError(e);
          err.hidden = false;
        }
      },
    },
    h('label', { for: 'np-name' }, pt('patients.add.name')), name,
    h('label', { for: 'np-year' }, pt('patients.add.year')), year,
    err, h('button', { type: 'submit' }, pt('patients.add.submit'))));
}
