// The end-to-end tests' server and data: the real telearm-server binary on a fresh database
// in a temporary folder, physicians made with its admin CLI, and, through the real API and
// ingest protocol, a patient with a prescription, a paired device and past sessions.
// Shared by e2e/run.mjs (Chromium), e2e/firefox.mjs (Firefox) and e2e/soak.mjs.
import { spawn, spawnSync } from 'node:child_process';
import crypto from 'node:crypto';
import fs from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import { fileURLToPath } from 'node:url';
import { Http, FakeAgent, wireSample } from './lib.mjs';
import { setCounter, orientedAngle } from '../src/reps.js';

export const WEB = path.resolve(path.dirname(fileURLToPath(import.meta.url)), '..');
export const REPO = path.resolve(WEB, '..');
export const ART = process.env.E2E_ARTIFACTS || path.join(WEB, 'test-artifacts');
export const BIN = process.env.TELEARM_SERVER_BIN || path.join(process.env.CARGO_TARGET_DIR || path.join(REPO, 'target'), 'debug', 'telearm-server');
export const DIST = path.join(WEB, 'dist');
export const PASSWORD = 'e2e-Password-1';
export const DAY = 86400000;
export const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

export function assert(cond, msg) {
  if (!cond) throw new Error(msg);
}

export function createUser(db, username, displayName) {
  const r = spawnSync(BIN, ['--database', db, 'create-user', '--username', username, '--display-name', displayName], { input: `${PASSWORD}\n`, encoding: 'utf8' });
  if (r.status !== 0) throw new Error(`create-user ${username} failed: ${r.stderr}`);
}

/** Starts the server on a free port; E2E_EMBEDDED=1 serves the copy of web/dist built into the binary. */
export async function startServer(db) {
  const webArgs = process.env.E2E_EMBEDDED === '1' ? [] : ['--web-dir', DIST];
  const proc = spawn(BIN, ['--database', db, '--listen', '127.0.0.1:0', ...webArgs, '--log', 'warn'], { stdio: ['ignore', 'pipe', 'pipe'] });
  let stderr = '';
  proc.stderr.on('data', (d) => { stderr += d; });
  const addr = await new Promise((resolve, reject) => {
    let out = '';
    const timer = setTimeout(() => reject(new Error(`server did not start in 30 s: ${stderr}`)), 30000);
    proc.stdout.on('data', (d) => {
      out += d;
      const m = out.match(/listening on (https?:\/\/[\d.:]+)/);
      if (m) {
        clearTimeout(timer);
        resolve(m[1]);
      }
    });
    proc.on('exit', (code) => reject(new Error(`server exited with ${code}: ${stderr}`)));
  });
  return { proc, base: addr, stderr: () => stderr };
}

/** Elbow flexion cycles of amplitude `amp` (0..amp, period 4 s) with a little shoulder flexion. */
export function exerciseAngles(tS, amp) {
  const e = (amp / 2) * (1 - Math.cos((2 * Math.PI * tS) / 4));
  return { shoulder_flexion: 10 + 0.1 * e, shoulder_abduction: 5, shoulder_rotation: 0, elbow_flexion: e, forearm_pronation: 20, wrist_flexion: 0, wrist_deviation: 0 };
}

/** The agent's own count of a set (as telearm-agent does; the server recounts the stored samples). */
export function agentCounter(direction = 'positive') {
  const c = setCounter(direction);
  return { push: (t, x) => c.push(t, orientedAngle(direction, x)), finish: () => c.finish() };
}

/**
 * A completed session of one set of `exercise` (marked start to end, protocol 3) whose
 * primary joint is `joint`; pain before/after when given. Returns the session id.
 */
export async function uploadSession(agent, startedAtMs, seconds, anglesAt, { exercise = 'elbow_flexion', joint = 'elbow_flexion', plan = null, pain = null } = {}) {
  const sid = crypto.randomUUID();
  await agent.startSession({ session_id: sid, side: 'right', exercise, started_at_unix_ms: startedAtMs });
  if (pain) agent.pain('before', pain[0]);
  agent.setStart(exercise, 0, plan);
  const count = agentCounter();
  const n = Math.round(seconds * 100);
  for (let k = 0; k < n; k += 1000) {
    const samples = [];
    for (let i = k; i < Math.min(n, k + 1000); i++) {
      const a = anglesAt(i / 100);
      count.push(i / 100, a[joint]);
      samples.push(wireSample(i * 10000, a));
    }
    await agent.batch(samples);
  }
  agent.setEnd((n - 1) * 10000, count.finish());
  if (pain) agent.pain('after', pain[1]);
  await agent.end(startedAtMs + seconds * 1000);
  return sid;
}

/**
 * Streams a new live session like an agent: 100 Hz samples in `batchMs` batches (100 ms by
 * default; the real agent sends 20 ms ones while online), t from the wall clock. `live.pose`
 * (an angles object, or a function of stream time in s) may be changed while it runs.
 * Returns {sid, startedAt, sent:[[t_ms, angles]], pose, stopStream}.
 */
export async function startStream(agent, pose, { exercise = 'elbow_flexion', plan = null, batchMs = 100 } = {}) {
  const sid = crypto.randomUUID();
  const startedAt = Date.now();
  await agent.startSession({ session_id: sid, side: 'right', exercise, started_at_unix_ms: startedAt });
  // one set of the exercise from the start (the agent marks it, protocol 3)
  agent.setStart(exercise, 0, plan);
  const live = { sid, startedAt, sent: [], pose };
  let stop = false;
  let k = 0;
  const pump = (async () => {
    while (!stop) {
      const samples = [];
      const target = Date.now() - startedAt;
      while (k * 10 <= target) {
        const ang = typeof live.pose === 'function' ? live.pose(k / 100) : live.pose;
        samples.push(wireSample(k * 10000, ang));
        live.sent.push([k * 10, ang]);
        k++;
      }
      if (samples.length) await agent.batch(samples, false);
      await sleep(batchMs - ((Date.now() - startedAt) % batchMs));
    }
  })();
  live.stopStream = async () => { stop = true; await pump; };
  /** Ends the session (its open set first, at the last sample sent). */
  live.end = () => agent.end(Date.now(), { lastTUs: (k - 1) * 10000, reps: 0 });
  return live;
}

