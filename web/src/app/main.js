// The patient's app (app.html), served by telearm-agent on 127.0.0.1: first run
// (pairing), home, calibration, the guided session and its summary, driven by the agent's
// State (docs/patient-app-api.md). The agent owns what happens; this page shows it, speaks
// the cues and sends the patient's choices. Pure logic is in logic.js, the API in
// client.js, pictures in pictures.js, texts in src/i18n/app-*.js.
import './app.css';
import { h } from '../dom.js';
import { AgentClient, eventsUrl, pairingPrefill, readToken } from './client.js';
import * as L from './logic.js';
import * as P from './pictures.js';
import { appTranslator } from './i18n.js';
import { Speaker } from './speech.js';
import { demoAngles, demoPhase } from '../figure.js';
import { segmentsFromAngles } from '../fk.js';

const app = {
  client: null,
  state: null,
  local: { step: null, painBefore: null },
  problems: [],
  link: 'connecting',
  key: null,
  view: null,
  busy: false,
  t: appTranslator('en'),
  lang: 'en',
  speaker: new Speaker(window),
  prefill: pairingPrefill(location.search),
  cueLog: [], // every cue shown (window.__telearmApp, read by the e2e)
  // the own arm's frames during the sets: [board_t_us of the reading drawn, wall time (ms)
  // the frame was drawn, wall time its event arrived], the latest 20000 (e2e/app.mjs:
  // the board -> own arm latency)
  ownArmFrames: [],
  frameCostMs: [], // how long each drawn frame took (ms), the latest 5000
  eventStates: 0, // State messages received on the event stream
};
window.__telearmApp = app;

const screenEl = document.getElementById('screen');
const problemsEl = document.getElementById('problems');
const linkEl = document.getElementById('link');
const topEl = document.getElementById('top-actions');

// ---- start ---------------------------------------------------------------------------------

function boot() {
  const token = readToken(location.search, window.sessionStorage);
  if (!token) {
    showNoToken();
    return;
  }
  // the token stays in sessionStorage; the address bar keeps only the pairing prefill
  const q = new URLSearchParams(location.search);
  if (q.has('token')) {
    q.delete('token');
    history.replaceState(null, '', location.pathname + (q.toString() ? `?${q}` : ''));
  }
  app.client = new AgentClient(token);
  app.client.events(eventsUrl(location, token), onEvent, (s) => { app.link = s; renderLink(); });
  app.client.state().then(setState, (e) => {
    if (e.code === 'bad_token') showNoToken();
  });
  requestAnimationFrame(frame);
}

function showNoToken() {
  document.body.dataset.screen = 'no_token';
  screenEl.replaceChildren(h('h1', app.t('notoken.title')), h('p.lead', app.t('notoken.body')));
  document.body.dataset.ready = 'yes';
}

// ---- events ---------------------------------------------------------------------------------

function onEvent(m) {
  if (m.type === 'state') {
    app.eventStates += 1;
    setState(m.state);
  }
  else if (m.type === 'angles') app.view?.onAngles?.(m);
  else if (m.type === 'say') cue(m);
  else if (m.type === 'problem') {
    app.problems = L.applyProblem(app.problems, m);
    renderProblems();
  }
}

function setState(state) {
  if (!state || typeof state !== 'object') return;
  app.state = state;
  if (state.language !== app.lang) {
    app.lang = state.language === 'es' ? 'es' : 'en';
    app.t = appTranslator(app.lang);
    document.documentElement.lang = app.lang;
  }
  // a session or calibration started elsewhere (or resumed) ends the app's own steps
  if (state.activity) app.local.step = null;
  app.problems = L.settleProblems(app.problems, state);
  render();
}

function cue(m) {
  const text = m.text || '';
  app.cueLog.push({ key: m.key, text, cue: m.cue });
  if (app.cueLog.length > 200) app.cueLog.shift();
  // counts are shown (and announced) by the counter itself; the rest on the cue line
  if (m.cue === 'count') app.view?.onCount?.(text);
  else app.view?.onCue?.(text, m.cue);
  app.speaker.say(text, app.lang, { urgent: m.cue === 'count' });
}

// ---- actions --------------------------------------------------------------------------------

