import * as api from '../api.js';
import { h, fmtDateTime, errorBox } from '../dom.js';
import { JOINTS, formatDeg, jointLabel } from '../joints.js';
import { sessionChart } from '../charts.js';
import { ArmView } from '../arm3d.js';
import { segmentsFromAngles } from '../fk.js';
import { indexAt } from '../timeline.js';

/** Joint whose repetitions the chart marks: the session's exercise if it is a joint, else the one with most. */
function repJoint(s) {
  if (s.rom[s.exercise]) return s.exercise;
  return Object.entries(s.rom).sort((a, b) => b[1].reps - a[1].reps)[0]?.[0] ?? null;
}

export async function sessionPage(main, { id }) {
  const s = await api.getSession(id);
  document.title = `Session ${fmtDateTime(s.startedAt)} · telearm`;
  main.append(h('p', h('a', { href: `#/patients/${encodeURIComponent(s.patientId)}` }, '← Back to the patient')));
  main.append(h('h1', `Session of ${fmtDateTime(s.startedAt)}`));
  main.append(h('p.muted', `${Math.round(s.durationS)} s · ${s.sampleCount} samples · exercise: ${jointLabel(s.exercise)} · ${s.side} arm · data quality: `,
    h('b', { class: `q-${s.quality.flag}` }, s.quality.flag), s.quality.reasons.length ? ` (${s.quality.reasons.join('; ')})` : ''));

  main.append(h('div.exports', { role: 'group', 'aria-label': 'Export this session' },
    h('a.button', { href: api.sessionExportUrl(s.id, 'stream'), download: '' }, 'Samples CSV'),
    h('a.button', { href: api.sessionExportUrl(s.id, 'rom'), download: '' }, 'ROM CSV')));
  main.append(h('section.card', { 'aria-labelledby': 'h-rom' }, h('h2', { id: 'h-rom' }, 'Range of motion'),
    h('p.muted', 'Minimum and maximum are robust (2nd and 98th percentile of the samples); the raw extremes are in brackets.'),
    h('table.rom',
      h('thead', h('tr', ['Joint', 'Minimum', 'Maximum', 'ROM', 'Repetitions', 'Target', 'Time in target'].map((c) => h('th', { scope: 'col' }, c)))),
      h('tbody', JOINTS.filter((j) => s.rom[j.key]).map((j) => {
        const r = s.rom[j.key];
        return h('tr', { 'data-joint': j.key }, h('th', { scope: 'row' }, j.label),
          h('td.num', `${formatDeg(r.min)} (${formatDeg(r.rawMin)})`), h('td.num', `${formatDeg(r.max)} (${formatDeg(r.rawMax)})`),
          h('td.num', h('b', { 'data-deg': r.range }, formatDeg(r.range))), h('td.num', String(r.reps)),
          h('td.num', r.target ? `${formatDeg(r.target[0])} to ${formatDeg(r.target[1])}` : '–'),
          h('td.num', r.timeInTargetS !== null ? `${Math.round(r.timeInTargetS)} s` : '–'));
      })))));

  let samples;
  try {
    samples = await api.getSessionSamples(id);
  } catch (e) {
    main.append(errorBox(e));
    return;
  }
  const rj = repJoint(s);
  const chartBox = h('div.session-chart');
  const stage = h('div.arm-stage.replay');
  const scrub = h('input', { type: 'range', id: 'scrub', min: 0, max: Math.max(0, samples.t.length - 1), step: 1, value: 0 });
  const timeEl = h('output', { for: 'scrub' }, '0.0 s');
  const playBtn = h('button', { type: 'button' }, 'Play');
  const readout = h('p.replay-angles');
  main.append(h('section.card', { 'aria-labelledby': 'h-curves' }, h('h2', { id: 'h-curves' }, 'Angles over time'),
    h('p.muted', `Vertical lines mark the peak of each repetition${rj ? ` of ${jointLabel(rj).toLowerCase()}` : ''}. Drag across the chart to zoom; double-click to reset.`), chartBox));
  main.append(h('section.card', { 'aria-labelledby': 'h-replay' }, h('h2', { id: 'h-replay' }, '3D replay'), stage,
    h('div.scrubber', playBtn, h('label', { for: 'scrub' }, 'Time '), scrub, timeEl), readout));

  const t0 = samples.t.length ? samples.t[0] : 0;
  const rel = Array.from(samples.t, (t) => t - t0);
  // the server's repetitions (session clock, like samples.t), shifted like the curves
  const repTimes = rj ? s.rom[rj].repList.map((r) => r.peakS - t0) : [];
  const chart = sessionChart(chartBox, {
    t: rel,
    series: JOINTS.map((j) => ({ label: j.label, values: Array.from(samples.angles[j.key]) })),
    reps: repTimes,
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
