// The patient app's pure logic (src/app/logic.js, client.js): which screen a State of
// docs/patient-app-api.md shows, the count and set texts, the goal gauge, the problems
// list, the summary rows, the token and pairing inputs.
import test from 'node:test';
import assert from 'node:assert/strict';
import * as L from '../src/app/logic.js';
import { readToken, pairingPrefill, eventsUrl, AgentClient, AgentError, TOKEN_KEY } from '../src/app/client.js';
import { appTranslator } from '../src/app/i18n.js';

const SET = { item_index: 0, exercise: 'elbow_flexion', name: 'Elbow flexion', joint: 'elbow_flexion', direction: 'positive', set_number: 1, sets: 2, repetitions: 10, goal_deg: 120, tolerance_deg: 5, rest_s: 30 };
const base = { version: '0.1.0', language: 'en', paired: { server: 'https://c' }, board: { connected: true, sensors: [true, true, true, true] }, calibration: { status: 'fresh', age_days: 1 }, plan: null, upload: { state: 'online', queued: 0 }, resumable: null, activity: null };
const st = (over) => ({ ...base, ...over });

test('state -> screen, for every activity of the contract', () => {
  assert.equal(L.screenFor(null), 'loading');
  assert.equal(L.screenFor(st({ paired: null })), 'pairing');
  assert.equal(L.screenFor(st({})), 'home');
  assert.equal(L.screenFor(st({}), { step: 'pain_before' }), 'pain_before');
  assert.equal(L.screenFor(st({}), { step: 'placement' }), 'placement');
  for (const phase of ['six_faces', 'turning', 'done', 'failed']) assert.equal(L.screenFor(st({ activity: { kind: 'calibration', phase } })), 'calibration');
  for (const phase of ['connecting', 'pose', 'raise', 'get_ready', 'rest', 'set', 'recording', 'pain_after', 'finishing']) assert.equal(L.screenFor(st({ activity: { kind: 'session', phase } })), phase);
  assert.equal(L.screenFor(st({ activity: { kind: 'session', phase: 'a_new_one' } })), 'finishing', 'an unknown phase: a neutral wait screen');
  assert.equal(L.screenFor(st({ activity: { kind: 'summary', sets: [] } })), 'summary');
  // a running activity wins over the app's own steps (and over not being paired: a
  // simulated calibration runs before pairing)
  assert.equal(L.screenFor(st({ activity: { kind: 'session', phase: 'set' } }), { step: 'pain_before' }), 'set');
  assert.equal(L.screenFor(st({ paired: null, activity: { kind: 'calibration', phase: 'turning' } })), 'calibration');
});

test('the screen is rebuilt on a new set or language, not on a new count', () => {
  const a = st({ activity: { kind: 'session', phase: 'set', set: SET, count: 3 } });
  const b = st({ activity: { kind: 'session', phase: 'set', set: SET, count: 4 } });
  const c = st({ activity: { kind: 'session', phase: 'set', set: { ...SET, set_number: 2 }, count: 0 } });
  assert.equal(L.screenKey(a), L.screenKey(b));
  assert.notEqual(L.screenKey(a), L.screenKey(c));
  assert.notEqual(L.screenKey(a), L.screenKey({ ...a, language: 'es' }));
  const rest = st({ activity: { kind: 'session', phase: 'rest', seconds_left: 8, next: SET } });
  assert.equal(L.screenKey(rest), L.screenKey({ ...rest, activity: { ...rest.activity, seconds_left: 7 } }));
});

test('count and set texts in both languages', () => {
  const en = appTranslator('en'), es = appTranslator('es');
  assert.equal(L.countText(en, 4, 10), '4 of 10');
  assert.equal(L.countText(es, 4, 10), '4 de 10');
  assert.equal(L.countText(en, undefined, 10), '0 of 10');
  assert.equal(L.setOfText(en, SET), 'Set 1 of 2');
  assert.equal(L.setOfText(es, { ...SET, set_number: 2 }), 'Serie 2 de 2');
  assert.deepEqual([3.1, 3, 0.2, 0, -1, NaN].map(L.wholeSeconds), [4, 3, 1, 0, 0, 0]);
  assert.deepEqual([0, 0.5, 1.2, -1, NaN].map(L.percent), [0, 50, 100, 0, 0]);
});

