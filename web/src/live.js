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
import { trunkWatch } from './trunk.js';
import { setCounter, orientedAngle } from './reps.js';
import { exerciseName, primaryMeasure } from './exercises.js';
import { inGoalZone } from './plainwords.js';
import { rangeForJoint, ticks } from './axis.js';
import { translator, pt, ptJoint } from './i18n.js';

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

/** Seconds of history for a two-sided exercise's current arc (the goal zone's measure). */
const ARC_WINDOW_S = 6;

/**
 * Builds the live panel into `root` and runs it until dispose().
 * @param {HTMLElement} root
 * @param {{patientId:string, side?:string, mode?:'physician'|'patient', lang?:'en'|'es',
 *   exercise?:{exercise?:string, joint:string, direction?:string, goal:number|null, tolerance:number|null}|null}} opts
 * Counting: with set marks (protocol 3) the count starts at each set's start (the catch-up
 * samples of a set in progress are counted too) and shows the server's count once the set
 * ended; without marks (older agents) it counts the session on the exercise's joint.
 */
export function mountLive(root, opts) {
  const mode = opts.mode || 'physician';
  const t = translator(opts.lang || 'en');
  let exercise = opts.exercise || null;
  const state = { conn: 'connecting', lastSampleAt: 0, applied: null, sessionId: null, startedAtMs: null, ended: null, finalReps: null, lastTUs: -Infinity, set: null, hadSets: false, relay: null };
  let reps = setCounter(exercise && exercise.direction);
  const arc = { t: [], x: [] };
  // 2.5 s of 100 Hz kept: far more than the play-out delay; its lag window 3 s.
  // `playout: 'p95'` is the earlier rule, for side-by-side measurements (src/playout.js).
  const playout = new Playout(256, 300, { mode: opts.playout === 'p95' ? 'p95' : 'adaptive' });
  // `playout: 'compare'`: the earlier rule runs beside the shown one on the same arrivals
  // and frames, and its latency is measured as if it had chosen the frame's sample (e2e)
  const shadow = opts.playout === 'compare' ? { playout: new Playout(256, 300, { mode: 'p95' }), latency: new StatWindow(6000), applied: null } : null;
  const stats = {
    playout, shadow, frames: 0, samples: 0, fps: 0, latency: new StatWindow(6000), frameMs: new StatWindow(3600),
    // per-frame work in ms (performance.now spans; read by the e2e test's profile)
    spans: { apply: new StatWindow(3600), render: new StatWindow(3600), readout: new StatWindow(600), chart: new StatWindow(600), message: new StatWindow(600) },
  };
  const full = opts.quality === 'full';

  // the physician's words (pt, src/i18n/physician-*.js) or the patient's (t, src/i18n/{en,es}.js)
  const banner = h('p.live-state', { role: 'status', 'aria-live': 'polite', 'data-state': 'connecting' }, mode === 'patient' ? t('state.connecting') : pt('liveview.state.connecting'));
  const setEl = h('p.set-now', { 'data-set': '' }, '');
  // the live trunk cue (physician's view; the patient's app hears the agent's own cue)
  const cueEl = h('p.live-cue', { role: 'alert', hidden: true }, '');
  const stage = h('div.arm-stage');
  const repsEl = h('output.reps', { 'aria-label': mode === 'patient' ? t('reps.label') : pt('liveview.reps') }, '0');
  const repsGoal = opts.repetitionGoal ? h('span.reps-goal', opts.repetitionGoal) : null;
  const targetEl = h('span.target', '');
  const readouts = {};
  const rows = JOINTS.map((j) => {
    const v = h('td.num', { 'data-joint': j.key }, '–');
    readouts[j.key] = v;
    return h('tr', h('th', { scope: 'row' }, mode === 'patient' ? j.label : ptJoint(j.key)), v);
  });
  const readoutTables = [];
  const faceBtn = mode === 'patient' ? null : h('button', { type: 'button', onclick: () => arm.faceCamera() }, pt('liveview.face'));

  let chartBox = null;
  let gauge = null;
  if (mode === 'physician') {
    chartBox = h('div.strip', { 'aria-label': pt('liveview.chart') });
    root.append(
      h('div.live-grid',
        h('section.live-3d', { 'aria-label': pt('liveview.arm3d') }, banner, stage, h('p.hint', pt('liveview.hint'), ' ', faceBtn)),
        h('section.live-side', { 'aria-label': pt('liveview.readouts') },
          setEl,
          cueEl,
          h('div.counter', h('span', pt('liveview.reps'), ' '), repsEl),
          h('p', pt('liveview.goal'), ' ', targetEl),
          readoutTables[readoutTables.push(h('table.readouts', h('caption', pt('liveview.anglesnow')), h('tbody', rows))) - 1])),
      chartBox,
    );
  } else {
    gauge = h('div.gauge', { role: 'img', 'aria-label': t('gauge.label', { text: t('gauge.waiting') }) });
    const plain = h('p.plain-now', '');
    gauge.plain = plain;
    root.append(
      h('div.patient-live',
        banner,
        h('div.patient-stage', stage),
        h('div.patient-side',
          setEl,
          h('div.counter.big', h('span', t('reps.label')), repsEl, repsGoal),
          h('p.big-target', t('aim'), targetEl),
          gauge, plain,
          h('details', h('summary', t('angles.all')), readoutTables[readoutTables.push(h('table.readouts', h('tbody', rows))) - 1]))),
    );
  }

  const readoutTable = readoutTables[0];
  const arm = new ArmView(stage, { side: opts.side, quality: full ? 'full' : 'auto', label: mode === 'patient' ? undefined : pt(opts.side === 'left' ? 'liveview.arm.left' : 'liveview.arm.right') });
  const chart = chartBox ? new StripChart(chartBox, JOINTS.map((j) => ({ ...j, label: ptJoint(j.key) })), { seconds: 10, rateHz: 100, fps: full ? CHART_FPS_FULL : CHART_FPS }) : null;
  const chartVals = new Float64Array(JOINTS.length);

  const setExercise = (ex) => {
    exercise = ex;
    const name = ex ? (ex.exercise ? exerciseName(ex.exercise, opts.lang || 'en') : mode === 'patient' ? jointLabel(ex.joint) : ptJoint(ex.joint)) : '';
    if (mode === 'patient') {
      targetEl.textContent = !ex ? t('aim.none') : Number.isFinite(ex.goal) ? t('aim.text', { name, goal: Math.round(ex.goal) }) : name;
    } else {
      const goal = ex && Number.isFinite(ex.goal) ? ` ${formatDeg(ex.goal)}${Number.isFinite(ex.tolerance) ? ` (±${formatDeg(ex.tolerance)})` : ''}` : '';
      targetEl.textContent = ex ? `${name}${goal}` : pt('liveview.goal.none');
    }
    if (chart && ex) {
      const r = rangeForJoint(ex.joint);
      chart.setRange(...r);
      chartBox.dataset.yTicks = ticks(r).join(','); // the axis' ticks (drawn on the canvas), for tests
    }
    // the camera across the exercise's plane (a forward raise from the side), as the app
    if (ex && ex.exercise && typeof arm.showExercise === 'function') arm.showExercise(ex.exercise);
  };
  setExercise(exercise);

  /** "Elbow flexion, set 2 of 3" (or the exercise alone without a plan). */
  const showSet = () => {
    const st = state.set;
    if (!st) {
      setEl.textContent = '';
      setEl.dataset.set = '';
      return;
    }
    const name = exerciseName(st.exercise, opts.lang || 'en');
    let txt = st.plan && st.plan.setNumber ? t('set.now', { name, n: st.plan.setNumber, of: st.plan.sets }) : t('set.free', { name });
    if (mode !== 'patient') txt = st.plan && st.plan.setNumber ? pt('liveview.set', { name, n: st.plan.setNumber, of: st.plan.sets }) : name;
    if (st.ended) txt += ` · ${mode === 'patient' ? t('set.done', { reps: st.finalReps ?? '–' }) : pt('liveview.set.done', { reps: st.finalReps ?? '–' })}`;
    setEl.textContent = txt;
    setEl.dataset.set = String(st.index);
    setEl.dataset.state = st.ended ? 'ended' : 'running';
  };

  function setStarted(m) {
    if (m.sessionId !== state.sessionId) startSession(m.sessionId, null);
    // a reconnect's catch-up repeats the set in progress: keep counting it
    if (state.set && state.set.index === m.setIndex && !state.set.ended) return;
    state.hadSets = true;
    const measure = primaryMeasure(m.exercise) || { joint: m.exercise, direction: 'positive' };
    state.set = { index: m.setIndex, exercise: m.exercise, plan: m.plan, startT: m.t, ended: false, finalReps: null, measure };
    // the default threshold (10 deg): the live set marks do not carry the plan's own
    state.trunk = mode === 'physician' ? trunkWatch({ threshold: 10, side: opts.side || 'right' }) : null;
    showCue(null);
    reps = setCounter(measure.direction);
    state.finalReps = null;
    arc.t.length = 0;
    arc.x.length = 0;
    repsEl.textContent = '0';
    // the planned repetitions of this set; a set without a plan has no "of N"
    if (repsGoal) repsGoal.textContent = m.plan && m.plan.repetitions ? t('reps.of', { n: m.plan.repetitions }) : '';
    const keepGoal = exercise && exercise.exercise === m.exercise;
    setExercise({
      exercise: m.exercise, joint: measure.joint, direction: measure.direction,
      goal: m.plan ? m.plan.goal : keepGoal ? exercise.goal : null,
      tolerance: m.plan ? m.plan.tolerance : keepGoal ? exercise.tolerance : null,
    });
    showSet();
  }

  /** Shows (a trunk watch's answer while active) or hides the trunk cue. */
  let cueOffAt = 0;
  function showCue(r) {
    if (r && r.active) {
      const deg = Math.round(Math.abs(r.angles[r.largest]));
      const key = { flexion: 'liveview.cue.flexion', lateral: 'liveview.cue.lateral', axial: 'liveview.cue.axial' }[r.largest];
      cueEl.textContent = pt(key, { deg });
      cueEl.hidden = false;
      cueOffAt = performance.now() + 1000;
    } else if (!r || performance.now() > cueOffAt) {
      cueEl.hidden = true;
    }
  }

  function setEnded(m) {
    const st = state.set;
    if (!st || st.index !== m.setIndex || m.sessionId !== state.sessionId) return;
    st.ended = true;
    state.trunk = null;
    showCue(null);
    // the server's count on the stored samples: the number every page shows for this set
    st.finalReps = m.repetitions ?? reps.finish();
    state.finalReps = st.finalReps;
    repsEl.textContent = String(st.finalReps);
    showSet();
  }

  let lastAccessCheck = 0;
  const conn = new LiveConnection(opts.liveUrl || liveUrl(opts.patientId), {
    onState: (s) => {
      state.conn = s;
      // a new socket is told the relay's state by the server if it is not connected
      if (s === 'open') state.relay = null;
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
      if (m.type === 'relay') {
        state.relay = m.state;
        updateBanner(performance.now());
        return;
      }
      if (m.type === 'session_started') {
        startSession(m.sessionId, m);
        return;
      }
      if (m.type === 'set_started') {
        setStarted(m);
        return;
      }
      if (m.type === 'set_ended') {
        setEnded(m);
        return;
      }
      if (m.type === 'session_ended') {
        state.ended = m.sessionId;
        if (m.sessionId === state.sessionId && state.set && !state.set.ended) {
          state.set.ended = true;
          state.set.finalReps = null; // not completed: the server counts no repetitions for it
          showSet();
        }
        if (m.sessionId === state.sessionId && exercise && !state.hadSets) {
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
        // the catch-up and the live stream overlap: a sample already had is dropped
        if (smp.tUs <= state.lastTUs) continue;
        state.lastTUs = smp.tUs;
        stats.samples++;
        smp.wallMs = state.startedAtMs === null ? null : state.startedAtMs + smp.t * 1000;
        smp.reps = countSample(smp);
        if (state.trunk && state.set && !state.set.ended && smp.t >= state.set.startT && smp.segments) showCue(state.trunk.push(smp.t, smp.segments.thorax));
        playout.push(smp.t * 1000, smp, arrival, !m.catchUp);
        if (shadow) shadow.playout.push(smp.t * 1000, smp, arrival, !m.catchUp);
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

  /** Feeds the counter: within the running set (from its start), or the whole session without marks. */
  function countSample(smp) {
    const st = state.set;
    if (st) {
      if (st.ended || smp.t < st.startT) return null;
      const x = orientedAngle(st.measure.direction, smp.angles[st.measure.joint]);
      if (st.measure.direction === 'both' && typeof x === 'number') {
        arc.t.push(smp.t);
        arc.x.push(x);
        while (arc.t.length && arc.t[0] < smp.t - ARC_WINDOW_S) {
          arc.t.shift();
          arc.x.shift();
        }
      }
      return reps.push(smp.t, x);
    }
    if (state.hadSets || !exercise) return null;
    return reps.push(smp.t, orientedAngle(exercise.direction, smp.angles[exercise.joint]));
  }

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
      state.set = null;
      state.hadSets = false;
      state.lastTUs = -Infinity;
      showSet();
      playout.reset();
      if (shadow) shadow.playout.reset();
      if (chart) chart.clear();
      state.startedAtMs = null;
    }
    if (started && started.startedAtMs) state.startedAtMs = started.startedAtMs;
    // an older agent's session label (no set marks): the exercise it names, until a set says otherwise
    const m0 = started && started.exercise ? primaryMeasure(started.exercise) : null;
    if (m0 && !state.set && (!exercise || exercise.exercise !== started.exercise)) {
      const keep = exercise && exercise.joint === m0.joint;
      setExercise({ exercise: started.exercise, joint: m0.joint, direction: m0.direction, goal: keep ? exercise.goal : null, tolerance: keep ? exercise.tolerance : null });
      reps = setCounter(m0.direction);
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

  const patientStateText = (s) => ({
    connecting: t('state.connecting'), reconnecting: t('state.reconnecting'), relay: t('state.relay'), offline: t('state.offline'), live: t('state.live'),
    closed: t('state.closed'), denied: t('state.denied'), ended: t('state.ended'),
  })[s];

  let shown = '';
  function updateBanner(now) {
    let s;
    if (state.conn === 'reconnecting') s = 'reconnecting';
    else if (state.conn === 'connecting') s = 'connecting';
    else if (state.conn === 'closed') s = 'closed';
    else if (state.relay === 'reconnecting') s = 'relay';
    else if (state.ended && now - state.lastSampleAt > OFFLINE_AFTER_MS) s = 'ended';
    else if (!state.lastSampleAt || now - state.lastSampleAt > OFFLINE_AFTER_MS) s = 'offline';
    else s = 'live';
    if (s === shown) return;
    shown = s;
    banner.dataset.state = s;
    banner.textContent = mode === 'patient' ? patientStateText(s) : {
      connecting: pt('liveview.state.connecting'),
      reconnecting: pt('liveview.state.reconnecting'),
      relay: pt('liveview.state.relay'),
      offline: pt('liveview.state.offline'),
      live: pt('liveview.state.live'),
      closed: pt('liveview.state.closed'),
      denied: pt('liveview.state.denied'),
      ended: pt('liveview.state.ended'),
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
      // Wall clock at the end of this frame's render call minus the agent's wall clock at
      // send: both clocks are the same machine's in the tests, so this is agent -> frame.
      const end = performance.timeOrigin + performance.now();
      if (m && m !== state.applied && m.wallMs) stats.latency.add(end - m.wallMs);
      if (shadow) {
        const sm = shadow.playout.at(now);
        if (sm && sm !== shadow.applied && sm.wallMs) shadow.latency.add(end - sm.wallMs);
        if (sm) shadow.applied = sm;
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
      const r = state.finalReps !== null ? state.finalReps : m.reps === null || m.reps === undefined ? null : m.reps;
      if (r !== null && repsEl.textContent !== String(r)) repsEl.textContent = String(r);
      if (gauge) drawGauge(gauge, exercise, m.angles, arcNow(), t, opts.lang || 'en');
      spans.readout.add(performance.now() - r0);
    }
    if (chart) {
      const c0 = performance.now();
      if (chart.tick(now)) spans.chart.add(performance.now() - c0);
    }
  }
  function arcNow() {
    if (!arc.x.length) return NaN;
    return Math.max(...arc.x) - Math.min(...arc.x);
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

/**
 * Patient view: a horizontal bar with the goal zone and the current angle, in words. The
 * goal is an amplitude in the exercise's direction (plainwords.inGoalZone): the zone starts
 * at goal - tolerance and runs to the end of the bar; rest is never in it.
 */
function drawGauge(el, exercise, angles, arc, t, lang) {
  if (!exercise) {
    el.textContent = '';
    el.plain.textContent = t('gauge.noexercise');
    el.setAttribute('aria-label', t('gauge.label', { text: t('gauge.noexercise') }));
    return;
  }
  const name = exercise.exercise ? exerciseName(exercise.exercise, lang) : jointLabel(exercise.joint);
  const raw = angles[exercise.joint];
  if (!Number.isFinite(exercise.goal)) {
    const words = typeof raw === 'number' ? t('gauge.nogoal', { name, deg: Math.round(raw) }) : t('gauge.waiting');
    el.plain.textContent = words;
    el.setAttribute('aria-label', t('gauge.label', { text: words }));
    return;
  }
  const dir = exercise.direction || 'positive';
  const both = dir === 'both';
  // the bar shows the amplitude in the exercise's direction (the arc for a two-sided one)
  const amp = both ? arc : typeof raw === 'number' ? (dir === 'negative' ? -raw : raw) : NaN;
  const need = Math.max(exercise.goal - Math.abs(exercise.tolerance || 0), 15);
  const lo = -20, hi = Math.max(exercise.goal + 30, 60);
  const pct = (v) => `${(100 * (Math.min(hi, Math.max(lo, v)) - lo)) / (hi - lo)}%`;
  if (!el.firstChild) el.append(h('div.zone'), h('div.needle'));
  const zone = el.children[0], needle = el.children[1];
  zone.style.left = pct(need);
  zone.style.width = `calc(100% - ${pct(need)})`;
  if (Number.isFinite(amp)) needle.style.left = pct(amp);
  const inZone = inGoalZone(dir, exercise.goal, exercise.tolerance, raw, arc);
  el.dataset.inzone = inZone ? 'yes' : 'no';
  const words = !Number.isFinite(amp) ? t('gauge.waiting')
    : inZone ? t('gauge.in')
      : both ? t('gauge.arc', { n: Math.round(amp), goal: Math.round(exercise.goal) })
        : t('gauge.further', { n: Math.max(1, Math.round(need - amp)) });
  el.setAttribute('aria-label', t('gauge.label', { text: `${name}: ${words}` }));
  if (el.plain.textContent !== words) el.plain.textContent = words;
}
