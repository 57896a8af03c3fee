import * as api from '../api.js';
import { h, errorBox, fmtDateTime, announce } from '../dom.js';
import { JOINTS, formatDeg, formatPercent, jointLabel } from '../joints.js';
import { progressChart } from '../charts.js';

/** Joints whose best ROM stays below this (and have no target) get no chart of their own. */
const MIN_SHOWN_ROM_DEG = 10;

export function patientHeader(p, active) {
  const id = encodeURIComponent(p.id);
  const tab = (href, label, key) => h('a', { href, 'aria-current': active === key ? 'page' : false }, label);
  return h('header.patient-head',
    h('h1', p.name),
    h('p.muted', p.birthYear ? `Born ${p.birthYear}` : ''),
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
  const [progress, sessions, prescription] = await Promise.all([
    api.getProgress(id).catch((e) => e),
    api.listSessions(id).catch((e) => e),
    api.getPrescription(id).catch((e) => e),
  ]);

  // progress charts
  const prog = h('section.card', { 'aria-labelledby': 'h-progress' }, h('h2', { id: 'h-progress' }, 'Progress per joint'));
  main.append(prog);
  if (progress instanceof Error) prog.append(errorBox(progress));
  else {
    prog.append(adherenceLine(progress.adherence));
    prog.append(h('p.muted', 'Per session: the highest (solid) and lowest (dashed) angle reached; the range of motion (ROM) is the gap. Orange band: target; green band: normal range.'));
    const grid = h('div.chart-grid');
    prog.append(grid);
    // joints with a target, or that moved at least 10 deg in some session; the rest in one line
    const moved = (j) => j.target || (j.best !== null && j.best >= MIN_SHOWN_ROM_DEG);
    const shown = progress.joints.filter(moved);
    const still = progress.joints.filter((j) => j.t.length && !moved(j));
    if (!progress.joints.some((j) => j.t.length)) grid.append(h('p', 'No sessions recorded yet.'));
    if (still.length) prog.append(h('p.muted', `Hardly moved (ROM below ${MIN_SHOWN_ROM_DEG}° in every session): ${still.map((j) => jointLabel(j.key).toLowerCase()).join(', ')}.`));
    for (const j of shown) {
      const box = h('figure.chart', { 'data-joint': j.key });
      box.append(h('figcaption',
        h('b', jointLabel(j.key)), ' · ROM latest ', h('span.latest', { 'data-deg': j.latest ?? '' }, formatDeg(j.latest)),
        j.first !== null && j.t.length > 1 ? ` (first ${formatDeg(j.first)}, best ${formatDeg(j.best)})` : '',
        j.target ? ` · target ${formatDeg(j.target[0])} to ${formatDeg(j.target[1])}${j.targetReached ? ' ✓' : ''}` : '',
        j.slope !== null ? ` · trend ${j.slope >= 0 ? '+' : '−'}${Math.abs(j.slope).toFixed(1)}°/week` : ''));
      grid.append(box);
      charts.push(progressChart(box, { t: j.t, min: j.min, max: j.max, target: j.target, normal: j.normal }));
    }
  }

  // sessions
  const sess = h('section.card', { 'aria-labelledby': 'h-sessions' }, h('h2', { id: 'h-sessions' }, 'Sessions'));
  main.append(sess);
  if (sessions instanceof Error) sess.append(errorBox(sessions));
  else if (!sessions.length) sess.append(h('p', 'No sessions yet.'));
  else {
    // ROM per session from the progress trend points (one request for all sessions)
    const romOf = {};
    if (!(progress instanceof Error)) {
      for (const j of progress.joints) j.sessionIds.forEach((sid, i) => { (romOf[sid] ||= []).push([j.key, j.range[i], j.reps[i], j.quality[i]]); });
    }
    const ex = (sid) => (romOf[sid] || []);
    sess.append(h('table.sessions',
      h('thead', h('tr', ['Started', 'Duration', 'Exercise', 'Arm', 'Repetitions', 'ROM (exercise joint)', 'Quality'].map((c) => h('th', { scope: 'col' }, c)))),
      h('tbody', sessions.map((s) => {
        const rows = ex(s.id);
        const main = rows.find((r) => r[0] === s.exercise) || rows.slice().sort((a, b) => b[1] - a[1])[0];
        return h('tr', { 'data-session': s.id },
          h('td', h('a', { href: `#/sessions/${encodeURIComponent(s.id)}` }, fmtDateTime(s.startedAt))),
          h('td.num', s.live ? 'live' : s.durationS !== null ? `${Math.max(1, Math.round(s.durationS / 60))} min` : '–'),
          h('td', jointLabel(s.exercise)),
          h('td', s.side),
          h('td.num', main ? String(main[2]) : '–'),
          h('td.num', main ? `${formatDeg(main[1])} ${jointLabel(main[0]).toLowerCase()}` : '–'),
          h('td', main ? main[3] : '–'));
      }))));
  }

  main.append(prescriptionEditor(id, prescription));
  main.append(pairingCard(id));
  main.append(patientLinkCard(id));
  return () => charts.forEach((c) => c.destroy());
}

function adherenceLine(a) {
  return h('p.adherence', 'Adherence this week: ', h('b', { 'data-adherence': a.week ?? '' }, formatPercent(a.week)),
    a.prescribed ? ` (${a.done} of ${a.prescribed} prescribed sessions)` : a.done !== null ? ` (${a.done} sessions, none prescribed)` : ' (no prescription yet)',
    a.ratio !== null ? ` · since the first prescription: ${formatPercent(a.ratio)}` : '');
}

function prescriptionEditor(patientId, pres) {
  const card = h('section.card', { 'aria-labelledby': 'h-rx' }, h('h2', { id: 'h-rx' }, 'Prescription'));
  if (pres instanceof Error) {
    card.append(errorBox(pres));
    return card;
  }
  const cur = pres || { exercises: [], targets: {}, targetRepetitions: 10, sessionsPerWeek: 5 };
  card.append(h('p.muted', pres && pres.createdAtMs ? `In force since ${fmtDateTime(new Date(pres.createdAtMs).toISOString())}. Saving writes a new prescription from now on.` : 'No prescription yet.'));
  const num = (id, value, label) => h('input', { type: 'number', id, min: -180, max: 180, step: 1, value: value ?? '', 'aria-label': label });
  const rows = JOINTS.map((j) => {
    const t = cur.targets[j.key];
    const on = h('input', { type: 'checkbox', id: `rx-on-${j.key}`, checked: cur.exercises.includes(j.key) });
    const min = num(`rx-min-${j.key}`, t ? t.min : '', `${j.label} target from (degrees)`);
    const max = num(`rx-max-${j.key}`, t ? t.max : '', `${j.label} target to (degrees)`);
    return { j, on, min, max, el: h('tr', h('td', h('label.inline', { for: `rx-on-${j.key}` }, on, ' ', j.label)), h('td', min), h('td', max)) };
  });
  const reps = h('input', { type: 'number', id: 'rx-reps', min: 1, max: 500, step: 1, value: cur.targetRepetitions ?? 10 });
  const perWeek = h('input', { type: 'number', id: 'rx-per-week', min: 1, max: 21, step: 1, value: cur.sessionsPerWeek ?? 5 });
  const msg = h('p', { role: 'status' });
  const fail = (text) => {
    msg.textContent = text;
    msg.className = 'error';
  };
  card.append(h('form.rx', {
    onsubmit: async (ev) => {
      ev.preventDefault();
      const exercises = rows.filter((r) => r.on.checked).map((r) => r.j.key);
      const targets = {};
      for (const r of rows) {
        if (r.min.value === '' && r.max.value === '') {
          if (r.on.checked) return fail(`Give ${r.j.label} a target range in degrees.`);
          continue;
        }
        const lo = Number(r.min.value), hi = Number(r.max.value);
        if (r.min.value === '' || r.max.value === '' || !(lo < hi)) return fail(`${r.j.label}: the target needs a "from" lower than its "to".`);
        targets[r.j.key] = { min: lo, max: hi };
      }
      if (!exercises.length) return fail('Tick at least one exercise.');
      try {
        await api.putPrescription(patientId, {
          exercises, targets, targetRepetitions: Number(reps.value), sessionsPerWeek: Number(perWeek.value),
        });
        msg.textContent = 'Prescription saved.';
        msg.className = 'ok';
        announce('Prescription saved');
      } catch (e) {
        fail(e.message);
      }
    },
  },
  h('table', h('thead', h('tr', h('th', { scope: 'col' }, 'Exercise (joint)'), h('th', { scope: 'col' }, 'Target from (deg)'), h('th', { scope: 'col' }, 'Target to (deg)'))),
    h('tbody', rows.map((r) => r.el))),
  h('div.row', h('label', { for: 'rx-reps' }, 'Repetitions per session'), reps,
    h('label', { for: 'rx-per-week' }, 'Sessions per week'), perWeek),
  h('div', h('button', { type: 'submit' }, 'Save prescription')), msg));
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
      list.replaceChildren(h('table.pv-links',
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
          }, 'Withdraw') : ''))))));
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
