// The API module's normalisers against JSON shaped exactly like the server's structs
// (server/src/progress.rs Progress, live.rs messages, wire Sample).
import test from 'node:test';
import assert from 'node:assert/strict';
import { normaliseProgress, normaliseSessionRom, normaliseField, summarise, parseLiveMessage, samplesToColumns, RANGE_DROP_FLAG_DEG_PER_WEEK } from '../src/api.js';

const DAY = 86400000;
const NOW = Date.parse('2026-12-13T12:00:00Z');
const pt = (days, min, max, quality = 'good') => ({
  session_id: `s${days}`, started_at_ms: NOW - days * DAY, min_deg: min, max_deg: max, range_deg: max - min, repetitions: 10, quality,
});
const normal = { positive_deg: 150, positive: 'flexion', negative_deg: 0, negative: 'hyperextension' };
const server = {
  patient_id: 'p1',
  session_count: 3,
  latest_session_id: 's5',
  latest_session_at_ms: NOW - 5 * DAY,
  live_session: { session_id: 'live1', started_at_ms: NOW - 60000 },
  exercises: [
    {
      exercise: 'shoulder_flexion', prescribed: true,
      sessions: [20, 13, 6].map((d, i) => ({ session_id: `s${d}`, started_at_ms: NOW - d * DAY, value_deg: [120, 110, 90][i], sets: 2, sets_reaching_goal: i === 0 ? 2 : 0, repetitions: 20 })),
      trend: { sessions: 3, first_deg: 120, latest_deg: 90, best_deg: 120, change_deg: -30, trend_deg_per_week: -15 },
      latest_session_id: 's6', latest_at_ms: NOW - 6 * DAY, goal_deg: 110, tolerance_deg: 5,
      sets_completed: 6, sets_with_goal: 6, sets_reaching_goal: 2, goal_share: 1 / 3, latest_reached_goal: false,
    },
    {
      exercise: 'shoulder_abduction', prescribed: false, sessions: [],
      trend: { sessions: 0, first_deg: null, latest_deg: null, best_deg: null, change_deg: null, trend_deg_per_week: null },
      latest_session_id: null, latest_at_ms: null, goal_deg: null, tolerance_deg: null,
      sets_completed: 0, sets_with_goal: 0, sets_reaching_goal: 0, goal_share: null, latest_reached_goal: null,
    },
  ],
  pain: [{ session_id: 's6', started_at_ms: NOW - 6 * DAY, before: 3, after: null }],
  quickdash: [{ answered_at_ms: NOW - 10 * DAY, score: 40.9, answers: [2, 2, 3, 2, 2, 3, 2, 2, 3, 2, null] }],
  quickdash_due: false,
  joints: [
    {
      joint: 'elbow_flexion', points: [pt(9, 5, 85), pt(5, 4, 95, 'poor'), pt(6, 2, 100)],
      first_range_deg: 80, latest_range_deg: 98, best_range_deg: 98, change_since_baseline_deg: 18, slope_deg_per_week: 42,
      normal, target: [0, 120], target_reached: false,
    },
    {
      joint: 'shoulder_flexion', points: [pt(20, 0, 120), pt(13, 0, 110), pt(6, 0, 90)],
      first_range_deg: 120, latest_range_deg: 90, best_range_deg: 120, change_since_baseline_deg: -30, slope_deg_per_week: -15,
      normal: { positive_deg: 180, positive: 'flexion', negative_deg: 60, negative: 'extension' }, target: null, target_reached: null,
    },
  ],
  adherence: { weeks: [{ week_start: '2026-11-30', done: 5, prescribed: 5 }, { week_start: '2026-12-07', done: 2, prescribed: 4 }], ratio: 7 / 9 },
};

test('progress is normalised per joint in the brief order, poor sessions not counted', () => {
  const p = normaliseProgress(server);
  assert.equal(p.joints.length, 7);
  assert.equal(p.joints[0].key, 'shoulder_flexion');
  const e = p.joints.find((j) => j.key === 'elbow_flexion');
  assert.deepEqual(e.max, [85, 95, 100]);
  assert.deepEqual(e.countedIndex, [0, 2]);
  assert.deepEqual(e.normal, [-0, 150]);
  assert.deepEqual(e.target, [0, 120]);
  assert.equal(e.t[0], (NOW - 9 * DAY) / 1000);
  assert.equal(p.adherence.week, 0.5); // 2 of 4 this week
  assert.equal(p.adherence.ratio, 7 / 9);
  assert.equal(p.joints.find((j) => j.key === 'wrist_flexion').t.length, 0);
});