/** Runs an API call, shows its State or its error in plain words; returns whether it worked. */
async function act(call, { errorEl = null } = {}) {
  if (app.busy) return false;
  app.busy = true;
  document.body.dataset.busy = 'yes';
  if (errorEl) errorEl.textContent = '';
  const before = app.eventStates;
  try {
    const state = await call();
    // The answer's State is older than one the event stream brought meanwhile (pairing
    // answers after the plan fetched behind it was announced): keep the newer one.
    if (app.eventStates === before || app.link !== 'open') setState(state);
    return true;
  } catch (e) {
    const msg = e.code === 'agent_gone' ? app.t('error.agent_gone') : e.message || app.t('error.generic');
    if (errorEl) errorEl.textContent = msg;
    else showToast(msg);
    return false;
  } finally {
    app.busy = false;
    document.body.dataset.busy = 'no';
  }
}

function showToast(msg) {
  const el = document.getElementById('toast');
  el.textContent = msg;
  el.hidden = false;
}

// ---- rendering ------------------------------------------------------------------------------

function render() {
  renderTop();
  renderLink();
  renderProblems();
  const key = L.screenKey(app.state, app.local);
  if (key !== app.key) {
    app.view?.dispose?.();
    app.key = key;
    const screen = L.screenFor(app.state, app.local);
    document.body.dataset.screen = screen;
    document.getElementById('toast').hidden = true;
    const view = SCREENS[screen](app.state);
    app.view = view;
    screenEl.replaceChildren(view.el);
    const heading = view.el.querySelector('h1');
    if (heading) {
      heading.tabIndex = -1;
      heading.focus({ preventScroll: false });
    }
    document.title = `${heading ? heading.textContent : 'telearm'} · telearm`;
  }
  app.view.update?.(app.state);
  document.body.dataset.ready = 'yes';
}

function renderTop() {
  const t = app.t;
  const langs = h('div.lang-switch', { role: 'group', 'aria-label': t('lang.label') },
    ['en', 'es'].map((l) => h('button.toggle', {
      type: 'button', lang: l, 'aria-pressed': String(app.lang === l), 'data-lang': l,
      onclick: () => { if (app.lang !== l) act(() => app.client.setLanguage(l)); },
    }, t(l === 'en' ? 'lang.en' : 'lang.es'))));
  const voice = app.speaker.available
    ? h('button.toggle', {
      type: 'button', 'aria-pressed': String(app.speaker.on), 'data-voice': '',
      onclick: () => { app.speaker.setOn(!app.speaker.on); renderTop(); },
    }, t('voice.label'))
    : null;
  topEl.replaceChildren(langs, voice || '');
}

function renderLink() {
  const down = app.link !== 'open' && app.link !== 'connecting';
  linkEl.hidden = !down;
  linkEl.textContent = down ? app.t('link.down') : '';
}

const PROBLEM_TITLE = {
  board_unplugged: 'problem.board_unplugged',
  sensor_lost: 'problem.sensor_lost',
  offline: 'problem.offline',
  calibration_missing: 'problem.calibration_missing',
  calibration_old: 'problem.calibration_old',
  resumed: 'problem.resumed',
  spool_nearly_full: 'problem.spool_nearly_full',
};

function renderProblems() {
  const t = app.t;
  problemsEl.replaceChildren(...app.problems.map((p) => {
    const title = t(PROBLEM_TITLE[p.key], { sensor: p.sensor ?? '', queued: p.queued ?? 0 });
    return h('div.problem', { 'data-problem': p.key },
      P.problemPicture(p.key, title),
      h('div',
        h('p.problem-title', title),
        p.text ? h('p', p.text) : null,
        p.key === 'offline' && p.queued !== null ? h('p', t('problem.queued', { n: p.queued })) : null,
        p.key === 'resumed' ? h('button', { type: 'button', onclick: () => { app.problems = app.problems.filter((x) => x !== p); renderProblems(); } }, t('problem.ok')) : null));
  }));
}

// the one animation loop: the views draw their 3D figures here, at most 30 times a
// second (a patient's laptop often has no GPU; 30 fps is smooth for arm movements)
let lastFrame = 0;
function frame(now) {
  if (now - lastFrame >= 32) {
    lastFrame = now;
    if (app.view?.frame) {
      const t0 = performance.now();
      app.view.frame(now);
      app.frameCostMs.push(performance.now() - t0);
      if (app.frameCostMs.length > 5000) app.frameCostMs.splice(0, 1000);
    }
  }
  requestAnimationFrame(frame);
}

