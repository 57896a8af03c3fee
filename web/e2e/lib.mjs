// Helpers for the end-to-end test: a cookie-keeping HTTP client for the server's JSON API,
// an agent-like WebSocket client speaking the ingest protocol of crate telearm-wire
// (wire/src/lib.rs, docs/ingest-protocol.md; version 3: set marks and pain), and the
// headless Chromium launcher.
import fs from 'node:fs';
import WebSocket from 'ws';
import { chromium } from 'playwright-core';
import { segmentsFromAngles } from '../src/fk.js';
import { JOINT_KEYS } from '../src/joints.js';

// E2E_GPU_ARGS (space-separated) replaces `--disable-gpu`, e.g. "--use-angle=swiftshader
// --enable-unsafe-swiftshader" for Chromium's GPU process on SwiftShader (the own-arm
// latency comparison in docs/benchmarks.md)
export const CHROMIUM_ARGS = [
  '--headless', '--no-sandbox', ...(process.env.E2E_GPU_ARGS ? process.env.E2E_GPU_ARGS.split(' ') : ['--disable-gpu']), '--disable-quic', '--no-first-run',
  '--disable-background-networking', '--disable-component-update', '--disable-sync',
];

/** Debian's chromium driven by playwright-core (never a downloaded browser build). */
export async function launchBrowser() {
  const exe = process.env.CHROMIUM || '/usr/bin/chromium';
  if (!fs.existsSync(exe)) throw new Error(`${exe} not found: apt-get install -y chromium`);
  // playwright's launch() gives the browser a fresh temporary profile of its own
  const browser = await chromium.launch({ executablePath: exe, headless: true, args: CHROMIUM_ARGS });
  return { browser };
}

/** JSON over HTTP with a cookie jar and the CSRF header, like the browser app. */
export class Http {
  constructor(base) {
    this.base = base;
    this.cookies = new Map();
    this.csrf = null;
    this.csrfHeader = 'X-CSRF-Token';
  }
  async req(method, p, body, { raw = false, headers = {} } = {}) {
    const h = { Accept: 'application/json', ...headers };
    if (body !== undefined) h['Content-Type'] = 'application/json';
    if (this.cookies.size) h.Cookie = [...this.cookies].map(([k, v]) => `${k}=${v}`).join('; ');
    if (method !== 'GET' && this.csrf) h[this.csrfHeader] = this.csrf;
    const res = await fetch(this.base + p, { method, headers: h, body: body === undefined ? undefined : JSON.stringify(body), redirect: 'manual' });
    for (const c of res.headers.getSetCookie ? res.headers.getSetCookie() : []) {
      const [kv] = c.split(';');
      const i = kv.indexOf('=');
      this.cookies.set(kv.slice(0, i).trim(), kv.slice(i + 1).trim());
    }
    if (raw) return res;
    const text = await res.text();
    let data = null;
    try {
      data = text ? JSON.parse(text) : null;
    } catch {
      data = text;
    }
    if (!res.ok) {
      const e = new Error(`${method} ${p}: ${res.status} ${typeof data === 'string' ? data : JSON.stringify(data)}`);
      e.status = res.status;
      throw e;
    }
    return data;
  }
}

/** Angles (deg) -> one wire Sample at t_us, orientations from the documented forward kinematics. */
export function wireSample(tUs, angles, side = 'right') {
  const seg = segmentsFromAngles(angles, side);
  return {
    t_us: Math.round(tUs),
    angles_deg: JOINT_KEYS.map((k) => angles[k] ?? 0),
    orientations: [seg.thorax, seg.upper_arm, seg.forearm, seg.hand],
  };
}

