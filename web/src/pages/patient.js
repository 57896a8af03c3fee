import * as api from '../api.js';
import { h, errorBox, fmtDateTime, announce } from '../dom.js';
import { formatDeg, formatPercent, signed, perWeek } from '../joints.js';
import { valueChart } from '../charts.js';
import { exerciseName, exercises as catalogue, exerciseDef } from '../exercises.js';

const SIDES = [['', 'not set'], ['left', 'left'], ['right', 'right']];
export const sideWord = (s) => (s ? s : '–');
export { signed, perWeek };
export const fmtMsDate = (ms) => (ms ? fmtDateTime(new Date(ms).toISOString()) : '–');

/** "2 of 3 sets (67%)" */
export function goalShareText(e) {
  if (!e.setsWithGoal) return e.goal === null ? 'no goal' : 'no set with a goal yet';
  return `${e.setsReachingGoal} of ${e.setsWithGoal} sets (${formatPercent(e.goalShare)})`;
}

/** The exercises worth a row: in the plan, or with completed sessions (pure). */
export function shownExercises(progress) {
  return progress.exercises.filter((e) => e.prescribed || e.sessions.length);
}

export function patientHeader(p, active) {
  const id = encodeURIComponent(p.id);
  const tab = (href, label, key) => h('a', { href, 'aria-current': active === key ? 'page' : false }, label);
  return h('header.patient-head',
    h('h1', p.name),
    h('p.muted', [p.birthYear ? `Born ${p.birthYear}` : '', p.diagnosis ? `${p.diagnosis}${p.icd10 ? ` (${p.icd10})` : ''}` : '',
      p.affectedSide ? `affected side ${p.affectedSide}` : ''].filter(Boolean).join(' · ')),
    h('nav.tabs', { 'aria-label': 'Patient' },
      tab(`#/patients/${id}`, 'Overview', 'overview'),
      tab(`#/patients/${id}/live`, 'Live view', 'live'),
      tab(`#/patients/${id}/report`, 'Progress report', 'report'),
      tab(`#/patients/${id}/tablet`, 'Patient view', 'tablet')),
    h('div.exports', { role: 'group', 'aria-label': 'Export' },
      h('a.button', { href: api.exportUrl(p.id, 'csv'), download: '' }, 'Export CSV'),
      h('a.button', { href: api.exportUrl(p.id, 'fhir'), download: '' }, 'Export FHIR')));
}

