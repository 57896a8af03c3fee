import * as api from '../api.js';
import { h, announce } from '../dom.js';
import { formatDeg, formatPercent, signed } from '../joints.js';
import { valueChart } from '../charts.js';
import { exerciseName, exercises as catalogue, exerciseDef } from '../exercises.js';
import { pairingLink } from '../router.js';
import { pt, ptError, ptErrorBox, ptDateTime, ptPerWeek, ptSide, ptLanguageName, physicianLanguage, LANGUAGES } from '../i18n.js';

const SIDES = ['', 'left', 'right'];
export const sideWord = (s) => ptSide(s);
export { signed };
export const perWeek = ptPerWeek;
export const fmtMsDate = (ms) => (ms ? ptDateTime(new Date(ms).toISOString()) : '–');
const exName = (id) => exerciseName(id, physicianLanguage());

/** "2 of 3 sets (67%)" */
export function goalShareText(e) {
  if (!e.setsWithGoal) return e.goal === null ? pt('patient.share.nogoal') : pt('patient.share.noset');
  return pt('patient.share', { n: e.setsReachingGoal, of: e.setsWithGoal, pct: formatPercent(e.goalShare) });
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
    h('p.muted', [p.birthYear ? pt('patient.born', { year: p.birthYear }) : '', p.diagnosis ? `${p.diagnosis}${p.icd10 ? ` (${p.icd10})` : ''}` : '',
      p.affectedSide ? pt('patient.affected', { side: ptSide(p.affectedSide) }) : '',
      h('span', { 'data-patient-language': p.language || 'en' }, pt('patient.language', { language: ptLanguageName(p.language || 'en') }))]
      .filter(Boolean).flatMap((x, i) => (i ? [' · ', x] : [x]))),
    h('nav.tabs', { 'aria-label': pt('patient.tabs') },
      tab(`#/patients/${id}`, pt('patient.tab.overview'), 'overview'),
      tab(`#/patients/${id}/live`, pt('patient.tab.live'), 'live'),
      tab(`#/patients/${id}/report`, pt('patient.tab.report'), 'report'),
      tab(`#/patients/${id}/tablet`, pt('patient.tab.tablet'), 'tablet')),
    h('div.exports', { role: 'group', 'aria-label': pt('patient.export') },
      h('a.button', { href: api.exportUrl(p.id, 'csv'), download: '' }, pt('patient.export.csv')),
      h('a.button', { href: api.exportUrl(p.id, 'fhir'), download: '' }, pt('patient.export.fhir'))));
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
  const prog = h('section.card', { 'aria-labelledby': 'h-progress' }, h('h2', { id: 'h-progress' }, pt('patient.progress.title')));
  main.append(prog);
  if (progress instanceof Error) prog.append(ptErrorBox(progress));
  else {
    prog.append(adherenceLine(progress.adherence));
    if (progress.liveSession) {
      prog.append(h('p.live-now', { 'data-live': progress.liveSession.sessionId },
        h('b', pt('patient.live.label')), ' ', pt('patient.live.text', { when: fmtMsDate(progress.liveSession.startedAtMs) }), ' ',
        h('a', { href: `#/patients/${encodeURIComponent(id)}/live` }, pt('patient.live.watch'))));
    }
    prog.append(h('p.muted', progress.latestSessionAtMs
      ? pt('patient.progress.explain', { when: fmtMsDate(progress.latestSessionAtMs) })
      : pt('patient.progress.none')));
    const list = shownExercises(progress);
    if (list.length) {
      prog.append(h('div.table-scroll', h('table.exercises',
        h('caption.sr-only', pt('patient.progress.caption')),
        h('thead', h('tr', ['patient.col.exercise', 'patient.col.sessions', 'patient.col.first', 'patient.col.latest', 'patient.col.best', 'patient.col.change', 'patient.col.trend', 'patient.col.goal', 'patient.col.setsreaching'].map((c) => h('th', { scope: 'col' }, pt(c))))),
        h('tbody', list.map((e) => h('tr', { 'data-exercise': e.exercise },
          h('th', { scope: 'row' }, exName(e.exercise), e.prescribed ? '' : h('span.muted', ` ${pt('patient.notinplan')}`)),
          h('td.num', String(e.sessions.length)),
          h('td.num', formatDeg(e.first)),
          h('td.num', h('b.latest', { 'data-deg': e.latest ?? '' }, formatDeg(e.latest))),
          h('td.num', formatDeg(e.best)),
          h('td.num', signed(e.change)),
          h('td.num', perWeek(e.slope)),
          h('td.num', e.goal === null ? '–' : `${formatDeg(e.goal)}${e.tolerance ? ` ±${formatDeg(e.tolerance)}` : ''}`),
          h('td', { 'data-share': e.goalShare ?? '' }, goalShareText(e), e.latestReachedGoal === true ? h('span.ok', ` · ${pt('patient.latest.reached')}`) : e.latestReachedGoal === false ? h('span.muted', ` · ${pt('patient.latest.notyet')}`) : '')))))));
      const grid = h('div.chart-grid.small');
      prog.append(grid);
      for (const e of list.filter((x) => x.sessions.length)) {
        const fig = h('figure.chart', { 'data-exercise': e.exercise }, h('figcaption', h('b', exName(e.exercise)),
          ` · ${pt('patient.chart.caption', { latest: formatDeg(e.latest), best: formatDeg(e.best), change: signed(e.change) })}`));
        grid.append(fig);
        charts.push(valueChart(fig, { t: e.sessions.map((x) => x.t), series: [{ label: pt('patient.chart.peak'), values: e.sessions.map((x) => x.value), stroke: '#1d4ed8' }], goal: e.goal, tolerance: e.tolerance, yLabel: pt('patient.chart.deg') }));
        const quality = qualityFigure(e);
        if (quality) {
          grid.append(quality[0]);
          charts.push(...quality[1]());
        }
      }
      prog.append(h('p.muted', pt('quality.explain')));
    } else prog.append(h('p', pt('patient.progress.noexercise')));
  }

  // pain and QuickDASH beside the ROM
  if (!(progress instanceof Error)) main.append(outcomesCard(progress, charts));

  // sessions: named by their sets' exercises (completed sets, from the progress)
  const sess = h('section.card', { 'aria-labelledby': 'h-sessions' }, h('h2', { id: 'h-sessions' }, pt('patient.sessions.title')));
  main.append(sess);
  if (sessions instanceof Error) sess.append(ptErrorBox(sessions));
  else if (!sessions.length) sess.append(h('p', pt('patient.sessions.none')));
  else {
    const bySession = {};
    if (!(progress instanceof Error)) {
      for (const e of progress.exercises) for (const x of e.sessions) (bySession[x.sessionId] ||= []).push({ exercise: e.exercise, ...x });
    }
    sess.append(h('div.table-scroll', h('table.sessions',
      h('thead', h('tr', ['patient.sessions.col.started', 'patient.sessions.col.duration', 'patient.sessions.col.exercises', 'patient.sessions.col.reps', 'patient.sessions.col.peak', 'patient.sessions.col.pain'].map((c) => h('th', { scope: 'col' }, pt(c))))),
      h('tbody', sessions.map((s) => {
        const ex = bySession[s.id] || [];
        return h('tr', { 'data-session': s.id, 'data-live': s.live ? 'yes' : 'no' },
          h('td', h('a', { href: `#/sessions/${encodeURIComponent(s.id)}` }, ptDateTime(s.startedAt))),
          h('td.num', s.live ? h('b', pt('patient.sessions.live')) : s.durationS !== null ? pt('patient.sessions.min', { n: Math.max(1, Math.round(s.durationS / 60)) }) : '–'),
          h('td', s.live ? h('span.muted', pt('patient.sessions.notcounted')) : ex.length ? ex.map((x) => `${exName(x.exercise)} × ${x.sets}`).join(', ') : h('span.muted', pt('patient.sessions.noset'))),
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
/**
 * Movement quality over time for one exercise (issue 16): a caption with the first and the
 * latest session's median SPARC and share of repetitions with trunk compensation, and two
 * small charts per session: SPARC (closer to 0 = smoother; a smooth single movement is
 * about -1.4) and the share of repetitions flagged for trunk compensation (%). Returns
 * [figure, draw(width) -> charts] or null when no session has either number.
 */
export function qualityFigure(e) {
  const pts = e.sessions.filter((x) => Number.isFinite(x.sparc) || Number.isFinite(x.compensationShare));
  if (!pts.length) return null;
  const first = pts[0];
  const last = pts[pts.length - 1];
  const num = (v, d) => (Number.isFinite(v) ? v.toFixed(d) : '–');
  const pct = (v) => (Number.isFinite(v) ? `${Math.round(v * 100)} %` : '–');
  const sparcEl = h('div.quality-sparc');
  const trunkEl = h('div.quality-trunk');
  const fig = h('figure.chart.quality', { 'data-exercise': e.exercise },
    h('figcaption', h('b', pt('quality.caption', { name: exName(e.exercise) })),
      ` · ${pt('quality.sparc', { first: num(first.sparc, 2), latest: num(last.sparc, 2) })}`,
      ` · ${pt('quality.trunk', { first: pct(first.compensationShare), latest: pct(last.compensationShare) })}`),
    sparcEl, trunkEl);
  const t = pts.map((x) => x.t);
  const draw = (width) => [
    valueChart(sparcEl, { t, series: [{ label: pt('quality.series.sparc'), values: pts.map((x) => x.sparc), stroke: '#7c3aed' }], y: [-4, -1], width, height: 120, yLabel: pt('quality.axis.sparc') }),
    valueChart(trunkEl, { t, series: [{ label: pt('quality.series.trunk'), values: pts.map((x) => (Number.isFinite(x.compensationShare) ? x.compensationShare * 100 : null)), stroke: '#b45309' }], y: [0, 100], width, height: 120, yLabel: pt('quality.axis.trunk') }),
  ];
  return [fig, draw];
}

export function outcomesCard(progress, charts, { width } = {}) {
  const card = h('section.card.outcomes', { 'aria-labelledby': 'h-outcomes' }, h('h2', { id: 'h-outcomes' }, pt('outcomes.title')));
  const grid = h('div.chart-grid.small');
  card.append(grid);
  const pain = progress.pain.filter((x) => x.before !== null || x.after !== null);
  const lastPain = pain.at(-1);
  const pf = h('figure.chart', { 'data-chart': 'pain' }, h('figcaption', h('b', pt('outcomes.pain')),
    ` · ${lastPain ? pt('outcomes.pain.latest', { before: lastPain.before ?? '–', after: lastPain.after ?? '–' }) : pt('outcomes.pain.none')}`));
  grid.append(pf);
  if (pain.length) {
    charts.push(valueChart(pf, {
      t: pain.map((x) => x.t), y: [0, 10], yLabel: pt('outcomes.pain.axis'), width,
      series: [{ label: pt('outcomes.pain.before'), values: pain.map((x) => x.before), stroke: '#7c3aed', dash: [4, 3] }, { label: pt('outcomes.pain.after'), values: pain.map((x) => x.after), stroke: '#b91c1c' }],
    }));
  }
  const qd = progress.quickdash;
  const qf = h('figure.chart', { 'data-chart': 'quickdash' }, h('figcaption', h('b', pt('outcomes.qd')),
    ` · ${qd.length ? pt('outcomes.qd.latest', { score: qd.at(-1).score.toFixed(1), when: fmtMsDate(qd.at(-1).t * 1000) }) : pt('outcomes.qd.none')}`,
    progress.quickdashDue ? h('span.muted', ` · ${pt('outcomes.qd.due')}`) : ''));
  grid.append(qf);
  if (qd.length) charts.push(valueChart(qf, { t: qd.map((x) => x.t), y: [0, 100], yLabel: pt('outcomes.qd.axis'), width, series: [{ label: 'QuickDASH', values: qd.map((x) => x.score), stroke: '#166534' }] }));
  return card;
}

function clinicalCard(p) {
  const msg = h('p', { role: 'status' });
  const diag = h('input', { id: 'cl-diagnosis', value: p.diagnosis, maxlength: 500, autocomplete: 'off' });
  const icd = h('input', { id: 'cl-icd10', value: p.icd10 || '', maxlength: 8, autocomplete: 'off', placeholder: 'I63.9', 'aria-describedby': 'cl-icd10-help' });
  const sel = (id, v) => h('select', { id }, SIDES.map((val) => h('option', { value: val, selected: (v || '') === val }, val ? ptSide(val) : pt('clinical.side.unset'))));
  const aff = sel('cl-affected', p.affectedSide);
  const dom = sel('cl-dominant', p.dominantSide);
  // each language named in itself, so a physician who reads only one finds it
  const lang = h('select', { id: 'cl-language', 'aria-describedby': 'cl-language-help' }, LANGUAGES.map((v) => h('option', { value: v, lang: v, selected: (p.language || 'en') === v }, v === 'es' ? 'Español' : 'English')));
  return h('section.card', { 'aria-labelledby': 'h-clinical' }, h('h2', { id: 'h-clinical' }, pt('clinical.title')),
    h('form.clinical', {
      onsubmit: async (ev) => {
        ev.preventDefault();
        try {
          const saved = await api.setClinical(p.id, { diagnosis: diag.value.trim(), icd10: icd.value.trim() || null, affectedSide: aff.value || null, dominantSide: dom.value || null, language: lang.value });
          p.language = (saved && saved.language) || lang.value;
          const shown = document.querySelector('[data-patient-language]');
          if (shown) {
            shown.dataset.patientLanguage = p.language;
            shown.textContent = pt('patient.language', { language: ptLanguageName(p.language) });
          }
          msg.textContent = pt('clinical.saved');
          msg.className = 'ok';
          announce(pt('clinical.saved'));
        } catch (e) {
          msg.textContent = ptError(e);
          msg.className = 'error';
        }
      },
    },
    h('div.form-grid',
      h('div', h('label', { for: 'cl-diagnosis' }, pt('clinical.diagnosis')), diag),
      h('div', h('label', { for: 'cl-icd10' }, pt('clinical.icd10')), icd, h('span.muted', { id: 'cl-icd10-help' }, ` ${pt('clinical.icd10.help')}`)),
      h('div', h('label', { for: 'cl-affected' }, pt('clinical.affected')), aff),
      h('div', h('label', { for: 'cl-dominant' }, pt('clinical.dominant')), dom),
      h('div', h('label', { for: 'cl-language' }, pt('clinical.language')), lang, h('span.muted', { id: 'cl-language-help' }, ` ${pt('clinical.language.help')}`))),
    h('div', h('button', { type: 'submit' }, pt('clinical.save'))), msg));
}

function notesCard(patientId, notes) {
  const list = h('ol.notes');
  const show = (ns) => list.replaceChildren(...(ns.length ? ns.map((n) => h('li', { 'data-note': n.id },
    h('p.note-meta', h('b', n.authorName || pt('notes.unknown')), ' · ', h('time', { datetime: new Date(n.createdAtMs).toISOString() }, fmtMsDate(n.createdAtMs))),
    h('p.note-body', n.body))) : [h('li.muted', pt('notes.none'))]));
  const card = h('section.card', { 'aria-labelledby': 'h-notes' }, h('h2', { id: 'h-notes' }, pt('notes.title')));
  if (notes instanceof Error) {
    card.append(ptErrorBox(notes));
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
        msg.textContent = pt('notes.added');
        msg.className = 'ok';
      } catch (e) {
        msg.textContent = ptError(e);
        msg.className = 'error';
      }
    },
  }, h('label', { for: 'note-body' }, pt('notes.new')), body, h('div', h('button', { type: 'submit' }, pt('notes.add'))), msg), list);
  return card;
}

function adherenceLine(a) {
  return h('p.adherence', pt('patient.adherence'), ' ', h('b', { 'data-adherence': a.week ?? '' }, formatPercent(a.week)), ' ',
    a.prescribed ? pt('patient.adherence.of', { done: a.done, of: a.prescribed }) : a.done !== null ? pt('patient.adherence.noplan', { done: a.done }) : pt('patient.adherence.none'),
    a.ratio !== null ? ` · ${pt('patient.adherence.since', { pct: formatPercent(a.ratio) })}` : '');
}

/** The plan editor: ordered items (exercise, side, sets, repetitions, goal, tolerance, hold, rest, trunk threshold), sessions per week. */
function prescriptionEditor(patientId, pres) {
  const card = h('section.card', { 'aria-labelledby': 'h-rx' }, h('h2', { id: 'h-rx' }, pt('plan.title')));
  if (pres instanceof Error) {
    card.append(ptErrorBox(pres));
    return card;
  }
  card.append(h('p.muted', pres && pres.createdAtMs
    ? `${pt('plan.since', { when: fmtMsDate(pres.createdAtMs) })}${pres.startDate ? ` ${pt('plan.start', { date: pres.startDate })}` : ''}. ${pt('plan.versions')}`
    : pt('plan.none')));
  const tbody = h('tbody');
  let n = 0;
  const rows = [];
  const lang = physicianLanguage();
  const num = (cls, value, label, min, max, step = 1) => h(`input.${cls}`, { type: 'number', min, max, step, value: value ?? '', 'aria-label': label });
  const addRow = (it) => {
    const k = n++;
    const item = (what) => pt('plan.item', { n: k + 1, what });
    const ex = h('select.rx-exercise', { 'aria-label': item(pt('plan.col.exercise')) }, catalogue().map((e) => h('option', { value: e.id, selected: e.id === it.exercise }, e.name[lang] || e.name.en)));
    const side = h('select.rx-side', { 'aria-label': item(pt('plan.col.side')) }, ['right', 'left'].map((v) => h('option', { value: v, selected: v === it.side }, ptSide(v))));
    const sets = num('rx-sets', it.sets, item(pt('plan.col.sets')), 1, 20);
    const reps = num('rx-reps', it.repetitions, item(pt('plan.label.reps')), 1, 100);
    const goal = num('rx-goal', it.goalDeg, item(pt('plan.label.goal')), 1, 360);
    const tol = num('rx-tol', it.toleranceDeg, item(pt('plan.label.tolerance')), 0, 90);
    const hold = num('rx-hold', it.holdS ?? '', item(pt('plan.label.hold')), 0, 120, 0.5);
    const rest = num('rx-rest', it.restS, item(pt('plan.label.rest')), 0, 600);
    const trunk = num('rx-trunk', it.trunkThresholdDeg ?? '', item(pt('plan.label.trunk')), 3, 45);
    trunk.placeholder = '10';
    ex.addEventListener('change', () => {
      const d = exerciseDef(ex.value);
      if (d) {
        goal.value = d.defaultGoalDeg ?? '';
        tol.value = d.defaultToleranceDeg ?? '';
      }
    });
    const row = { ex, side, sets, reps, goal, tol, hold, rest, trunk };
    const remove = h('button.link', { type: 'button', 'aria-label': pt('plan.remove.label', { n: k + 1 }), onclick: () => { rows.splice(rows.indexOf(row), 1); row.el.remove(); } }, pt('plan.remove'));
    row.el = h('tr', { 'data-item': k }, h('td', ex), h('td', side), h('td', sets), h('td', reps), h('td', goal), h('td', tol), h('td', hold), h('td', rest), h('td', trunk), h('td', remove));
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
      if (!rows.length) return fail(pt('plan.error.empty'));
      const out = [];
      for (const [i, r] of rows.entries()) {
        const v = (x) => Number(x.value);
        if (!(v(r.sets) >= 1 && v(r.reps) >= 1)) return fail(pt('plan.error.sets', { n: i + 1 }));
        if (!(v(r.goal) > 0)) return fail(pt('plan.error.goal', { n: i + 1 }));
        out.push({
          exercise: r.ex.value, side: r.side.value, sets: v(r.sets), repetitions: v(r.reps), goalDeg: v(r.goal),
          toleranceDeg: r.tol.value === '' ? 0 : v(r.tol), holdS: r.hold.value === '' ? null : v(r.hold), restS: r.rest.value === '' ? 0 : v(r.rest),
          trunkThresholdDeg: r.trunk.value === '' ? null : v(r.trunk),
        });
      }
      try {
        await api.putPrescription(patientId, { items: out, sessionsPerWeek: Number(perWeekIn.value), startDate: start.value || undefined });
        msg.textContent = pt('plan.saved');
        msg.className = 'ok';
        announce(pt('plan.saved'));
      } catch (e) {
        fail(ptError(e));
      }
    },
  },
  h('div.table-scroll', h('table.plan',
    h('thead', h('tr', ['plan.col.exercise', 'plan.col.side', 'plan.col.sets', 'plan.col.reps', 'plan.col.goal', 'plan.col.tolerance', 'plan.col.hold', 'plan.col.rest', 'plan.col.trunk'].map((c) => h('th', { scope: 'col' }, pt(c))), h('th', { scope: 'col' }, h('span.sr-only', pt('plan.col.action'))))),
    tbody)),
  h('div', h('button.secondary', { type: 'button', onclick: () => addRow(defaultItem()) }, pt('plan.addexercise'))),
  h('div.row', h('label', { for: 'rx-per-week' }, pt('plan.perweek')), perWeekIn, h('label', { for: 'rx-start' }, pt('plan.startdate')), start),
  h('p.muted', pt('plan.explain')),
  h('div', h('button', { type: 'submit' }, pt('plan.save'))), msg));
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
        // the patient's app opens this link (telearm-agent app --pair-link URL): the
        // address of this server, as the physician's browser reached it, and the code
        const server = location.origin;
        const link = pairingLink(server, p.code);
        out.replaceChildren(
          h('p', pt('pairing.code.intro')),
          h('p.code', { 'data-code': p.code }, p.code),
          p.expiresAt ? h('p.muted', pt('pairing.valid', { when: ptDateTime(p.expiresAt) })) : '',
          h('p', pt('pairing.link.intro')),
          h('p', h('a.pair-link', { href: link, 'data-pair-link': link }, link)),
          h('h3', pt('pairing.read.title')),
          h('ol.pair-steps',
            h('li', pt('pairing.read.install')),
            h('li', pt('pairing.read.open')),
            h('li', pt('pairing.read.address'), ' ', h('b.pair-server', { 'data-server': server }, server)),
            h('li', pt('pairing.read.code'), ' ', h('b', p.code)),
            h('li', pt('pairing.read.done'))));
      } catch (e) {
        out.replaceChildren(ptErrorBox(e));
      } finally {
        btn.disabled = false;
      }
    },
  }, pt('pairing.button'));
  return h('section.card', { 'aria-labelledby': 'h-pair' }, h('h2', { id: 'h-pair' }, pt('pairing.title')),
    h('p', pt('pairing.intro')), btn, out);
}

