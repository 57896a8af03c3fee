// Memory soak of the live view (not run in CI; the e2e run keeps a 12 s heap check):
// the real server, the physician's live view in headless Chromium, and an agent-like
// client streaming elbow cycles at 100 Hz in 100 ms batches for --minutes. Every
// --every seconds: forced garbage collection, then the JS heap in use, the DOM node and
// event-listener counts (CDP Memory.getDOMCounters), the frame rate and the latency since
// the previous sample. Prints one line per sample and writes test-artifacts/soak.json
// with least-squares slopes over the second half of the run.
//
// Usage: node e2e/soak.mjs --minutes 60 [--every 30]
import fs from 'node:fs';
import path from 'node:path';
import { launchBrowser } from './lib.mjs';
import { ART, PASSWORD, demoServer, exerciseAngles, sleep, startStream } from './setup.mjs';

const arg = (name, dflt) => {
  const i = process.argv.indexOf(`--${name}`);
  return i > 0 ? Number(process.argv[i + 1]) : dflt;
};
const minutes = arg('minutes', 5);
const everyS = arg('every', 30);

/** Least-squares slope of y on x. */
function slope(xs, ys) {
  const n = xs.length;
  if (n < 2) return null;
  const mx = xs.reduce((s, x) => s + x, 0) / n, my = ys.reduce((s, y) => s + y, 0) / n;
  let sxx = 0, sxy = 0;
  for (let i = 0; i < n; i++) {
    sxx += (xs[i] - mx) ** 2;
    sxy += (xs[i] - mx) * (ys[i] - my);
  }
  return sxx > 0 ? sxy / sxx : null;
}

const demo = await demoServer({ sessions: [[2, 100]] });
const { base, patient, agent } = demo;
const { browser } = await launchBrowser();
const samples = [];
let live;
try {
  const page = await (await browser.newContext({ viewport: { width: 1280, height: 900 } })).newPage();
  const errors = [];
  page.on('pageerror', (e) => errors.push(e.message));
  await page.goto(`${base}/#/login`);
  await page.fill('#username', 'dr_alvarez');
  await page.fill('#password', PASSWORD);
  await page.keyboard.press('Enter');
  await page.waitForFunction(() => location.hash.startsWith('#/patients'));
  await page.goto(`${base}/#/patients/${patient.id}/live`);
  await page.waitForFunction(() => document.body.dataset.ready === 'yes');
  live = await startStream(agent, (t) => exerciseAngles(t, 100));
  await page.waitForFunction(() => document.querySelector('.live-state')?.dataset.state === 'live', null, { timeout: 15000 });
  const cdp = await page.context().newCDPSession(page);
  await cdp.send('Memory.enable').catch(() => {});
  const t0 = Date.now();
  console.log(`soak: ${minutes} min of 100 Hz streaming, a sample every ${everyS} s`);
  console.log('   min   heap_MB  nodes  listeners   fps  lat_p50  lat_p99');
  while (Date.now() - t0 < minutes * 60000) {
    await page.evaluate(() => {
      const s = window.__telearm.live.stats;
      s.frames = 0;
      s.latency.n = 0;
      window.__soakStart = performance.now();
    });
    await sleep(everyS * 1000);
    const st = await page.evaluate(() => {
      const s = window.__telearm.live.stats;
      return { fps: s.frames / ((performance.now() - window.__soakStart) / 1000), p50: s.latency.percentile(50), p99: s.latency.percentile(99) };
    });
    await cdp.send('HeapProfiler.collectGarbage');
    const heap = (await cdp.send('Runtime.getHeapUsage')).usedSize;
    const dom = await cdp.send('Memory.getDOMCounters');
    const row = { min: (Date.now() - t0) / 60000, heap_bytes: heap, nodes: dom.nodes, listeners: dom.jsEventListeners, documents: dom.documents, fps: st.fps, latency_p50_ms: st.p50, latency_p99_ms: st.p99 };
    samples.push(row);
    console.log(`${row.min.toFixed(1).padStart(6)} ${(heap / 1e6).toFixed(2).padStart(8)} ${String(dom.nodes).padStart(6)} ${String(dom.jsEventListeners).padStart(10)} ${st.fps.toFixed(1).padStart(5)} ${Math.round(st.p50).toString().padStart(8)} ${Math.round(st.p99).toString().padStart(8)}`);
  }
  const half = samples.slice(Math.floor(samples.length / 2));
  const xs = half.map((s) => s.min);
  const summary = {
    minutes,
    samples: samples.length,
    heap_first_mb: samples[0].heap_bytes / 1e6,
    heap_last_mb: samples.at(-1).heap_bytes / 1e6,
    heap_max_mb: Math.max(...samples.map((s) => s.heap_bytes)) / 1e6,
    heap_slope_second_half_kb_per_min: slope(xs, half.map((s) => s.heap_bytes / 1e3)),
    nodes_first: samples[0].nodes,
    nodes_last: samples.at(-1).nodes,
    nodes_slope_second_half_per_min: slope(xs, half.map((s) => s.nodes)),
    listeners_first: samples[0].listeners,
    listeners_last: samples.at(-1).listeners,
    page_errors: errors,
  };
  fs.mkdirSync(ART, { recursive: true });
  fs.writeFileSync(path.join(ART, 'soak.json'), JSON.stringify({ summary, samples }, null, 2));
  console.log('summary:', JSON.stringify(summary));
} finally {
  if (live) await live.stopStream().catch(() => {});
  await browser.close();
  await demo.close();
}