// ---- screens --------------------------------------------------------------------------------
// Each returns {el, update?(state), onAngles?(ev), onCue?(text, kind), frame?(now), dispose?()}.

const t = (...a) => app.t(...a);

function bigButton(label, onclick, attrs = {}) {
  return h('button.big', { type: 'button', onclick, ...attrs }, label);
}

function errorLine() {
  return h('p.error', { role: 'alert', 'data-error': '' });
}

function loading() {
  return { el: h('section', h('h1', t('connecting.title')), h('p.lead', t('connecting.body'))) };
}

/** The session waits for the sensor box and its four sensors (engine phase `connecting`). */
function sessionConnecting() {
  return {
    el: h('section', h('h1', t('wait.board.title')),
      h('div.two', P.problemPicture('board_unplugged', t('wait.board.picture')), h('p.lead', t('wait.board.body'))),
      stopButton()),
  };
}

/** The session's end is being saved (engine phase `finishing`, or a phase this app does not know). */
function finishing() {
  return { el: h('section', h('h1', t('pain.saving')), h('p.lead', t('finishing.body'))) };
}

/** A session without a plan: the count of the counted joint and the patient's arm. */
function recording(state) {
  const a = state.activity;
  const count = h('p.count', { role: 'status', 'aria-live': 'polite', 'aria-atomic': 'true', 'data-count': '' });
  const own = stage3d(t('own.label'), { exercise: a.exercise, side: 'right' }, 'own');
  return {
    el: h('section.exercise', h('h1', t('recording.title')), count,
      h('figure.view', own.box, h('figcaption', t('own.caption'))), stopButton()),
    update(s) { count.textContent = t('recording.count', { n: s.activity.repetitions ?? 0 }); },
    onAngles(ev) { const seg = L.segmentsOf(ev); if (seg) own.show(seg); },
    frame: (now) => own.frame(now),
    dispose: () => own.dispose(),
  };
}

function pairing() {
  const err = errorLine();
  const server = h('input', { id: 'server', type: 'url', inputmode: 'url', autocomplete: 'url', spellcheck: 'false', placeholder: 'https://', value: app.prefill.server || '' });
  const code = h('input.code-input', { id: 'code', type: 'text', autocomplete: 'off', autocapitalize: 'characters', spellcheck: 'false', maxlength: '9', value: app.prefill.code || '', 'aria-describedby': 'code-hint' });
  const submit = async (ev) => {
    ev.preventDefault();
    const s = L.normaliseServer(server.value);
    const c = L.normaliseCode(code.value);
    if (!s) { err.textContent = t('pair.need_server'); server.focus(); return; }
    if (!c) { err.textContent = t('pair.need_code'); code.focus(); return; }
    await act(() => app.client.pair(s, c), { errorEl: err });
  };
  const el = h('section',
    h('h1', t('pair.title')),
    h('p.lead', t('pair.intro')),
    h('form.pair', { onsubmit: submit, novalidate: true },
      h('label', { for: 'server' }, t('pair.server')),
      server,
      h('label', { for: 'code' }, t('pair.code')),
      code,
      h('p.hint', { id: 'code-hint' }, t('pair.code_hint')),
      err,
      h('button.big', { type: 'submit' }, t('pair.submit'))));
  return { el };
}

function statusRow(label, value, ok, attrs = {}) {
  return h('li.status', { 'data-ok': ok ? 'yes' : 'no', ...attrs },
    h('span.status-mark', { 'aria-hidden': 'true' }, ok ? '✓' : '!'),
    h('span', h('strong', label, ': '), value));
}

function calibrationWords(cal) {
  const days = L.calibrationDays(cal);
  if (!cal || cal.status === 'missing') return t('cal.status.missing');
  if (cal.status === 'old') return t('cal.status.old', { days: days ?? '?' });
  if (days === 0) return t('cal.status.today');
  return t('cal.status.fresh', { days: days ?? '?' });
}

function uploadWords(u) {
  if (!u) return t('upload.connecting');
  if (u.state === 'online') return u.queued ? t('upload.sending', { n: u.queued }) : t('upload.online');
  if (u.state === 'offline') return t('upload.offline', { n: u.queued || 0 });
  return t('upload.connecting');
}

