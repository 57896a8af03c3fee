import * as api from '../api.js';
import { h, fmtDateTime, errorBox } from '../dom.js';
import { JOINTS, formatDeg, jointLabel } from '../joints.js';
import { sessionChart } from '../charts.js';
import { ArmView } from '../arm3d.js';
import { segmentsFromAngles } from '../fk.js';
import { indexAt } from '../timeline.js';
import * as api2 from '../api.js';
import { exerciseName } from '../exercises.js';

/** The session's name from its sets' exercises, in order, each once ("Shoulder flexion, elbow flexion"). */
export function sessionTitle(sets) {
  const names = [...new Set(sets.map((x) => x.exercise))].map((e) => exerciseName(e));
  if (!names.length) return 'no exercise recorded';
  return names.map((n, i) => (i ? n.toLowerCase() : n)).join(', ');
}

/** "set 2 of 3" / "set 2" from a set's plan. */
function setLabel(x, ordinal) {
  if (x.setNumber && x.plannedSets) return `set ${x.setNumber} of ${x.plannedSets}`;
  return `set ${x.setNumber || ordinal}`;
}

export async function sessionPage(main, { id }) {
  const [s] = await Promise.all([api.getSession(id), api2.getExercises().catch(() => null)]);
  document.title = `Session ${fmtDateTime(s.startedAt)} · telearm`;
  main.append(h('p', h('a', { href: `#/patients/${encodeURIComponent(s.patientId)}` }, '← Back to the patient')));
  main.append(h('h1', `${sessionTitle(s.sets)}: session of ${fmtDateTime(s.startedAt)}`));
  main.append(h('p.muted', `${s.live ? 'live now (not counted until it ends)' : `${Math.round(s.durationS)} s`} · ${s.sampleCount} samples · ${s.sets.length} ${s.sets.length === 1 ? 'set' : 'sets'} · ${s.side} arm · data quality: `,
    h('b', { class: `q-${s.quality.flag}` }, s.quality.flag), s.quality.reasons.length ? ` (${s.quality.reasons.join('; ')})` : ''));

  main.append(h('div.exports', { role: 'group', 'aria-label': 'Export this session' },
    h('a.button', { href: api.sessionExportUrl(s.id, 'stream'), download: '' }, 'Samples CSV'),
    h('a.button', { href: api.sessionExportUrl(s.id, 'rom'), download: '' }, 'ROM CSV')));
  // the sets: what was done, counted and reached
  const ordinals = {};
  main.append(h('section.card', { 'aria-labelledby': 'h-sets' }, h('h2', { id: 'h-sets' }, 'Sets'),
    s.sets.length ? h('div.table-scroll', h('table.sets',
      h('thead', h('tr', ['Exercise', 'Set', 'Time', 'Repetitions', 'Peak', 'Goal', 'Reached', 'Source'].map((c) => h('th', { scope: 'col' }, c)))),
      h('tbody', s.sets.map((x) => {
        ordinals[x.exercise] = (ordinals[x.exercise] || 0) + 1;
        return h('tr', { 'data-set': x.index, 'data-exercise': x.exercise, 'data-completed': x.completed ? 'yes' : 'no' },
          h('th', { scope: 'row' }, exerciseName(x.exercise), ` (${x.side})`),
          h('td', setLabel(x, ordinals[x.exercise])),
          h('td.num', `${Math.round(x.startS)}–${x.endS === null ? '…' : Math.round(x.endS)} s`),
          h('td.num', h('b', { 'data-reps': x.repetitions }, String(x.repetitions)), x.plannedRepetitions ? ` of ${x.plannedRepetitions}` : ''),
          h('td.num', formatDeg(x.peakDeg)),
          h('td.num', x.goal ? `${formatDeg(x.goal.goalDeg)} ±${formatDeg(x.goal.toleranceDeg)}` : '–'),
          h('td', !x.completed ? h('span.muted', 'not completed') : !x.goal ? '–' : x.goal.reached ? h('span.ok', 'reached ✓') : h('span', 'not reached')),
          h('td', x.source === 'marked' ? 'marked by the agent' : x.source === 'migrated' ? 'from an older recording' : 'attributed by the server'));
      }))))
      : h('p', 'No sets in this session: nothing of it counts as progress.')));

  main.append(h('section.card', { 'aria-labelledby': 'h-rom' }, h('h2', { id: 'h-rom' }, 'Range of motion (whole session)'),
    h('p.muted', 'Over the whole session, sets or not (progress counts only the sets above). Minimum and maximum are robust (2nd and 98th percentile of the samples); the raw extremes are in brackets.'),
    h('div.table-scroll', h('table.rom',
      h('thead', h('tr', ['Joint', 'Minimum', 'Maximum', 'ROM', 'Repetitions'].map((c) => h('th', { scope: 'col' }, c)))),
      h('tbody', JOINTS.filter((j) => s.rom[j.key]).map((j) => {
        const r = s.rom[j.key];
        return h('tr', { 'data-joint': j.key }, h('th', { scope: 'row' }, j.label),
          h('td.num', `${formatDeg(r.min)} (${formatDeg(r.rawMin)})`), h('td.num', `${formatDeg(r.max)} (${formatDeg(r.rawMax)})`),
          h('td.num', h('b', { 'data-deg': r.range }, formatDeg(r.range))), h('td.num', String(r.reps)));
      }))))));

  let samples;
  try {
    samples = await api.getSessionSamples(id);
  } catch (e) {
    main.append(errorBox(e));
    return;
  }

  const chartBox = h('div.session-chart');
  const stage = h('div.arm-stage.replay');
  const scrub = h('input', { type: 'range', id: 'scrub', min: 0, max: Math.max(0, samples.t.length - 1), step: 1, value: 0 });
  const timeEl = h('output', { for: 'scrub' }, '0.0 s');
  const playBtn = h('button', { type: 'button' }, 'Play');
  const readout = h('p.replay-angles');
  main.append(h('section.card', { 'aria-labelledby': 'h-curves' }, h('h2', { id: 'h-curves' }, 'Angles over time'),
    h('p.muted', 'Shaded spans: the sets (labelled); vertical lines: the peak of each counted repetition. Drag across the chart to zoom; double-click to reset.'), chartBox));
  main.append(h('section.card', { 'aria-labelledby': 'h-replay' }, h('h2', { id: 'h-replay' }, '3D replay'), stage,
    h('div.scrubber', playBtn, h('label', { for: 'scrub' }, 'Time '), scrub, timeEl), readout));

  const t0 = samples.t.length ? samples.t[0] : 0;
  const rel = Array.from(samples.t, (t) => t - t0);
  // the sets' spans and repetitions (session clock, like samples.t), shifted like the curves
  const repTimes = s.sets.flatMap((x) => x.repList.map((r) => r.peakS - t0));
  const lastT = rel.length ? rel[rel.length - 1] : 0;
  const ord = {};
  const spans = s.sets.map((x) => {
    ord[x.exercise] = (ord[x.exercise] || 0) + 1;
    return { start: x.startS - t0, end: x.endS === null ? lastT : x.endS - t0, label: `${exerciseName(x.exercise)} ${setLabel(x, ord[x.exercise])}` };
  });
  const chart = sessionChart(chartBox, {
    t: rel,
    series: JOINTS.map((j) => ({ label: j.label, values: Array.from(samples.angles[j.key]) })),
    reps: repTimes,
    spans,
  });
  const arm = new ArmView(stage, { side: s.side, label: '3D replay of the session' });
  const show = (i) => {
    const angles = {};
    for (const j of JOINTS) angles[j.key] = samples.angles[j.key] ? samples.angles[j.key][i] : NaN;
    arm.setSegments(samples.segments[i] || segmentsFromAngles(angles, s.side));
    arm.render();
    timeEl.textContent = `${(rel[i] ?? 0).toFixed(1)} s`;
    readout.textContent = JOINTS.filter((j) => Number.isFinite(angles[j.key])).map((j) => `${j.label} ${formatDeg(angles[j.key])}`).join(' · ');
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
    playBtn.textContent = 'Play';
  };
  playBtn.addEventListener('click', () => {
    if (playing) return stop();
    playing = true;
    playBtn.textContent = 'Pause';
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
