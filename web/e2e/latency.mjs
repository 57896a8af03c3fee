// The live view's latency with the adaptive play-out delay against the earlier p95 rule,
// on the same stream and the same frames (e2e/setup.mjs comparePlayout), alone: the real
// server, a demo patient, headless Chromium, `--rounds N` of 20 ms and 100 ms batches.
// Prints one JSON line per round and writes test-artifacts/latency.json.
//
// Usage: node e2e/latency.mjs [--rounds 3] [--seconds 10] [--browser firefox]   (env as
// e2e/run.mjs; Firefox under xvfb-run -a -s "-screen 0 1280x1024x24", as in web/test.sh)
import fs from 'node:fs';
import path from 'node:path';
import { browserArg, launchBrowser } from './browsers.mjs';
import { ART, PASSWORD, comparePlayout, demoServer } from './setup.mjs';

const arg = (name, dflt) => {
  const i = process.argv.indexOf(`--${name}`);
  return i > 0 ? Number(process.argv[i + 1]) : dflt;
};
const rounds = arg('rounds', 3);
const seconds = arg('seconds', 10);

const demo = await demoServer({ sessions: [] });
let browser;
const out = [];
try {
  const name = browserArg();
  ({ browser } = await launchBrowser(name));
  const page = await (await browser.newContext({ viewport: { width: 1280, height: 900 } })).newPage();
  await page.goto(`${demo.base}/#/login`);
  await page.fill('#username', 'dr_alvarez');
  await page.fill('#password', PASSWORD);
  await page.focus('#password');
  await page.keyboard.press('Enter');
  await page.waitForFunction(() => location.hash.startsWith('#/patients') && document.body.dataset.ready === 'yes', null, { timeout: 20000 });
  for (let r = 0; r < rounds; r++) {
    for (const batchMs of [20, 100]) {
      const res = await comparePlayout(page, { base: demo.base, patientId: demo.patient.id, agent: demo.agent, batchMs, seconds });
      const row = { browser: name, round: r + 1, batch_ms: batchMs, load1: Number(fs.readFileSync('/proc/loadavg', 'utf8').split(' ')[0]), ...res };
      out.push(row);
      console.log(JSON.stringify(row));
    }
  }
} finally {
  if (browser) await browser.close();
  await demo.close();
}
fs.mkdirSync(ART, { recursive: true });
fs.writeFileSync(path.join(ART, browserArg() === 'chromium' ? 'latency.json' : `latency-${browserArg()}.json`), JSON.stringify(out, null, 2));