function home(state) {
  const err = errorLine();
  const status = h('ul.statuslist');
  const planBox = h('div');
  const resumeBox = h('div');
  const startBtn = bigButton(t('home.start'), () => { app.local = { step: 'pain_before', painBefore: null }; render(); }, { 'data-action': 'start' });
  const calBtn = h('button.secondary', { type: 'button', 'data-action': 'calibrate', onclick: () => act(() => app.client.startCalibration(), { errorEl: err }) }, t('home.calibrate'));
  const startHint = h('p.hint');
  const el = h('section',
    h('h1', t('home.title')),
    h('div.card', h('h2', t('home.status')), status),
    resumeBox,
    h('div.card', h('h2', t('home.plan')), planBox),
    startHint,
    startBtn,
    err,
    h('p', calBtn));
  return {
    el,
    update(s) {
      const b = s.board || {};
      const sensors = Array.isArray(b.sensors) ? b.sensors : [];
      const cal = s.calibration || { status: 'missing' };
      status.replaceChildren(
        statusRow(t('home.board'), b.connected ? (b.simulated ? t('home.board.simulated') : t('home.board.ok')) : t('home.board.missing'), !!b.connected, { 'data-status': 'board' }),
        statusRow(t('home.sensors'), sensors.length ? sensors.map((ok, i) => t(ok ? 'home.sensor.ok' : 'home.sensor.missing', { n: i + 1 })).join(', ') : t('home.board.missing'), sensors.length === 4 && sensors.every(Boolean), { 'data-status': 'sensors' }),
        statusRow(t('home.calibration'), calibrationWords(cal), cal.status === 'fresh', { 'data-status': 'calibration' }),
        statusRow(t('home.clinic'), uploadWords(s.upload), s.upload && s.upload.state === 'online', { 'data-status': 'upload' }),
      );
      const items = (s.plan && s.plan.items) || [];
      planBox.replaceChildren(items.length
        ? h('ol.plan-list', items.map((it) => h('li', h('strong', it.name), ' — ', t('home.item', { n: it.sets, reps: it.repetitions, goal: Math.round(it.goal_deg) }))))
        : h('p', t('home.no_plan')));
      if (s.plan && s.plan.source && items.length) planBox.append(h('p.hint', t('home.plan_source', { source: s.plan.source })));
      resumeBox.replaceChildren(s.resumable
        ? h('div.card.resume', h('h2', t('home.resume_title')), h('p', t('home.resume_body')),
          bigButton(t('home.resume'), () => act(() => app.client.startSession(null), { errorEl: err }), { 'data-action': 'resume' }))
        : '');
      const canStart = items.length > 0 && cal.status !== 'missing';
      startBtn.disabled = !canStart;
      startHint.textContent = !items.length ? t('home.start_needs_plan') : cal.status === 'missing' ? t('home.start_needs_cal') : '';
      calBtn.classList.toggle('big', cal.status !== 'fresh');
    },
  };
}

// ---- calibration ------------------------------------------------------------------------------

const FACE_LABEL = {
  x_up: 'cal.face.x_up', x_down: 'cal.face.x_down', y_up: 'cal.face.y_up',
  y_down: 'cal.face.y_down', z_up: 'cal.face.z_up', z_down: 'cal.face.z_down',
};