export async function patientPage(main, { id }) {
  const p = await api.getPatient(id);
  document.title = `${p.name} · telearm`;
  main.append(patientHeader(p, 'overview'));
  const charts = [];
  const [progress, sessions, prescription, notes] = await Promise.all([
    api.getProgress(id).catch((e) => e),
    api.listSessions(id).catch((e) => e),
    api.getPrescription(id).catch((e) => e),
    api.listNotes(id).catch((e) => e),
    api.getExercises().catch(() => null),
  ]);

  // progress per exercise, from completed sets of ended sessions only
  const prog = h('section.card', { 'aria-labelledby': 'h-progress' }, h('h2', { id: 'h-progress' }, 'Progress per exercise'));
  main.append(prog);
  if (progress instanceof Error) prog.append(errorBox(progress));
  else {
    prog.append(adherenceLine(progress.adherence));
    if (progress.liveSession) {
      prog.append(h('p.live-now', { 'data-live': progress.liveSession.sessionId },
        h('b', 'Live now: '), `a session started ${fmtMsDate(progress.liveSession.startedAtMs)} is being recorded; it counts once it has ended. `,
        h('a', { href: `#/patients/${encodeURIComponent(id)}/live` }, 'Watch it live')));
    }
    prog.append(h('p.muted', progress.latestSessionAtMs
      ? `Latest completed session: ${fmtMsDate(progress.latestSessionAtMs)}. Value per session: the best set's peak (the median of its repetitions' amplitudes in the exercise's direction). A set reaches its goal when that peak is within the tolerance of the goal or beyond.`
      : 'No completed session yet.'));
    const list = shownExercises(progress);
    if (list.length) {
      prog.append(h('div.table-scroll', h('table.exercises',
        h('caption.sr-only', 'Progress per exercise from completed sets'),
        h('thead', h('tr', ['Exercise', 'Sessions', 'First', 'Latest', 'Best', 'Change', 'Trend', 'Goal', 'Sets reaching goal'].map((c) => h('th', { scope: 'col' }, c)))),
        h('tbody', list.map((e) => h('tr', { 'data-exercise': e.exercise },
          h('th', { scope: 'row' }, exerciseName(e.exercise), e.prescribed ? '' : h('span.muted', ' (not in the plan)')),
          h('td.num', String(e.sessions.length)),
          h('td.num', formatDeg(e.first)),
          h('td.num', h('b.latest', { 'data-deg': e.latest ?? '' }, formatDeg(e.latest))),
          h('td.num', formatDeg(e.best)),
          h('td.num', signed(e.change)),
          h('td.num', perWeek(e.slope)),
          h('td.num', e.goal === null ? '–' : `${formatDeg(e.goal)}${e.tolerance ? ` ±${formatDeg(e.tolerance)}` : ''}`),
          h('td', { 'data-share': e.goalShare ?? '' }, goalShareText(e), e.latestReachedGoal === true ? h('span.ok', ' · latest ✓') : e.latestReachedGoal === false ? h('span.muted', ' · latest not yet') : '')))))));
      const grid = h('div.chart-grid.small');
      prog.append(grid);
      for (const e of list.filter((x) => x.sessions.length)) {
        const fig = h('figure.chart', { 'data-exercise': e.exercise }, h('figcaption', h('b', exerciseName(e.exercise)),
          ` · latest ${formatDeg(e.latest)}, best ${formatDeg(e.best)}, change ${signed(e.change)}`));
        grid.append(fig);
        charts.push(valueChart(fig, { t: e.sessions.map((x) => x.t), series: [{ label: 'peak', values: e.sessions.map((x) => x.value), stroke: '#1d4ed8' }], goal: e.goal, tolerance: e.tolerance }));
      }
    } else prog.append(h('p', 'No exercise prescribed or recorded yet.'));
  }

  // pain and QuickDASH beside the ROM
  if (!(progress instanceof Error)) main.append(outcomesCard(progress, charts));

  // sessions: named by their sets' exercises (completed sets, from the progress)
  const sess = h('section.card', { 'aria-labelledby': 'h-sessions' }, h('h2', { id: 'h-sessions' }, 'Sessions'));
  main.append(sess);
  if (sessions instanceof Error) sess.append(errorBox(sessions));
  else if (!sessions.length) sess.append(h('p', 'No sessions yet.'));
  else {
    const bySession = {};
    if (!(progress instanceof Error)) {
      for (const e of progress.exercises) for (const x of e.sessions) (bySession[x.sessionId] ||= []).push({ exercise: e.exercise, ...x });
    }
    sess.append(h('div.table-scroll', h('table.sessions',
      h('thead', h('tr', ['Started', 'Duration', 'Exercises (completed sets)', 'Repetitions', 'Peak', 'Pain before / after'].map((c) => h('th', { scope: 'col' }, c)))),
      h('tbody', sessions.map((s) => {
        const ex = bySession[s.id] || [];
        return h('tr', { 'data-session': s.id, 'data-live': s.live ? 'yes' : 'no' },
          h('td', h('a', { href: `#/sessions/${encodeURIComponent(s.id)}` }, fmtDateTime(s.startedAt))),
          h('td.num', s.live ? h('b', 'live now') : s.durationS !== null ? `${Math.max(1, Math.round(s.durationS / 60))} min` : '–'),
          h('td', s.live ? h('span.muted', 'not counted until it ends') : ex.length ? ex.map((x) => `${exerciseName(x.exercise)} × ${x.sets}`).join(', ') : h('span.muted', 'no completed set')),
          h('td.num', ex.length ? ex.map((x) => String(x.repetitions)).join(' / ') : '–'),
          h('td.num', ex.length ? ex.map((x) => formatDeg(x.value)).join(' / ') : '–'),
          h('td.num', `${s.painBefore ?? '–'} / ${s.painAfter ?? '–'}`));
      })))));
  }

  main.append(clinicalCard(p));
  main.append(notesCard(id, notes));
  main.append(prescriptionEditor(id, prescription));
  main.append(pairingCard(id));
  main.append(patientLinkCard(id));
  return () => charts.forEach((c) => c.destroy());
}