/** An agent-like client: Hello, SessionStart, Batch..., SessionEnd; waits for each ack. */
export class FakeAgent {
  constructor(wsUrl, token) {
    this.wsUrl = wsUrl;
    this.token = token;
    this.waiters = [];
    this.inbox = [];
  }
  async connect() {
    this.ws = new WebSocket(this.wsUrl, { headers: { Authorization: `Bearer ${this.token}` } });
    this.ws.on('message', (d) => {
      const m = JSON.parse(String(d));
      const i = this.waiters.findIndex((w) => w.pred(m));
      if (i >= 0) this.waiters.splice(i, 1)[0].resolve(m);
      else this.inbox.push(m);
    });
    await new Promise((res, rej) => {
      this.ws.once('open', res);
      this.ws.once('error', rej);
      this.ws.once('unexpected-response', (_req, r) => rej(new Error(`ingest upgrade refused: HTTP ${r.statusCode}`)));
    });
    this.send({ type: 'hello', protocol_version: 3, agent_version: 'telearm-web-e2e' });
    return this.expect((m) => m.type === 'welcome' || m.type === 'error', 'welcome');
  }
  send(m) {
    this.ws.send(JSON.stringify(m));
  }
  expect(pred, what, ms = 10000) {
    const i = this.inbox.findIndex(pred);
    if (i >= 0) return Promise.resolve(this.inbox.splice(i, 1)[0]);
    return new Promise((resolve, reject) => {
      const w = { pred, resolve };
      this.waiters.push(w);
      setTimeout(() => {
        const k = this.waiters.indexOf(w);
        if (k >= 0) {
          this.waiters.splice(k, 1);
          reject(new Error(`no ${what} from the server within ${ms} ms (inbox: ${JSON.stringify(this.inbox.slice(-3))})`));
        }
      }, ms);
    });
  }
  async startSession(s) {
    this.session = s;
    this.seq = 0;
    this.setIndex = 0;
    this.openSet = null;
    this.send({ type: 'session_start', calibration_quality: 0.95, sample_rate_hz: 100, ...s });
    const m = await this.expect((x) => (x.type === 'session_started' && x.session_id === s.session_id) || x.type === 'error', 'session_started');
    if (m.type === 'error') throw new Error(`session_start refused: ${m.message}`);
  }
  /** Sends one batch; resolves on its ack when `wait`. */
  batch(samples, wait = true) {
    const seq = this.seq++;
    this.send({ type: 'batch', session_id: this.session.session_id, seq, samples });
    if (!wait) return Promise.resolve(seq);
    return this.expect((x) => (x.type === 'batch_ack' && x.seq === seq && x.session_id === this.session.session_id) || x.type === 'error', `ack of batch ${seq}`)
      .then((m) => {
        if (m.type === 'error') throw new Error(`batch ${seq} refused: ${m.message}`);
        return seq;
      });
  }
  /**
   * Marks a set's start (protocol 3; no reply). plan: {prescription_id, item_index,
   * set_number, sets, repetitions, goal_deg, tolerance_deg} or null.
   */
  setStart(exercise, tUs, plan = null, side = this.session.side) {
    if (this.openSet) this.setEnd(tUs, 0);
    const set = { set_index: this.setIndex++, exercise, t_us: Math.round(tUs) };
    this.send({ type: 'set_start', session_id: this.session.session_id, set_index: set.set_index, exercise, side, t_us: set.t_us, plan });
    this.openSet = set;
    return set.set_index;
  }
  /** Marks the open set's end at tUs with the agent's count. */
  setEnd(tUs, repetitions) {
    if (!this.openSet) return;
    this.send({ type: 'set_end', session_id: this.session.session_id, set_index: this.openSet.set_index, t_us: Math.round(tUs), repetitions });
    this.openSet = null;
  }
  /** The patient's pain 0..10 before or after the session. */
  pain(phase, score) {
    this.send({ type: 'pain', session_id: this.session.session_id, phase, score });
  }
  /** Ends the session; an open set ends first at `lastTUs` (the last sample's time) with `reps`. */
  async end(endedAtMs, { lastTUs = null, reps = 0 } = {}) {
    if (this.openSet && lastTUs !== null) this.setEnd(lastTUs, reps);
    this.send({ type: 'session_end', session_id: this.session.session_id, ended_at_unix_ms: endedAtMs, last_seq: this.seq ? this.seq - 1 : null });
    const m = await this.expect((x) => (x.type === 'session_ended' || x.type === 'session_incomplete' || x.type === 'error') && (x.session_id === undefined || x.session_id === this.session.session_id), 'session_ended');
    if (m.type !== 'session_ended') throw new Error(`session end refused: ${JSON.stringify(m)}`);
  }
  close() {
    if (this.ws) this.ws.close();
  }
}

/** Minimal test registry printing one line per test and "N passed, M failed". */
export function makeRunner() {
  const results = [];
  return {
    results,
    async test(name, fn) {
      const t0 = Date.now();
      try {
        await fn();
        results.push({ name, ok: true });
        console.log(`ok - ${name} (${Date.now() - t0} ms)`);
      } catch (e) {
        results.push({ name, ok: false, error: e });
        console.log(`not ok - ${name}\n  ${String(e && e.stack ? e.stack : e).split('\n').slice(0, 6).join('\n  ')}`);
      }
    },
  };
}