function calibration(state) {
  const a = state.activity;
  const err = errorLine();
  const cancel = h('button.secondary', { type: 'button', 'data-action': 'cancel-cal', onclick: () => act(() => app.client.cancelCalibration(), { errorEl: err }) }, t('cal.cancel'));
  if (a.phase === 'done') {
    return {
      el: h('section', h('h1', t('cal.done.title')), h('p.lead', t('cal.done.body')),
        bigButton(t('cal.done.continue'), () => act(() => app.client.cancelCalibration(), { errorEl: err }), { 'data-action': 'cal-done' }), err),
    };
  }
  if (a.phase === 'failed') {
    return {
      el: h('section', h('h1', t('cal.failed.title')),
        h('p.lead', { 'data-reason': '' }, a.sensor ? t('cal.failed.sensor', { n: a.sensor }) : '', ' ', a.reason || ''),
        h('h2', t('cal.failed.what')),
        h('ul.todo', h('li', t('cal.failed.tip1')), h('li', t('cal.failed.tip2')), h('li', t('cal.failed.tip3'))),
        bigButton(t('cal.failed.retry'), () => act(() => app.client.startCalibration(), { errorEl: err }), { 'data-action': 'cal-retry' }),
        err, h('p', cancel)),
    };
  }
  const sensorsBox = h('div.sensor-progress', { 'aria-live': 'polite' });
  if (a.phase === 'turning') {
    return {
      el: h('section', h('h1', t('cal.turning.title')), h('p.step', t('cal.step', { n: 2, of: 2 })),
        h('div.two', P.turning(t('cal.turning.picture')), h('p.lead', t('cal.turning.body'))),
        sensorsBox, err, h('p', cancel)),
      update(s) {
        const cals = (s.activity && s.activity.sensors) || [];
        sensorsBox.replaceChildren(...cals.map((c, i) => {
          const pct = Math.round(c.coverage_pct || 0);
          return h('div.bar-row', { 'data-sensor': i + 1 },
            h('label', { for: `cov${i}` }, t('cal.sensor', { n: i + 1 })),
            h('progress', { id: `cov${i}`, max: '100', value: String(pct) }),
            h('span.pct', `${pct} %`));
        }));
      },
    };
  }
  // six sides
  const grid = h('ol.faces');
  const figures = P.FACES.map((f, i) => {
    const marks = h('span.face-marks');
    const fig = h('li.face', { 'data-face': f }, P.sensorSide(f, t(FACE_LABEL[f])), h('span.face-name', t('cal.face.n', { n: i + 1 }), ': ', t(FACE_LABEL[f])), marks);
    fig.marks = marks;
    grid.append(fig);
    return fig;
  });
  const still = h('p.still', { 'aria-live': 'polite' });
  return {
    el: h('section', h('h1', t('cal.faces.title')), h('p.step', t('cal.step', { n: 1, of: 2 })),
      h('p.lead', t('cal.faces.body')), still, grid, err, h('p', cancel)),
    update(s) {
      const cals = (s.activity && s.activity.sensors) || [];
      const current = cals.map((c) => c.current_face).find(Boolean) || null;
      figures.forEach((fig, fi) => {
        const done = cals.map((c) => !!(c.faces && c.faces[fi]));
        fig.dataset.current = fig.dataset.face === current ? 'yes' : 'no';
        fig.dataset.done = done.length && done.every(Boolean) ? 'yes' : 'no';
        fig.marks.replaceChildren(...done.map((d, si) => h('span.mark', { 'data-done': d ? 'yes' : 'no', title: t(d ? 'cal.sensor.done' : 'cal.sensor.todo', { n: si + 1 }) },
          h('span', { 'aria-hidden': 'true' }, d ? `${si + 1}✓` : `${si + 1}`),
          h('span.sr-only', t(d ? 'cal.sensor.done' : 'cal.sensor.todo', { n: si + 1 })))));
      });
      const allStill = cals.length && cals.every((c) => c.still);
      still.textContent = current ? (allStill ? t('cal.still.yes', { side: t(FACE_LABEL[current]) }) : t('cal.still.no', { side: t(FACE_LABEL[current]) })) : t('cal.still.none');
    },
  };
}

// ---- session: before ------------------------------------------------------------------------------

function painScale(onPick, selected = null) {
  const buttons = [];
  const scale = h('div.pain-scale', { role: 'group', 'aria-labelledby': 'pain-q' });
  for (let n = 0; n <= 10; n++) {
    const b = h('button.pain-n', { type: 'button', 'aria-pressed': String(selected === n), 'data-pain': n, onclick: () => { buttons.forEach((x, i) => x.setAttribute('aria-pressed', String(i === n))); onPick(n); } },
      h('span.n', String(n)),
      n === 0 ? h('span.w', t('pain.none')) : n === 5 ? h('span.w', t('pain.middle')) : n === 10 ? h('span.w', t('pain.worst')) : null);
    buttons.push(b);
    scale.append(b);
  }
  return scale;
}

function painBefore() {
  let picked = null;
  const next = bigButton(t('pain.next'), () => { app.local = { step: 'placement', painBefore: picked }; render(); }, { disabled: true, 'data-action': 'pain-next' });
  return {
    el: h('section', h('h1', { id: 'pain-q' }, t('pain.before.q')), h('p.lead', t('pain.explain')),
      painScale((n) => { picked = n; next.disabled = false; }),
      h('div.actions', next,
        h('button.secondary', { type: 'button', 'data-action': 'pain-skip', onclick: () => { app.local = { step: 'placement', painBefore: null }; render(); } }, t('pain.skip')),
        h('button.secondary', { type: 'button', onclick: () => { app.local = { step: null, painBefore: null }; render(); } }, t('nav.back')))),
  };
}