/** Pain (0-10 before and after each ended session) and QuickDASH (0-100) over time. */
export function outcomesCard(progress, charts, { width } = {}) {
  const card = h('section.card.outcomes', { 'aria-labelledby': 'h-outcomes' }, h('h2', { id: 'h-outcomes' }, 'Pain and QuickDASH'));
  const grid = h('div.chart-grid.small');
  card.append(grid);
  const pain = progress.pain.filter((x) => x.before !== null || x.after !== null);
  const lastPain = pain.at(-1);
  const pf = h('figure.chart', { 'data-chart': 'pain' }, h('figcaption', h('b', 'Pain (0-10, numeric rating scale)'),
    lastPain ? ` · latest: before ${lastPain.before ?? '–'}, after ${lastPain.after ?? '–'}` : ' · none reported yet'));
  grid.append(pf);
  if (pain.length) {
    charts.push(valueChart(pf, {
      t: pain.map((x) => x.t), y: [0, 10], yLabel: 'pain', width,
      series: [{ label: 'before', values: pain.map((x) => x.before), stroke: '#7c3aed', dash: [4, 3] }, { label: 'after', values: pain.map((x) => x.after), stroke: '#b91c1c' }],
    }));
  }
  const qd = progress.quickdash;
  const qf = h('figure.chart', { 'data-chart': 'quickdash' }, h('figcaption', h('b', 'QuickDASH (0 no disability to 100)'),
    qd.length ? ` · latest ${qd.at(-1).score.toFixed(1)} on ${fmtMsDate(qd.at(-1).t * 1000)}` : ' · not answered yet',
    progress.quickdashDue ? h('span.muted', ' · due (offered in the patient view)') : ''));
  grid.append(qf);
  if (qd.length) charts.push(valueChart(qf, { t: qd.map((x) => x.t), y: [0, 100], yLabel: 'score', width, series: [{ label: 'QuickDASH', values: qd.map((x) => x.score), stroke: '#166534' }] }));
  return card;
}

function clinicalCard(p) {
  const msg = h('p', { role: 'status' });
  const diag = h('input', { id: 'cl-diagnosis', value: p.diagnosis, maxlength: 500, autocomplete: 'off' });
  const icd = h('input', { id: 'cl-icd10', value: p.icd10 || '', maxlength: 8, autocomplete: 'off', placeholder: 'I63.9', 'aria-describedby': 'cl-icd10-help' });
  const sel = (id, v) => h('select', { id }, SIDES.map(([val, label]) => h('option', { value: val, selected: (v || '') === val }, label)));
  const aff = sel('cl-affected', p.affectedSide);
  const dom = sel('cl-dominant', p.dominantSide);
  const lang = h('select', { id: 'cl-language' }, [['en', 'English'], ['es', 'Español']].map(([v, l]) => h('option', { value: v, selected: p.language === v }, l)));
  return h('section.card', { 'aria-labelledby': 'h-clinical' }, h('h2', { id: 'h-clinical' }, 'Clinical context'),
    h('form.clinical', {
      onsubmit: async (ev) => {
        ev.preventDefault();
        try {
          await api.setClinical(p.id, { diagnosis: diag.value.trim(), icd10: icd.value.trim() || null, affectedSide: aff.value || null, dominantSide: dom.value || null, language: lang.value });
          msg.textContent = 'Clinical context saved.';
          msg.className = 'ok';
          announce('Clinical context saved');
        } catch (e) {
          msg.textContent = e.message;
          msg.className = 'error';
        }
      },
    },
    h('div.form-grid',
      h('div', h('label', { for: 'cl-diagnosis' }, 'Diagnosis'), diag),
      h('div', h('label', { for: 'cl-icd10' }, 'ICD-10 code'), icd, h('span.muted', { id: 'cl-icd10-help' }, ' e.g. I63.9')),
      h('div', h('label', { for: 'cl-affected' }, 'Affected side'), aff),
      h('div', h('label', { for: 'cl-dominant' }, 'Dominant side'), dom),
      h('div', h('label', { for: 'cl-language' }, 'Language of the patient view'), lang)),
    h('div', h('button', { type: 'submit' }, 'Save clinical context')), msg));
}