test('patient summary: latest counted ROM and range, flags for silence and falling range', () => {
  const s = summarise(normaliseProgress(server), NOW);
  assert.deepEqual(s.joints.elbow_flexion, { rom: 98, min: 2, max: 100, target: [0, 120], reached: false });
  assert.equal(s.adherenceWeek, 0.5);
  assert.equal(s.lastSessionAt, new Date(NOW - 5 * DAY).toISOString());
  assert.deepEqual(s.flags.map((f) => f.kind), ['no_session', 'range_dropping']);
  // per exercise: only exercises with completed sessions or in the plan; the live session is not latest
  assert.deepEqual(s.exercises.map((e) => e.exercise), ['shoulder_flexion']);
  assert.equal(s.exercises[0].latest, 90);
  assert.equal(s.exercises[0].goalShare, 1 / 3);
  assert.equal(s.liveSince, NOW - 60000);
  const p = normaliseProgress(server);
  assert.equal(p.liveSession.sessionId, 'live1');
  assert.equal(p.latestSessionId, 's5');
  assert.deepEqual(p.pain[0], { sessionId: 's6', t: (NOW - 6 * DAY) / 1000, before: 3, after: null });
  assert.equal(p.quickdash[0].score, 40.9);
  assert.match(s.flags[0].text, /no session in 5 days/);
  assert.ok(-15 <= RANGE_DROP_FLAG_DEG_PER_WEEK);
  // a recent session and a rising trend: no flags
  const fresh = structuredClone(server);
  fresh.latest_session_at_ms = NOW - DAY;
  fresh.exercises[0].trend.trend_deg_per_week = 2;
  assert.deepEqual(summarise(normaliseProgress(fresh), NOW).flags, []);
  // no session at all
  assert.equal(summarise(normaliseProgress({ joints: [], adherence: { weeks: [], ratio: null } }), NOW).flags[0].kind, 'no_session');
});

test('live samples message: angles by name, orientations by segment, t in seconds', () => {
  const q = [[1, 0, 0, 0], [0.5, 0.5, 0.5, 0.5], [0, 1, 0, 0], [0, 0, 1, 0]];
  const m = parseLiveMessage(JSON.stringify({
    type: 'samples', session_id: 'abc', seq: 4,
    samples: [{ t_us: 1500000, angles_deg: [10, -5, 0, 90, 45, -20, 15], orientations: q }],
  }));
  assert.equal(m.type, 'samples');
  assert.equal(m.sessionId, 'abc');
  const s = m.samples[0];
  assert.equal(s.t, 1.5);
  assert.deepEqual(s.angles, { shoulder_flexion: 10, shoulder_abduction: -5, shoulder_rotation: 0, elbow_flexion: 90, forearm_pronation: 45, wrist_flexion: -20, wrist_deviation: 15 });
  assert.deepEqual(s.segments.upper_arm, [0.5, 0.5, 0.5, 0.5]);
  assert.deepEqual(s.segments.hand, [0, 0, 1, 0]);
  assert.deepEqual(parseLiveMessage('{"type":"session_started","session_id":"x","side":"left","exercise":"elbow_flexion","sample_rate_hz":100}'),
    { type: 'session_started', sessionId: 'x', side: 'left', exercise: 'elbow_flexion', startedAtMs: null, catchUp: false });
  const st = parseLiveMessage(JSON.stringify({ type: 'set_started', session_id: 'x', set_index: 1, exercise: 'elbow_flexion', side: 'right', t_us: 2000000, plan: { prescription_id: 'p', item_index: 0, set_number: 2, sets: 3, repetitions: 10, goal_deg: 120, tolerance_deg: 5 }, catch_up: true }));
  assert.equal(st.type, 'set_started');
  assert.equal(st.t, 2);
  assert.equal(st.catchUp, true);
  assert.deepEqual(st.plan, { setNumber: 2, sets: 3, repetitions: 10, goal: 120, tolerance: 5, itemIndex: 0 });
  assert.deepEqual(parseLiveMessage('{"type":"set_ended","session_id":"x","set_index":1,"t_us":9000000,"repetitions":7,"agent_repetitions":8}'),
    { type: 'set_ended', sessionId: 'x', setIndex: 1, t: 9, repetitions: 7, agentRepetitions: 8 });
  assert.deepEqual(parseLiveMessage('{"type":"relay","state":"reconnecting"}'), { type: 'relay', state: 'reconnecting' });
  assert.deepEqual(parseLiveMessage('{"type":"relay","state":"connected"}'), { type: 'relay', state: 'connected' });
  assert.equal(parseLiveMessage('not json'), null);
  assert.equal(parseLiveMessage('{"type":"other"}'), null);
});

