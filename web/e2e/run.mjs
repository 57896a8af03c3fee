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
import { ART, PASSWORD, assert, demoServer, exerciseAngles, sleep, startStream } from './setup.mjs';
import { formatDeg, parseDeg, JOINT_KEYS } from '../src/joints.js';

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
    const elbow = progress.joints.find((j) => j.joint === 'elbow_flexion');
    assert(elbow.points.length === 3, `server has ${elbow.points.length} elbow sessions, expected 3`);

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

    await test('patient list shows the latest ROM vs target and adherence from the server', async () => {
      const li = page.locator(`tr[data-patient="${patient.id}"] li[data-joint="elbow_flexion"]`);
      const txt = await li.textContent();
      assert(txt.includes(formatDeg(elbow.latest_range_deg)), `list shows "${txt}", server latest ROM ${elbow.latest_range_deg}`);
      assert(txt.includes('target 0° to 120°'), `target missing in "${txt}"`);
    });

    await test('patient page: progress charts with the server numbers', async () => {
      const t0 = Date.now();
      await page.click(`tr[data-patient="${patient.id}"] a`);
      await ready(page);
      await page.waitForSelector('figure.chart[data-joint="elbow_flexion"] canvas');
      metrics.patient_page_load_ms = Date.now() - t0;
      const latest = await page.textContent('figure.chart[data-joint="elbow_flexion"] .latest');
      assert(parseDeg(latest) === Math.round(elbow.latest_range_deg), `chart caption ${latest}, server ${elbow.latest_range_deg}`);
      const cap = await page.textContent('figure.chart[data-joint="elbow_flexion"] figcaption');
      assert(cap.includes(`first ${formatDeg(elbow.first_range_deg)}`) && cap.includes(`best ${formatDeg(elbow.best_range_deg)}`), `caption "${cap}"`);
      const sessions = await page.$$('tr[data-session]');
      assert(sessions.length === 3, `${sessions.length} session rows`);
      await shot(page, '03-patient');
    });

    await test('device pairing shows a one-time code', async () => {
      await page.click('text=Pair a device');
      await page.waitForSelector('.code[data-code]');
      const c = await page.getAttribute('.code', 'data-code');
      assert(/^[0-9A-Z]{4}-[0-9A-Z]{4}$/.test(c), `code ${c}`);
    });

    await test('prescription editor saves a new prescription the server returns', async () => {
      await page.fill('#rx-max-elbow_flexion', '125');
      await page.click('text=Save prescription');
      await page.waitForSelector('form.rx p.ok');
      const list = await a.req('GET', `/api/v1/patients/${patient.id}/prescriptions`);
      const last = list.at(-1);
      assert(last.targets.find((t) => t.joint === 'elbow_flexion').max_deg === 125, JSON.stringify(last));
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
        s.latency.n = 0;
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
      await agent.end(Date.now());
      await page.waitForFunction(() => ['ended', 'offline'].includes(document.querySelector('.live-state')?.dataset.state), null, { timeout: 10000 });
      await shot(page, '07-live-ended');
    });

    await test('live repetition count equals the server\'s count for the session', async () => {
      // the live counter uses the extremes seen so far, the server the session's robust
      // (2nd/98th percentile) extremes: on this clean stream both cross the same thresholds
      const shown = Number(await page.textContent('output.reps'));
      const rom = await a.req('GET', `/api/v1/sessions/${live.sid}/rom`);
      const ej = rom.rom.joints.find((j) => j.joint === 'elbow_flexion');
      metrics.live_repetitions_shown_at_end = shown;
      metrics.live_repetitions_server = ej.repetitions;
      assert(ej.repetitions >= 3, `server counted only ${ej.repetitions}`);
      assert(shown === ej.repetitions, `live counter ${shown}, server ${ej.repetitions}`);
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
          s.frameMs.n = 0;
          for (const w of Object.values(s.spans)) w.n = 0;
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
        await agent.end(Date.now());
      }
    });

    await test('patient tablet view renders large and high contrast', async () => {
      await page.goto(`${base}/#/patients/${patient.id}/tablet`);
      await ready(page);
      await page.setViewportSize({ width: 1024, height: 768 });
      await page.waitForSelector('.self-progress p.big');
      const words = await page.textContent('.self-progress');
      assert(words.includes(`${Math.round(elbow.latest_range_deg)} degrees`), `plain words: ${words}`);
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
      const el = prog.joints.find((j) => j.joint === 'elbow_flexion');
      const words = await pp.textContent('.self-progress');
      assert(words.includes(`moved through ${Math.round(el.latest_range_deg)} degrees last time`), `plain words: ${words}`);
      assert(words.includes('Your goal: from 0 to 125 degrees'), `goal missing: ${words}`);
      const aim = await pp.textContent('.big-target');
      assert(aim.includes('0°') && aim.includes('125°'), `target zone "${aim}"`);
      assert((await pp.textContent('.reps-goal')) === 'of 10', 'repetition goal missing');
      const style = await pp.$eval('.self-progress p.big', (e) => ({ size: parseFloat(getComputedStyle(e).fontSize), color: getComputedStyle(e).color, bg: getComputedStyle(document.body).backgroundColor }));
      assert(style.size >= 24 && style.color === 'rgb(255, 255, 255)' && style.bg === 'rgb(0, 0, 0)', `patient text ${JSON.stringify(style)}`);
      const touch = await pp.$eval('.patient-live button, .patient-live summary', (e) => e.getBoundingClientRect().height).catch(() => 48);
      assert(touch >= 44, `touch target ${touch}px`);
      assert(apiCalls.length && apiCalls.every((x) => x.startsWith('/api/v1/patient-view/')), `the patient page called ${apiCalls.join(' ')}`);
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
          await agent.end(Date.now());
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
      const line = text.split('\n').find((l) => l.includes('Elbow flexion') && l.includes('°'));
      assert(line, 'no elbow row in the PDF');
      for (const v of [el.first_range_deg, el.latest_range_deg, el.best_range_deg, el.change_since_baseline_deg]) {
        assert(line.includes(formatDeg(v)), `PDF row "${line.trim()}" lacks ${formatDeg(v)}`);
      }
      assert(text.includes('Demo Patient'), 'patient name missing from the PDF');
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
      const real = problems.filter((p) => !/401 \(Unauthorized\)/.test(p) && !(p.startsWith('physician B') && /404 \(Not Found\)/.test(p)));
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