function notesCard(patientId, notes) {
  const list = h('ol.notes');
  const show = (ns) => list.replaceChildren(...(ns.length ? ns.map((n) => h('li', { 'data-note': n.id },
    h('p.note-meta', h('b', n.authorName || 'unknown'), ' · ', h('time', { datetime: new Date(n.createdAtMs).toISOString() }, fmtMsDate(n.createdAtMs))),
    h('p.note-body', n.body))) : [h('li.muted', 'No notes yet.')]));
  const card = h('section.card', { 'aria-labelledby': 'h-notes' }, h('h2', { id: 'h-notes' }, 'Notes'));
  if (notes instanceof Error) {
    card.append(errorBox(notes));
    return card;
  }
  let current = notes;
  show(current);
  const body = h('textarea', { id: 'note-body', rows: 3, maxlength: 5000 });
  const msg = h('p', { role: 'status' });
  card.append(h('form.note-form', {
    onsubmit: async (ev) => {
      ev.preventDefault();
      if (!body.value.trim()) return;
      try {
        current = await api.addNote(patientId, body.value.trim());
        show(current);
        body.value = '';
        msg.textContent = 'Note added.';
        msg.className = 'ok';
      } catch (e) {
        msg.textContent = e.message;
        msg.className = 'error';
      }
    },
  }, h('label', { for: 'note-body' }, 'New note (dated, with your name)'), body, h('div', h('button', { type: 'submit' }, 'Add note')), msg), list);
  return card;
}

function adherenceLine(a) {
  return h('p.adherence', 'Adherence this week: ', h('b', { 'data-adherence': a.week ?? '' }, formatPercent(a.week)),
    a.prescribed ? ` (${a.done} of ${a.prescribed} prescribed sessions)` : a.done !== null ? ` (${a.done} sessions, none prescribed)` : ' (no prescription yet)',
    a.ratio !== null ? ` · since the first prescription: ${formatPercent(a.ratio)}` : '');
}

