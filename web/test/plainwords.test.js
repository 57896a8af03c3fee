import { test } from 'node:test';
import assert from 'node:assert/strict';
import { jointSentence, weekSentence, progressSentences, repetitionGoal } from '../src/plainwords.js';
import { normaliseViewSummary } from '../src/api.js';

// The server's answer of GET /patient-view/summary for a patient with three sessions
// (shape of server/src/patient_view.rs `Summary`).
const SERVER = {
  display_name: 'Ana Lima', side: 'right',
  exercise: { joint: 'elbow_flexion', min_deg: 10, max_deg: 120 },
  target_repetitions: 12, sessions_per_week: 3, sessions_this_week: 1, session_count: 3, last_session_at_ms: 1797120000000,
  joints: [
    { joint: 'shoulder_flexion', sessions: 3, first_range_deg: 12.2, latest_range_deg: 11.6, best_range_deg: 12.4, target: null, target_reached: null },
    { joint: 'elbow_flexion', sessions: 3, first_range_deg: 69.6, latest_range_deg: 99.4, best_range_deg: 99.4, target: [10, 120], target_reached: false },
    { joint: 'wrist_flexion', sessions: 0, first_range_deg: null, latest_range_deg: null, best_range_deg: null, target: [0, 40], target_reached: null },
  ],
};

test('summary normalises the server fields', () => {
  const s = normaliseViewSummary(SERVER);
  assert.equal(s.name, 'Ana Lima');
  assert.deepEqual(s.exercise, { joint: 'elbow_flexion', min: 10, max: 120 });
  assert.equal(s.targetRepetitions, 12);
  assert.deepEqual(s.joints[1], { key: 'elbow_flexion', sessions: 3, first: 69.6, latest: 99.4, best: 99.4, target: [10, 120], targetReached: false });
});

test('plain words: change since the start rounded, goal, reached', () => {
  const s = normaliseViewSummary(SERVER);
  // 99.4 - 69.6 = 29.8 -> 30
  assert.equal(jointSentence(s.joints[1]), 'Your elbow flexion moved through 99 degrees last time, 30 degrees more than at the start. Your goal: from 10 to 120 degrees.');
  // 11.6 - 12.2 = -0.6 -> -1
  assert.equal(jointSentence(s.joints[0]), 'Your shoulder flexion moved through 12 degrees last time, 1 degree less than at the start.');
  assert.equal(jointSentence({ ...s.joints[1], targetReached: true }), 'Your elbow flexion moved through 99 degrees last time, 30 degrees more than at the start. You reached your goal!');
  assert.equal(jointSentence({ ...s.joints[1], sessions: 1 }), 'Your elbow flexion moved through 99 degrees last time. Your goal: from 10 to 120 degrees.');
  assert.equal(jointSentence(s.joints[2]), 'Your goal for wrist flexion: from 0 to 40 degrees.');
});

test('plain words: the week and the order of the sentences', () => {
  const s = normaliseViewSummary(SERVER);
  assert.equal(weekSentence(s), 'This week you exercised 1 time out of 3.');
  assert.equal(weekSentence({ ...s, sessionsThisWeek: 3 }), 'This week you exercised 3 times: all 3 sessions done. Well done!');
  assert.equal(weekSentence({ ...s, sessionsPerWeek: null }), null);
  const all = progressSentences(s);
  // the week, shoulder (best 12.4 deg) and elbow; wrist has no session yet
  assert.equal(all.length, 3);
  assert.match(all[2], /^Your elbow flexion/);
  // a joint that never moved 10 deg and has no goal is not mentioned
  assert.equal(progressSentences({ ...s, joints: [{ ...s.joints[0], best: 9.9 }] }).length, 1);
  assert.equal(progressSentences({ ...s, joints: [{ ...s.joints[0], best: 10 }] }).length, 2);
  assert.match(all[0], /^This week/);
  assert.deepEqual(progressSentences({ ...s, sessionsPerWeek: null, joints: [] }), ['Your first session will appear here.']);
  assert.equal(repetitionGoal(12), 'of 12');
  assert.equal(repetitionGoal(0), null);
  assert.equal(repetitionGoal(null), null);
});
