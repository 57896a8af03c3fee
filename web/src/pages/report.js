// Progress report designed for printing (browser print -> PDF): clinic, patient, per-joint
// summary table (numbers as text, so they are searchable in the PDF), trend charts and
// adherence. The screen shows a "Print" button; print CSS hides everything else.
import * as api from '../api.js';
import { h, fmtDate } from '../dom.js';
import { formatDeg, formatPercent, jointLabel } from '../joints.js';
import { progressChart } from '../charts.js';
import { patientHeader } from './patient.js';

export async function reportPage(main, { id }) {
  const [p, progress, me] = await Promise.all([api.getPatient(id), api.getProgress(id), api.getClinic().catch(() => null)]);
  document.title = `Progress report: ${p.name}`;
  main.append(h('div.no-print', patientHeader(p, 'report'),
    h('p', h('button', { type: 'button', onclick: () => window.print() }, 'Print or save as PDF'))));
  const rows = progress.joints.filter((j) => j.latest !== null);
  const ts = progress.joints.flatMap((j) => j.t);
  const period = ts.length
    ? `${fmtDate(new Date(Math.min(...ts) * 1000).toISOString())} to ${fmtDate(new Date(Math.max(...ts) * 1000).toISOString())}`
    : 'no sessions yet';
  const charts = [];
  const sheet = h('article.report',
    h('header.report-head',
      h('p.clinic', me && me.name ? me.name : 'telearm · upper-limb telerehabilitation'),
      h('h1', `Progress report: ${p.name}`),
      h('p', `${p.birthYear ? `Born ${p.birthYear} · ` : ''}Period: ${period} · ${progress.sessionCount} sessions · Printed ${fmtDate(new Date().toISOString())}`)),
    h('section', h('h2', 'Summary per joint'),
      rows.length ? h('table.report-table',
        h('thead', h('tr', ['Joint', 'First ROM', 'Latest ROM', 'Best ROM', 'Change', 'Trend', 'Latest range', 'Target', 'Normal'].map((c) => h('th', { scope: 'col' }, c)))),
        h('tbody', rows.map((r) => {
          const li = r.countedIndex.at(-1);
          return h('tr', { 'data-joint': r.key },
            h('th', { scope: 'row' }, jointLabel(r.key)),
            h('td.num', formatDeg(r.first)), h('td.num', h('b', formatDeg(r.latest))), h('td.num', formatDeg(r.best)),
            h('td.num', r.change === null ? '–' : (r.change > 0 ? '+' : '') + formatDeg(r.change)),
            h('td.num', r.slope === null ? '–' : `${r.slope >= 0 ? '+' : '−'}${Math.abs(r.slope).toFixed(1)}°/wk`),
            h('td.num', li === undefined ? '–' : `${formatDeg(r.min[li])} to ${formatDeg(r.max[li])}`),
            h('td.num', r.target ? `${formatDeg(r.target[0])} to ${formatDeg(r.target[1])}${r.targetReached ? ' (reached)' : ''}` : '–'),
            h('td.num', r.normal ? `${formatDeg(r.normal[0])} to ${formatDeg(r.normal[1])}` : '–'));
        })))
        : h('p', 'No sessions recorded yet.')),
    h('section', h('h2', 'Adherence'), adherenceBlock(progress.adherence)),
    h('section.report-charts', h('h2', 'Trends'), h('p.muted', 'Per session: highest (solid) and lowest (dashed) angle; orange band target, green band normal range (AAOS).'), h('div.chart-grid.print-grid', ...progress.joints
      .filter((j) => j.t.length)
      .map((j) => {
        const fig = h('figure.chart', h('figcaption', jointLabel(j.key)));
        charts.push([fig, j]);
        return fig;
      }))));
  main.append(sheet);
  for (const [fig, j] of charts) {
    fig.chart = progressChart(fig, { t: j.t, min: j.min, max: j.max, target: j.target, normal: j.normal, width: 330 });
  }
  return () => charts.forEach(([fig]) => fig.chart && fig.chart.destroy());
}

function adherenceBlock(a) {
  if (!a.weeks.length) return h('p', 'No prescription yet, so no adherence.');
  return h('div',
    h('p', 'This week: ', h('b', formatPercent(a.week)), a.prescribed ? ` (${a.done} of ${a.prescribed} prescribed sessions)` : '',
      a.ratio !== null ? ` · overall since the first prescription: ${formatPercent(a.ratio)}` : ''),
    h('table.report-table',
      h('thead', h('tr', h('th', { scope: 'col' }, 'Week starting'), h('th', { scope: 'col' }, 'Sessions done'), h('th', { scope: 'col' }, 'Prescribed'))),
      h('tbody', a.weeks.map((w) => h('tr', h('td', fmtDate(`${w.start}T00:00:00Z`)), h('td.num', String(w.done)), h('td.num', String(w.prescribed)))))));
}
