// End-to-end journey of the patient's app (app.html) in headless Chromium (or, with
// `--browser firefox`, in Firefox ESR over WebDriver BiDi, e2e/browsers.mjs) against the REAL
// binaries: a fresh telearm-server (a physician, a patient, a two-exercise plan and a
// pairing code made through its API, as the physician's app does) and
// `telearm-agent app --simulate --no-browser` (its simulated board and patient). The page
// is driven like a patient would: pairing (a wrong code first), calibration, pain, the
// sensor picture, pose, raise, every set of the plan (with "I'm ready" in a rest, a
// reload in the middle, the clinic's network down for 12 s during a set and the board's
// cable pulled for 4 s in a rest), pain after, summary, then a switch to Spanish. The
// counts and set marks are checked where they arrive: the server's API, which must hold
// every sample the board made at 100 Hz except the 4 s without a cable (e2e/faults.mjs).
// The own arm's latency (the sample leaving the simulated board -> the frame that draws
// it) goes to the metrics (`own_arm_latency_ms`). axe-core on every screen,
// a 390 px phone page following the same State, screenshots web/test-artifacts/app-NN-*.png
// (Firefox: app-firefox-NN-*.png, app-firefox-metrics.json, line `e2e-app-firefox: ...`).
//
//   node e2e/app.mjs          the real agent (TELEARM_AGENT_BIN, else built with cargo)
//   node e2e/app.mjs --browser firefox
//                             the same journey and checks in Firefox ESR (FIREFOX); run it
//                             under xvfb-run -a -s "-screen 0 1280x1024x24" (WebGL needs a display)
//   node e2e/app.mjs --bench  the own arm's latency benchmark: the same journey and checks
//                             of counts, sets and samples, but one page (the phone page
//                             closes once paired) and no screenshots or axe audits, which
//                             stall the page; line `e2e-app-bench: ...` (not counted by test.sh)
//   node e2e/app.mjs --mock   the app against e2e/mock-agent.mjs: a development run, NOT the
//                             real e2e; its summary line says MOCK and test.sh does not count it
import { spawn, spawnSync } from 'node:child_process';
import { createRequire } from 'node:module';
import fs from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import WebSocket from 'ws';
import { Http, makeRunner } from './lib.mjs';
import { browserArg, launchBrowser } from './browsers.mjs';
import { ART, BIN, DIST, PASSWORD, REPO, assert, createUser, sleep, startServer } from './setup.mjs';
import { startMock } from './mock-agent.mjs';
import { sampleGaps, startProxy } from './faults.mjs';

const MOCK = process.argv.includes('--mock');
const BROWSER = browserArg();
const BENCH = process.argv.includes('--bench');
const NAME = (BROWSER === 'chromium' ? 'app' : `app-${BROWSER}`) + (BENCH ? '-bench' : ''); // e2e-app, app-*.png; e2e-app-firefox, app-firefox-*.png
const LABEL = MOCK ? `e2e-${NAME} (MOCK agent, not the real e2e)` : `e2e-${NAME}`;
const metrics = { mock: MOCK, browser: BROWSER };
const problems = [];
fs.mkdirSync(ART, { recursive: true });
const { test, results } = makeRunner();
const AXE_SOURCE = fs.readFileSync(createRequire(import.meta.url).resolve('axe-core/axe.min.js'), 'utf8');
const PREFIX = MOCK ? `${NAME}-mock` : NAME;
// this run's screenshots only, PREFIX-NN-*.png (never the other browser's or the mock's)
for (const f of fs.readdirSync(ART)) if (new RegExp(`^${PREFIX}-\\d{2}-.*\\.png$`).test(f)) fs.rmSync(path.join(ART, f));

// ---- the agent ----------------------------------------------------------------------------

function agentBinary() {
  if (process.env.TELEARM_AGENT_BIN) return process.env.TELEARM_AGENT_BIN;
  const bin = path.join(process.env.CARGO_TARGET_DIR || path.join(REPO, 'target'), 'debug', 'telearm-agent');
  const r = spawnSync('cargo', ['build', '-q', '-p', 'telearm-agent'], { cwd: REPO, stdio: 'inherit' });
  if (r.status !== 0) throw new Error('cargo build -p telearm-agent failed');
  return bin;
}

/** Starts `telearm-agent app --simulate --no-browser`; resolves with its URL from the first stdout line. */
async function startAgent(configDir, frameLog) {
  const bin = agentBinary();
  assert(fs.existsSync(bin), `agent binary ${bin} missing`);
  // E2E_AGENT_ARGS: extra options for a development run (e.g. a faster simulated patient)
  const extra = (process.env.E2E_AGENT_ARGS || '').split(/\s+/).filter(Boolean);
  const proc = spawn(bin, ['app', '--simulate', '--no-browser', '--config-dir', configDir, '--simulate-frame-log', frameLog, ...extra], { stdio: ['ignore', 'pipe', 'pipe'], env: { ...process.env, RUST_LOG: process.env.RUST_LOG || 'warn' } });
  let stderr = '';
  proc.stderr.on('data', (d) => { stderr += d; });
  const url = await new Promise((resolve, reject) => {
    let out = '';
    const timer = setTimeout(() => reject(new Error(`agent printed no URL in 30 s; stderr: ${stderr.slice(-2000)}`)), 30000);
    proc.stdout.on('data', (d) => {
      out += d;
      const line = out.split('\n')[0];
      const m = out.includes('\n') && line.match(/^telearm app: (http:\/\/127\.0\.0\.1:\d+\/\?token=[0-9a-f]+)\s*$/);
      if (out.includes('\n')) {
        clearTimeout(timer);
        if (m) resolve(m[1]);
        else reject(new Error(`agent's first stdout line is not "telearm app: URL": ${JSON.stringify(line)}`));
      }
    });
    proc.on('exit', (code) => reject(new Error(`agent exited with ${code}: ${stderr.slice(-2000)}`)));
  });
  return { proc, url, stderr: () => stderr, close: async () => { proc.kill('SIGTERM'); await new Promise((r) => (proc.exitCode !== null ? r() : proc.once('exit', r))); } };
}

