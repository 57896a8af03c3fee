// End-to-end test of the web app in headless Chromium against the real telearm-server
// binary: a fresh database, two physician accounts made with the server's admin CLI, a
// patient, a pairing and an agent-like client that uploads sessions with known angles
// over the real ingest protocol. Screenshots go to web/test-artifacts/ (not committed);
// the measured figures to web/test-artifacts/metrics.json.
//
// Usage: node e2e/run.mjs   (env TELEARM_SERVER_BIN, CHROMIUM, E2E_ARTIFACTS override)
import { spawnSync } from 'node:child_process';
import { createRequire } from 'node:module';
import fs from 'node:fs';
import path from 'node:path';
import { launchBrowser, makeRunner } from './lib.mjs';
import { ART, PASSWORD, assert, comparePlayout, demoServer, exerciseAngles, sleep, startStream } from './setup.mjs';
import { formatDeg, parseDeg, signed, JOINT_KEYS } from '../src/joints.js';

const metrics = {};
const problems = []; // console errors and page errors, across all pages

fs.mkdirSync(ART, { recursive: true });
const { test, results } = makeRunner();

// ---- browser helpers -------------------------------------------------------------------

function watch(page, name) {
  page.on('console', (m) => {
    if (m.type() === 'error') problems.push(`${name}: console error: ${m.text()}`);
  });
  page.on('pageerror', (e) => problems.push(`${name}: page error: ${e.message}`));
  page.on('requestfailed', (r) => {
    if (!r.url().includes('/live')) problems.push(`${name}: request failed: ${r.url()} ${r.failure()?.errorText}`);
  });
}

async function ready(page) {
  await page.waitForFunction(() => document.body.dataset.ready === 'yes', null, { timeout: 20000 });
}

async function shot(page, name) {
  await page.screenshot({ path: path.join(ART, `${name}.png`), fullPage: true });
}

async function login(page, base, username) {
  await page.goto(`${base}/#/login`);
  await page.waitForSelector('#username');
  // keyboard only: the login form must work without a mouse
  await page.focus('#username');
  await page.keyboard.type(username);
  await page.keyboard.press('Tab');
  await page.keyboard.type(PASSWORD);
  await page.keyboard.press('Enter');
  await page.waitForFunction(() => location.hash.startsWith('#/patients') && document.body.dataset.ready === 'yes', null, { timeout: 20000 });
}

async function readouts(page) {
  return page.$$eval('td[data-joint]', (tds) => Object.fromEntries(tds.map((td) => [td.dataset.joint, Number(td.dataset.deg)])));
}

async function canvasShot(page) {
  return page.locator('.arm-stage canvas').first().screenshot();
}

function differingPixels(a, b) {
  // PNG bytes differ if and only if the pixels differ (same encoder, same size); count
  // differing bytes as a cheap proxy for how much changed.
  if (a.length !== b.length) return Math.max(a.length, b.length);
  let n = 0;
  for (let i = 0; i < a.length; i++) if (a[i] !== b[i]) n++;
  return n;
}

// axe-core (Deque's accessibility engine, from npm) against WCAG 2.0/2.1 A and AA and its
// best practices: labels and names, contrast, landmarks, roles, keyboard reachability of
// what it can see. Evaluated through the DevTools protocol, which the page's
// Content-Security-Policy does not govern (an injected <script> would be refused).
const AXE_SOURCE = fs.readFileSync(createRequire(import.meta.url).resolve('axe-core/axe.min.js'), 'utf8');

async function axeViolations(pg) {
  if (!(await pg.evaluate(() => typeof window.axe === 'object'))) await pg.evaluate(AXE_SOURCE);
  return pg.evaluate(async () => {
    const r = await window.axe.run(document, { runOnly: ['wcag2a', 'wcag2aa', 'wcag21a', 'wcag21aa', 'best-practice'] });
    return r.violations.map((v) => `${v.id} (${v.impact}): ${v.help}; ${v.nodes.slice(0, 3).map((n) => n.target.join(' ')).join(', ')}`);
  });
}

// ---- the run -----------------------------------------------------------------------------