/**
 * A fresh server with physicians dr_alvarez and dr_berg, and dr_alvarez's "Demo Patient"
 * (elbow 0..120 target, 10 repetitions, 4 a week) with three sessions 15, 8 and 2 days ago
 * (elbow cycles of 70, 85 and 100 deg). Returns everything a test needs; close() stops it.
 */
export async function demoServer({ sessions = [[15, 70], [8, 85], [2, 100]] } = {}) {
  assert(fs.existsSync(BIN), `server binary ${BIN} missing: cargo build -p telearm-server`);
  assert(fs.existsSync(path.join(DIST, 'index.html')), 'web/dist missing: npm run build');
  fs.mkdirSync(ART, { recursive: true });
  const tmp = fs.mkdtempSync(path.join(os.tmpdir(), 'telearm-e2e-'));
  const db = path.join(tmp, 'telearm.db');
  createUser(db, 'dr_alvarez', 'Dr. Alvarez');
  createUser(db, 'dr_berg', 'Dr. Berg');
  const server = await startServer(db);
  const { base } = server;
  let agent = null;
  const close = async () => {
    if (agent) agent.close();
    server.proc.kill('SIGTERM');
    await new Promise((r) => (server.proc.exitCode !== null ? r() : server.proc.once('exit', r)));
    fs.rmSync(tmp, { recursive: true, force: true });
  };
  try {
    const a = new Http(base);
    const me = await a.req('POST', '/api/v1/auth/login', { username: 'dr_alvarez', password: PASSWORD });
    a.csrf = me.csrf_token;
    const patient = await a.req('POST', '/api/v1/patients', { display_name: 'Demo Patient', birth_year: 1956 });
    const rx = await a.req('POST', `/api/v1/patients/${patient.id}/prescriptions`, {
      items: [{ exercise: 'elbow_flexion', side: 'right', sets: 3, repetitions: 10, goal_deg: 120, tolerance_deg: 5, hold_s: null, rest_s: 30 }],
      sessions_per_week: 4,
    });
    const { code } = await a.req('POST', `/api/v1/patients/${patient.id}/pairing-codes`);
    const paired = await new Http(base).req('POST', '/api/v1/pair', { code, device_name: 'e2e agent' });
    agent = new FakeAgent(`${base.replace('http', 'ws')}/api/v1/ingest`, paired.device_token);
    const welcome = await agent.connect();
    assert(welcome.type === 'welcome', `ingest hello refused: ${JSON.stringify(welcome)}`);
    const now = Date.now();
    const plan = { prescription_id: rx.id, item_index: 0, set_number: 1, sets: 3, repetitions: 10, goal_deg: 120, tolerance_deg: 5 };
    let pain = 4;
    for (const [daysAgo, amp] of sessions) {
      await uploadSession(agent, now - daysAgo * DAY, 20, (t) => exerciseAngles(t, amp), { plan, pain: [pain, pain - 1] });
      pain = Math.max(1, pain - 1);
    }
    return { server, base, a, patient, agent, plan, prescriptionId: rx.id, close };
  } catch (e) {
    await close();
    throw e;
  }
}

/**
 * The live view's latency (the sample's wall time at the agent -> the end of the render
 * call of the frame that first shows it, src/live.js stats.latency) with the adaptive
 * play-out delay, and with the earlier p95 rule on the same arrivals and frames
 * (`?playout=compare`, stats.shadow), on a stream of `batchMs` batches. `page` is a
 * logged-in physician's page. Returns {adaptive, p95_rule, fps} with p50/p99 (ms), the
 * number of frames measured, the buffer above the fastest sample (ms) and the samples
 * that arrived after their play-out time.
 */
export async function comparePlayout(page, { base, patientId, agent, batchMs, seconds = 10 }) {
  const st = await startStream(agent, (t) => exerciseAngles(t, 100), { batchMs });
  try {
    await page.goto(`${base}/#/patients/${patientId}/live?playout=compare`);
    await page.waitForFunction(() => document.querySelector('.live-state')?.dataset.state === 'live', null, { timeout: 20000 });
    await sleep(3000); // the delays settle (they start from the first lag)
    await page.evaluate(() => {
      const s = window.__telearm.live.stats;
      for (const x of [s, s.shadow]) {
        // empty the window: its percentile reads the first n slots, so the write index too
        x.latency.n = 0;
        x.latency.i = 0;
        x.playout.late = 0;
        x.playout.pushed = 0;
      }
    });
    await sleep(seconds * 1000);
    return await page.evaluate(() => {
      const s = window.__telearm.live.stats;
      const r = (x) => Math.round(x * 10) / 10;
      const of = (x) => ({ p50_ms: r(x.latency.percentile(50)), p99_ms: r(x.latency.percentile(99)), n: x.latency.n, buffer_ms: r(x.playout.spreadMs), late: x.playout.late, samples: x.playout.pushed });
      return { adaptive: of(s), p95_rule: of(s.shadow), fps: r(s.fps) };
    });
  } finally {
    await st.stopStream();
    await st.end();
  }
}