test('the exercise angle and the goal gauge', () => {
  const angles = [10, 0, 0, 100, 0, 0, 0]; // joint order of body/ (JOINT_KEYS)
  assert.equal(L.exerciseAngle(angles, SET), 100);
  assert.equal(L.exerciseAngle([-30, 0, 0, 0, 0, 0, 0], { ...SET, joint: 'shoulder_flexion', direction: 'negative' }), 30);
  assert.equal(L.exerciseAngle(angles, { ...SET, joint: 'nope' }), null);
  const g = L.gauge(100, SET); // scale 0..150, zone from 115
  assert.ok(Math.abs(g.needle - 100 / 150) < 1e-12);
  assert.deepEqual(g.zones, [[115 / 150, 1]]);
  assert.equal(g.reached, false);
  assert.equal(L.gauge(116, SET).reached, true);
  assert.equal(L.gauge(null, SET).needle, null);
  // two-sided: goal = arc; both ends are goal zones
  const both = { ...SET, joint: 'forearm_pronation', direction: 'both', goal_deg: 160, tolerance_deg: 10 };
  assert.equal(L.gauge(76, both).reached, true);
  assert.equal(L.gauge(-76, both).reached, true);
  assert.equal(L.gauge(60, both).reached, false);
  assert.equal(L.gauge(0, both).needle, 0.5);
});

test('angles event segments -> the view object', () => {
  const q = [1, 0, 0, 0];
  assert.deepEqual(L.segmentsOf({ segments: [q, q, q, q] }), { thorax: q, upper_arm: q, forearm: q, hand: q });
  assert.equal(L.segmentsOf({ segments: [q] }), null);
  assert.equal(L.segmentsOf({}), null);
});

test('problems: shown until their end event or a State that settles them', () => {
  let p = [];
  p = L.applyProblem(p, { key: 'sensor_lost', sensor: 2, text: 'Sensor 2 stopped' });
  p = L.applyProblem(p, { key: 'sensor_lost', sensor: 3, text: 'Sensor 3 stopped' });
  p = L.applyProblem(p, { key: 'offline', queued: 4, text: 'offline' });
  p = L.applyProblem(p, { key: 'offline', queued: 9, text: 'offline' }); // replaces, not adds
  assert.deepEqual(p.map((x) => [x.key, x.sensor, x.queued]), [['sensor_lost', 2, null], ['sensor_lost', 3, null], ['offline', null, 9]]);
  p = L.applyProblem(p, { key: 'sensor_back', sensor: 2 });
  assert.deepEqual(p.map((x) => x.sensor), [3, null]);
  p = L.applyProblem(p, { key: 'back_online' });
  assert.deepEqual(p.map((x) => x.key), ['sensor_lost']);
  assert.deepEqual(L.applyProblem([], { key: 'made_up' }), []);
  let q = [{ key: 'board_unplugged' }, { key: 'calibration_old' }, { key: 'offline' }, { key: 'resumed' }];
  q = L.settleProblems(q, st({ board: { connected: true }, calibration: { status: 'fresh' }, upload: { state: 'offline' } }));
  assert.deepEqual(q.map((x) => x.key), ['offline', 'resumed']);
  assert.deepEqual(L.settleProblems(q, st({ board: { connected: false }, upload: { state: 'online' } })).map((x) => x.key), ['resumed']);
});

test('problems: during a session a State shows the offline and unplugged boxes whose events the page missed', () => {
  const session = (phase, board, upload) => st({ activity: { kind: 'session', phase }, board: { connected: board }, upload });
  // a page that connects while the clinic is unreachable and the cable is out
  let p = L.settleProblems([], session('set', false, { state: 'offline', queued: 7 }));
  assert.deepEqual(p.map((x) => [x.key, x.queued]), [['offline', 7], ['board_unplugged', null]]);
  // the count of waiting items follows the State; the agent's own text is kept
  p = L.settleProblems(L.applyProblem([], { key: 'offline', queued: 3, text: 'No connection' }), session('rest', true, { state: 'offline', queued: 12 }));
  assert.deepEqual(p.map((x) => [x.key, x.queued, x.text]), [['offline', 12, 'No connection']]);
  // and both end with the condition
  assert.deepEqual(L.settleProblems(p, session('rest', true, { state: 'online', queued: 0 })), []);
  // no board box while the session waits for the board (its own screen says so) or after the sets
  for (const phase of ['connecting', 'pain_after', 'finishing']) {
    assert.deepEqual(L.settleProblems([], session(phase, false, { state: 'online', queued: 0 })), [], phase);
  }
  // outside a session nothing is added (home shows the upload state itself)
  assert.deepEqual(L.settleProblems([], st({ board: { connected: false }, upload: { state: 'offline', queued: 2 } })), []);
});