function placementScreen(state) {
  const err = errorLine();
  const side = (state.plan && state.plan.items && state.plan.items[0] && state.plan.items[0].side) || 'right';
  return {
    el: h('section', h('h1', t('place.title')),
      h('div.two', P.placement(t('place.picture', { side: t(side === 'left' ? 'side.left' : 'side.right') }), side),
        h('ol.places',
          h('li', h('strong', '1 '), t('place.1')),
          h('li', h('strong', '2 '), t('place.2')),
          h('li', h('strong', '3 '), t('place.3')),
          h('li', h('strong', '4 '), t('place.4')))),
      h('p.lead', t('place.next')),
      h('div.actions',
        bigButton(t('place.start'), () => act(() => app.client.startSession(app.local.painBefore), { errorEl: err }), { 'data-action': 'session-start' }),
        h('button.secondary', { type: 'button', onclick: () => { app.local = { step: 'pain_before', painBefore: null }; render(); } }, t('nav.back'))),
      err),
  };
}

function stopButton() {
  return h('button.secondary.stop', { type: 'button', 'data-action': 'stop', onclick: () => act(() => app.client.stopSession()) }, t('session.stop'));
}

function poseScreen() {
  const count = h('p.countdown', { 'aria-live': 'polite', 'data-countdown': '' });
  const meter = h('meter', { id: 'still', min: '0', max: '100', low: '50', high: '80', optimum: '100', value: '0' });
  const meterText = h('span.pct');
  return {
    el: h('section', h('h1', t('pose.title')),
      h('div.two', P.pose(t('pose.picture')),
        h('div', h('p.lead', t('pose.body')), count,
          h('div.bar-row', h('label', { for: 'still' }, t('pose.still')), meter, meterText))),
      stopButton()),
    update(s) {
      const a = s.activity;
      const n = L.wholeSeconds(a.remaining_s);
      count.textContent = t('pose.count', { n });
      const pct = L.percent(a.stillness);
      meter.value = pct;
      meterText.textContent = `${pct} %`;
    },
  };
}

function raiseScreen() {
  const bar = h('progress', { id: 'raise', max: '100', value: '0' });
  const wait = h('p.hint', { 'aria-live': 'polite' });
  return {
    el: h('section', h('h1', t('raise.title')),
      h('div.two', P.raise(t('raise.picture')),
        h('div', h('p.lead', t('raise.body')), h('div.bar-row', h('label', { for: 'raise' }, t('raise.progress')), bar), wait)),
      stopButton()),
    update(s) {
      bar.value = L.percent(s.activity.progress);
      // while waiting for the raise to begin, the agent gives the seconds left to start it
      const r = s.activity.remaining_s;
      wait.textContent = Number.isFinite(r) && r > 0 ? t('raise.start_within', { n: L.wholeSeconds(r) }) : '';
    },
  };
}

// ---- session: exercises -----------------------------------------------------------------------

/**
 * A 3D view loaded on demand (the three.js chunk only loads on the exercise screens).
 * `kind` 'demo' plays the exercise between start and goal; 'own' shows the patient's arm.
 */
function stage3d(label, set, kind) {
  const box = h('div.stage', { 'data-stage': kind });
  const holder = { arm: null, disposed: false, pending: null, box };
  import('../arm3d.js').then(({ ArmView }) => {
    if (holder.disposed) return;
    const side = set.side === 'left' ? 'left' : 'right';
    holder.arm = new ArmView(box, { side, label, background: kind === 'demo' ? 0x1b2430 : 0x10151c });
    holder.arm.showExercise(set.exercise);
    if (holder.pending) holder.arm.setSegments(holder.pending);
  });
  holder.frame = (now) => {
    if (!holder.arm) return;
    if (kind === 'demo') {
      const angles = demoAngles(set.exercise, set.goal_deg, demoPhase(now / 1000, 4));
      holder.arm.setSegments(segmentsFromAngles(angles, holder.arm.side));
    }
    holder.arm.render();
    if (kind === 'own' && holder.arm && holder.newest !== undefined && holder.newest !== holder.drawn) {
      holder.drawn = holder.newest;
      app.ownArmFrames.push([holder.newest, performance.timeOrigin + performance.now(), holder.arrived]);
      if (app.ownArmFrames.length > 20000) app.ownArmFrames.splice(0, 5000);
    }
  };
  // boardT: the board's clock of the reading shown (the event's board_t_us), traced to
  // the frame that draws it
  holder.show = (segments, boardT) => {
    if (holder.arm) holder.arm.setSegments(segments);
    else holder.pending = segments;
    holder.newest = boardT;
    holder.arrived = performance.timeOrigin + performance.now();
  };
  holder.dispose = () => { holder.disposed = true; holder.arm?.dispose(); };
  return holder;
}