// ---- the server and the physician's side (the real API) -------------------------------------------

const PLAN = [
  { exercise: 'elbow_flexion', side: 'right', sets: 2, repetitions: 3, goal_deg: 110, tolerance_deg: 10, hold_s: null, rest_s: 20 },
  { exercise: 'shoulder_flexion', side: 'right', sets: 1, repetitions: 3, goal_deg: 80, tolerance_deg: 10, hold_s: null, rest_s: 10 },
];

async function clinic(tmp) {
  const db = path.join(tmp, 'telearm.db');
  createUser(db, 'dr_alvarez', 'Dr. Alvarez');
  const server = await startServer(db);
  const a = new Http(server.base);
  const me = await a.req('POST', '/api/v1/auth/login', { username: 'dr_alvarez', password: PASSWORD });
  a.csrf = me.csrf_token;
  const patient = await a.req('POST', '/api/v1/patients', { display_name: 'App Patient', birth_year: 1950 });
  const rx = await a.req('POST', `/api/v1/patients/${patient.id}/prescriptions`, { items: PLAN, sessions_per_week: 3 });
  const { code } = await a.req('POST', `/api/v1/patients/${patient.id}/pairing-codes`);
  return { server, a, patient, rx, code };
}

// ---- browser helpers ---------------------------------------------------------------------------

// the browser logs the refused wrong code (a 400 answer) as a console error: expected there only
let expect400 = false;
function watch(page, name) {
  page.on('console', (m) => {
    if (m.type() !== 'error') return;
    if (expect400 && /status of 400/.test(m.text())) return;
    problems.push(`${name}: console error: ${m.text()}`);
  });
  page.on('pageerror', (e) => problems.push(`${name}: page error: ${e.message}`));
}

let shotN = 0;
async function shot(page, name) {
  shotN += 1;
  const file = `${PREFIX}-${String(shotN).padStart(2, '0')}-${name}.png`;
  await page.screenshot({ path: path.join(ART, file), fullPage: true });
  return file;
}

async function axe(page, where) {
  if (!(await page.evaluate(() => typeof window.axe === 'object'))) await page.evaluate(AXE_SOURCE);
  const v = await page.evaluate(async () => {
    const r = await window.axe.run(document, { runOnly: ['wcag2a', 'wcag2aa', 'wcag21a', 'wcag21aa', 'best-practice'] });
    return r.violations.map((x) => `${x.id} (${x.impact}): ${x.help}; ${x.nodes.slice(0, 3).map((n) => n.target.join(' ')).join(', ')}`);
  });
  assert(v.length === 0, `axe on ${where}:\n    ${v.join('\n    ')}`);
}

async function onScreen(page, name, timeout = 120000) {
  await page.waitForFunction((n) => document.body.dataset.screen === n && document.body.dataset.ready === 'yes', name, { timeout });
}

const screenOf = (page) => page.evaluate(() => document.body.dataset.screen);
const activity = (page) => page.evaluate(() => window.__telearmApp.state && window.__telearmApp.state.activity);

/** Type and target sizes: body text >= 20 px, every button >= 48 x 48 px; nothing wider than the page. */
async function layoutCheck(page, where) {
  const r = await page.evaluate(() => {
    const small = [...document.querySelectorAll('button')].filter((b) => b.offsetParent !== null).map((b) => b.getBoundingClientRect()).filter((x) => x.width < 48 || x.height < 48).length;
    const texts = [...document.querySelectorAll('main p, main li, main label, main td, main th, main span')].filter((e) => e.offsetParent !== null && e.textContent.trim() && !e.closest('.sr-only'));
    const tiny = texts.filter((e) => parseFloat(getComputedStyle(e).fontSize) < 19.5).map((e) => `${e.tagName}.${e.className}: ${getComputedStyle(e).fontSize}`);
    // clientWidth, not innerWidth: Chromium's mobile emulation widens innerWidth to the
    // content, and Firefox's innerWidth includes the scroll bar
    return { small, tiny: tiny.slice(0, 5), overflow: document.documentElement.scrollWidth - document.documentElement.clientWidth };
  });
  assert(r.small === 0, `${where}: ${r.small} buttons smaller than 48 px`);
  assert(r.tiny.length === 0, `${where}: text under 20 px: ${r.tiny.join(', ')}`);
  assert(r.overflow <= 0, `${where}: page ${r.overflow} px wider than the ${await page.evaluate(() => window.innerWidth)} px window`);
}