test('summary rows: done vs planned and the change against last time', () => {
  const rows = L.summaryRows({
    sets: [
      { exercise: 'elbow_flexion', name: 'Elbow flexion', set_number: 1, planned: 10, done: 10, peak_deg: 112.4 },
      { exercise: 'elbow_flexion', name: 'Elbow flexion', set_number: 2, planned: 10, done: 8, peak_deg: 99.6 },
      { exercise: 'shoulder_flexion', name: 'Shoulder flexion', set_number: 1, planned: 5, done: 5, peak_deg: null },
    ],
    last_time: { elbow_flexion: { peak_deg: 105 } },
  });
  assert.deepEqual(rows.map((r) => [r.complete, r.change]), [[true, 7], [false, -5], [true, null]]);
  assert.deepEqual(L.changeWords(7), { key: 'summary.more', n: 7 });
  assert.deepEqual(L.changeWords(-5), { key: 'summary.less', n: 5 });
  assert.deepEqual(L.changeWords(0), { key: 'summary.same', n: 0 });
  assert.deepEqual(L.changeWords(null), { key: 'summary.first', n: 0 });
  assert.deepEqual(L.summaryRows(null), []);
});

test('pairing inputs as a patient types them', () => {
  assert.equal(L.normaliseCode('k7qm 2xpa'), 'K7QM-2XPA');
  assert.equal(L.normaliseCode('K7QM-2XPA'), 'K7QM-2XPA');
  assert.equal(L.normaliseCode('K7QM-2XP'), null);
  assert.equal(L.normaliseServer(' clinic.example '), 'https://clinic.example');
  assert.equal(L.normaliseServer('http://127.0.0.1:8080'), 'http://127.0.0.1:8080');
  assert.equal(L.normaliseServer(''), null);
  assert.deepEqual(pairingPrefill('?token=x&server=https%3A%2F%2Fc.example&code=ABCD-EFGH'), { server: 'https://c.example', code: 'ABCD-EFGH' });
  assert.deepEqual(pairingPrefill(''), { server: '', code: '' });
});

test('the token: from the URL (and kept), else from sessionStorage', () => {
  const store = new Map();
  const storage = { getItem: (k) => store.get(k) ?? null, setItem: (k, v) => store.set(k, v) };
  assert.equal(readToken('', storage), null);
  assert.equal(readToken('?token=abc', storage), 'abc');
  assert.equal(store.get(TOKEN_KEY), 'abc');
  assert.equal(readToken('?server=x', storage), 'abc', 'a reload without the token keeps working');
  const broken = { getItem: () => { throw new Error('denied'); }, setItem: () => { throw new Error('denied'); } };
  assert.equal(readToken('?token=t2', broken), 't2');
  assert.equal(readToken('', broken), null);
  assert.equal(eventsUrl({ protocol: 'http:', host: '127.0.0.1:5000' }, 'a b'), 'ws://127.0.0.1:5000/api/events?token=a%20b');
  assert.equal(L.speechLang('es'), 'es-ES');
  assert.equal(L.speechLang('en'), 'en-GB');
});

test('the client sends the token header and turns error answers into the agent message', async () => {
  const calls = [];
  const fake = async (url, init) => {
    calls.push([url, init]);
    if (url.endsWith('/api/pair')) return { ok: false, status: 400, json: async () => ({ error: { code: 'wrong_code', message: 'That code did not work.' } }) };
    return { ok: true, status: 200, json: async () => ({ language: 'en' }) };
  };
  const c = new AgentClient('tok', { fetch: fake });
  assert.deepEqual(await c.state(), { language: 'en' });
  assert.equal(calls[0][1].headers['X-Telearm-Token'], 'tok');
  await assert.rejects(c.pair('https://x', 'ABCD-EFGH'), (e) => e instanceof AgentError && e.code === 'wrong_code' && e.message === 'That code did not work.');
  assert.deepEqual(JSON.parse(calls[1][1].body), { server: 'https://x', code: 'ABCD-EFGH' });
  const gone = new AgentClient('tok', { fetch: async () => { throw new TypeError('fetch failed'); } });
  await assert.rejects(gone.state(), (e) => e.code === 'agent_gone');
});
