// End-to-end test of the main flows in Firefox (Debian's firefox-esr), driven by
// puppeteer-core over WebDriver BiDi (playwright-core cannot drive a stock Firefox):
// login with the keyboard, the patient list and the patient page with the server's
// numbers, the live view (offline state, the 3D canvas changes, the readouts follow the
// stream exactly, the repetition counter counts), the patient view link, no console errors.
// Screenshots: web/test-artifacts/firefox-*.png; figures: firefox-metrics.json.
//
// Usage: node e2e/firefox.mjs   (env FIREFOX, TELEARM_SERVER_BIN, E2E_EMBEDDED)
import fs from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import puppeteer from 'puppeteer-core';
import { firefoxLaunchOptions } from './browsers.mjs';
import { makeRunner } from './lib.mjs';
import { ART, PASSWORD, assert, demoServer, exerciseAngles, sleep, startStream } from './setup.mjs';
import { formatDeg, JOINT_KEYS } from '../src/joints.js';

const FIREFOX = process.env.FIREFOX || '/usr/bin/firefox-esr';
const { test, results } = makeRunner();
const metrics = {};
const problems = [];

function watch(page, name) {
  page.on('console', (m) => {
    if (m.type() === 'error') problems.push(`${name}: console error: ${m.text()}`);
  });
  page.on('pageerror', (e) => problems.push(`${name}: page error: ${e.message}`));
}

const ready = (page) => page.waitForFunction(() => document.body.dataset.ready === 'yes', { timeout: 20000 });
const liveState = (page, states) => page.waitForFunction((s) => s.includes(document.querySelector('.live-state')?.dataset.state), { timeout: 15000 }, states);
const shot = (page, name) => page.screenshot({ path: path.join(ART, `firefox-${name}.png`) });

async function canvasShot(page) {
  const el = await page.$('.arm-stage canvas');
  return Buffer.from(await el.screenshot({ encoding: 'binary' }));
}

function differingBytes(a, b) {
  if (a.length !== b.length) return Math.max(a.length, b.length);
  let n = 0;
  for (let i = 0; i < a.length; i++) if (a[i] !== b[i]) n++;
  return n;
}