/** The arm of a set: SetInfo has no side; the plan's item has. */
function withSide(state, set) {
  const item = state.plan && state.plan.items && state.plan.items[set.item_index];
  return { ...set, side: set.side || (item && item.side) || 'right' };
}

function setLabel(set) {
  return h('p.setof', { 'data-setof': '' }, L.setOfText(app.t, set));
}

function restScreen(state) {
  const a = state.activity;
  const next = withSide(state, a.next);
  const firstOfExercise = next.set_number === 1;
  const timer = h('p.countdown', { 'data-timer': '' });
  const demo = stage3d(t('demo.label', { name: next.name }), next, 'demo');
  const title = a.phase === 'rest' ? t('rest.title') : t('ready.title');
  return {
    el: h('section', h('h1', title),
      h('p.lead.next', firstOfExercise ? t('rest.next_exercise', { name: next.name }) : t('rest.next_set', { name: next.name }), ' ', setLabel(next)),
      timer,
      bigButton(t('rest.ready'), () => act(() => app.client.skipRest()), { 'data-action': 'ready' }),
      h('div.two',
        h('figure.view', demo.box, h('figcaption', t('demo.caption'))),
        h('div',
          next.start_position ? h('p', h('strong', t('ex.start'), ' '), next.start_position) : null,
          next.instructions ? h('p', h('strong', t('ex.how'), ' '), next.instructions) : null,
          h('p', t('ex.goal', { reps: next.repetitions, goal: Math.round(next.goal_deg) })))),
      stopButton()),
    update(s) {
      timer.textContent = t('rest.seconds', { n: L.wholeSeconds(s.activity.seconds_left) });
    },
    frame: (now) => demo.frame(now),
    dispose: () => demo.dispose(),
  };
}

function setScreen(state) {
  const set = withSide(state, state.activity.set);
  const count = h('p.count', { role: 'status', 'aria-live': 'polite', 'aria-atomic': 'true', 'data-count': '' });
  const cueEl = h('p.cue', { 'aria-live': 'polite', 'data-cue': '' });
  const demo = stage3d(t('demo.label', { name: set.name }), set, 'demo');
  const own = stage3d(t('own.label'), set, 'own');
  const zoneBox = h('div.gauge-zones');
  const needle = h('div.needle');
  const gaugeEl = h('div.gauge', { role: 'img', 'aria-label': t('gauge.waiting') }, zoneBox, needle);
  const gaugeText = h('p.gauge-text');
  let lastGaugeAt = 0;
  let lastReached = null;
  let shownCount = 0;
  const gz = L.gauge(null, set);
  zoneBox.replaceChildren(...gz.zones.map(([a, b]) => h('div.zone', { style: `left:${a * 100}%;width:${(b - a) * 100}%` })));
  return {
    el: h('section.exercise',
      h('div.ex-head', h('h1', set.name), setLabel(set)),
      count,
      h('div.views',
        h('figure.view', demo.box, h('figcaption', t('demo.caption'))),
        h('figure.view', own.box, h('figcaption', t('own.caption')))),
      gaugeEl, gaugeText, cueEl,
      set.instructions ? h('p.instr', set.instructions) : null,
      stopButton()),
    update(s) {
      const a = s.activity;
      shownCount = Math.max(shownCount, a.count || 0);
      count.textContent = L.countText(app.t, shownCount, a.set.repetitions);
    },
    // a spoken count ("3") can arrive before the State that carries it (the last one of a
    // set may come with the set's end): the counter never lags what was just said
    onCount(text) {
      const m = /^\s*(\d+)\b/.exec(text); // "3" or "3 / 10"
      const n = m ? Number(m[1]) : null;
      if (n === null || n <= shownCount) return;
      shownCount = n;
      count.textContent = L.countText(app.t, shownCount, set.repetitions);
    },
    onAngles(ev) {
      const seg = L.segmentsOf(ev);
      if (seg) own.show(seg, ev.board_t_us);
      const now = performance.now();
      if (now - lastGaugeAt < 100) return; // the gauge at 10 Hz is plenty
      lastGaugeAt = now;
      const x = L.exerciseAngle(ev.angles_deg, set);
      const g = L.gauge(x, set);
      if (g.needle !== null) needle.style.left = `${g.needle * 100}%`;
      gaugeEl.dataset.inzone = g.reached ? 'yes' : 'no';
      if (g.reached !== lastReached) {
        lastReached = g.reached;
        const words = g.reached ? t('gauge.in') : t('gauge.out');
        gaugeText.textContent = words;
        gaugeEl.setAttribute('aria-label', t('gauge.label', { text: words }));
      }
    },
    onCue(text, kind) {
      cueEl.textContent = text;
      cueEl.dataset.kind = kind || 'info';
    },
    frame: (now) => { demo.frame(now); own.frame(now); },
    dispose: () => { demo.dispose(); own.dispose(); },
  };
}

