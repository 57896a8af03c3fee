import * as api from '../api.js';
import { h } from '../dom.js';
import { JOINTS, formatDeg } from '../joints.js';
import { sessionChart } from '../charts.js';
import { ArmView } from '../arm3d.js';
import { segmentsFromAngles } from '../fk.js';
import { indexAt, fieldMarks } from '../timeline.js';
import * as api2 from '../api.js';
import { exerciseName } from '../exercises.js';
import { pt, ptErrorBox, ptDateTime as fmtDateTime, ptJoint, ptSide, physicianLanguage } from '../i18n.js';

const exName = (id) => exerciseName(id, physicianLanguage());

/** The session's name from its sets' exercises, in order, each once ("Shoulder flexion, elbow flexion"). */
export function sessionTitle(sets) {
  const names = [...new Set(sets.map((x) => x.exercise))].map((e) => exName(e));
  if (!names.length) return pt('session.noexercise');
  return names.map((n, i) => (i ? n.toLowerCase() : n)).join(', ');
}

/** "set 2 of 3" / "set 2" from a set's plan. */
function setLabel(x, ordinal) {
  if (x.setNumber && x.plannedSets) return pt('session.set.of', { n: x.setNumber, of: x.plannedSets });
  return pt('session.set', { n: x.setNumber || ordinal });
}

const QUALITY = { good: 'session.quality.good', fair: 'session.quality.fair', poor: 'session.quality.poor' };
const SOURCE = { marked: 'session.source.marked', migrated: 'session.source.migrated' };

const FIELD_KIND = { rejected: 'session.field.rejected', bent: 'session.field.bent' };
/** Why a session has no spans when the agent could not have reported any (FieldMeasured). */
const FIELD_NOT_MEASURED = {
  no_magnetometer: 'session.field.no_magnetometer', older_agent: 'session.field.older_agent', unknown: 'session.field.unknown',
};
const FIELD_MARK = { rejected: 'session.field.mark.rejected', bent: 'session.field.mark.bent' };
const SEGMENT = {
  thorax: 'session.field.segment.thorax', upper_arm: 'session.field.segment.upper_arm',
  forearm: 'session.field.segment.forearm', hand: 'session.field.segment.hand',
};

/** Where and when the magnetic field was not trusted, and which angles that touched (server/src/rom/field.rs). */
export function fieldSection(field) {
  const spans = (field && field.spans) || [];
  return h('section.card', { 'aria-labelledby': 'h-field' }, h('h2', { id: 'h-field' }, pt('session.field.title')),
    h('p.muted', pt('session.field.explain')),
    spans.length ? h('div.table-scroll', h('table.field',
      h('thead', h('tr', ['session.field.col.sensor', 'session.field.col.what', 'session.field.col.time', 'session.field.col.sigma', 'session.field.col.correction', 'session.field.col.angles'].map((c) => h('th', { scope: 'col' }, pt(c))))),
      h('tbody', spans.map((x) => h('tr', { 'data-segment': x.segment, 'data-kind': x.kind },
        h('th', { scope: 'row' }, SEGMENT[x.segment] ? pt(SEGMENT[x.segment]) : x.segment),
        h('td', FIELD_KIND[x.kind] ? pt(FIELD_KIND[x.kind]) : x.kind),
        h('td.num', `${Math.round(x.startS)}–${Math.round(x.endS)} s`),
        h(x.sigmaDeg > 5 ? 'td.num.q-fair' : 'td.num', `±${formatDeg(x.sigmaDeg, 1)}`),
        h('td.num', x.correctionDeg === null ? '–' : formatDeg(x.correctionDeg)),
        h('td', x.joints.map((j) => ptJoint(j)).join(', ')))))))
      : FIELD_NOT_MEASURED[field && field.measured]
        ? h('p', { 'data-field': field.measured }, pt(FIELD_NOT_MEASURED[field.measured]))
        : h('p', { 'data-field': 'none' }, pt('session.field.none')));
}