async function main() {
  if (!fs.existsSync(FIREFOX)) throw new Error(`${FIREFOX} not found: apt-get install -y firefox-esr`);
  const demo = await demoServer();
  const { base, a, patient, agent } = demo;
  const profile = fs.mkdtempSync(path.join(os.tmpdir(), 'telearm-firefox-'));
  let browser;
  try {
    browser = await puppeteer.launch(firefoxLaunchOptions(FIREFOX, profile));
    metrics.firefox_version = await browser.version();
    const page = await browser.newPage();
    await page.setViewport({ width: 1280, height: 900 });
    watch(page, 'firefox');
    const progress = await a.req('GET', `/api/v1/patients/${patient.id}/progress`);
    const elbow = progress.exercises.find((e) => e.exercise === 'elbow_flexion');

    await test('firefox: login with the keyboard, patient list with the server numbers', async () => {
      await page.goto(`${base}/#/login`);
      await page.waitForSelector('#username');
      const t0 = Date.now();
      await page.focus('#username');
      await page.keyboard.type('dr_alvarez');
      await page.keyboard.press('Tab');
      await page.keyboard.type(PASSWORD);
      await page.keyboard.press('Enter');
      await page.waitForSelector(`tr[data-patient="${patient.id}"] li[data-exercise="elbow_flexion"]`, { timeout: 20000 });
      metrics.login_to_patient_list_ms = Date.now() - t0;
      const txt = await page.$eval(`tr[data-patient="${patient.id}"] li[data-exercise="elbow_flexion"]`, (e) => e.textContent);
      assert(txt.includes(formatDeg(elbow.trend.latest_deg)) && txt.includes('goal 120°'), `list row "${txt}"`);
      await shot(page, '01-patients');
    });

    await test('firefox: patient page draws the progress charts with the server numbers', async () => {
      const t0 = Date.now();
      await page.click(`tr[data-patient="${patient.id}"] a`);
      await page.waitForSelector('figure.chart[data-exercise="elbow_flexion"] canvas', { timeout: 20000 });
      await ready(page);
      metrics.patient_page_load_ms = Date.now() - t0;
      const cap = await page.$eval('figure.chart[data-exercise="elbow_flexion"] figcaption', (e) => e.textContent);
      assert(cap.includes(`latest ${formatDeg(elbow.trend.latest_deg)}`) && cap.includes(`best ${formatDeg(elbow.trend.best_deg)}`), `caption "${cap}"`);
      // the chart really drew: its canvas has non-background pixels
      const inked = await page.$eval('figure.chart[data-exercise="elbow_flexion"] canvas', (c) => {
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let n = 0;
        for (let i = 3; i < d.length; i += 4) if (d[i] > 0) n++;
        return n;
      });
      assert(inked > 500, `chart canvas has ${inked} drawn pixels`);
      await shot(page, '02-patient');
    });

    let live;
    await test('firefox: live view renders, the 3D arm moves and the readouts follow the stream', async () => {
      await page.goto(`${base}/#/patients/${patient.id}/live`);
      await ready(page);
      await liveState(page, ['offline']);
      live = await startStream(agent, { shoulder_flexion: 10, shoulder_abduction: 5, shoulder_rotation: 0, elbow_flexion: 20, forearm_pronation: 0, wrist_flexion: 0, wrist_deviation: 0 });
      await liveState(page, ['live']);
      await sleep(1500);
      const imgA = await canvasShot(page);
      const t0 = live.sent.length / 100;
      live.pose = (t) => exerciseAngles(t - t0, 100);
      await page.evaluate(() => {
        const s = window.__telearm.live.stats;
        s.frames = 0;
        s.latency.n = 0;
        window.__e2eStart = performance.now();
      });
      let maxErr = 0;
      for (let i = 0; i < 10; i++) {
        await sleep(1000);
        const { r, tS } = await page.evaluate(() => ({
          tS: Number(document.querySelector('table.readouts').dataset.t),
          r: Object.fromEntries([...document.querySelectorAll('td[data-joint]')].map((td) => [td.dataset.joint, Number(td.dataset.deg)])),
        }));
        const sentAt = live.sent[Math.round(tS * 100)];
        assert(sentAt, `no sent sample at t = ${tS}`);
        maxErr = Math.max(maxErr, ...JOINT_KEYS.map((k) => Math.abs(sentAt[1][k] - r[k])));
        assert(Date.now() - live.startedAt - tS * 1000 < 1500, 'readouts more than 1.5 s behind the stream');
      }
      const stats = await page.evaluate(() => {
        const s = window.__telearm.live.stats;
        return { fps: s.frames / ((performance.now() - window.__e2eStart) / 1000), p50: s.latency.percentile(50), p99: s.latency.percentile(99), n: s.latency.n };
      });
      const imgB = await canvasShot(page);
      const changed = differingBytes(imgA, imgB);
      const reps = Number(await page.$eval('output.reps', (e) => e.textContent));
      Object.assign(metrics, { live_fps: Number(stats.fps.toFixed(1)), live_latency_p50_ms: Math.round(stats.p50), live_latency_p99_ms: Math.round(stats.p99), live_readout_max_error_deg: Number(maxErr.toFixed(3)), live_canvas_bytes_changed: changed, live_repetitions: reps });
      assert(maxErr < 0.05, `readouts off the sent angles by ${maxErr}`);
      assert(changed > 500, `the 3D canvas hardly changed (${changed} bytes)`);
      assert(reps >= 2, `repetition counter ${reps} after 10 s of 4 s cycles`);
      assert(stats.n > 100, `only ${stats.n} rendered samples`);
      await shot(page, '03-live');
    });

    await test('firefox: the stream ends and the banner says so', async () => {
      await live.stopStream();
      await live.end();
      await liveState(page, ['ended', 'offline']);
    });

    await test('firefox: the patient view link opens the patient\'s page', async () => {
      const made = await a.req('POST', `/api/v1/patients/${patient.id}/patient-view-links`, {});
      const ctx = await browser.createBrowserContext();
      const pp = await ctx.newPage();
      await pp.setViewport({ width: 1024, height: 768 });
      watch(pp, 'firefox patient');
      await pp.goto(base + made.path);
      await pp.waitForSelector('.self-progress p.big', { timeout: 20000 });
      const words = await pp.$eval('.self-progress', (e) => e.textContent);
      assert(words.includes(`Last time, your elbow flexion reached ${Math.round(elbow.trend.latest_deg)} degrees`), `plain words: ${words}`);
      const url = pp.url();
      assert(!url.includes('link='), `token left in the address bar: ${url}`);
      await shot(pp, '04-patient-view');
      await ctx.close();
    });

    await test('firefox: no console errors or page errors', async () => {
      // expected by design: the 401 of /auth/me before login (Firefox logs no failed
      // fetches as console errors, but accept the same as in Chromium)
      const real = problems.filter((p) => !/401/.test(p));
      assert(real.length === 0, real.join('\n'));
    });
  } finally {
    if (browser) await browser.close().catch(() => {});
    await demo.close();
    fs.rmSync(profile, { recursive: true, force: true });
  }
}

try {
  await main();
} catch (e) {
  results.push({ name: 'firefox setup', ok: false, error: e });
  console.log(`not ok - firefox setup\n  ${e.stack}`);
}
fs.mkdirSync(ART, { recursive: true });
fs.writeFileSync(path.join(ART, 'firefox-metrics.json'), JSON.stringify(metrics, null, 2));
console.log('\nfirefox metrics:', JSON.stringify(metrics));
const passed = results.filter((r) => r.ok).length;
console.log(`e2e-firefox: ${passed} passed, ${results.length - passed} failed`);
process.exit(results.length - passed ? 1 : 0);