/** Patient-view links: make one for the patient, see and withdraw the earlier ones. */
function patientLinkCard(patientId) {
  const out = h('div.pv-new', { 'aria-live': 'polite' });
  const list = h('div.pv-list');
  const days = h('select', { id: 'pv-days' }, [7, 30, 90].map((d) => h('option', { value: d, selected: d === 30 }, pt('pvlink.days', { n: d }))));
  const stateText = (l) => (l.revokedAtMs ? pt('pvlink.state.withdrawn') : l.active ? pt('pvlink.state.active') : pt('pvlink.state.expired'));
  const refresh = async () => {
    try {
      const links = await api.listPatientLinks(patientId);
      if (!links.length) return list.replaceChildren(h('p.muted', pt('pvlink.none')));
      list.replaceChildren(h('div.table-scroll', h('table.pv-links',
        h('thead', h('tr', ['pvlink.col.made', 'pvlink.col.until', 'pvlink.col.opened', 'pvlink.col.state'].map((c) => h('th', { scope: 'col' }, pt(c))),
          h('th', { scope: 'col' }, h('span.sr-only', pt('pvlink.col.action'))))),
        h('tbody', links.map((l) => h('tr', { 'data-link': l.id, 'data-state': l.revokedAtMs ? 'withdrawn' : l.active ? 'active' : 'expired' },
          h('td', fmtMsDate(l.createdAtMs)), h('td', fmtMsDate(l.expiresAtMs)), h('td', fmtMsDate(l.lastUsedAtMs)),
          h('td', stateText(l)),
          h('td', l.active ? h('button', {
            type: 'button',
            'data-action': 'withdraw',
            'aria-label': pt('pvlink.withdraw.label', { when: fmtMsDate(l.createdAtMs) }),
            onclick: async (ev) => {
              ev.target.disabled = true;
              try {
                await api.revokePatientLink(patientId, l.id);
                announce(pt('pvlink.withdrawn'));
              } catch (e) {
                list.append(ptErrorBox(e));
              }
              refresh();
            },
          }, pt('pvlink.withdraw')) : '')))))));
    } catch (e) {
      list.replaceChildren(ptErrorBox(e));
    }
  };
  const btn = h('button', {
    type: 'button',
    'data-action': 'make-link',
    onclick: async () => {
      btn.disabled = true;
      try {
        const l = await api.createPatientLink(patientId, Number(days.value));
        const field = h('input.pv-url', { id: 'pv-url', type: 'text', readonly: true, value: l.url, 'aria-label': pt('pvlink.field') });
        const copy = h('button', {
          type: 'button',
          onclick: async () => {
            field.select();
            try {
              await navigator.clipboard.writeText(l.url);
              announce(pt('pvlink.copied'));
            } catch {
              announce(pt('pvlink.copyself'));
            }
          },
        }, pt('pvlink.copy'));
        out.replaceChildren(
          h('p', pt('pvlink.give')),
          h('div.row', field, copy),
          h('p.muted', pt('pvlink.valid', { when: fmtMsDate(l.expiresAtMs) })));
        refresh();
      } catch (e) {
        out.replaceChildren(ptErrorBox(e));
      } finally {
        btn.disabled = false;
      }
    },
  }, pt('pvlink.make'));
  refresh();
  return h('section.card', { 'aria-labelledby': 'h-pv' }, h('h2', { id: 'h-pv' }, pt('pvlink.title')),
    h('p', pt('pvlink.intro')),
    h('div.row', h('label', { for: 'pv-days' }, pt('pvlink.validfor')), days, btn), out, list);
}
