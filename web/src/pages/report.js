// Progress report designed for printing (browser print -> PDF): clinic, patient, per-joint
// summary table (numbers as text, so they are searchable in the PDF), trend charts and
// adherence. The screen shows a "Print" button; print CSS hides everything else.
import * as api from '../api.js';
import { h, fmtDate } from '../dom.js';
import { formatDeg, formatPercent, jointLabel } from '../joints.js';
import { progressChart } from '../charts.js';
import { patientHeader } from './patient.js';

/** Per-joint summary rows from normalised progress: first, latest, best, change, target. */
export function summarise(joints) {
  return joints
    .map((j) => {
      const vals = j.rom.map((v, i) => [j.t[i], v]).filter(([, v]) => Number.isFinite(v));
      if (!vals.length) return null;
      const first = vals[0][1], latest = vals.at(-1)[1];
      return {
        key: j.key, first, latest, best: Math.max(...vals.map(([, v]) => v)), change: latest - first,
        target: j.target, sessions: vals.length, from: vals[0][0], to: vals.at(-1)[0],
        reached: j.target !== null && latest >= j.target,
      };
    })
    .filter(Boolean);
}

export async function reportPage(main, { id }) {
  const [p, progress, me] = await Promise.all([api.getPatient(id), api.getProgress(id), api.getClinic().catch(() => null)]);
  document.title = `Progress report: ${p.name}`;
  main.append(h('div.no-print', patientHeader(p, 'report'),
    h('p', h('button', { type: 'button', onclick: () => window.print() }, 'Print or save as PDF'))));
  const rows = summarise(progress.joints);
  const period = rows.length
    ? `${fmtDate(new Date(Math.min(...rows.map((r) => r.from)) * 1000).toISOString())} to ${fmtDate(new Date(Math.max(...rows.map((r) => r.to)) * 1000).toISOString())}`
    : 'no sessions yet';
  const charts = [];
  const sheet = h('article.report',
    h('header.report-head',
      h('p.clinic', me && me.name ? me.name : 'telearm'),
      h('h1', `Progress report: ${p.name}`),
      h('p', `Arm: ${p.side} · Period: ${period} · Printed ${fmtDate(new Date().toISOString())}`)),
    h('section', h('h2', 'Summary per joint'),
      rows.length ? h('table.report-table',
        h('thead', h('tr', ['Joint', 'First ROM', 'Latest ROM', 'Best ROM', 'Change', 'Target', 'Sessions'].map((c) => h('th', { scope: 'col' }, c)))),
        h('tbody', rows.map((r) => h('tr', { 'data-joint': r.key },
          h('th', { scope: 'row' }, jointLabel(r.key)),
          h('td.num', formatDeg(r.first)), h('td.num', h('b', formatDeg(r.latest))), h('td.num', formatDeg(r.best)),
          h('td.num', (r.change > 0 ? '+' : '') + formatDeg(r.change)),
          h('td.num', r.target !== null ? formatDeg(r.target) + (r.reached ? ' (reached)' : '') : '–'),
          h('td.num', String(r.sessions))))))
        : h('p', 'No sessions recorded yet.')),
    h('section', h('h2', 'Adherence'), adherenceBlock(progress.adherence)),
    h('section.report-charts', h('h2', 'Trends'), h('div.chart-grid.print-grid', ...progress.joints
      .filter((j) => j.rom.some(Number.isFinite))
      .map((j) => {
        const fig = h('figure.chart', h('figcaption', jointLabel(j.key)));
        charts.push([fig, j]);
        return fig;
      }))));
  main.append(sheet);
  for (const [fig, j] of charts) {
    fig.chart = progressChart(fig, { t: j.t, rom: j.rom, target: j.target, normal: j.normal, title: '', width: 330 });
  }
  return () => charts.forEach(([fig]) => fig.chart && fig.chart.destroy());
}

function adherenceBlock(a) {
  if (!a) return h('p', 'No adherence data.');
  const weeks = a.weeks || [];
  return h('div',
    h('p', 'This week: ', h('b', formatPercent(a.week)),
      a.sessionsThisWeek !== null ? ` (${a.sessionsThisWeek} of ${a.plannedPerWeek ?? '?'} planned sessions)` : ''),
    weeks.length ? h('table.report-table',
      h('thead', h('tr', h('th', { scope: 'col' }, 'Week starting'), h('th', { scope: 'col' }, 'Sessions'), h('th', { scope: 'col' }, 'Adherence'))),
      h('tbody', weeks.map((w) => h('tr', h('td', fmtDate(w.start)), h('td.num', String(w.sessions)), h('td.num', formatPercent(w.adherence))))))
      : '');
}
