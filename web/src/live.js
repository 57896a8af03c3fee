// Live view: a WebSocket to the server's live relay, the 3D arm, readouts of the seven
// joint angles, the rolling strip chart, the repetition counter and the target range.
// One controller serves both the physician's page and the patient's own view.
import { liveUrl, parseLiveMessage } from './api.js';
import { ArmView } from './arm3d.js';
import { StripChart } from './stripchart.js';
import { StatWindow } from './ring.js';
import { Playout } from './playout.js';
import { JOINTS, formatDeg, describeAngle, jointLabel } from './joints.js';
import { h } from './dom.js';
import { LiveConnection } from './live-connection.js';
import { segmentsFromAngles } from './fk.js';
import { LiveRepCounter } from './reps.js';

/** A sample older than this with the socket open means the patient's agent is silent. */
const OFFLINE_AFTER_MS = 2000;
const READOUT_INTERVAL_MS = 100;
/**
 * Strip-chart redraw rate. A redraw re-rasterises 7 lines x 1000 points (several ms on a
 * software canvas), so 10 Hz, which still scrolls smoothly at 10 s of history per width;
 * `?quality=full` restores the earlier 20 Hz (for comparisons, docs/web.md).
 */
const CHART_FPS = 10;
const CHART_FPS_FULL = 20;
/** How often a dead socket may ask whether the patient-view access still exists. */
const ACCESS_CHECK_MS = 5000;

/**
 * Builds the live panel into `root` and runs it until dispose().
 * @param {HTMLElement} root
 * @param {{patientId:string, side?:string, mode?:'physician'|'patient', exercise?:{joint:string,min:number,max:number}|null}} opts
 */