/** The plan editor: ordered items (exercise, side, sets, repetitions, goal, tolerance, hold, rest), sessions per week. */
function prescriptionEditor(patientId, pres) {
  const card = h('section.card', { 'aria-labelledby': 'h-rx' }, h('h2', { id: 'h-rx' }, 'Exercise plan'));
  if (pres instanceof Error) {
    card.append(errorBox(pres));
    return card;
  }
  card.append(h('p.muted', pres && pres.createdAtMs ? `In force since ${fmtMsDate(pres.createdAtMs)}${pres.startDate ? ` (start date ${pres.startDate})` : ''}. Saving writes a new version from now on; the earlier ones are kept.` : 'No plan yet.'));
  const tbody = h('tbody');
  let n = 0;
  const rows = [];
  const num = (cls, value, label, min, max, step = 1) => h(`input.${cls}`, { type: 'number', min, max, step, value: value ?? '', 'aria-label': label });
  const addRow = (it) => {
    const k = n++;
    const ex = h('select.rx-exercise', { 'aria-label': `Item ${k + 1}: exercise` }, catalogue().map((e) => h('option', { value: e.id, selected: e.id === it.exercise }, e.name.en)));
    const side = h('select.rx-side', { 'aria-label': `Item ${k + 1}: side` }, ['right', 'left'].map((v) => h('option', { value: v, selected: v === it.side }, v)));
    const sets = num('rx-sets', it.sets, `Item ${k + 1}: sets`, 1, 20);
    const reps = num('rx-reps', it.repetitions, `Item ${k + 1}: repetitions per set`, 1, 100);
    const goal = num('rx-goal', it.goalDeg, `Item ${k + 1}: goal (degrees)`, 1, 360);
    const tol = num('rx-tol', it.toleranceDeg, `Item ${k + 1}: tolerance (degrees)`, 0, 90);
    const hold = num('rx-hold', it.holdS ?? '', `Item ${k + 1}: hold (seconds, optional)`, 0, 120, 0.5);
    const rest = num('rx-rest', it.restS, `Item ${k + 1}: rest between sets (seconds)`, 0, 600);
    ex.addEventListener('change', () => {
      const d = exerciseDef(ex.value);
      if (d) {
        goal.value = d.defaultGoalDeg ?? '';
        tol.value = d.defaultToleranceDeg ?? '';
      }
    });
    const row = { ex, side, sets, reps, goal, tol, hold, rest };
    const remove = h('button.link', { type: 'button', 'aria-label': `Remove item ${k + 1}`, onclick: () => { rows.splice(rows.indexOf(row), 1); row.el.remove(); } }, 'Remove');
    row.el = h('tr', { 'data-item': k }, h('td', ex), h('td', side), h('td', sets), h('td', reps), h('td', goal), h('td', tol), h('td', hold), h('td', rest), h('td', remove));
    rows.push(row);
    tbody.append(row.el);
  };
  const items = pres && pres.items.length ? pres.items : [];
  for (const it of items) addRow(it);
  const defaultItem = () => {
    const d = exerciseDef('elbow_flexion') || catalogue()[0];
    return { exercise: d.id, side: 'right', sets: 3, repetitions: 10, goalDeg: d.defaultGoalDeg, toleranceDeg: d.defaultToleranceDeg, holdS: null, restS: 30 };
  };
  if (!items.length) addRow(defaultItem());
  const perWeekIn = h('input', { type: 'number', id: 'rx-per-week', min: 1, max: 21, step: 1, value: (pres && pres.sessionsPerWeek) ?? 5 });
  const start = h('input', { type: 'date', id: 'rx-start', value: '' });
  const msg = h('p', { role: 'status' });
  const fail = (text) => {
    msg.textContent = text;
    msg.className = 'error';
  };
  card.append(h('form.rx', {
    onsubmit: async (ev) => {
      ev.preventDefault();
      if (!rows.length) return fail('Add at least one exercise.');
      const out = [];
      for (const [i, r] of rows.entries()) {
        const v = (x) => Number(x.value);
        if (!(v(r.sets) >= 1 && v(r.reps) >= 1)) return fail(`Item ${i + 1}: give the sets and repetitions.`);
        if (!(v(r.goal) > 0)) return fail(`Item ${i + 1}: give a goal in degrees.`);
        out.push({
          exercise: r.ex.value, side: r.side.value, sets: v(r.sets), repetitions: v(r.reps), goalDeg: v(r.goal),
          toleranceDeg: r.tol.value === '' ? 0 : v(r.tol), holdS: r.hold.value === '' ? null : v(r.hold), restS: r.rest.value === '' ? 0 : v(r.rest),
        });
      }
      try {
        await api.putPrescription(patientId, { items: out, sessionsPerWeek: Number(perWeekIn.value), startDate: start.value || undefined });
        msg.textContent = 'Plan saved.';
        msg.className = 'ok';
        announce('Plan saved');
      } catch (e) {
        fail(e.message);
      }
    },
  },
  h('div.table-scroll', h('table.plan',
    h('thead', h('tr', ['Exercise', 'Side', 'Sets', 'Repetitions', 'Goal (°)', 'Tolerance (°)', 'Hold (s)', 'Rest (s)'].map((c) => h('th', { scope: 'col' }, c)), h('th', { scope: 'col' }, h('span.sr-only', 'Action')))),
    tbody)),
  h('div', h('button.secondary', { type: 'button', onclick: () => addRow(defaultItem()) }, 'Add an exercise')),
  h('div.row', h('label', { for: 'rx-per-week' }, 'Sessions per week'), perWeekIn, h('label', { for: 'rx-start' }, 'Start date (optional)'), start),
  h('p.muted', 'The goal is the angle to reach in the exercise\'s direction (for a two-sided movement, the whole arc); a set reaches it when its repetitions\' median peak is within the tolerance of the goal or beyond.'),
  h('div', h('button', { type: 'submit' }, 'Save plan')), msg));
  return card;
}