test('stored samples become columns', () => {
  const c = samplesToColumns([
    { t_us: 0, angles_deg: [1, 2, 3, 4, 5, 6, 7], orientations: [[1, 0, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0]] },
    { t_us: 10000, angles_deg: [8, 9, 10, 11, 12, 13, 14], orientations: [[1, 0, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0], [0, 1, 0, 0]] },
  ]);
  assert.deepEqual([...c.t], [0, 0.01]);
  assert.deepEqual([...c.angles.elbow_flexion], [4, 11]);
  assert.deepEqual(c.segments[1].hand, [0, 1, 0, 0]);
});

test('session ROM: the server\'s repetition list becomes the chart marks\' times', () => {
  // shaped like sessions.rs SessionWithRom with rom.rs JointRom / RepetitionSpan
  const d = {
    session: { id: 's1', patient_id: 'p1', device_id: 'd1', side: 'right', exercise: 'shoulder_flexion', started_at_ms: NOW, ended_at_ms: NOW + 30000, sample_rate_hz: 100, calibration_quality: 0.9 },
    rom: {
      sample_count: 3000, duration_s: 29.99,
      quality: { flag: 'good', calibration_quality: 0.9, gap_count: 0, gap_total_s: 0, longest_gap_s: 0, reasons: [] },
      joints: [{
        joint: 'shoulder_flexion', min_deg: -39.8, max_deg: 0, range_deg: 39.8, raw_min_deg: -40, raw_max_deg: 0,
        repetitions: 2, repetition_peaks_deg: [-39.6, -39.7],
        repetition_list: [{ start_s: 0, peak_s: 2, end_s: 3.3, peak_deg: -39.6 }, { start_s: 3.31, peak_s: 5, end_s: 29.99, peak_deg: -39.7 }],
        target: null, time_in_target_s: null,
      }],
    },
  };
  const s = normaliseSessionRom(d);
  assert.equal(s.durationS, 29.99);
  const j = s.rom.shoulder_flexion;
  assert.equal(j.reps, 2);
  assert.deepEqual(j.peaks, [-39.6, -39.7]);
  assert.deepEqual(j.repList, [{ startS: 0, peakS: 2, endS: 3.3, peakDeg: -39.6 }, { startS: 3.31, peakS: 5, endS: 29.99, peakDeg: -39.7 }]);
  // a joint without the field (never from this server) has no marks rather than failing
  delete d.rom.joints[0].repetition_list;
  assert.deepEqual(normaliseSessionRom(d).rom.shoulder_flexion.repList, []);
});

test('session ROM: the magnetic-trust report in the app\'s names; none from an older server', () => {
  // shaped like server/src/field.rs FieldReport (as server/tests/field.rs reads it)
  const f = {
    spans: [{ segment: 'forearm', kind: 'bent', start_s: 5, end_s: 20, peak_heading_sigma_deg: 2.3, peak_correction_deg: 30, joints: ['elbow_flexion', 'forearm_pronation', 'wrist_flexion', 'wrist_deviation'] },
      { segment: 'upper_arm', kind: 'rejected', start_s: 10, end_s: 15, peak_heading_sigma_deg: 7, peak_correction_deg: null, joints: ['shoulder_flexion'] }],
    joints: [{ joint: 'elbow_flexion', rejected_s: 5, bent_s: 15, worst_heading_sigma_deg: 7 }],
  };
  const n = normaliseField(f);
  assert.deepEqual(n.spans[0], { segment: 'forearm', kind: 'bent', startS: 5, endS: 20, sigmaDeg: 2.3, correctionDeg: 30, joints: ['elbow_flexion', 'forearm_pronation', 'wrist_flexion', 'wrist_deviation'] });
  assert.equal(n.spans[1].correctionDeg, null);
  assert.deepEqual(n.joints.elbow_flexion, { rejectedS: 5, bentS: 15, worstSigmaDeg: 7 });
  assert.equal(n.measured, 'reported');
  assert.equal(normaliseField({ measured: 'older_agent', spans: [], joints: [] }).measured, 'older_agent');
  assert.deepEqual(normaliseField(undefined), { measured: 'reported', spans: [], joints: {} });
});