// when the checks ran (wall ms): the own-arm latency is also given outside them (a
// screenshot and an axe audit stall the page for a moment)
const checkWindows = [];

/** Screenshot, axe and layout on the tablet page and (when it shows the same screen) the phone page. */
async function check(pages, name) {
  if (BENCH) return;
  const started = Date.now();
  try {
    await checkPages(pages, name);
  } finally {
    checkWindows.push([started, Date.now()]);
  }
}

async function checkPages(pages, name) {
  const [tablet, phone] = pages;
  await shot(tablet, name);
  await axe(tablet, `${name} (tablet)`);
  await layoutCheck(tablet, `${name} (tablet)`);
  if (phone && (await screenOf(phone)) === (await screenOf(tablet))) {
    await shot(phone, `${name}-phone`);
    await axe(phone, `${name} (phone)`);
    await layoutCheck(phone, `${name} (phone)`);
  }
}

async function press(page, selector) {
  // keyboard: focus and Enter, as a patient with a keyboard (or a switch) would
  await page.waitForSelector(`${selector}:not([disabled])`, { timeout: 30000 });
  await page.focus(selector);
  await page.keyboard.press('Enter');
}

// ---- the run -------------------------------------------------------------------------------------

async function main() {
  const tmp = fs.mkdtempSync(path.join(os.tmpdir(), 'telearm-app-e2e-'));
  let c = null, agent = null, browser = null;
  try {
    assert(fs.existsSync(path.join(DIST, 'app.html')), 'web/dist/app.html missing: npm run build');
    if (MOCK) {
      console.log('MOCK RUN: the app against e2e/mock-agent.mjs, not telearm-agent; nothing here is checked against the real agent or server');
      const m = await startMock({ speed: 1 });
      agent = { url: m.url, close: m.close, stderr: () => '' };
      c = { code: 'K7QM-2XPA', server: { base: 'http://127.0.0.1:9' }, clinicBase: 'http://127.0.0.1:9' };
    } else {
      assert(fs.existsSync(BIN), `server binary ${BIN} missing: cargo build -p telearm-server`);
      c = await clinic(tmp);
      // the agent reaches the clinic through a proxy the test can cut (the network down)
      c.proxy = await startProxy(c.server.base);
      c.clinicBase = c.proxy.base;
      c.frameLog = path.join(tmp, 'frames.log');
      agent = await startAgent(path.join(tmp, 'agent'), c.frameLog);
    }
    const token = new URL(agent.url).searchParams.get('token');
    const origin = new URL(agent.url).origin;
    const api = async (method, p, body) => {
      const res = await fetch(origin + p, { method, headers: { 'X-Telearm-Token': token, 'Content-Type': 'application/json' }, body: body === undefined ? undefined : JSON.stringify(body) });
      return { status: res.status, body: await res.json().catch(() => null) };
    };

    // an observer of the agent's event stream beside the page: every set and its count as
    // the agent announced them (the page's screenshots and checks take time, a set can
    // pass meanwhile)
    // lastT: the newest session time (us) of a sample with all seven angles while the
    // session records (where the cable pull's gap must start)
    // angleArrivals: board_t_us -> when the angles event reached this client (wall ms):
    // the agent's part of the own arm's latency, without the browser
    const observed = { sets: [], events: 0, recording: false, lastT: null, angleArrivals: new Map(), offlineQueuedMax: 0, onRest: null, onBoard: null };
    const observer = new WebSocket(`${origin.replace('http', 'ws')}/api/events?token=${token}`, { origin });
    observer.on('message', (data) => {
      let m;
      try { m = JSON.parse(String(data)); } catch { return; }
      observed.events += 1;
      if (m.type === 'angles') {
        if (observed.recording && m.angles_deg.every((x) => x !== null)) observed.lastT = m.t_us;
        if (observed.recording) observed.angleArrivals.set(m.board_t_us, performance.timeOrigin + performance.now());
        return;
      }
      // the set's last count comes as a spoken count ("3 / 3") right before the set ends
      // (the next State is already the rest): the app's counter takes it, so does this
      if (m.type === 'say' && m.key === 'count') {
        const s = observed.sets[observed.sets.length - 1];
        const n = parseInt(String(m.text), 10);
        if (s && Number.isFinite(n)) s.count = Math.max(s.count, n);
        return;
      }
      const a = m.type === 'state' && m.state && m.state.activity;
      if (m.type === 'state' && m.state) {
        const u = m.state.upload;
        if (u && u.state === 'offline') observed.offlineQueuedMax = Math.max(observed.offlineQueuedMax, u.queued || 0);
        if (observed.onBoard) observed.onBoard(m.state.board);
      }
      if (a && a.kind === 'session' && a.phase === 'rest' && a.next && observed.onRest) observed.onRest(a.next);
      if (a && a.kind === 'session' && ['set', 'rest', 'get_ready'].includes(a.phase)) observed.recording = true;
      if (!a || a.kind !== 'session' || a.phase !== 'set' || !a.set) return;
      const k = `${a.set.item_index}/${a.set.set_number}`;
      let s = observed.sets[observed.sets.length - 1];
      if (!s || s.k !== k) {
        s = { k, exercise: a.set.exercise, set_number: a.set.set_number, repetitions: a.set.repetitions, count: 0, shown: [] };
        observed.sets.push(s);
      }
      s.count = Math.max(s.count, a.count || 0);
    });
    await new Promise((r, j) => { observer.once('open', r); observer.once('error', j); });

    ({ browser } = await launchBrowser(BROWSER));
    metrics.browser_version = await browser.version();
    const tabletCtx = await browser.newContext({ viewport: { width: 1024, height: 768 } });
    const phoneCtx = await browser.newContext({ viewport: { width: 390, height: 844 }, deviceScaleFactor: 1, isMobile: true, hasTouch: true });
    const page = await tabletCtx.newPage();
    const phone = await phoneCtx.newPage();
    watch(page, 'tablet');
    watch(phone, 'phone');
    const pages = [page, phone];

    await test('the app loads from the agent; the token leaves the address bar; the API refuses a wrong token', async () => {
      const t0 = Date.now();
      await page.goto(agent.url);
      await onScreen(page, 'pairing', 20000);
      metrics.load_to_pairing_ms = Date.now() - t0;
      assert(!page.url().includes('token='), `token still in the address bar: ${page.url()}`);
      const bad = await fetch(`${origin}/api/state`, { headers: { 'X-Telearm-Token': 'nope' } });
      assert(bad.status === 401, `wrong token: ${bad.status}`);
      // the phone page comes from a pairing link: server and code prefilled
      await phone.goto(`${agent.url}&server=${encodeURIComponent(c.clinicBase)}&code=${c.code}`);
      await onScreen(phone, 'pairing', 20000);
      const pre = await phone.evaluate(() => [document.getElementById('server').value, document.getElementById('code').value]);
      assert(pre[0] === c.clinicBase && pre[1] === c.code, `prefill ${pre}`);
      await check(pages, 'pairing');
    });

    await test('pairing: a wrong code is refused in the agent\'s plain words; the right one pairs', async () => {
      // the words the API gives for a wrong code, asked directly, must be what the page shows
      const wrong = await api('POST', '/api/pair', { server: c.clinicBase, code: 'AAAA-AAAA' });
      assert(wrong.status >= 400 && wrong.body && wrong.body.error && wrong.body.error.code === 'wrong_code', `wrong code: ${JSON.stringify(wrong)}`);
      await page.focus('#server');
      await page.keyboard.type(c.clinicBase);
      await page.keyboard.press('Tab');
      await page.keyboard.type('aaaa aaaa');
      expect400 = true;
      await page.keyboard.press('Enter');
      await page.waitForFunction(() => document.querySelector('[data-error]') && document.querySelector('[data-error]').textContent.length > 0, null, { timeout: 30000 });
      expect400 = false;
      const shown = await page.textContent('[data-error]');
      assert(shown === wrong.body.error.message, `page says ${JSON.stringify(shown)}, API says ${JSON.stringify(wrong.body.error.message)}`);
      assert(!/os error|io:|ECONN/i.test(shown), `not plain words: ${shown}`);
      await check(pages, 'pairing-wrong-code');
      await page.fill('#code', c.code.toLowerCase());
      await page.keyboard.press('Enter');
      await onScreen(page, 'home', 60000);
      await onScreen(phone, 'home', 20000);
      if (BENCH) {
        // one page draws from now on (the phone page's two 3D views would share the CPU)
        await phone.close();
        pages.pop();
      }
    });

    await test('home: board, sensors, calibration missing, the clinic\'s two-exercise plan', async () => {
      // the agent fetches the plan after pairing: wait for it in the agent's own State
      const seenPlans = [];
      let st = null;
      for (let i = 0; i < 300; i++) {
        st = (await api('GET', '/api/state')).body;
        const n = st && st.plan && st.plan.items ? st.plan.items.length : null;
        if (seenPlans[seenPlans.length - 1] !== n) seenPlans.push(n);
        if (n === 2) break;
        await sleep(200);
      }
      assert(st.plan && st.plan.items.length === 2, `the agent's plan never had the two items; plan item counts seen: ${JSON.stringify(seenPlans)}; State: ${JSON.stringify(st)}`);
      assert(st.paired && st.paired.server, 'not paired');
      assert(st.plan.items.map((i) => i.exercise).join() === 'elbow_flexion,shoulder_flexion', `plan ${JSON.stringify(st.plan.items.map((i) => i.exercise))}`);
      await page.waitForFunction(() => document.querySelectorAll('.plan-list li').length === 2, null, { timeout: 10000 })
        .catch(async () => { throw new Error(`the page does not show the plan; page State plan: ${JSON.stringify(await page.evaluate(() => window.__telearmApp.state.plan))}`); });
      assert((await page.isDisabled('[data-action=start]')) === (st.calibration.status === 'missing'), 'start enabled without a calibration');
      await check(pages, 'home');
    });

    await test('calibration: the six sides with per-sensor progress, the turning, done', async () => {
      await press(page, '[data-action=calibrate]');
      await onScreen(page, 'calibration', 20000);
      await page.waitForSelector('.faces .face', { timeout: 20000 });
      // some side done for every sensor before the picture is taken
      await page.waitForFunction(() => document.querySelectorAll('.mark[data-done=yes]').length >= 4, null, { timeout: 120000 });
      await check(pages, 'calibration-sides');
      await page.waitForSelector('.sensor-progress progress', { timeout: 180000 });
      await page.waitForFunction(() => [...document.querySelectorAll('.sensor-progress progress')].some((p) => p.value > 0), null, { timeout: 120000 });
      await check(pages, 'calibration-turning');
      await page.waitForSelector('[data-action=cal-done]', { timeout: 180000 });
      await check(pages, 'calibration-done');
      await press(page, '[data-action=cal-done]');
      await onScreen(page, 'home', 20000);
      const cal = await page.evaluate(() => window.__telearmApp.state.calibration);
      assert(cal.status === 'fresh', `calibration ${JSON.stringify(cal)}`);
    });

    const seen = { sets: [], restSkipped: false, reloads: 0, cues: 0 };
    await test('session: pain before, sensor picture, pose with countdown and stillness, raise', async () => {
      await press(page, '[data-action=start]');
      await onScreen(page, 'pain_before', 5000);
      await check([page], 'pain-before');
      await press(page, '[data-pain="3"]');
      await press(page, '[data-action=pain-next]');
      await onScreen(page, 'placement', 5000);
      await check([page], 'placement');
      await press(page, '[data-action=session-start]');
      await onScreen(page, 'pose', 30000);
      await page.waitForFunction(() => /\d/.test(document.querySelector('[data-countdown]').textContent), null, { timeout: 10000 });
      await check(pages, 'pose');
      await onScreen(page, 'raise', 60000);
      await check(pages, 'raise');
    });

    const faults = { offline: null, cable: null };
    /** Problem boxes the page shows now. */
    const problemsShown = (p) => p.evaluate(() => [...document.querySelectorAll('[data-problem]')].map((e) => e.dataset.problem));
    /** From now on the page records every problem box that appears (window.__problemsSeen). */
    const recordProblems = (p) => p.evaluate(() => {
      if (window.__problemsSeen) return;
      window.__problemsSeen = [];
      const note = () => {
        for (const e of document.querySelectorAll('[data-problem]')) {
          if (!window.__problemsSeen.some((x) => x.key === e.dataset.problem)) window.__problemsSeen.push({ key: e.dataset.problem, at: Date.now() });
        }
      };
      new MutationObserver(note).observe(document.body, { childList: true, subtree: true });
      note();
    });
    /**
     * The faults, driven by timers and by the event stream, not by this loop (whose
     * screenshots and audits can take most of a rest on a loaded machine): the clinic's
     * network goes down during the first set (after the reload) and comes back 12 s later;
     * the board's cable is pulled the moment the agent announces the rest before the second
     * exercise (the simulated patient waits out the rest: no repetition is lost) and
     * plugged back 4 s later. The page records the problem boxes it shows; this loop only
     * takes their screenshots when it sees them.
     */
    const startOffline = async () => {
      await recordProblems(page);
      c.proxy.cut();
      faults.offline = { cut_at: Date.now(), restored_at: null, shot: false };
      setTimeout(() => { c.proxy.restore(); faults.offline.restored_at = Date.now(); }, 12000);
    };
    observed.onRest = (next) => {
      if (faults.cable || !faults.offline || next.exercise !== 'shoulder_flexion') return;
      faults.cable = { pulled_at: Date.now(), last_t_us: observed.lastT, plugged_at: null, back_at: null, shot: false, errors: [] };
      const cab = faults.cable;
      api('POST', '/api/simulate/cable', { plugged: false }).then((r) => {
        if (r.status !== 200) cab.errors.push(`pull: ${JSON.stringify(r)}`);
        setTimeout(() => {
          api('POST', '/api/simulate/cable', { plugged: true }).then((r2) => {
            if (r2.status !== 200) cab.errors.push(`plug: ${JSON.stringify(r2)}`);
            cab.plugged_at = Date.now();
          }, (e) => cab.errors.push(`plug: ${e}`));
        }, 4000);
      }, (e) => cab.errors.push(`pull: ${e}`));
    };
    observed.onBoard = (board) => {
      const cab = faults.cable;
      if (cab && cab.plugged_at !== null && cab.back_at === null && board && board.connected) cab.back_at = Date.now();
    };
    async function faultStep(screen) {
      if (!faults.offline && screen === 'set' && seen.reloads === 1) await startOffline();
      const off = faults.offline;
      if (off && off.restored_at === null && !off.shot && (await problemsShown(page)).includes('offline')) {
        off.shot = true;
        await check(pages, 'offline');
      }
      const cab = faults.cable;
      if (cab && cab.plugged_at === null && !cab.shot && (await problemsShown(page)).includes('board_unplugged')) {
        cab.shot = true;
        await check(pages, 'cable-pulled');
      }
    }

    await test('every set of the plan: demonstration and own arm, the count, rest with "I\'m ready", a reload mid-set, the network down, the cable pulled', async () => {
      const deadline = Date.now() + 600000;
      const shotSets = new Set();
      seen.sets = observed.sets;
      seen.shown = [];
      let away = null; // since when the page shows no session screen (a stalled agent)
      while (Date.now() < deadline) {
        const screen = await screenOf(page);
        const a = await activity(page);
        if (screen === 'pain_after') break;
        if (['connecting', 'pose', 'raise', 'get_ready', 'rest', 'set'].includes(screen)) away = null;
        else if (away === null) away = Date.now();
        else if (Date.now() - away > 30000) throw new Error(`the session left its screens: the page shows ${screen} for 30 s (activity ${JSON.stringify(a)})`);
        if (screen === 'set' && a && a.set) {
          const k = `${a.set.item_index}/${a.set.set_number}`;
          // read without waiting: the set may just have ended (a waiting read would sit out the rest)
          const text = await page.evaluate(() => (document.querySelector('[data-count]') || {}).textContent || '');
          if (text && !seen.shown.includes(text)) seen.shown.push(text);
          if (a.count >= 1 && !shotSets.has(k)) {
            shotSets.add(k);
            // both 3D views drawn
            await page.waitForFunction(() => document.querySelectorAll('.stage canvas').length === 2, null, { timeout: 20000 })
              .catch(() => { throw new Error('the set screen did not get both 3D views (demonstration and own arm)'); });
            await check(pages, `set-${a.set.exercise}-${a.set.set_number}`);
            if (seen.reloads === 0) {
              // a reload shows the same set (the token comes back from sessionStorage)
              await page.reload();
              await page.waitForFunction(() => document.body.dataset.ready === 'yes' && ['set', 'rest', 'get_ready', 'pain_after'].includes(document.body.dataset.screen), null, { timeout: 20000 });
              seen.reloads += 1;
            }
          }
        } else if ((screen === 'rest' || screen === 'get_ready') && a && a.next) {
          const k = `${screen}-${a.next.item_index}/${a.next.set_number}`;
          if (!seen[k]) {
            seen[k] = true;
            await page.waitForSelector('.stage canvas', { timeout: 20000 });
            await check(pages, `${screen}-${a.next.exercise}-${a.next.set_number}`);
            if (screen === 'rest' && !seen.restSkipped) {
              const before = a.seconds_left;
              await press(page, '[data-action=ready]');
              await page.waitForFunction(() => document.body.dataset.screen === 'set', null, { timeout: 15000 });
              seen.restSkipped = true;
              metrics.rest_skipped_with_seconds_left = before;
            }
          }
        }
        if (!MOCK) await faultStep(screen);
        await sleep(150);
      }
      await onScreen(page, 'pain_after', 5000);
      seen.cues = await page.evaluate(() => window.__telearmApp.cueLog.length);
      metrics.sets_seen = seen.sets.map((s) => ({ exercise: s.exercise, set: s.set_number, count: s.count }));
      metrics.cues = seen.cues;
      metrics.cue_log = await page.evaluate(() => window.__telearmApp.cueLog.map((c) => `${c.cue}:${c.text}`));
      metrics.spoken = await page.evaluate(() => window.__telearmApp.speaker.spoken.length);
      metrics.speech_available = await page.evaluate(() => window.__telearmApp.speaker.available);
      const planned = PLAN.flatMap((p) => Array.from({ length: p.sets }, (_, i) => `${p.exercise}#${i + 1}`));
      if (!MOCK) assert(seen.sets.map((s) => `${s.exercise}#${s.set_number}`).join() === planned.join(), `sets ${seen.sets.map((s) => `${s.exercise}#${s.set_number}`)} vs plan ${planned}`);
      assert(seen.restSkipped, 'no rest was seen to skip');
      assert(seen.reloads === 1, 'no reload mid-set');
      for (const s of seen.sets) assert(s.count >= 1, `${s.exercise} set ${s.set_number}: no repetition counted`);
      assert(seen.shown.length > 0 && seen.shown.every((x) => /^\d+ of \d+$/.test(x)), `count texts ${seen.shown}`);
      assert(seen.cues > 0, 'no cue arrived');
      if (!MOCK) {
        const rel = (x, t0) => (x === null ? null : (x - t0) / 1000);
        const off = faults.offline;
        const cab = faults.cable;
        const seenOnPage = await page.evaluate(() => window.__problemsSeen || []);
        const shownAt = (key) => { const x = seenOnPage.find((p) => p.key === key); return x ? x.at : null; };
        metrics.faults = {
          offline: off && { shown_after_s: rel(shownAt('offline'), off.cut_at), restored_after_s: rel(off.restored_at, off.cut_at), queued_max: observed.offlineQueuedMax, screenshot: off.shot },
          cable: cab && { shown_after_s: rel(shownAt('board_unplugged'), cab.pulled_at), plugged_after_s: rel(cab.plugged_at, cab.pulled_at), back_after_plug_s: rel(cab.back_at, cab.plugged_at), screenshot: cab.shot, errors: cab.errors },
        };
        assert(off && off.restored_at !== null, `the network was not cut and restored during the sets: ${JSON.stringify(metrics.faults)}`);
        assert(shownAt('offline') !== null, `the page never said the clinic cannot be reached: ${JSON.stringify(metrics.faults)}`);
        assert(observed.offlineQueuedMax > 0, `offline, nothing was queued: ${JSON.stringify(metrics.faults)}`);
        assert(cab && cab.plugged_at !== null && cab.errors.length === 0, `the cable was not pulled and plugged back during the rest: ${JSON.stringify(metrics.faults)}`);
        assert(shownAt('board_unplugged') !== null, `the page never said the board is unplugged: ${JSON.stringify(metrics.faults)}`);
        assert(cab.back_at !== null, `after the cable was plugged back the agent never had the board again: ${JSON.stringify(metrics.faults)}`);
      }
    });

    const summary = { rows: [] };
    await test('pain after, summary: done vs planned per set, uploaded', async () => {
      await check(pages, 'pain-after');
      await press(page, '[data-pain="2"]');
      await press(page, '[data-action=finish]');
      await onScreen(page, 'summary', 30000);
      const rows = summary.rows = await page.$$eval('table.summary tbody tr', (trs) => trs.map((tr) => ({ exercise: tr.dataset.exercise, set: Number(tr.dataset.set), done: Number(tr.querySelector('[data-done]').dataset.done) })));
      assert(rows.length === seen.sets.length, `${rows.length} summary rows, ${seen.sets.length} sets seen`);
      // the count the patient saw last on each set screen is the set's count in the summary
      // (the agent must send the set's final count before it ends the set)
      for (const [i, r] of rows.entries()) assert(r.done === seen.sets[i].count, `summary ${r.exercise} set ${r.set}: ${r.done} done, but the agent's last count of that set (State or spoken, what the screen showed) had ${seen.sets[i].count}`);
      metrics.summary = rows;
      metrics.summary_upload = await page.getAttribute('[data-upload]', 'data-upload');
      // the network came back during the sets: everything queued offline has gone
      if (!MOCK) assert(metrics.summary_upload === 'uploaded', `summary says ${metrics.summary_upload}`);
      await check(pages, 'summary');
    });

    if (!MOCK) {
      await test("the own arm's latency: the sample leaving the board -> the frame that draws it", async () => {
        // written by the agent when the session ended (--simulate-frame-log)
        for (let i = 0; i < 100 && !fs.existsSync(c.frameLog); i++) await sleep(100);
        const left = new Map();
        for (const line of fs.readFileSync(c.frameLog, 'utf8').split('\n')) {
          const [b, w] = line.split(' ').map(Number);
          if (Number.isFinite(b) && Number.isFinite(w)) left.set(b, w / 1000);
        }
        const drawn = await page.evaluate(() => window.__telearmApp.ownArmFrames);
        const all = [];
        const quiet = [];
        const toPage = []; // the sample leaving the board -> its event in the page
        const inPage = []; // its event in the page -> the frame that draws it
        let unknown = 0;
        for (const [b, at, arrived] of drawn) {
          const t = left.get(b);
          if (t === undefined) { unknown += 1; continue; }
          const ms = at - t;
          all.push(ms);
          toPage.push(arrived - t);
          inPage.push(at - arrived);
          if (!checkWindows.some(([s, e]) => at >= s && at <= e + 500)) quiet.push(ms);
        }
        const stats = (v) => {
          const s = [...v].sort((x, y) => x - y);
          const q = (p) => (s.length ? Math.round(s[Math.min(s.length - 1, Math.round((s.length - 1) * p))] * 10) / 10 : null);
          return { n: s.length, p50: q(0.5), p95: q(0.95), p99: q(0.99), max: q(1), min: q(0) };
        };
        // the agent alone: the sample leaving the board -> its event at a node client
        const toClient = [];
        for (const [b, at] of observed.angleArrivals) if (left.has(b)) toClient.push(at - left.get(b));
        const cost = await page.evaluate(() => window.__telearmApp.frameCostMs);
        metrics.own_arm_latency_ms = { all: stats(all), outside_checks: stats(quiet), board_to_page: stats(toPage), page_to_frame: stats(inPage), board_to_event_client: stats(toClient), frame_cost: stats(cost), frames_not_in_the_board_log: unknown, frame_log_samples: left.size };
        const o = metrics.own_arm_latency_ms;
        console.log(`  own arm latency, board -> drawn frame (ms): ${JSON.stringify(o.all)}; outside the screenshot/axe checks ${JSON.stringify(o.outside_checks)}`);
        console.log(`    parts: board -> page ${JSON.stringify(o.board_to_page)}; page -> frame ${JSON.stringify(o.page_to_frame)}; board -> a node client of the event stream ${JSON.stringify(o.board_to_event_client)}; a frame's drawing ${JSON.stringify(o.frame_cost)}`);
        assert(all.length >= 20, `only ${all.length} own-arm frames traced to the board (${unknown} not in its log of ${left.size})`);
        // the two clocks agree (the board's log and the page's are the same wall clock; a
        // frame cannot be drawn before its sample left the board). 20 ms of slack: Firefox's
        // performance.timeOrigin was seen 10 ms off; a wrong mapping is off by seconds
        assert(stats(all).min >= -20, `a frame drawn ${-stats(all).min} ms before its sample left the board: the mapping is wrong`);
      });
    }

    if (!MOCK) {
      await test('the server has the session: its sets marked with the agent\'s counts of the summary, pain before and after', async () => {
        const sessions = await c.a.req('GET', `/api/v1/patients/${c.patient.id}/sessions`);
        assert(sessions.length === 1, `${sessions.length} sessions on the server`);
        const s = sessions[0];
        assert(s.ended_at_ms !== null, 'the session has not ended on the server');
        assert(s.pain_before === 3 && s.pain_after === 2, `pain ${s.pain_before}/${s.pain_after}`);
        const rom = await c.a.req('GET', `/api/v1/sessions/${s.id}/rom`);
        const serverSets = (rom.rom && rom.rom.sets) || [];
        const marked = serverSets.filter((x) => x.source === 'marked');
        metrics.server_sets = marked.map((x) => ({ exercise: x.exercise, set: x.set_number, agent_repetitions: x.agent_repetitions, repetitions: x.repetitions }));
        assert(marked.length === seen.sets.length, `${marked.length} marked sets on the server, ${seen.sets.length} in the app; the server's sets: ${JSON.stringify(serverSets.map((x) => ({ source: x.source, exercise: x.exercise, set_number: x.set_number, agent_repetitions: x.agent_repetitions })))}`);
        for (const [i, x] of marked.entries()) {
          const app = seen.sets[i];
          const row = summary.rows[i];
          assert(x.exercise === app.exercise && x.set_number === app.set_number, `set ${i}: server ${x.exercise}#${x.set_number}, app ${app.exercise}#${app.set_number}`);
          assert(row && x.agent_repetitions === row.done, `set ${i} (${x.exercise}#${x.set_number}): server has ${x.agent_repetitions} repetitions from the agent, the app's summary ${row && row.done}`);
          assert(x.completed === true, `set ${i}: not completed on the server`);
        }
      });

      await test('nothing lost: the server holds every 100 Hz sample but those of the 4 s without a cable, the offline ones too', async () => {
        const [s] = await c.a.req('GET', `/api/v1/patients/${c.patient.id}/sessions`);
        const stored = await c.a.req('GET', `/api/v1/sessions/${s.id}/samples`);
        const g = sampleGaps(stored.map((x) => x.t_us));
        const cab = faults.cable;
        metrics.stored = { samples: g.samples, gaps: g.gaps, bad_steps: g.badSteps, cable_pulled_s: (cab.plugged_at - cab.pulled_at) / 1000, last_t_us_before_pull: cab.last_t_us };
        assert(g.badSteps === 0, `${g.badSteps} steps that are neither 10 ms nor a gap (a duplicate or a step back): ${JSON.stringify(metrics.stored)}`);
        assert(g.gaps.length === 1, `${g.gaps.length} gaps in the stored samples, only the cable pull's expected: ${JSON.stringify(metrics.stored)}`);
        const [gap] = g.gaps;
        const pulledS = (cab.plugged_at - cab.pulled_at) / 1000;
        const gapS = (gap.to_us - gap.from_us) / 1e6;
        assert(cab.last_t_us !== null && gap.from_us >= cab.last_t_us - 100000 && gap.from_us <= cab.last_t_us + 2e6, `the gap starts at ${gap.from_us} us, the cable was pulled after ${cab.last_t_us} us`);
        assert(gapS >= pulledS - 1 && gapS <= pulledS + 5, `the gap is ${gapS} s, the cable was out ${pulledS} s`);
      });
    }

    await test('back home, switch to Spanish: the app speaks Spanish and the agent keeps it', async () => {
      await press(page, '[data-action=close-summary]');
      await onScreen(page, 'home', 20000);
      await press(page, '[data-lang=es]');
      await page.waitForFunction(() => document.documentElement.lang === 'es' && document.querySelector('h1').textContent === 'Sus ejercicios de hoy', null, { timeout: 10000 });
      const st = await api('GET', '/api/state');
      assert(st.body.language === 'es', `agent language ${st.body.language}`);
      await page.waitForFunction(() => document.querySelector('[data-action=start]').textContent === 'Empezar la sesión de hoy', null, { timeout: 10000 });
      if (!BENCH) await phone.waitForFunction(() => document.documentElement.lang === 'es', null, { timeout: 10000 });
      await check(pages, 'home-es');
      // Spanish from the start: the pain question
      await press(page, '[data-action=start]');
      await onScreen(page, 'pain_before', 5000);
      assert((await page.textContent('h1')) === '¿Cuánto dolor tiene ahora en el brazo?', 'pain question not in Spanish');
      await check([page], 'pain-before-es');
    });

    if (!MOCK) {
      await test("the patient's choice of Spanish reaches the server", async () => {
        let lang = null;
        for (let i = 0; i < 50 && lang !== 'es'; i++) {
          const p = await c.a.req('GET', `/api/v1/patients/${c.patient.id}`);
          lang = (p.clinical && p.clinical.language) || p.language || null;
          if (lang !== 'es') await sleep(200);
        }
        assert(lang === 'es', `server has the patient's language ${lang}`);
      });
    }

    observer.close();
    await test('no console or page errors', async () => {
      assert(problems.length === 0, problems.join('\n'));
    });
  } catch (e) {
    results.push({ name: 'set-up', ok: false, error: e });
    console.log(`not ok - set-up\n  ${String(e && e.stack ? e.stack : e).split('\n').slice(0, 8).join('\n  ')}`);
  } finally {
    if (browser) await browser.close().catch(() => {});
    if (agent) await agent.close().catch(() => {});
    if (c && c.proxy) await c.proxy.close().catch(() => {});
    if (c && c.server && c.server.proc) {
      c.server.proc.kill('SIGTERM');
      await new Promise((r) => (c.server.proc.exitCode !== null ? r() : c.server.proc.once('exit', r)));
    }
    fs.rmSync(tmp, { recursive: true, force: true });
  }
  fs.writeFileSync(path.join(ART, `${PREFIX}-metrics.json`), JSON.stringify(metrics, null, 2));
  const passed = results.filter((r) => r.ok).length;
  const failed = results.length - passed;
  console.log(`${LABEL}: ${passed} passed, ${failed} failed`);
  process.exit(failed ? 1 : 0);
}

main();
