// A MOCK of telearm-agent's local app API (docs/patient-app-api.md), a development tool
// for web/src/app while the agent's real app server is being built: it serves web/dist
// (app.html at /) and the API and event WebSocket of the contract, and plays a scripted
// patient (calibration, pose, raise, the plan's sets with counts and cues, one offline
// period). It is NOT the agent and proves nothing about it; e2e/app.mjs runs against the
// real binary and only uses this with --mock, labelling every result as a mock result.
//
//   node e2e/mock-agent.mjs [--port 0] [--speed 1]   -> prints "telearm app (MOCK): URL"
import crypto from 'node:crypto';
import fs from 'node:fs';
import http from 'node:http';
import path from 'node:path';
import { fileURLToPath } from 'node:url';
import { WebSocketServer } from 'ws';
import { segmentsFromAngles } from '../src/fk.js';
import { demoAngles, demoPhase } from '../src/figure.js';
import { JOINT_KEYS } from '../src/joints.js';

const DIST = path.resolve(path.dirname(fileURLToPath(import.meta.url)), '..', 'dist');
const TYPES = { '.html': 'text/html; charset=utf-8', '.js': 'text/javascript', '.css': 'text/css', '.svg': 'image/svg+xml' };

const TEXT = {
  en: {
    wrong_code: 'That code did not work. Codes work once and expire after a while: ask your physician for a new one.',
    bad_address: 'That does not look like a clinic address. It starts with https://',
    no_connection: 'Cannot reach the clinic. Check that the computer is connected to the internet, then try again.',
    busy: 'Something is already running. Finish it first.',
    start: 'Start now.', done: 'Well done. That set is complete.', straight: 'Keep your back straight.',
    offline: 'No connection to the clinic. Keep going: everything is saved and will be sent later.',
    back: 'Connected again.',
  },
  es: {
    wrong_code: 'Ese código no funcionó. Los códigos sirven una vez y vencen: pida a su médico uno nuevo.',
    bad_address: 'Eso no parece la dirección de una clínica. Empieza por https://',
    no_connection: 'No se puede llegar a la clínica. Compruebe que la computadora tenga internet e inténtelo de nuevo.',
    busy: 'Ya hay algo en marcha. Termínelo primero.',
    start: 'Empiece ahora.', done: 'Muy bien. Serie completa.', straight: 'Mantenga la espalda derecha.',
    offline: 'Sin conexión con la clínica. Siga: todo se guarda y se enviará más tarde.',
    back: 'Conectado de nuevo.',
  },
};

const PLAN_ITEMS = [
  ['elbow_flexion', { en: 'Elbow flexion', es: 'Flexión de codo' }, 2, 4, 110],
  ['shoulder_flexion', { en: 'Shoulder flexion', es: 'Flexión de hombro' }, 1, 3, 90],
];