function painAfter(state) {
  const err = errorLine();
  let picked = null;
  const a = state.activity;
  const finish = (pain) => act(() => app.client.finishSession(pain), { errorEl: err }).then((ok) => { if (!ok) saving.textContent = ''; });
  const saving = h('p.hint', { 'aria-live': 'polite' });
  const next = bigButton(t('pain.finish'), () => { saving.textContent = t('pain.saving'); finish(picked); }, { disabled: true, 'data-action': 'finish' });
  return {
    el: h('section', h('h1', { id: 'pain-q' }, t('pain.after.q')),
      h('p.lead', t('pain.after.done', { done: a.done_sets ?? 0, planned: a.planned_sets ?? 0 })),
      painScale((n) => { picked = n; next.disabled = false; }),
      h('div.actions', next,
        h('button.secondary', { type: 'button', 'data-action': 'finish-skip', onclick: () => { saving.textContent = t('pain.saving'); finish(null); } }, t('pain.skip'))),
      saving, err),
  };
}

function summary(state) {
  const a = state.activity;
  const rows = L.summaryRows(a);
  const err = errorLine();
  const upload = a.uploaded ? t('summary.uploaded') : t('summary.queued', { n: a.queued ?? 0 });
  return {
    el: h('section', h('h1', t('summary.title')),
      h('p.lead', { 'data-summary-sets': '' }, t('summary.sets', { done: a.done_sets ?? 0, planned: a.planned_sets ?? 0 })),
      h('div.table-scroll', { tabindex: '0', role: 'region', 'aria-label': t('summary.caption') }, h('table.summary',
        h('caption.sr-only', t('summary.caption')),
        h('thead', h('tr', h('th', { scope: 'col' }, t('summary.col.exercise')), h('th', { scope: 'col' }, t('summary.col.reps')), h('th', { scope: 'col' }, t('summary.col.peak')), h('th', { scope: 'col' }, t('summary.col.last')))),
        h('tbody', rows.map((r) => {
          const cw = L.changeWords(r.change);
          return h('tr', { 'data-exercise': r.exercise, 'data-set': r.set_number },
            h('th', { scope: 'row' }, r.name, ' · ', t('summary.set', { n: r.set_number })),
            h('td', { 'data-done': r.done }, t('summary.reps', { done: r.done, planned: r.planned }), r.complete ? ' ✓' : ''),
            h('td', r.peak === null ? '–' : t('summary.deg', { n: Math.round(r.peak) })),
            h('td', t(cw.key, { n: cw.n })));
        })))),
      h('p.lead', { 'data-upload': a.uploaded ? 'uploaded' : 'queued' }, upload),
      bigButton(t('summary.close'), () => act(() => app.client.closeSummary(), { errorEl: err }), { 'data-action': 'close-summary' }),
      err),
  };
}

const SCREENS = {
  loading,
  connecting: sessionConnecting,
  recording,
  finishing,
  pairing,
  home,
  calibration,
  pain_before: painBefore,
  placement: placementScreen,
  pose: poseScreen,
  raise: raiseScreen,
  get_ready: restScreen,
  rest: restScreen,
  set: setScreen,
  pain_after: painAfter,
  summary,
};

boot();