export function mountLive(root, opts) {
  const mode = opts.mode || 'physician';
  let exercise = opts.exercise || null;
  const state = { conn: 'connecting', lastSampleAt: 0, applied: null, sessionId: null, startedAtMs: null, ended: null, finalReps: null };
  const reps = new LiveRepCounter();
  const playout = new Playout(256, 150); // 2.5 s of 100 Hz: far more than the play-out delay
  const stats = {
    playout, frames: 0, samples: 0, fps: 0, latency: new StatWindow(6000), frameMs: new StatWindow(3600),
    // per-frame work in ms (performance.now spans; read by the e2e test's profile)
    spans: { apply: new StatWindow(3600), render: new StatWindow(3600), readout: new StatWindow(600), chart: new StatWindow(600), message: new StatWindow(600) },
  };
  const full = opts.quality === 'full';

  const banner = h('p.live-state', { role: 'status', 'aria-live': 'polite', 'data-state': 'connecting' }, 'Connecting…');
  const stage = h('div.arm-stage');
  const repsEl = h('output.reps', { 'aria-label': 'Repetitions' }, '0');
  const repsGoal = opts.repetitionGoal ? h('span.reps-goal', opts.repetitionGoal) : null;
  const targetEl = h('span.target', '');
  const readouts = {};
  const rows = JOINTS.map((j) => {
    const v = h('td.num', { 'data-joint': j.key }, '–');
    readouts[j.key] = v;
    return h('tr', h('th', { scope: 'row' }, j.label), v);
  });
  const readoutTables = [];
  const faceBtn = h('button', { type: 'button', onclick: () => arm.faceCamera() }, 'Face the patient');

  let chartBox = null;
  let gauge = null;
  if (mode === 'physician') {
    chartBox = h('div.strip', { 'aria-label': 'Joint angles, last 10 seconds' });
    root.append(
      h('div.live-grid',
        h('section.live-3d', { 'aria-label': '3D arm' }, banner, stage, h('p.hint', 'Drag to orbit, wheel to zoom; with the view focused, arrow keys turn it and + / − zoom. ', faceBtn)),
        h('section.live-side', { 'aria-label': 'Readouts' },
          h('div.counter', h('span', 'Repetitions '), repsEl),
          h('p', 'Target: ', targetEl),
          readoutTables[readoutTables.push(h('table.readouts', h('caption', 'Joint angles now'), h('tbody', rows))) - 1])),
      chartBox,
    );
  } else {
    gauge = h('div.gauge', { role: 'img', 'aria-label': 'Target gauge: waiting for your arm' });
    const plain = h('p.plain-now', '');
    gauge.plain = plain;
    root.append(
      h('div.patient-live',
        banner,
        h('div.patient-stage', stage),
        h('div.patient-side',
          h('div.counter.big', h('span', 'Repetitions'), repsEl, repsGoal),
          h('p.big-target', 'Aim: ', targetEl),
          gauge, plain,
          h('details', h('summary', 'All joint angles'), readoutTables[readoutTables.push(h('table.readouts', h('tbody', rows))) - 1]))),
    );
  }

  const readoutTable = readoutTables[0];
  const arm = new ArmView(stage, { side: opts.side, quality: full ? 'full' : 'auto' });
  const chart = chartBox ? new StripChart(chartBox, JOINTS, { seconds: 10, rateHz: 100, fps: full ? CHART_FPS_FULL : CHART_FPS }) : null;
  const chartVals = new Float64Array(JOINTS.length);

  const setExercise = (ex) => {
    exercise = ex;
    const range = ex && Number.isFinite(ex.min) && Number.isFinite(ex.max) ? ` ${formatDeg(ex.min)} to ${formatDeg(ex.max)}` : '';
    targetEl.textContent = ex ? `${jointLabel(ex.joint)}${range}` : 'none set';
  };
  setExercise(exercise);

  let lastAccessCheck = 0;
  const conn = new LiveConnection(opts.liveUrl || liveUrl(opts.patientId), {
    onState: (s) => {
      state.conn = s;
      updateBanner(performance.now());
      if (s === 'denied') accessEnded();
      // a patient-view socket that keeps failing: is the link still valid at all?
      else if (s === 'reconnecting' && opts.checkAccess && performance.now() - lastAccessCheck > ACCESS_CHECK_MS) {
        lastAccessCheck = performance.now();
        opts.checkAccess().then((ok) => { if (!ok) accessEnded(); }, () => {});
      }
    },
    onMessage: (text) => {
      const t0 = performance.now();
      const m = parseLiveMessage(text);
      if (!m) return;
      if (m.type === 'session_started') {
        startSession(m.sessionId, m);
        return;
      }
      if (m.type === 'session_ended') {
        state.ended = m.sessionId;
        if (m.sessionId === state.sessionId && exercise) {
          // the last 0.1 s of the stream is smoothed with the truncated window, as the
          // server does: the final count is the server's on a stream like the e2e's
          state.finalReps = reps.finish();
          repsEl.textContent = String(state.finalReps);
        }
        updateBanner(performance.now());
        return;
      }
      if (m.type !== 'samples') return; // 'skipped': the play-out buffer jumps ahead by itself
      if (m.sessionId !== state.sessionId) startSession(m.sessionId, null);
      const arrival = performance.now();
      for (const smp of m.samples) {
        stats.samples++;
        smp.wallMs = state.startedAtMs === null ? null : state.startedAtMs + smp.t * 1000;
        smp.reps = exercise ? reps.push(smp.t, smp.angles[exercise.joint]) : null;
        playout.push(smp.t * 1000, smp, arrival);
        state.lastSampleAt = arrival;
        if (chart) {
          for (let i = 0; i < JOINTS.length; i++) {
            const x = smp.angles[JOINTS[i].key];
            chartVals[i] = typeof x === 'number' ? x : NaN;
          }
          chart.push(smp.t, chartVals);
        }
      }
      stats.spans.message.add(performance.now() - t0);
    },
  });

  let disposed = false;
  function accessEnded() {
    if (disposed) return;
    api.dispose();
    if (opts.onAccessEnded) opts.onAccessEnded();
  }

  /** A new session on the stream: reset the counter and chart, learn its start time. */
  function startSession(sessionId, started) {
    if (state.sessionId === sessionId && !started) return;
    const isNew = state.sessionId !== sessionId;
    state.sessionId = sessionId;
    state.ended = null;
    if (isNew) {
      reps.reset();
      state.finalReps = null;
      playout.reset();
      if (chart) chart.clear();
      state.startedAtMs = null;
    }
    if (started && started.startedAtMs) state.startedAtMs = started.startedAtMs;
    if (started && started.exercise && JOINTS.some((j) => j.key === started.exercise) && (!exercise || exercise.joint !== started.exercise)) {
      setExercise({ joint: started.exercise, min: exercise ? exercise.min : null, max: exercise ? exercise.max : null, fromSession: true });
    }
    if (state.startedAtMs === null && opts.resolveSessionStart) {
      // The relay's session_started carries no wall-clock start (and a browser that joins
      // mid-session never sees it): the session list has it.
      opts.resolveSessionStart(sessionId).then((ms) => {
        if (state.sessionId === sessionId && ms) state.startedAtMs = ms;
      }, () => {});
    }
    updateBanner(performance.now());
  }

  let shown = '';
  function updateBanner(now) {
    let s;
    if (state.conn === 'reconnecting') s = 'reconnecting';
    else if (state.conn === 'connecting') s = 'connecting';
    else if (state.conn === 'closed') s = 'closed';
    else if (state.ended && now - state.lastSampleAt > OFFLINE_AFTER_MS) s = 'ended';
    else if (!state.lastSampleAt || now - state.lastSampleAt > OFFLINE_AFTER_MS) s = 'offline';
    else s = 'live';
    if (s === shown) return;
    shown = s;
    banner.dataset.state = s;
    banner.textContent = {
      connecting: 'Connecting…',
      reconnecting: 'Connection lost: reconnecting…',
      offline: mode === 'patient' ? 'Waiting for your sensors… Is the telearm program running?' : 'Patient offline: no data from the patient’s computer.',
      live: mode === 'patient' ? 'Live' : 'Live: receiving data',
      closed: 'Stopped',
      denied: 'This link has ended.',
      ended: mode === 'patient' ? 'Session finished. Well done!' : 'Session ended: waiting for the next one.',
    }[s];
    arm.setOffline(s !== 'live');
  }

  let lastReadout = 0;
  let shownT = null;
  let fpsWindowStart = performance.now();
  let fpsFrames = 0;
  let lastFrame = 0;
  let raf = 0;
  const spans = stats.spans;
  function frame(now) {
    raf = requestAnimationFrame(frame);
    updateBanner(now);
    const m = playout.at(now);
    let t0 = performance.now();
    if (m && m !== state.applied) {
      arm.setSegments(m.segments || segmentsFromAngles(m.angles, opts.side));
      const t1 = performance.now();
      spans.apply.add(t1 - t0);
      t0 = t1;
    }
    const drawn = arm.render();
    if (drawn) {
      spans.render.add(performance.now() - t0);
      stats.frames++;
      fpsFrames++;
      if (lastFrame) stats.frameMs.add(now - lastFrame);
      lastFrame = now;
      if (m && m !== state.applied && m.wallMs) {
        // Wall clock at the end of this frame's render call minus the agent's wall clock at
        // send: both clocks are the same machine's in the tests, so this is agent -> frame.
        stats.latency.add(performance.timeOrigin + performance.now() - m.wallMs);
      }
    }
    if (m) state.applied = m;
    if (now - fpsWindowStart >= 1000) {
      stats.fps = (fpsFrames * 1000) / (now - fpsWindowStart);
      fpsWindowStart = now;
      fpsFrames = 0;
    }
    // readouts at 10 Hz, and only when the sample shown changed (a hold or a paused
    // stream costs nothing); DOM writes only for values that changed
    if (m && m.t !== shownT && now - lastReadout >= READOUT_INTERVAL_MS) {
      const r0 = performance.now();
      lastReadout = now;
      shownT = m.t;
      readoutTable.dataset.t = String(m.t); // stream time of the values shown (tests read it)
      for (const j of JOINTS) {
        const x = m.angles[j.key];
        const el = readouts[j.key];
        const txt = mode === 'patient' ? describeAngle(j.key, x) : formatDeg(x);
        if (el.textContent !== txt) el.textContent = txt;
        const deg = typeof x === 'number' ? x.toFixed(2) : '';
        if (el.dataset.deg !== deg) el.dataset.deg = deg;
      }
      // samples still playing out after the session's end carry counts from before finish()
      const r = m.reps === null || m.reps === undefined ? null : Math.max(m.reps, state.finalReps ?? 0);
      if (r !== null && repsEl.textContent !== String(r)) repsEl.textContent = String(r);
      if (gauge) drawGauge(gauge, exercise, m.angles);
      spans.readout.add(performance.now() - r0);
    }
    if (chart) {
      const c0 = performance.now();
      if (chart.tick(now)) spans.chart.add(performance.now() - c0);
    }
  }
  raf = requestAnimationFrame(frame);
  conn.start();

  const api = {
    stats,
    dispose() {
      if (disposed) return;
      disposed = true;
      cancelAnimationFrame(raf);
      conn.stop();
      arm.dispose();
      if (chart) chart.dispose();
    },
  };
  window.__telearm = window.__telearm || {};
  window.__telearm.live = api;
  return api;
}

