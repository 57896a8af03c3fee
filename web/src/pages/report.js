// Progress report designed for printing (browser print -> PDF): clinic, patient, per-joint
// summary table (numbers as text, so they are searchable in the PDF), trend charts and
// adherence. The screen shows a "Print" button; print CSS hides everything else.
import * as api from '../api.js';
import { h, fmtDate } from '../dom.js';
import { formatDeg, formatPercent } from '../joints.js';
import { valueChart } from '../charts.js';
import { exerciseName } from '../exercises.js';
import { patientHeader, signed, perWeek, goalShareText, shownExercises, outcomesCard } from './patient.js';

/** Weeks of adherence the report shows. */
export const REPORT_WEEKS = 8;

export async function reportPage(main, { id }) {
  const [p, progress, me] = await Promise.all([api.getPatient(id), api.getProgress(id), api.getClinic().catch(() => null), api.getExercises().catch(() => null)]);
  document.title = `Progress report: ${p.name}`;
  main.append(h('div.no-print', patientHeader(p, 'report'),
    h('p', h('button', { type: 'button', onclick: () => window.print() }, 'Print or save as PDF'))));
  const list = shownExercises(progress);
  const ts = list.flatMap((e) => e.sessions.map((x) => x.t));
  const period = ts.length
    ? `${fmtDate(new Date(Math.min(...ts) * 1000).toISOString())} to ${fmtDate(new Date(Math.max(...ts) * 1000).toISOString())}`
    : 'no completed session yet';
  const printed = fmtDate(new Date().toISOString());
  // the running header and footer of every printed page (CSS @page margin boxes read these)
  const pageSheet = runningHeads(`${p.name} · progress report`, `Printed ${printed}`);
  const charts = [];
  const sheet = h('article.report',
    h('header.report-head',
      h('p.clinic', me && me.name ? me.name : 'telearm · upper-limb telerehabilitation'),
      h('h1', `Progress report: ${p.name}`),
      h('p', `${p.birthYear ? `Born ${p.birthYear} · ` : ''}Period: ${period} · ${progress.sessionCount} completed sessions · Printed ${printed}`),
      p.diagnosis ? h('p', `Diagnosis: ${p.diagnosis}${p.icd10 ? ` (ICD-10 ${p.icd10})` : ''}${p.affectedSide ? ` · affected side ${p.affectedSide}` : ''}${p.dominantSide ? ` · dominant side ${p.dominantSide}` : ''}`) : '',
      progress.liveSession ? h('p', { 'data-live': 'yes' }, `A session started ${fmtDate(new Date(progress.liveSession.startedAtMs).toISOString())} was still being recorded when this report was made: it is not counted.`) : ''),
    h('section', h('h2', 'Summary per exercise'),
      h('p.muted', 'From completed sets of ended sessions. Value per session: the best set\'s peak (median amplitude of its repetitions in the exercise\'s direction).'),
      list.length ? h('div.table-scroll', h('table.report-table',
        h('thead', h('tr', ['Exercise', 'Sessions', 'First', 'Latest', 'Best', 'Change', 'Trend', 'Goal', 'Goal reached'].map((c) => h('th', { scope: 'col' }, c)))),
        h('tbody', list.map((e) => h('tr', { 'data-exercise': e.exercise },
          h('th', { scope: 'row' }, exerciseName(e.exercise)),
          h('td.num', String(e.sessions.length)),
          h('td.num', formatDeg(e.first)), h('td.num', h('b', formatDeg(e.latest))), h('td.num', formatDeg(e.best)),
          h('td.num', signed(e.change)), h('td.num', perWeek(e.slope)),
          h('td.num', e.goal === null ? '–' : `${formatDeg(e.goal)}${e.tolerance ? ` ±${formatDeg(e.tolerance)}` : ''}`),
          h('td', goalShareText(e)))))))
        : h('p', 'No completed sessions yet.')),
    h('section.report-charts', h('h2', 'Per exercise over time'), h('div.chart-grid.print-grid', ...list.filter((e) => e.sessions.length).map((e) => {
      const fig = h('figure.chart', { 'data-exercise': e.exercise }, h('figcaption', `${exerciseName(e.exercise)}: peak per session${e.goal !== null ? `, goal ${formatDeg(e.goal)} (dashed)` : ''}`));
      charts.push([fig, e]);
      return fig;
    }))),
    h('section.report-outcomes', outcomesCard(progress, charts, { width: 320 })),
    h('section', h('h2', `Adherence (last ${REPORT_WEEKS} weeks)`), adherenceBlock(progress.adherence)));
  main.append(sheet);
  for (const [fig, e] of charts.filter((c) => Array.isArray(c))) {
    fig.chart = valueChart(fig, { t: e.sessions.map((x) => x.t), series: [{ label: 'peak', values: e.sessions.map((x) => x.value), stroke: '#1d4ed8' }], goal: e.goal, tolerance: e.tolerance, width: 320 });
  }
  return () => {
    charts.forEach((c) => (Array.isArray(c) ? c[0].chart && c[0].chart.destroy() : c.destroy()));
    if (pageSheet) document.adoptedStyleSheets = document.adoptedStyleSheets.filter((x) => x !== pageSheet);
  };
}

/**
 * The patient's name, the date and the page number on every printed page: CSS @page
 * margin boxes (Chromium 131+) with the text as literal strings, in a constructed style
 * sheet (the Content-Security-Policy allows no inline <style>).
 */
function runningHeads(name, date) {
  try {
    const sheet = new CSSStyleSheet();
    const q = (x) => JSON.stringify(String(x));
    sheet.replaceSync(`@media print { @page {
      @top-left { content: ${q(name)}; font-size: 9pt; color: #52606d; }
      @top-right { content: ${q(date)}; font-size: 9pt; color: #52606d; }
      @bottom-right { content: "Page " counter(page) " of " counter(pages); font-size: 9pt; color: #52606d; } } }`);
    document.adoptedStyleSheets = [...document.adoptedStyleSheets, sheet];
    return sheet;
  } catch {
    return null; // older browsers: the report's own header still names the patient
  }
}

function adherenceBlock(a) {
  if (!a.weeks.length) return h('p', 'No prescription yet, so no adherence.');
  const weeks = a.weeks.slice(-REPORT_WEEKS);
  return h('div',
    h('p', 'This week: ', h('b', formatPercent(a.week)), a.prescribed ? ` (${a.done} of ${a.prescribed} prescribed sessions)` : '',
      a.ratio !== null ? ` · overall since the first prescription: ${formatPercent(a.ratio)}` : ''),
    h('table.report-table.adherence',
      h('thead', h('tr', h('th', { scope: 'col' }, 'Week starting'), h('th', { scope: 'col' }, 'Sessions done'), h('th', { scope: 'col' }, 'Prescribed'))),
      h('tbody', weeks.map((w) => h('tr', h('td', fmtDate(`${w.start}T00:00:00Z`)), h('td.num', String(w.done)), h('td.num', String(w.prescribed)))))));
}