export async function startMock({ port = 0, speed = 1 } = {}) {
  const token = crypto.randomBytes(32).toString('hex');
  const ms = (x) => x / speed;
  const sockets = new Set();
  const S = {
    version: '0.0.0-mock', language: 'en', paired: null,
    board: { connected: true, port: 'simulated', simulated: true, sensors: [true, true, true, true] },
    calibration: { status: 'missing', age_days: null },
    plan: null,
    upload: { state: 'not_paired', queued: 0, queued_bytes: 0 },
    resumable: null, activity: null,
  };
  const T = () => TEXT[S.language];
  const plan = () => ({
    source: 'the clinic',
    items: PLAN_ITEMS.map(([ex, name, sets, reps, goal]) => ({ exercise: ex, name: name[S.language], instructions: '', start_position: '', joint: ex, direction: 'positive', side: 'right', sets, repetitions: reps, goal_deg: goal, tolerance_deg: 5, rest_s: 6 })),
  });
  const send = (m) => { const s = JSON.stringify(m); for (const ws of sockets) ws.send(s); };
  const changed = () => send({ type: 'state', state: S });
  let run = 0; // increments to cancel a running script
  const sleep = (x) => new Promise((r) => setTimeout(r, ms(x)));

  async function calibrate(id) {
    const sensors = () => [0, 1, 2, 3].map(() => ({ faces: [false, false, false, false, false, false], current_face: null, still: false, coverage_pct: 0 }));
    S.activity = { kind: 'calibration', phase: 'six_faces', sensors: sensors() };
    changed();
    const faces = ['x_up', 'x_down', 'y_up', 'y_down', 'z_up', 'z_down'];
    for (let f = 0; f < 6; f++) {
      for (const s of S.activity.sensors) { s.current_face = faces[f]; s.still = false; }
      changed();
      await sleep(400);
      if (run !== id) return;
      for (const s of S.activity.sensors) { s.still = true; }
      changed();
      await sleep(400);
      if (run !== id) return;
      for (const s of S.activity.sensors) s.faces[f] = true;
      changed();
    }
    S.activity.phase = 'turning';
    for (const s of S.activity.sensors) s.current_face = null;
    for (let p = 0; p <= 100; p += 20) {
      for (const [i, s] of S.activity.sensors.entries()) s.coverage_pct = Math.min(100, p + i * 5);
      changed();
      await sleep(300);
      if (run !== id) return;
    }
    S.activity = { kind: 'calibration', phase: 'done' };
    S.calibration = { status: 'fresh', age_days: 0 };
    changed();
  }

  function setInfo(i, setNumber) {
    const it = plan().items[i];
    return { item_index: i, exercise: it.exercise, name: it.name, instructions: it.instructions, start_position: it.start_position, joint: it.joint, direction: it.direction, set_number: setNumber, sets: it.sets, repetitions: it.repetitions, goal_deg: it.goal_deg, tolerance_deg: it.tolerance_deg, rest_s: it.rest_s };
  }

  const sets = [];
  async function session(id) {
    const base = { kind: 'session', session_id: crypto.randomUUID(), resumed: false, done_sets: 0, planned_sets: plan().items.reduce((n, x) => n + x.sets, 0) };
    const angles = (a) => {
      const seg = segmentsFromAngles(a, 'right');
      send({ type: 'angles', t_us: Date.now() * 1000, angles_deg: JOINT_KEYS.map((k) => a[k]), segments: [seg.thorax, seg.upper_arm, seg.forearm, seg.hand] });
    };
    for (let k = 30; k >= 0; k--) {
      S.activity = { ...base, phase: 'pose', remaining_s: k / 10, stillness: Math.min(1, (30 - k) / 20) };
      if (k % 5 === 0) changed();
      angles(demoAngles('shoulder_flexion', 90, 0));
      await sleep(100);
      if (run !== id) return;
    }
    for (let k = 0; k <= 20; k++) {
      S.activity = { ...base, phase: 'raise', progress: k / 20 };
      if (k % 4 === 0) changed();
      angles(demoAngles('shoulder_flexion', 90, Math.sin((Math.PI * k) / 20)));
      await sleep(100);
      if (run !== id) return;
    }
    sets.length = 0;
    let first = true;
    for (const [i, it] of plan().items.entries()) {
      for (let n = 1; n <= it.sets; n++) {
        const next = setInfo(i, n);
        S.skip = false;
        for (let sLeft = first ? 3 : it.rest_s; sLeft > 0 && !S.skip; sLeft--) {
          S.activity = { ...base, phase: first ? 'get_ready' : 'rest', seconds_left: sLeft, next };
          changed();
          await sleep(1000);
          if (run !== id) return;
        }
        first = false;
        S.activity = { ...base, phase: 'set', set: next, count: 0 };
        changed();
        send({ type: 'say', key: 'start', text: T().start, cue: 'info' });
        let peak = 0;
        for (let r = 0; r < it.repetitions; r++) {
          if (i === 1 && r === 1) {
            S.upload = { ...S.upload, state: 'offline', queued: 7 };
            send({ type: 'problem', key: 'offline', text: T().offline, queued: 7 });
            changed();
          }
          for (let k = 0; k < 40; k++) {
            const a = demoAngles(it.exercise, it.goal_deg, demoPhase(k / 40, 1));
            peak = Math.max(peak, a[it.joint]);
            angles(a);
            await sleep(25);
            if (run !== id) return;
            if (S.stop) break;
          }
          if (S.stop) break;
          S.activity = { ...S.activity, count: r + 1 };
          changed();
          send({ type: 'say', key: 'count', text: String(r + 1), cue: 'count' });
          if (r === 1 && i === 0) send({ type: 'say', key: 'straight', text: T().straight, cue: 'warning' });
        }
        if (i === 1 && S.upload.state === 'offline') {
          S.upload = { ...S.upload, state: 'online', queued: 0 };
          send({ type: 'problem', key: 'back_online', text: T().back, queued: 0 });
        }
        sets.push({ exercise: it.exercise, name: it.name, set_number: n, planned: it.repetitions, done: S.activity.count, peak_deg: peak });
        base.done_sets += 1;
        send({ type: 'say', key: 'set_done', text: T().done, cue: 'info' });
        if (S.stop) break;
      }
      if (S.stop) break;
    }
    S.stop = false;
    S.activity = { ...base, phase: 'pain_after' };
    changed();
  }

  const routes = {
    'GET /api/state': () => S,
    'POST /api/language': (b) => { S.language = b.language === 'es' ? 'es' : 'en'; if (S.plan) S.plan = plan(); return S; },
    'POST /api/pair': (b) => {
      if (!/^https?:\/\/\S+$/.test(b.server || '')) throw err(400, 'bad_address', T().bad_address);
      if (/unreachable/.test(b.server)) throw err(502, 'no_connection', T().no_connection);
      if (b.code === 'AAAA-AAAA') throw err(400, 'wrong_code', T().wrong_code);
      S.paired = { server: b.server };
      S.plan = plan();
      S.upload = { state: 'online', queued: 0, queued_bytes: 0 };
      return S;
    },
    'POST /api/calibration/start': () => { if (S.activity && S.activity.kind !== 'calibration') throw err(409, 'busy', T().busy); calibrate(++run); return S; },
    'POST /api/calibration/cancel': () => { run++; S.activity = null; return S; },
    'POST /api/session/start': () => { if (S.activity) throw err(409, 'busy', T().busy); session(++run); return S; },
    'POST /api/session/skip': () => { S.skip = true; return S; },
    'POST /api/session/stop': () => { S.stop = true; return S; },
    'POST /api/session/finish': () => {
      const last = { elbow_flexion: { peak_deg: 100 } };
      S.activity = { kind: 'summary', sets: [...sets], planned_sets: 3, done_sets: sets.length, last_time: last, uploaded: true, queued: 0 };
      return S;
    },
    'POST /api/summary/close': () => { S.activity = null; return S; },
  };
  function err(status, code, message) { return Object.assign(new Error(message), { status, code }); }

  const server = http.createServer(async (req, res) => {
    const url = new URL(req.url, 'http://x');
    if (url.pathname.startsWith('/api/')) {
      if (url.pathname === '/api/health') return json(res, 200, { ok: true });
      if (req.headers['x-telearm-token'] !== token) return json(res, 401, { error: { code: 'bad_token', message: 'bad token' } });
      const route = routes[`${req.method} ${url.pathname}`];
      if (!route) return json(res, 404, { error: { code: 'bad_request', message: 'no such route' } });
      let body = '';
      for await (const c of req) body += c;
      try {
        const out = route(body ? JSON.parse(body) : {});
        json(res, 200, out);
        changed();
      } catch (e) {
        json(res, e.status || 500, { error: { code: e.code || 'internal', message: e.message } });
      }
      return;
    }
    const file = url.pathname === '/' ? 'app.html' : url.pathname.slice(1);
    const p = path.join(DIST, path.normalize(file));
    if (!p.startsWith(DIST) || !fs.existsSync(p) || fs.statSync(p).isDirectory()) { res.writeHead(404); res.end('not found'); return; }
    res.writeHead(200, { 'Content-Type': TYPES[path.extname(p)] || 'application/octet-stream' });
    fs.createReadStream(p).pipe(res);
  });
  function json(res, status, obj) {
    res.writeHead(status, { 'Content-Type': 'application/json', 'Cache-Control': 'no-store' });
    res.end(JSON.stringify(obj));
  }
  const wss = new WebSocketServer({ noServer: true });
  server.on('upgrade', (req, sock, head) => {
    const url = new URL(req.url, 'http://x');
    if (url.pathname !== '/api/events' || url.searchParams.get('token') !== token) { sock.destroy(); return; }
    wss.handleUpgrade(req, sock, head, (ws) => {
      sockets.add(ws);
      ws.on('close', () => sockets.delete(ws));
      ws.send(JSON.stringify({ type: 'state', state: S }));
    });
  });
  await new Promise((r) => server.listen(port, '127.0.0.1', r));
  const url = `http://127.0.0.1:${server.address().port}/?token=${token}`;
  return {
    url, token, state: S,
    /** Drops every event socket (the app must reconnect by itself). */
    dropSockets: () => { for (const ws of sockets) ws.terminate(); },
    close: () => new Promise((r) => { run++; for (const ws of sockets) ws.terminate(); server.close(r); }),
  };
}

if (process.argv[1] && fileURLToPath(import.meta.url) === path.resolve(process.argv[1])) {
  const arg = (k, d) => { const i = process.argv.indexOf(k); return i > 0 ? Number(process.argv[i + 1]) : d; };
  const m = await startMock({ port: arg('--port', 0), speed: arg('--speed', 1) });
  console.log(`telearm app (MOCK): ${m.url}`);
}