/** Patient view: a horizontal bar with the target zone and the current angle, in words. */
function drawGauge(el, exercise, angles) {
  if (!exercise) {
    el.textContent = '';
    el.plain.textContent = 'No exercise set yet. Your physiotherapist will add one.';
    el.setAttribute('aria-label', 'Target gauge: no exercise set yet');
    return;
  }
  const x = angles[exercise.joint];
  if (!Number.isFinite(exercise.min) || !Number.isFinite(exercise.max)) {
    el.plain.textContent = typeof x === 'number' ? `${jointLabel(exercise.joint)}: ${Math.round(x)} degrees.` : 'Waiting for your arm…';
    el.setAttribute('aria-label', `${jointLabel(exercise.joint)}: ${formatDeg(x)}, no target range set`);
    return;
  }
  const lo = Math.min(-20, exercise.min - 20), hi = Math.max(160, exercise.max + 20);
  const pct = (v) => `${(100 * (Math.min(hi, Math.max(lo, v)) - lo)) / (hi - lo)}%`;
  if (!el.firstChild) {
    el.append(h('div.zone'), h('div.needle'));
  }
  const zone = el.children[0], needle = el.children[1];
  zone.style.left = pct(exercise.min);
  zone.style.width = `calc(${pct(exercise.max)} - ${pct(exercise.min)})`;
  if (typeof x === 'number') needle.style.left = pct(x);
  const inZone = typeof x === 'number' && x >= exercise.min && x <= exercise.max;
  el.dataset.inzone = inZone ? 'yes' : 'no';
  el.setAttribute('aria-label', `${jointLabel(exercise.joint)}: ${formatDeg(x)}, target ${formatDeg(exercise.min)} to ${formatDeg(exercise.max)}`);
  const words = typeof x !== 'number' ? 'Waiting for your arm…'
    : inZone ? 'Well done: you are in the target zone. Hold it.'
      : x < exercise.min ? `A little further: ${Math.round(exercise.min - x)}° to go.` : 'A little less: you have gone past the zone.';
  if (el.plain.textContent !== words) el.plain.textContent = words;
}