async function main() {
  // demo data through the real API (e2e/setup.mjs): a patient of dr_alvarez with a
  // prescription and three past sessions
  const demo = await demoServer();
  const { base, a, patient, agent } = demo;
  let browser;
  try {
    const progress = await a.req('GET', `/api/v1/patients/${patient.id}/progress`);
    const elbowJoint = progress.joints.find((j) => j.joint === 'elbow_flexion');
    assert(elbowJoint.points.length === 3, `server has ${elbowJoint.points.length} elbow sessions, expected 3`);
    const elbowEx = progress.exercises.find((e) => e.exercise === 'elbow_flexion');
    assert(elbowEx && elbowEx.sessions.length === 3, `server has ${elbowEx && elbowEx.sessions.length} elbow flexion sessions, expected 3`);
    const elbow = elbowEx.trend;

    ({ browser } = await launchBrowser());
    const ctxA = await browser.newContext({ viewport: { width: 1280, height: 900 } });
    const page = await ctxA.newPage();
    watch(page, 'physician A');

    await test('login page renders and logs in with the keyboard', async () => {
      await page.goto(`${base}/`);
      await page.waitForSelector('#username');
      await shot(page, '01-login');
      const t0 = Date.now();
      await login(page, base, 'dr_alvarez');
      metrics.login_to_patient_list_ms = Date.now() - t0;
      await page.waitForSelector(`tr[data-patient="${patient.id}"]`);
      await shot(page, '02-patients');
    });

    await test('cache headers: the shell is revalidated, hashed assets are immutable', async () => {
      const shell = await fetch(`${base}/`);
      assert(shell.headers.get('cache-control') === 'no-cache', `index.html: Cache-Control ${shell.headers.get('cache-control')}`);
      const html = await shell.text();
      const asset = html.match(/src="\.?(\/assets\/[^"]+\.js)"/);
      assert(asset, 'no hashed script in index.html');
      const js = await fetch(base + asset[1]);
      assert(js.ok, `${asset[1]}: HTTP ${js.status}`);
      assert(js.headers.get('cache-control') === 'public, max-age=31536000, immutable', `${asset[1]}: Cache-Control ${js.headers.get('cache-control')}`);
      const deep = await fetch(`${base}/assets/not-a-file`);
      assert(deep.headers.get('cache-control') !== 'public, max-age=31536000, immutable', 'the index.html fallback under /assets/ is immutable');
    });

    await test('patient list shows each exercise\'s latest completed value vs goal from the server', async () => {
      const li = page.locator(`tr[data-patient="${patient.id}"] li[data-exercise="elbow_flexion"]`);
      const txt = await li.textContent();
      assert(txt.includes(formatDeg(elbow.latest_deg)), `list shows "${txt}", server latest ${elbow.latest_deg}`);
      assert(txt.includes('goal 120°'), `goal missing in "${txt}"`);
      assert((await page.$$(`tr[data-patient="${patient.id}"] li[data-exercise]`)).length === 1, 'another exercise is listed');
    });

    await test('patient page: per-exercise progress, pain and QuickDASH with the server numbers', async () => {
      const t0 = Date.now();
      await page.click(`tr[data-patient="${patient.id}"] a`);
      await ready(page);
      await page.waitForSelector('figure.chart[data-exercise="elbow_flexion"] canvas');
      metrics.patient_page_load_ms = Date.now() - t0;
      const row = await page.textContent('tr[data-exercise="elbow_flexion"]');
      for (const v of [elbow.first_deg, elbow.latest_deg, elbow.best_deg]) assert(row.includes(formatDeg(v)), `row "${row}" lacks ${formatDeg(v)}`);
      assert(row.includes(signed(elbow.change_deg)), `row "${row}" lacks the change ${signed(elbow.change_deg)}`);
      assert(row.includes(`${elbowEx.sets_reaching_goal} of ${elbowEx.sets_with_goal} sets`), `row "${row}" lacks the goal share`);
      const latest = await page.getAttribute('tr[data-exercise="elbow_flexion"] .latest', 'data-deg');
      assert(Number(latest) === elbow.latest_deg, `latest ${latest}, server ${elbow.latest_deg}`);
      assert((await page.$$('tr[data-exercise]')).length === 1, 'an exercise without completed sets or plan is shown');
      const pain = await page.textContent('figure[data-chart="pain"] figcaption');
      const lastPain = progress.pain.at(-1);
      assert(pain.includes(`before ${lastPain.before}, after ${lastPain.after}`), `pain caption "${pain}" vs ${JSON.stringify(lastPain)}`);
      assert(await page.$('figure[data-chart="pain"] canvas'), 'no pain chart');
      const sessions = await page.$$('tr[data-session]');
      assert(sessions.length === 3, `${sessions.length} session rows`);
      const s0 = await page.textContent('tr[data-session] td:nth-child(3)');
      assert(s0.includes('Elbow flexion × 1'), `session row names "${s0}"`);
      await shot(page, '03-patient');
    });

    await test('clinical context and dated notes with their author are saved', async () => {
      await page.fill('#cl-diagnosis', 'Ischaemic stroke, left hemisphere');
      await page.fill('#cl-icd10', 'bad');
      await page.selectOption('#cl-affected', 'right');
      await page.selectOption('#cl-dominant', 'right');
      await page.click('text=Save clinical context');
      await page.waitForSelector('form.clinical p.error');
      const err = await page.textContent('form.clinical p.error');
      assert(/ICD-10/i.test(err), `bad ICD-10 message "${err}"`);
      await page.fill('#cl-icd10', 'I63.9');
      await page.click('text=Save clinical context');
      await page.waitForSelector('form.clinical p.ok');
      const pt = await a.req('GET', `/api/v1/patients/${patient.id}`);
      assert(pt.diagnosis === 'Ischaemic stroke, left hemisphere' && pt.icd10 === 'I63.9' && pt.affected_side === 'right' && pt.dominant_side === 'right', JSON.stringify(pt));
      await page.fill('#note-body', 'Tolerates three sets well; progress elbow goal next week.');
      await page.click('text=Add note');
      await page.waitForSelector('ol.notes li[data-note]');
      const note = await page.textContent('ol.notes li[data-note]');
      assert(note.includes('Dr. Alvarez') && note.includes('Tolerates three sets'), `note "${note}"`);
      const notes = await a.req('GET', `/api/v1/patients/${patient.id}/notes`);
      assert(notes.length === 1 && notes[0].author_name === 'Dr. Alvarez', JSON.stringify(notes));
    });

    await test('device pairing shows a one-time code, a pairing link and what to read to the patient', async () => {
      await page.click('text=Pair a device');
      await page.waitForSelector('.code[data-code]');
      const c = await page.getAttribute('.code', 'data-code');
      assert(/^[0-9A-Z]{4}-[0-9A-Z]{4}$/.test(c), `code ${c}`);
      // the link the patient's app opens (telearm-agent app --pair-link URL): this server and the code
      const link = await page.getAttribute('a.pair-link', 'href');
      assert(link === `telearm://pair?server=${encodeURIComponent(base)}&code=${c}`, `pairing link ${link}`);
      const q = new URLSearchParams(link.slice(link.indexOf('?') + 1));
      assert(q.get('server') === base && q.get('code') === c, `link fields ${[...q]}`);
      const steps = await page.textContent('ol.pair-steps');
      assert(steps.includes('Install telearm') && steps.includes(base) && steps.includes(c), `instructions: ${steps}`);
      // the code really pairs: the server takes it once
      const paired = await fetch(`${base}/api/v1/pair`, { method: 'POST', headers: { 'Content-Type': 'application/json' }, body: JSON.stringify({ code: q.get('code'), device_name: 'e2e pairing link' }) });
      assert(paired.ok, `pairing with the link's code: HTTP ${paired.status}`);
      await shot(page, '03b-pairing');
    });

    await test('the physician sets the patient\'s language: shown on the list and the page, the patient view follows', async () => {
      await page.selectOption('#cl-language', 'es');
      await page.click('text=Save clinical context');
      await page.waitForFunction(() => document.querySelector('[data-patient-language]')?.dataset.patientLanguage === 'es', null, { timeout: 10000 });
      const pt = await a.req('GET', `/api/v1/patients/${patient.id}`);
      assert(pt.language === 'es', `server language ${pt.language}`);
      assert((await page.textContent('[data-patient-language]')).includes('Spanish'), 'the page does not say Spanish');
      await page.goto(`${base}/#/patients/${patient.id}/tablet`);
      await ready(page);
      await page.waitForFunction(() => document.querySelector('main h1')?.textContent === 'Hola, Demo Patient', null, { timeout: 10000 });
      assert(await page.evaluate(() => document.documentElement.lang) === 'es', 'the patient view is not lang=es');
      await page.goto(`${base}/#/patients`);
      await ready(page);
      assert((await page.getAttribute(`tr[data-patient="${patient.id}"] td[data-language]`, 'data-language')) === 'es', 'the list does not show es');
      assert(await page.evaluate(() => document.documentElement.lang) === 'en', 'the physician\'s pages are not lang=en again');
      // back to English for the rest of the run, through the same form
      await page.goto(`${base}/#/patients/${patient.id}`);
      await ready(page);
      await page.selectOption('#cl-language', 'en');
      await page.click('text=Save clinical context');
      await page.waitForFunction(() => document.querySelector('[data-patient-language]')?.dataset.patientLanguage === 'en', null, { timeout: 10000 });
      assert((await a.req('GET', `/api/v1/patients/${patient.id}`)).language === 'en', 'language not back to en');
    });

    await test('the physician\'s app in Spanish: the header switch, remembered in the browser, <html lang>', async () => {
      await page.goto(`${base}/#/patients/${patient.id}`);
      await ready(page);
      await page.click('button[data-ui-lang="es"]');
      await page.waitForFunction(() => document.querySelector('#h-progress')?.textContent === 'Evolución por ejercicio', null, { timeout: 10000 });
      assert(await page.evaluate(() => document.documentElement.lang) === 'es', 'html lang is not es');
      assert((await page.getAttribute('button[data-ui-lang="es"]', 'aria-pressed')) === 'true', 'the switch does not show Spanish pressed');
      const nav = await page.textContent('#nav');
      assert(nav.includes('Pacientes') && nav.includes('Cerrar sesión'), `nav: ${nav}`);
      for (const [sel, want] of [['#h-clinical', 'Contexto clínico'], ['#h-rx', 'Plan de ejercicios'], ['#h-pair', 'Vincular el dispositivo'], ['tr[data-exercise="elbow_flexion"] th', 'Flexión de codo']]) {
        const got = await page.textContent(sel);
        assert(got.startsWith(want), `${sel}: "${got}", want "${want}"`);
      }
      await shot(page, '03c-patient-es');
      // remembered in this browser: a reload and another page stay Spanish
      await page.reload();
      await ready(page);
      await page.goto(`${base}/#/patients`);
      await ready(page);
      assert((await page.textContent('main h1')) === 'Pacientes', 'the list is not in Spanish after a reload');
      const head = await page.textContent('table.patients thead');
      assert(head.includes('Adherencia esta semana'), `list header: ${head}`);
      await shot(page, '02b-patients-es');
      const v = await axeViolations(page);
      assert(v.length === 0, `axe on the Spanish patient list: ${v.join('; ')}`);
      // the live view and a session page speak it too
      await page.goto(`${base}/#/patients/${patient.id}/live`);
      await ready(page);
      await page.waitForFunction(() => document.querySelector('.live-state')?.dataset.state === 'offline', null, { timeout: 10000 });
      const banner = await page.textContent('.live-state');
      assert(banner.startsWith('Paciente desconectado'), `live banner: ${banner}`);
      assert((await page.textContent('table.readouts caption')) === 'Ángulos articulares ahora', 'live readouts caption');
      await shot(page, '05b-live-es');
      const sess = await a.req('GET', `/api/v1/patients/${patient.id}/sessions`);
      await page.goto(`${base}/#/sessions/${(sess.sessions || sess)[0].id}`);
      await ready(page);
      assert((await page.textContent('#h-sets')) === 'Series', 'session page sets heading');
      assert((await page.textContent('tr[data-joint="elbow_flexion"] th')) === 'Flexión de codo', 'session ROM joint name');
      await page.goto(`${base}/#/patients`);
      await ready(page);
      await page.click('button[data-ui-lang="en"]');
      await page.waitForFunction(() => document.querySelector('main h1')?.textContent === 'Patients', null, { timeout: 10000 });
      assert(await page.evaluate(() => document.documentElement.lang) === 'en', 'html lang is not en again');
      await page.goto(`${base}/#/patients/${patient.id}`);
      await ready(page);
    });

    await test('plan editor saves items the server returns', async () => {
      await page.fill('tr[data-item="0"] input.rx-goal', '125');
      await page.fill('tr[data-item="0"] input.rx-sets', '3');
      await page.fill('tr[data-item="0"] input.rx-hold', '2');
      await page.click('text=Save plan');
      await page.waitForSelector('form.rx p.ok');
      const list = await a.req('GET', `/api/v1/patients/${patient.id}/prescriptions`);
      const it = list.at(-1).items[0];
      assert(it.exercise === 'elbow_flexion' && it.goal_deg === 125 && it.sets === 3 && it.repetitions === 10 && it.tolerance_deg === 5 && it.hold_s === 2 && it.rest_s === 30, JSON.stringify(list.at(-1)));
    });

    let sessionId;
    await test('session page: ROM table from the server, curves, 3D replay scrubber', async () => {
      const first = page.locator('tr[data-session] a').first();
      sessionId = (await first.getAttribute('href')).split('/').pop();
      await first.click();
      await ready(page);
      const rom = await a.req('GET', `/api/v1/sessions/${sessionId}/rom`);
      const ej = rom.rom.joints.find((j) => j.joint === 'elbow_flexion');
      const cell = await page.getAttribute('tr[data-joint="elbow_flexion"] b[data-deg]', 'data-deg');
      assert(Math.abs(Number(cell) - ej.range_deg) < 1e-6, `table ${cell}, server ${ej.range_deg}`);
      // the sets: one per row with the server's count, peak and goal
      const sets = rom.rom.sets;
      assert(sets.length === 1 && sets[0].completed, JSON.stringify(sets));
      const setRow = await page.textContent(`tr[data-set="${sets[0].set_index}"]`);
      assert(setRow.includes('Elbow flexion') && setRow.includes('set 1 of 3'), `set row "${setRow}"`);
      assert(Number(await page.getAttribute(`tr[data-set="${sets[0].set_index}"] b[data-reps]`, 'data-reps')) === sets[0].repetition_count, 'set repetitions differ from the server');
      // the magnetic field: one row per span the server reports, or the sentence that none was
      const fieldSpans = rom.rom.field.spans;
      assert((await page.textContent('#h-field')) === 'Magnetic field', 'field heading');
      if (fieldSpans.length) assert((await page.locator('table.field tbody tr').count()) === fieldSpans.length, `field rows vs ${JSON.stringify(fieldSpans)}`);
      else {
        // "none" only where the agent could have reported a span (server/src/rom/field.rs)
        const said = rom.rom.field.measured === 'reported' ? 'none' : rom.rom.field.measured;
        assert(await page.locator(`p[data-field="${said}"]`).count() === 1, `no "${said}" sentence`);
      }
      assert(setRow.includes(formatDeg(sets[0].analysis.peak_deg)), `set row "${setRow}" lacks the peak`);
      assert(setRow.includes(sets[0].analysis.goal.reached ? 'reached' : 'not reached'), `set row "${setRow}"`);
      const h1 = await page.textContent('main h1');
      assert(h1.startsWith('Elbow flexion'), `session named "${h1}"`);
      await page.waitForSelector('.session-chart canvas');
      const before = await canvasShot(page);
      await page.focus('#scrub');
      for (let i = 0; i < 20; i++) await page.keyboard.press('PageUp');
      await page.$eval('#scrub', (el) => { el.value = String(Math.floor(Number(el.max) / 2) + 200); el.dispatchEvent(new Event('input')); });
      await sleep(200);
      const after = await canvasShot(page);
      assert(differingPixels(before, after) > 100, 'replay canvas did not change when scrubbing');
      await shot(page, '04-session');
    });

    let live;
    await test('live view: offline state before any data', async () => {
      await page.goto(`${base}/#/patients/${patient.id}/live`);
      await ready(page);
      await page.waitForFunction(() => document.querySelector('.live-state')?.dataset.state === 'offline', null, { timeout: 10000 });
      await shot(page, '05-live-offline');
    });

    await test('live view: the 3D arm moves and the readouts follow the simulator', async () => {
      // stream at 100 Hz in 100 ms batches (the real agent: 20 ms), with the wall clock as t
      live = await startStream(agent, { shoulder_flexion: 10, shoulder_abduction: 5, shoulder_rotation: 0, elbow_flexion: 20, forearm_pronation: 0, wrist_flexion: 0, wrist_deviation: 0 });
      const settle = async () => {
        await sleep(1500);
        return readouts(page);
      };
      await page.waitForFunction(() => document.querySelector('.live-state')?.dataset.state === 'live', null, { timeout: 10000 });
      const rA = await settle();
      const imgA = await canvasShot(page);
      let pose = live.pose;
      for (const key of JOINT_KEYS) assert(Math.abs(rA[key] - pose[key]) < 2, `pose A ${key}: readout ${rA[key]}, sent ${pose[key]}`);
      pose = live.pose = { shoulder_flexion: 70, shoulder_abduction: 30, shoulder_rotation: 20, elbow_flexion: 95, forearm_pronation: 60, wrist_flexion: 25, wrist_deviation: 10 };
      const rB = await settle();
      const imgB = await canvasShot(page);
      for (const key of JOINT_KEYS) assert(Math.abs(rB[key] - pose[key]) < 2, `pose B ${key}: readout ${rB[key]}, sent ${pose[key]}`);
      // the camera orbits with the keyboard
      await page.focus('.arm-stage canvas');
      for (let i = 0; i < 6; i++) await page.keyboard.press('ArrowLeft');
      await sleep(300);
      const imgOrbit = await canvasShot(page);
      assert(differingPixels(imgB, imgOrbit) > 500, 'arrow keys did not turn the 3D view');
      const changed = differingPixels(imgA, imgB);
      metrics.live_canvas_bytes_changed = changed;
      assert(changed > 500, `the 3D canvas hardly changed between the poses (${changed} bytes)`);
      await shot(page, '06-live');
    });

    await test('live view: moving arm, frame rate, latency, repetitions, no memory growth', async () => {
      assert(live, 'live stream not running');
      // elbow cycles 0..100 deg, period 4 s, from now on
      const t0 = live.sent.length / 100;
      const cdp = await page.context().newCDPSession(page);
      await page.evaluate(() => {
        const s = window.__telearm.live.stats;
        // empty the windows: a percentile reads the first n slots, so the write index too
        s.latency.n = 0;
        s.latency.i = 0;
        s.frames = 0;
        window.__e2eStart = performance.now();
      });
      live.pose = (t) => exerciseAngles(t - t0, 100);
      // (read before the forced garbage collection below, which stalls the page)
      const readStats = () => page.evaluate(() => {
        const s = window.__telearm.live.stats;
        const secs = (performance.now() - window.__e2eStart) / 1000;
        return { fps: s.frames / secs, p50: s.latency.percentile(50), p99: s.latency.percentile(99), n: s.latency.n, frameP99: s.frameMs.percentile(99), delay: s.playout.spreadMs };
      });
      const checks = [];
      const stale = [];
      const heap = [];
      // E2E_SOAK_S=600 streams longer and samples the heap every 20 s (for the closing
      // note's memory figure); the default run streams 12 s.
      const seconds = Math.max(12, Number(process.env.E2E_SOAK_S || 0));
      let stats;
      for (let i = 0; i < seconds; i++) {
        await sleep(1000);
        if (i === seconds - 1) stats = await readStats();
        if (i === 3 || i === seconds - 1 || (i > 3 && i % 20 === 3)) {
          await cdp.send('HeapProfiler.collectGarbage');
          heap.push((await cdp.send('Runtime.getHeapUsage')).usedSize);
        }
        // the readouts show one sample: all seven must equal what the agent sent for that
        // sample's time (f32 on the wire), and that sample must be recent
        const { r, tS } = await page.evaluate(() => ({
          tS: Number(document.querySelector('table.readouts').dataset.t),
          r: Object.fromEntries([...document.querySelectorAll('td[data-joint]')].map((td) => [td.dataset.joint, Number(td.dataset.deg)])),
        }));
        const nowMs = Date.now() - live.startedAt;
        const sentAt = live.sent[Math.round(tS * 100)];
        assert(sentAt && Math.abs(sentAt[0] - tS * 1000) < 1, `no sent sample at t = ${tS}`);
        const err = Math.max(...JOINT_KEYS.map((key) => Math.abs(sentAt[1][key] - r[key])));
        checks.push(err);
        stale.push(nowMs - tS * 1000);
      }

      const reps = Number(await page.textContent('output.reps'));
      Object.assign(metrics, {
        live_fps: Number(stats.fps.toFixed(1)), live_latency_p50_ms: Math.round(stats.p50), live_latency_p99_ms: Math.round(stats.p99),
        live_latency_samples: stats.n, live_frame_interval_p99_ms: Math.round(stats.frameP99), live_playout_delay_ms: Math.round(stats.delay),
        live_heap_growth_bytes: heap.at(-1) - heap[0], live_heap_growth_over_s: seconds - 4, live_heap_series_bytes: heap, live_repetitions_shown: reps,
      });
      metrics.live_readout_max_error_deg = Number(Math.max(...checks).toFixed(3));
      metrics.live_readout_staleness_max_ms = Math.round(Math.max(...stale));
      assert(Math.max(...checks) < 0.05, `readouts off the sent angles by up to ${Math.max(...checks).toFixed(2)} deg (shown to 0.01)`);
      assert(Math.max(...stale) < 1500, `readouts up to ${Math.max(...stale)} ms behind the stream`);
      assert(stats.n > 100, `only ${stats.n} latency samples`);
      assert(reps >= 2, `repetition counter shows ${reps} after ${seconds} s of 4 s cycles`);
      assert(heap.at(-1) - heap[0] < 3e6, `JS heap grew by ${heap.at(-1) - heap[0]} bytes in ${seconds - 4} s of streaming`);
    });

    await test('live view: patient offline after the stream stops', async () => {
      await live.stopStream();
      await live.end();
      await page.waitForFunction(() => ['ended', 'offline'].includes(document.querySelector('.live-state')?.dataset.state), null, { timeout: 10000 });
      await shot(page, '07-live-ended');
    });

    await test('live repetition count at the set\'s end is the server\'s count for the set', async () => {
      // at set_end the view shows the server's count on the stored samples
      await page.waitForFunction(() => document.querySelector('.set-now')?.dataset.state === 'ended', null, { timeout: 10000 });
      const shown = Number(await page.textContent('output.reps'));
      const rom = await a.req('GET', `/api/v1/sessions/${live.sid}/rom`);
      const set = rom.rom.sets[0];
      metrics.live_repetitions_shown_at_end = shown;
      metrics.live_repetitions_server = set.repetition_count;
      metrics.live_repetitions_shown_before_end = metrics.live_repetitions_shown;
      assert(set.repetition_count >= 3, `server counted only ${set.repetition_count}`);
      assert(shown === set.repetition_count, `live view ${shown}, server ${set.repetition_count}`);
      // the live count before the end agreed with it up to the repetition still in progress
      assert(Math.abs(metrics.live_repetitions_shown - set.repetition_count) <= 1, `live count ${metrics.live_repetitions_shown} vs ${set.repetition_count}`);
    });

    await test('live view joining mid-set: names the set and counts it from its start (catch-up)', async () => {
      const s4 = await startStream(agent, (t) => exerciseAngles(t, 100), { plan: { ...demo.plan, set_number: 2 } });
      try {
        await sleep(9000); // about two repetitions before the page opens
        await page.goto(`${base}/#/patients/${patient.id}/live`);
        await ready(page);
        await page.waitForFunction(() => document.querySelector('.live-state')?.dataset.state === 'live', null, { timeout: 10000 });
        const label = await page.textContent('.set-now');
        assert(label.startsWith('Elbow flexion, set 2 of 3'), `set label "${label}"`);
        await sleep(1500);
        const reps = Number(await page.textContent('output.reps'));
        assert(reps >= 2, `joined 9 s into the set, the count is ${reps} (counted from the page opening?)`);
        const ticks = (await page.getAttribute('.strip', 'data-y-ticks') || '').split(',').map(Number);
        metrics.live_axis_ticks = ticks;
        assert(ticks.at(-1) >= 150 && ticks.includes(140) && ticks[0] <= 0, `strip chart y ticks ${JSON.stringify(ticks)} (elbow: up to 150)`);
        await shot(page, '06b-live-set');
        metrics.live_join_mid_set_reps = reps;
      } finally {
        await s4.stopStream();
        await s4.end();
      }
    });

    await test('live view latency: the adaptive play-out delay against the earlier p95 rule, same stream, same frames', async () => {
      // e2e/setup.mjs comparePlayout: the earlier rule runs beside the shown one on the same
      // arrivals and is measured at the same frames; on the real agent's 20 ms batches, then
      // on the 100 ms ones of the other tests (e2e/latency.mjs repeats it alone)
      const seconds = Number(process.env.E2E_LATENCY_S || 10);
      const out = {};
      for (const batchMs of [20, 100]) out[`batch_${batchMs}ms`] = await comparePlayout(page, { base, patientId: patient.id, agent, batchMs, seconds });
      metrics.live_latency_playout = out;
      metrics.live_latency_playout_load1 = Number(fs.readFileSync('/proc/loadavg', 'utf8').split(' ')[0]);
      const j = JSON.stringify(out);
      for (const v of Object.values(out)) for (const x of [v.adaptive, v.p95_rule]) assert(x.n > 100 && x.samples > 500, `too few samples: ${j}`);
      // the delay covers the jitter about as the p95 rule does on the same arrivals (the
      // adaptive one rises at half speed, so a burst's start can cost it a few more), and a
      // broken rule would leave most samples late
      for (const v of Object.values(out)) assert(v.adaptive.late <= 1.25 * v.p95_rule.late + 10 && v.adaptive.late < 0.2 * v.adaptive.samples, `late samples: ${j}`);
    });

    await test('live view frame rate and per-frame work: lean rendering vs full quality, same stream', async () => {
      const s2 = await startStream(agent, (t) => exerciseAngles(t, 100));
      const measure = async (query) => {
        await page.goto(`${base}/#/patients/${patient.id}/live${query}`);
        await ready(page);
        await page.waitForFunction(() => document.querySelector('.live-state')?.dataset.state === 'live', null, { timeout: 10000 });
        await sleep(1000);
        await page.evaluate(() => {
          const s = window.__telearm.live.stats;
          s.frames = 0;
          for (const w of [s.frameMs, ...Object.values(s.spans)]) {
            w.n = 0;
            w.i = 0;
          }
          window.__e2eStart = performance.now();
        });
        await sleep(8000);
        return page.evaluate(() => {
          const s = window.__telearm.live.stats;
          const secs = (performance.now() - window.__e2eStart) / 1000;
          const r = (x) => Math.round(x * 100) / 100;
          const spans = Object.fromEntries(Object.entries(s.spans).map(([k, w]) => [k, { p50_ms: r(w.percentile(50)), p95_ms: r(w.percentile(95)), n: w.n }]));
          return { fps: r(s.frames / secs), frame_interval_p99_ms: r(s.frameMs.percentile(99)), spans };
        });
      };
      try {
        const lean = await measure('');
        const fullQ = await measure('?quality=full');
        metrics.fps_lean = lean;
        metrics.fps_full_quality = fullQ;
        assert(lean.fps > 20 && fullQ.fps > 5, `frame rates ${lean.fps} / ${fullQ.fps}`);
      } finally {
        await s2.stopStream();
        await s2.end();
      }
    });

    await test('patient tablet view renders large and high contrast', async () => {
      await page.goto(`${base}/#/patients/${patient.id}/tablet`);
      await ready(page);
      await page.setViewportSize({ width: 1024, height: 768 });
      await page.waitForSelector('.self-progress p.big');
      const words = await page.textContent('.self-progress');
      assert(words.includes(`${Math.round(elbow.latest_deg)} degrees`), `plain words: ${words}`);
      const size = await page.$eval('.self-progress p.big', (el) => parseFloat(getComputedStyle(el).fontSize));
      assert(size >= 24, `patient text is ${size}px`);
      await shot(page, '08-patient-view');
      await page.setViewportSize({ width: 1280, height: 900 });
    });

    let pp;
    let ctxP;
    let pvUrl;
    await test('patient view link: made on the patient page, opens the patient\'s own page on a tablet', async () => {
      await page.goto(`${base}/#/patients/${patient.id}`);
      await ready(page);
      await page.click('text=Make a link for the patient');
      await page.waitForSelector('#pv-url');
      pvUrl = await page.inputValue('#pv-url');
      assert(pvUrl.startsWith(`${base}/#/me?link=`) && /link=[0-9a-f]{64}$/.test(pvUrl), `link ${pvUrl}`);
      await page.waitForSelector('tr[data-link] button');
      ctxP = await browser.newContext({ viewport: { width: 1024, height: 768 }, hasTouch: true });
      pp = await ctxP.newPage();
      watch(pp, 'patient');
      const apiCalls = [];
      pp.on('request', (r) => {
        const u = new URL(r.url());
        if (u.pathname.startsWith('/api/')) apiCalls.push(u.pathname);
      });
      const t0 = Date.now();
      await pp.goto(pvUrl);
      await ready(pp);
      await pp.waitForSelector('.self-progress p.big');
      metrics.patient_view_load_ms = Date.now() - t0;
      assert(!pp.url().includes('link='), `the token stayed in the address bar: ${pp.url()}`);
      const h1 = await pp.textContent('main h1');
      assert(h1 === 'Hello, Demo Patient', `heading "${h1}"`);
      const prog = await a.req('GET', `/api/v1/patients/${patient.id}/progress`);
      const el = prog.exercises.find((e) => e.exercise === 'elbow_flexion');
      const words = await pp.textContent('.self-progress');
      assert(words.includes(`Last time, your elbow flexion reached ${Math.round(el.trend.latest_deg)} degrees`), `plain words: ${words}`);
      assert(words.includes('Your goal: 125 degrees'), `goal missing: ${words}`);
      const aim = await pp.textContent('.big-target');
      assert(aim.includes('125 degrees'), `goal zone "${aim}"`);
      assert((await pp.textContent('.reps-goal')) === 'of 10', 'repetition goal missing');
      const style = await pp.$eval('.self-progress p.big', (e) => ({ size: parseFloat(getComputedStyle(e).fontSize), color: getComputedStyle(e).color, bg: getComputedStyle(document.body).backgroundColor }));
      assert(style.size >= 24 && style.color === 'rgb(255, 255, 255)' && style.bg === 'rgb(0, 0, 0)', `patient text ${JSON.stringify(style)}`);
      const touch = await pp.$eval('.patient-live button, .patient-live summary', (e) => e.getBoundingClientRect().height).catch(() => 48);
      assert(touch >= 44, `touch target ${touch}px`);
      // the patient-view routes only, and the public exercise catalogue
      assert(apiCalls.length && apiCalls.every((x) => x.startsWith('/api/v1/patient-view/') || x === '/api/v1/exercises'), `the patient page called ${apiCalls.join(' ')}`);
      await shot(pp, '11-patient-link');
    });

    let s3;
    await test('patient view: own arm live, target zone and repetitions from the stream', async () => {
      assert(pp, 'patient page not open');
      s3 = await startStream(agent, (t) => exerciseAngles(t, 100));
      await pp.waitForFunction(() => document.querySelector('.live-state')?.dataset.state === 'live', null, { timeout: 10000 });
      const img1 = await pp.locator('.arm-stage canvas').screenshot();
      await sleep(9500);
      const img2 = await pp.locator('.arm-stage canvas').screenshot();
      assert(differingPixels(img1, img2) > 500, 'the patient\'s 3D arm did not move');
      const reps = Number(await pp.textContent('output.reps'));
      assert(reps >= 2, `patient repetition counter ${reps} after 9.5 s of 4 s cycles`);
      const { r, tS } = await pp.evaluate(() => ({
        tS: Number(document.querySelector('table.readouts').dataset.t),
        r: Object.fromEntries([...document.querySelectorAll('td[data-joint]')].map((td) => [td.dataset.joint, Number(td.dataset.deg)])),
      }));
      const sentAt = s3.sent[Math.round(tS * 100)];
      assert(sentAt && Math.abs(sentAt[1].elbow_flexion - r.elbow_flexion) < 0.05, `patient readout ${r.elbow_flexion} at t ${tS}, sent ${sentAt && sentAt[1].elbow_flexion}`);
      assert(await pp.$('.gauge .zone'), 'no target zone drawn');
      metrics.patient_view_repetitions = reps;
      await shot(pp, '12-patient-live');
    });

    await test('patient view: QuickDASH (11 items, 1-5), pain after the session, English/Spanish switch', async () => {
      assert(pp, 'patient page not open');
      await pp.waitForSelector('form.qd');
      const items = await pp.$$('form.qd fieldset.qd-item');
      assert(items.length === 11, `${items.length} QuickDASH items`);
      assert((await pp.textContent('fieldset[data-item="1"] legend')).includes('Open a tight or new jar.'), 'QuickDASH item 1 wording');
      // ten answered is too few? No: at least 10 is the rule; nine is refused in the page
      for (let i = 1; i <= 9; i++) await pp.check(`input[name="qd-${i}"][value="2"]`);
      await pp.click('text=Send my answers');
      await pp.waitForFunction(() => document.querySelector('form.qd p.error')?.textContent.includes('at least 10'), null, { timeout: 5000 });
      for (let i = 10; i <= 11; i++) await pp.check(`input[name="qd-${i}"][value="2"]`);
      await pp.click('text=Send my answers');
      await pp.waitForSelector('[data-saved="quickdash"]');
      assert(Number(await pp.getAttribute('[data-saved="quickdash"]', 'data-score')) === 25, 'QuickDASH of all 2s is not 25');
      const prog = await a.req('GET', `/api/v1/patients/${patient.id}/progress`);
      assert(prog.quickdash.at(-1).score === 25 && prog.quickdash_due === false, JSON.stringify(prog.quickdash));
      const summary = await (await pp.request.get(`${base}/api/v1/patient-view/summary`)).json();
      // the streamed sessions ended without a pain rating: the page asks for it (last ended session)
      assert(summary.pain_after_missing === true, `pain_after_missing ${summary.pain_after_missing}`);
      assert(!JSON.stringify(summary).includes(live.sid), 'the patient-view summary names a session id');
      await pp.click('.pain-n[data-score="3"]');
      await pp.click('[data-action="pain-send"]');
      await pp.waitForSelector('[data-saved="pain"]');
      const rows = await a.req('GET', `/api/v1/patients/${patient.id}/sessions`);
      const lastEnded = (rows.sessions || rows).filter((x) => x.ended_at_ms).sort((x, y) => y.started_at_ms - x.started_at_ms)[0];
      assert(lastEnded && lastEnded.pain_after === 3, `pain after not stored on the last ended session: ${JSON.stringify(lastEnded)}`);
      await pp.click('button[data-lang="es"]');
      await pp.waitForFunction(() => document.querySelector('main h1')?.textContent === 'Hola, Demo Patient', null, { timeout: 10000 });
      const es = await pp.textContent('.self-progress');
      assert(es.includes('La última vez, en flexión de codo llegó a'), `Spanish words: ${es}`);
      await shot(pp, '12b-patient-view-es');
      await pp.click('button[data-lang="en"]');
      await pp.waitForFunction(() => document.querySelector('main h1')?.textContent === 'Hello, Demo Patient', null, { timeout: 10000 });
      await pp.waitForFunction(() => document.querySelector('.live-state')?.dataset.state === 'live', null, { timeout: 10000 });
    });

    await test('accessibility: no axe-core WCAG 2.1 A/AA violations on any page, live ones streaming', async () => {
      const found = [];
      const audit = async (pg, name) => {
        for (const v of await axeViolations(pg)) found.push(`${name}: ${v}`);
      };
      const anon = await browser.newContext({ viewport: { width: 1280, height: 900 } });
      const pl = await anon.newPage();
      await pl.goto(`${base}/#/login`);
      await ready(pl);
      await audit(pl, 'login');
      await anon.close();
      const pa = await ctxA.newPage();
      watch(pa, 'accessibility audit');
      const sessions = await a.req('GET', `/api/v1/patients/${patient.id}/sessions`);
      const pages = [['patient list', '/patients'], ['patient page', `/patients/${patient.id}`],
        ['session page', `/sessions/${(sessions.sessions || sessions)[0].id}`], ['report', `/patients/${patient.id}/report`],
        ['live view', `/patients/${patient.id}/live`], ['tablet view', `/patients/${patient.id}/tablet`]];
      for (const [name, route] of pages) {
        await pa.goto(`${base}/#${route}`);
        await ready(pa);
        if (route.endsWith('/live') || route.endsWith('/tablet')) {
          await pa.waitForFunction(() => document.querySelector('.live-state')?.dataset.state === 'live', null, { timeout: 10000 });
        }
        await audit(pa, name);
      }
      await pa.close();
      await audit(pp, 'patient view link (live)');
      metrics.axe_pages_audited = pages.length + 2;
      assert(found.length === 0, found.join('\n'));
    });

    await test('patient view refuses physician routes, other patients and writes', async () => {
      const other = await a.req('POST', '/api/v1/patients', { display_name: 'Other Patient' });
      for (const p of ['/api/v1/auth/me', '/api/v1/patients', `/api/v1/patients/${patient.id}`, `/api/v1/patients/${patient.id}/progress`,
        `/api/v1/patients/${other.id}/sessions`, `/api/v1/sessions/${live.sid}/samples`, `/api/v1/patients/${patient.id}/patient-view-links`]) {
        const res = await pp.request.get(base + p);
        assert(res.status() === 401, `GET ${p} from the patient view: HTTP ${res.status()}`);
      }
      const w = await pp.request.post(`${base}/api/v1/patients/${patient.id}/prescriptions`, { data: { exercises: ['elbow_flexion'], target_repetitions: 1, sessions_per_week: 1 } });
      assert(w.status() === 401, `prescription write from the patient view: HTTP ${w.status()}`);
      const body = await (await pp.request.get(`${base}/api/v1/patient-view/summary`)).text();
      assert(!body.includes('Other Patient') && !body.includes(other.id), 'summary mentions another patient');
    });

    await test('withdrawing the link ends the open patient page; mistyped links are refused', async () => {
      try {
        await page.click('tr[data-link] button:has-text("Withdraw")');
        await page.waitForFunction(() => [...document.querySelectorAll('tr[data-link] td')].some((td) => td.textContent === 'withdrawn'), null, { timeout: 10000 });
        await pp.waitForSelector('[data-denied]', { timeout: 10000 });
        await shot(pp, '13-patient-link-withdrawn');
        // a fresh load each time (about:blank between: a hash change alone is no reload)
        for (const url of [`${base}/#/me`, pvUrl, `${base}/#/me?link=${'0'.repeat(64)}`]) {
          await pp.goto('about:blank');
          await pp.goto(url);
          await pp.waitForSelector('[data-denied]', { timeout: 10000 });
        }
      } finally {
        if (s3) {
          await s3.stopStream();
          await s3.end();
        }
        if (ctxP) await ctxP.close();
      }
    });

    await test('progress report prints to PDF with the ROM numbers', async () => {
      await page.goto(`${base}/#/patients/${patient.id}/report`);
      await ready(page);
      await page.waitForSelector('.report-charts canvas');
      await shot(page, '09-report');
      const pdf = path.join(ART, 'report.pdf');
      await page.emulateMedia({ media: 'print' });
      await page.pdf({ path: pdf, format: 'A4', printBackground: true });
      await page.emulateMedia({ media: 'screen' });
      const txt = spawnSync('pdftotext', ['-layout', pdf, '-'], { encoding: 'utf8' });
      assert(txt.status === 0, `pdftotext failed: ${txt.stderr} (apt-get install -y poppler-utils)`);
      const text = txt.stdout;
      fs.writeFileSync(path.join(ART, 'report.txt'), text);
      // the live session above is a fourth session: read the server's numbers now
      const prog = await a.req('GET', `/api/v1/patients/${patient.id}/progress`);
      const el = prog.joints.find((j) => j.joint === 'elbow_flexion');
      const ex = prog.exercises.find((e) => e.exercise === 'elbow_flexion').trend;
      const line = text.split('\n').find((l) => l.includes('Elbow flexion') && l.includes('°'));
      assert(line, 'no elbow row in the PDF');
      for (const v of [ex.first_deg, ex.latest_deg, ex.best_deg]) assert(line.includes(formatDeg(v)), `PDF row "${line.trim()}" lacks ${formatDeg(v)}`);
      assert(line.includes(signed(ex.change_deg)), `PDF row "${line.trim()}" lacks the change ${signed(ex.change_deg)}`);
      assert(text.includes('Demo Patient'), 'patient name missing from the PDF');
      // every page: the patient's name, the date and "Page n of N" (CSS @page margin boxes)
      const pages = text.split('\f').filter((x) => x.trim());
      metrics.report_pages = pages.length;
      pages.forEach((pg, i) => {
        assert(pg.includes('Demo Patient · progress report'), `page ${i + 1} has no running head with the name`);
        assert(pg.includes(`Page ${i + 1} of ${pages.length}`), `page ${i + 1} has no page number`);
        assert(/Printed /.test(pg), `page ${i + 1} has no date`);
      });
      assert(text.includes('Pain') && text.includes('QuickDASH') && text.includes('Adherence (last 8 weeks)'), 'pain, QuickDASH or adherence missing');
    });

    await test('an unfinished session of another exercise is progress nowhere: list, patient page, report, patient view', async () => {
      // completed sessions so far: elbow flexion only. Now shoulder abduction through 90 deg, never ended.
      const abd = (t) => ({ ...exerciseAngles(t, 0), elbow_flexion: 5, shoulder_abduction: 45 * (1 - Math.cos((2 * Math.PI * t) / 4)) });
      const ab = await startStream(agent, abd, { exercise: 'shoulder_abduction' });
      const ctxPhone = await browser.newContext({ viewport: { width: 390, height: 844 }, hasTouch: true, isMobile: true });
      const ph = await ctxPhone.newPage();
      watch(ph, 'phone');
      try {
        await sleep(6000);
        const prog = await a.req('GET', `/api/v1/patients/${patient.id}/progress`);
        assert(prog.live_session && prog.live_session.session_id === ab.sid, `live_session ${JSON.stringify(prog.live_session)}`);
        assert(prog.latest_session_id !== ab.sid, 'the live session is the latest');
        const abEx = prog.exercises.find((e) => e.exercise === 'shoulder_abduction');
        assert(!abEx || abEx.sessions.length === 0, `server reports abduction progress: ${JSON.stringify(abEx)}`);
        const abJ = prog.joints.find((j) => j.joint === 'shoulder_abduction');
        assert(!abJ || abJ.points.length === 0, `server reports abduction joint points: ${JSON.stringify(abJ && abJ.points)}`);
        // what the pages say, without the plan editor's catalogue drop-down
        const said = (pg, sel) => pg.evaluate((q) => {
          const m = document.querySelector(q).cloneNode(true);
          m.querySelectorAll('form.rx, select, .live, .self-live').forEach((e) => e.remove());
          return m.textContent;
        }, sel);
        const sessions = await a.req('GET', `/api/v1/patients/${patient.id}/sessions`);
        const ended = (sessions.sessions || sessions).find((x) => x.ended_at_ms);
        const link = await a.req('POST', `/api/v1/patients/${patient.id}/patient-view-links`, {});
        const overflow = {};
        for (const [pg, width] of [[page, 'desktop'], [ph, 'phone']]) {
          await pg.goto(`${base}/#/patients`);
          if (pg === ph) {
            await pg.goto(`${base}/#/login`);
            await pg.waitForSelector('#username');
            await pg.fill('#username', 'dr_alvarez');
            await pg.fill('#password', PASSWORD);
            await pg.press('#password', 'Enter');
          }
          await pg.waitForSelector(`tr[data-patient="${patient.id}"]`);
          await ready(pg);
          const listText = await pg.textContent(`tr[data-patient="${patient.id}"]`);
          assert(!/abduction/i.test(listText) && listText.includes('live now'), `${width} patient list row: ${listText}`);
          overflow[`${width}_patients`] = await pg.evaluate(() => document.documentElement.scrollWidth - window.innerWidth);
          const spillList = await pg.evaluate(() => [...document.querySelectorAll('main *')].filter((el) => el.getBoundingClientRect().right > window.innerWidth + 1 && !el.closest('.table-scroll')).length);
          assert(spillList === 0, `${width} patient list: ${spillList} elements spill past the screen`);
          await shot(pg, `${width}-patients`);
          for (const [name, route, sel, wait] of [
            ['patient', `/patients/${patient.id}`, 'main', 'figure.chart[data-exercise] canvas'],
            ['report', `/patients/${patient.id}/report`, 'article.report', '.report-charts canvas'],
            ['tablet', `/patients/${patient.id}/tablet`, '.self-progress', '.self-progress p.big'],
          ]) {
            await pg.goto(`${base}/#${route}`);
            await ready(pg);
            await pg.waitForSelector(wait);
            const txt = await said(pg, sel);
            assert(!/abduction/i.test(txt), `${width} ${name} mentions abduction: ${txt.slice(0, 400)}`);
            if (name === 'patient') assert(await pg.$(`.live-now[data-live="${ab.sid}"]`), 'the patient page does not show the session as live now');
            overflow[`${width}_${name}`] = await pg.evaluate(() => document.documentElement.scrollWidth - window.innerWidth);
            // nothing spills out of the screen outside a scrolling table box
            const spill = await pg.evaluate(() => [...document.querySelectorAll('main *')].filter((el) => {
              const r = el.getBoundingClientRect();
              return r.width > 0 && r.right > window.innerWidth + 1 && !el.closest('.table-scroll') && !el.closest('.u-wrap, .u-legend');
            }).slice(0, 5).map((el) => `${el.tagName.toLowerCase()}.${el.className} (${Math.round(el.getBoundingClientRect().right)} px)`));
            assert(spill.length === 0, `${width} ${name}: spills past the screen: ${spill.join(', ')}`);
            await shot(pg, `${width}-${name}`);
          }
          await pg.goto(`${base}/#/sessions/${ended.id}`);
          await ready(pg);
          await pg.waitForSelector('.session-chart canvas');
          overflow[`${width}_session`] = await pg.evaluate(() => document.documentElement.scrollWidth - window.innerWidth);
          await shot(pg, `${width}-session`);
          await pg.goto(`${base}/#/patients/${patient.id}/live`);
          await ready(pg);
          await pg.waitForFunction(() => document.querySelector('.live-state')?.dataset.state === 'live', null, { timeout: 10000 });
          await pg.waitForFunction(() => (document.querySelector('.set-now')?.textContent || '').startsWith('Shoulder abduction'), null, { timeout: 10000 });
          await sleep(1000);
          overflow[`${width}_live`] = await pg.evaluate(() => document.documentElement.scrollWidth - window.innerWidth);
          await shot(pg, `${width}-live`);
        }
        // the patient's own view through a link, on the phone
        const ctxLink = await browser.newContext({ viewport: { width: 390, height: 844 }, hasTouch: true, isMobile: true });
        const pl = await ctxLink.newPage();
        watch(pl, 'patient link phone');
        await pl.goto(`${base}${link.path}`);
        await ready(pl);
        await pl.waitForSelector('.self-progress p.big');
        const words = await pl.textContent('.self-progress');
        assert(!/abduction/i.test(words) && words.includes('being recorded right now'), `patient view words: ${words}`);
        const summary = await (await pl.request.get(`${base}/api/v1/patient-view/summary`)).json();
        const sAb = summary.exercises.find((e) => e.exercise === 'shoulder_abduction');
        assert(!sAb || (sAb.latest_deg === null && sAb.sessions === 0), `patient view summary: ${JSON.stringify(sAb)}`);
        assert(summary.live === true, 'summary not live');
        overflow.phone_patient_view = await pl.evaluate(() => document.documentElement.scrollWidth - window.innerWidth);
        await shot(pl, 'phone-patient-view');
        await pl.setViewportSize({ width: 1280, height: 900 });
        await sleep(300);
        await shot(pl, 'desktop-patient-view');
        await ctxLink.close();
        metrics.overflow_px = overflow;
        for (const k of ['phone_patients', 'phone_patient', 'phone_report', 'phone_patient_view']) assert(overflow[k] <= 0, `${k} spills ${overflow[k]} px past 390 px`);
      } finally {
        await ctxPhone.close();
        await ab.stopStream();
        await ab.end();
      }
    });

    await test('exports: CSV and FHIR links download from the server', async () => {
      await page.goto(`${base}/#/patients/${patient.id}`);
      await ready(page);
      for (const label of ['Export CSV', 'Export FHIR']) {
        const href = await page.getAttribute(`a.button:has-text("${label}")`, 'href');
        const res = await page.request.get(base + href);
        assert(res.ok(), `${label}: HTTP ${res.status()}`);
        const body = await res.text();
        assert(body.length > 20, `${label}: empty`);
      }
    });

    await test('a second physician cannot open the first one\'s patient', async () => {
      const ctxB = await browser.newContext({ viewport: { width: 1280, height: 900 } });
      const pb = await ctxB.newPage();
      watch(pb, 'physician B');
      await login(pb, base, 'dr_berg');
      assert((await pb.$(`tr[data-patient="${patient.id}"]`)) === null, 'B sees A\'s patient in the list');
      await pb.goto(`${base}/#/patients/${patient.id}`);
      await pb.waitForFunction(() => document.body.dataset.ready === 'yes', null, { timeout: 20000 });
      const h1 = await pb.textContent('main h1');
      assert(h1 === 'Not found', `B's page shows "${h1}"`);
      const body = await pb.textContent('main');
      assert(!body.includes('Demo Patient'), 'patient name leaked to B');
      await shot(pb, '10-other-physician');
      await ctxB.close();
    });

    await test('no console errors, page errors or failed requests', async () => {
      // the 401 of /auth/me before login is expected and not a console error in the app
      // expected by design: the 401 of /auth/me before login, and physician B's 404 for
      // A's patient (the browser logs every failed fetch as a console error)
      // and the one 400 of the clinical-context test's deliberately wrong ICD-10 code
      const bad400 = problems.filter((p) => p.startsWith('physician A') && /400 \(Bad Request\)/.test(p));
      assert(bad400.length <= 1, bad400.join('\n'));
      const real = problems.filter((p) => !/401 \(Unauthorized\)/.test(p) && !(p.startsWith('physician B') && /404 \(Not Found\)/.test(p)) && !bad400.includes(p));
      assert(real.length === 0, real.join('\n'));
    });
  } finally {
    if (browser) await browser.close();
    await demo.close();
  }
}

try {
  await main();
} catch (e) {
  results.push({ name: 'setup', ok: false, error: e });
  console.log(`not ok - setup\n  ${e.stack}`);
}
fs.writeFileSync(path.join(ART, 'metrics.json'), JSON.stringify(metrics, null, 2));
console.log('\nmetrics:', JSON.stringify(metrics));
const passed = results.filter((r) => r.ok).length;
const failed = results.length - passed;
console.log(`e2e: ${passed} passed, ${failed} failed`);
process.exit(failed ? 1 : 0);