function pairingCard(patientId) {
  const out = h('div.pairing', { 'aria-live': 'polite' });
  const btn = h('button', {
    type: 'button',
    onclick: async () => {
      btn.disabled = true;
      try {
        const p = await api.createPairing(patientId);
        out.replaceChildren(
          h('p', 'Type this one-time code into the telearm program on the patient’s computer (telearm-agent pair):'),
          h('p.code', { 'data-code': p.code }, p.code),
          p.expiresAt ? h('p.muted', `Valid until ${fmtDateTime(p.expiresAt)}.`) : '');
      } catch (e) {
        out.replaceChildren(errorBox(e));
      } finally {
        btn.disabled = false;
      }
    },
  }, 'Pair a device');
  return h('section.card', { 'aria-labelledby': 'h-pair' }, h('h2', { id: 'h-pair' }, 'Device pairing'),
    h('p', 'Pairing links the patient’s sensor kit to this patient. A new code replaces any earlier unused one.'), btn, out);
}

const fmtMs = (ms) => (ms ? fmtDateTime(new Date(ms).toISOString()) : '–');

/** Patient-view links: make one for the patient, see and withdraw the earlier ones. */
function patientLinkCard(patientId) {
  const out = h('div.pv-new', { 'aria-live': 'polite' });
  const list = h('div.pv-list');
  const days = h('select', { id: 'pv-days' }, [7, 30, 90].map((d) => h('option', { value: d, selected: d === 30 }, `${d} days`)));
  const refresh = async () => {
    try {
      const links = await api.listPatientLinks(patientId);
      if (!links.length) return list.replaceChildren(h('p.muted', 'No links made yet.'));
      list.replaceChildren(h('div.table-scroll', h('table.pv-links',
        h('thead', h('tr', ['Made', 'Valid until', 'Last opened', 'State'].map((c) => h('th', { scope: 'col' }, c)),
          h('th', { scope: 'col' }, h('span.sr-only', 'Action')))),
        h('tbody', links.map((l) => h('tr', { 'data-link': l.id },
          h('td', fmtMs(l.createdAtMs)), h('td', fmtMs(l.expiresAtMs)), h('td', fmtMs(l.lastUsedAtMs)),
          h('td', l.revokedAtMs ? 'withdrawn' : l.active ? 'active' : 'expired'),
          h('td', l.active ? h('button', {
            type: 'button',
            'aria-label': `Withdraw the link made ${fmtMs(l.createdAtMs)}`,
            onclick: async (ev) => {
              ev.target.disabled = true;
              try {
                await api.revokePatientLink(patientId, l.id);
                announce('Link withdrawn');
              } catch (e) {
                list.append(errorBox(e));
              }
              refresh();
            },
          }, 'Withdraw') : '')))))));
    } catch (e) {
      list.replaceChildren(errorBox(e));
    }
  };
  const btn = h('button', {
    type: 'button',
    onclick: async () => {
      btn.disabled = true;
      try {
        const l = await api.createPatientLink(patientId, Number(days.value));
        const field = h('input.pv-url', { id: 'pv-url', type: 'text', readonly: true, value: l.url, 'aria-label': 'Link for the patient' });
        const copy = h('button', {
          type: 'button',
          onclick: async () => {
            field.select();
            try {
              await navigator.clipboard.writeText(l.url);
              announce('Link copied');
            } catch {
              announce('Select the link and copy it');
            }
          },
        }, 'Copy');
        out.replaceChildren(
          h('p', 'Give this link to the patient (it is shown only now). It opens their own page without an account:'),
          h('div.row', field, copy),
          h('p.muted', `Valid until ${fmtMs(l.expiresAtMs)}, or until you withdraw it below.`));
        refresh();
      } catch (e) {
        out.replaceChildren(errorBox(e));
      } finally {
        btn.disabled = false;
      }
    },
  }, 'Make a link for the patient');
  refresh();
  return h('section.card', { 'aria-labelledby': 'h-pv' }, h('h2', { id: 'h-pv' }, 'Patient view link'),
    h('p', 'The patient opens this link on their tablet or computer to see their arm live with the exercise’s target zone and repetition count, and their progress in plain words. Whoever has the link sees this patient’s page (nothing else), so give it only to the patient; withdraw it if it is lost.'),
    h('div.row', h('label', { for: 'pv-days' }, 'Valid for'), days, btn), out, list);
}