export async function sessionPage(main, { id }) {
  const [s] = await Promise.all([api.getSession(id), api2.getExercises().catch(() => null)]);
  document.title = pt('session.doctitle', { when: fmtDateTime(s.startedAt) });
  main.append(h('p', h('a', { href: `#/patients/${encodeURIComponent(s.patientId)}` }, pt('session.back'))));
  main.append(h('h1', pt('session.title', { name: sessionTitle(s.sets), when: fmtDateTime(s.startedAt) })));
  main.append(h('p.muted', [s.live ? pt('session.live') : pt('session.seconds', { n: Math.round(s.durationS) }), pt('session.samples', { n: s.sampleCount }),
    s.sets.length === 1 ? pt('session.sets.one') : pt('session.sets', { n: s.sets.length }), pt('session.arm', { side: ptSide(s.side) }), pt('session.quality')].join(' · '), ' ',
  h('b', { class: `q-${s.quality.flag}`, 'data-quality': s.quality.flag }, QUALITY[s.quality.flag] ? pt(QUALITY[s.quality.flag]) : s.quality.flag), s.quality.reasons.length ? ` (${s.quality.reasons.join('; ')})` : ''));

  main.append(h('div.exports', { role: 'group', 'aria-label': pt('session.export') },
    h('a.button', { href: api.sessionExportUrl(s.id, 'stream'), download: '' }, pt('session.export.samples')),
    h('a.button', { href: api.sessionExportUrl(s.id, 'rom'), download: '' }, pt('session.export.rom'))));
  // the sets: what was done, counted and reached
  const ordinals = {};
  main.append(h('section.card', { 'aria-labelledby': 'h-sets' }, h('h2', { id: 'h-sets' }, pt('session.sets.title')),
    s.sets.length ? h('div.table-scroll', h('table.sets',
      h('thead', h('tr', ['session.col.exercise', 'session.col.set', 'session.col.time', 'session.col.reps', 'session.col.peak', 'session.col.goal', 'session.col.reached', 'session.col.source'].map((c) => h('th', { scope: 'col' }, pt(c))))),
      h('tbody', s.sets.map((x) => {
        ordinals[x.exercise] = (ordinals[x.exercise] || 0) + 1;
        return h('tr', { 'data-set': x.index, 'data-exercise': x.exercise, 'data-completed': x.completed ? 'yes' : 'no' },
          h('th', { scope: 'row' }, exName(x.exercise), ` (${ptSide(x.side)})`),
          h('td', setLabel(x, ordinals[x.exercise])),
          h('td.num', `${Math.round(x.startS)}–${x.endS === null ? '…' : Math.round(x.endS)} s`),
          h('td.num', h('b', { 'data-reps': x.repetitions }, String(x.repetitions)), x.plannedRepetitions ? ` ${pt('session.reps.of', { n: x.plannedRepetitions })}` : ''),
          h('td.num', formatDeg(x.peakDeg)),
          h('td.num', x.goal ? `${formatDeg(x.goal.goalDeg)} ±${formatDeg(x.goal.toleranceDeg)}` : '–'),
          h('td', !x.completed ? h('span.muted', pt('session.notcompleted')) : !x.goal ? '–' : x.goal.reached ? h('span.ok', pt('session.reached')) : h('span', pt('session.notreached'))),
          h('td', pt(SOURCE[x.source] || 'session.source.server')));
      }))))
      : h('p', pt('session.nosets'))));

  main.append(fieldSection(s.field));

  main.append(h('section.card', { 'aria-labelledby': 'h-rom' }, h('h2', { id: 'h-rom' }, pt('session.rom.title')),
    h('p.muted', pt('session.rom.explain')),
    h('div.table-scroll', h('table.rom',
      h('thead', h('tr', ['session.col.joint', 'session.col.min', 'session.col.max', 'session.col.rom', 'session.col.reps'].map((c) => h('th', { scope: 'col' }, pt(c))))),
      h('tbody', JOINTS.filter((j) => s.rom[j.key]).map((j) => {
        const r = s.rom[j.key];
        return h('tr', { 'data-joint': j.key }, h('th', { scope: 'row' }, ptJoint(j.key)),
          h('td.num', `${formatDeg(r.min)} (${formatDeg(r.rawMin)})`), h('td.num', `${formatDeg(r.max)} (${formatDeg(r.rawMax)})`),
          h('td.num', h('b', { 'data-deg': r.range }, formatDeg(r.range))), h('td.num', String(r.reps)));
      }))))));

  let samples;
  try {
    samples = await api.getSessionSamples(id);
  } catch (e) {
    main.append(ptErrorBox(e));
    return;
  }

  const chartBox = h('div.session-chart');
  const stage = h('div.arm-stage.replay');
  const scrub = h('input', { type: 'range', id: 'scrub', min: 0, max: Math.max(0, samples.t.length - 1), step: 1, value: 0 });
  const timeEl = h('output', { for: 'scrub' }, '0.0 s');
  const playBtn = h('button', { type: 'button' }, pt('session.play'));
  const readout = h('p.replay-angles');
  main.append(h('section.card', { 'aria-labelledby': 'h-curves' }, h('h2', { id: 'h-curves' }, pt('session.curves.title')),
    h('p.muted', pt('session.curves.explain')), chartBox));
  main.append(h('section.card', { 'aria-labelledby': 'h-replay' }, h('h2', { id: 'h-replay' }, pt('session.replay.title')), stage,
    h('div.scrubber', playBtn, h('label', { for: 'scrub' }, pt('session.replay.time'), ' '), scrub, timeEl), readout));

  const t0 = samples.t.length ? samples.t[0] : 0;
  const rel = Array.from(samples.t, (t) => t - t0);
  // the sets' spans and repetitions (session clock, like samples.t), shifted like the curves
  const repTimes = s.sets.flatMap((x) => x.repList.map((r) => r.peakS - t0));
  const lastT = rel.length ? rel[rel.length - 1] : 0;
  const ord = {};
  const spans = s.sets.map((x) => {
    ord[x.exercise] = (ord[x.exercise] || 0) + 1;
    return { start: x.startS - t0, end: x.endS === null ? lastT : x.endS - t0, label: `${exName(x.exercise)} ${setLabel(x, ord[x.exercise])}` };
  });
  const chart = sessionChart(chartBox, {
    t: rel,
    series: JOINTS.map((j) => ({ label: ptJoint(j.key), values: Array.from(samples.angles[j.key]) })),
    reps: repTimes,
    spans,
    field: fieldMarks(s.field.spans, t0, lastT, (x) => pt('session.field.mark', {
      sensor: SEGMENT[x.segment] ? pt(SEGMENT[x.segment]) : x.segment,
      what: FIELD_MARK[x.kind] ? pt(FIELD_MARK[x.kind]) : x.kind,
    })),
  });
  const arm = new ArmView(stage, { side: s.side, label: pt('session.replay.label') });
  const show = (i) => {
    const angles = {};
    for (const j of JOINTS) angles[j.key] = samples.angles[j.key] ? samples.angles[j.key][i] : NaN;
    arm.setSegments(samples.segments[i] || segmentsFromAngles(angles, s.side));
    arm.render();
    timeEl.textContent = `${(rel[i] ?? 0).toFixed(1)} s`;
    readout.textContent = JOINTS.filter((j) => Number.isFinite(angles[j.key])).map((j) => `${ptJoint(j.key)} ${formatDeg(angles[j.key])}`).join(' · ');
  };
  scrub.addEventListener('input', () => show(Number(scrub.value)));
  let playing = false, raf = 0, playStart = 0, playFrom = 0;
  const step = (now) => {
    if (!playing) return;
    const t = rel[playFrom] + (now - playStart) / 1000;
    const i = indexAt(rel, t);
    scrub.value = String(i);
    show(i);
    if (i >= rel.length - 1) stop();
    else raf = requestAnimationFrame(step);
  };
  const stop = () => {
    playing = false;
    cancelAnimationFrame(raf);
    playBtn.textContent = pt('session.play');
  };
  playBtn.addEventListener('click', () => {
    if (playing) return stop();
    playing = true;
    playBtn.textContent = pt('session.pause');
    playFrom = Number(scrub.value) >= rel.length - 1 ? 0 : Number(scrub.value);
    playStart = performance.now();
    raf = requestAnimationFrame(step);
  });
  const render = () => { if (arm.dirty) arm.render(); raf2 = requestAnimationFrame(render); };
  let raf2 = requestAnimationFrame(render); // orbiting redraws
  if (rel.length) show(0);
  return () => {
    stop();
    cancelAnimationFrame(raf2);
    chart.destroy();
    arm.dispose();
  };
}
