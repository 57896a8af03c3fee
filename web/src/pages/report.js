// Progress report designed for printing (browser print -> PDF): clinic, patient, per-joint
// summary table (numbers as text, so they are searchable in the PDF), trend charts and
// adherence. The screen shows a "Print" button; print CSS hides everything else.
import * as api from '../api.js';
import { h } from '../dom.js';
import { formatDeg, formatPercent } from '../joints.js';
import { valueChart } from '../charts.js';
import { exerciseName } from '../exercises.js';
import { patientHeader, signed, perWeek, goalShareText, shownExercises, outcomesCard, qualityFigure } from './patient.js';
import { pt, ptDate as fmtDate, ptSide, physicianLanguage } from '../i18n.js';

/** Weeks of adherence the report shows. */
export const REPORT_WEEKS = 8;

export async function reportPage(main, { id }) {
  const [p, progress, me] = await Promise.all([api.getPatient(id), api.getProgress(id), api.getClinic().catch(() => null), api.getExercises().catch(() => null)]);
  const exName = (id) => exerciseName(id, physicianLanguage());
  document.title = pt('report.doctitle', { name: p.name });
  main.append(h('div.no-print', patientHeader(p, 'report'),
    h('p', h('button', { type: 'button', onclick: () => window.print() }, pt('report.print')))));
  const list = shownExercises(progress);
  const ts = list.flatMap((e) => e.sessions.map((x) => x.t));
  const period = ts.length
    ? pt('report.period.range', { from: fmtDate(new Date(Math.min(...ts) * 1000).toISOString()), to: fmtDate(new Date(Math.max(...ts) * 1000).toISOString()) })
    : pt('report.period.none');
  const printed = fmtDate(new Date().toISOString());
  // the running header and footer of every printed page (CSS @page margin boxes read these)
  const pageSheet = runningHeads(pt('report.head', { name: p.name }), pt('report.printed', { date: printed }), pt('report.page'), pt('report.of'));
  const charts = [];
  const qualityDraws = [];
  const sheet = h('article.report',
    h('header.report-head',
      h('p.clinic', me && me.name ? me.name : pt('report.clinic')),
      h('h1', pt('report.title', { name: p.name })),
      h('p', [p.birthYear ? pt('patient.born', { year: p.birthYear }) : '', pt('report.period', { period }), pt('report.sessions', { n: progress.sessionCount }), pt('report.printed', { date: printed })].filter(Boolean).join(' · ')),
      p.diagnosis ? h('p', [`${pt('report.diagnosis', { diagnosis: p.diagnosis })}${p.icd10 ? ` (${pt('report.icd10', { code: p.icd10 })})` : ''}`,
        p.affectedSide ? pt('patient.affected', { side: ptSide(p.affectedSide) }) : '', p.dominantSide ? pt('report.dominant', { side: ptSide(p.dominantSide) }) : ''].filter(Boolean).join(' · ')) : '',
      progress.liveSession ? h('p', { 'data-live': 'yes' }, pt('report.live', { when: fmtDate(new Date(progress.liveSession.startedAtMs).toISOString()) })) : ''),
    h('section', h('h2', pt('report.summary')),
      h('p.muted', pt('report.summary.explain')),
      list.length ? h('div.table-scroll', h('table.report-table',
        h('thead', h('tr', ['patient.col.exercise', 'patient.col.sessions', 'patient.col.first', 'patient.col.latest', 'patient.col.best', 'patient.col.change', 'patient.col.trend', 'patient.col.goal', 'report.col.reached'].map((c) => h('th', { scope: 'col' }, pt(c))))),
        h('tbody', list.map((e) => h('tr', { 'data-exercise': e.exercise },
          h('th', { scope: 'row' }, exName(e.exercise)),
          h('td.num', String(e.sessions.length)),
          h('td.num', formatDeg(e.first)), h('td.num', h('b', formatDeg(e.latest))), h('td.num', formatDeg(e.best)),
          h('td.num', signed(e.change)), h('td.num', perWeek(e.slope)),
          h('td.num', e.goal === null ? '–' : `${formatDeg(e.goal)}${e.tolerance ? ` ±${formatDeg(e.tolerance)}` : ''}`),
          h('td', goalShareText(e)))))))
        : h('p', pt('report.none'))),
    h('section.report-charts', h('h2', pt('report.charts')), h('div.chart-grid.print-grid', ...list.filter((e) => e.sessions.length).map((e) => {
      const fig = h('figure.chart', { 'data-exercise': e.exercise }, h('figcaption', e.goal !== null
        ? pt('report.chart.goal', { name: exName(e.exercise), goal: formatDeg(e.goal) }) : pt('report.chart', { name: exName(e.exercise) })));
      charts.push([fig, e]);
      return fig;
    }))),
    h('section.report-quality', h('h2', pt('quality.title')), h('p.muted', pt('quality.explain')), h('div.chart-grid.print-grid', ...list.map((e) => {
      const q = qualityFigure(e);
      if (!q) return '';
      qualityDraws.push(q[1]);
      return q[0];
    }))),
    h('section.report-outcomes', outcomesCard(progress, charts, { width: 320 })),
    h('section', h('h2', pt('report.adherence', { n: REPORT_WEEKS })), adherenceBlock(progress.adherence)));
  main.append(sheet);
  for (const draw of qualityDraws) charts.push(...draw(320));
  for (const [fig, e] of charts.filter((c) => Array.isArray(c))) {
    fig.chart = valueChart(fig, { t: e.sessions.map((x) => x.t), series: [{ label: pt('patient.chart.peak'), values: e.sessions.map((x) => x.value), stroke: '#1d4ed8' }], goal: e.goal, tolerance: e.tolerance, width: 320, yLabel: pt('patient.chart.deg') });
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
function runningHeads(name, date, page, of) {
  try {
    const sheet = new CSSStyleSheet();
    const q = (x) => JSON.stringify(String(x));
    sheet.replaceSync(`@media print { @page {
      @top-left { content: ${q(name)}; font-size: 9pt; color: #52606d; }
      @top-right { content: ${q(date)}; font-size: 9pt; color: #52606d; }
      @bottom-right { content: ${q(`${page} `)} counter(page) ${q(` ${of} `)} counter(pages); font-size: 9pt; color: #52606d; } } }`);
    document.adoptedStyleSheets = [...document.adoptedStyleSheets, sheet];
    return sheet;
  } catch {
    return null; // older browsers: the report's own header still names the patient
  }
}

function adherenceBlock(a) {
  if (!a.weeks.length) return h('p', pt('report.adherence.none'));
  const weeks = a.weeks.slice(-REPORT_WEEKS);
  return h('div',
    h('p', pt('report.adherence.week'), ' ', h('b', formatPercent(a.week)), a.prescribed ? ` ${pt('patient.adherence.of', { done: a.done, of: a.prescribed })}` : '',
      a.ratio !== null ? ` · ${pt('report.adherence.overall', { pct: formatPercent(a.ratio) })}` : ''),
    h('table.report-table.adherence',
      h('thead', h('tr', h('th', { scope: 'col' }, pt('report.col.week')), h('th', { scope: 'col' }, pt('report.col.done')), h('th', { scope: 'col' }, pt('report.col.prescribed')))),
      h('tbody', weeks.map((w) => h('tr', h('td', fmtDate(`${w.start}T00:00:00Z`)), h('td.num', String(w.done)), h('td.num', String(w.prescribed)))))));
}
