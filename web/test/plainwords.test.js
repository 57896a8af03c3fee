import { test } from 'node:test';
import assert from 'node:assert/strict';
import { exerciseSentence, weekSentence, progressSentences, repetitionGoal, inGoalZone } from '../src/plainwords.js';
import { normaliseViewSummary } from '../src/api.js';

const server = {
  display_name: 'Ana', language: 'en', side: 'right',
  exercise: { exercise: 'elbow_flexion', joint: 'elbow_flexion', direction: 'positive', goal_deg: 120, tolerance_deg: 5 },
  target_repetitions: 10, sessions_per_week: 4, sessions_this_week: 2, session_count: 3, last_session_at_ms: 1, live: false,
  exercises: [
    { exercise: 'elbow_flexion', prescribed: true, sets: 3, repetitions: 10, goal_deg: 120, tolerance_deg: 5, sessions: 3, first_deg: 70.4, latest_deg: 100.2, best_deg: 100.2, change_deg: 29.8, latest_reached_goal: false, last_time_repetitions: [5, 5] },
  ],
  joints: [], pain_after_missing: true, quickdash_due: true, quickdash_latest: null,
};

test('summary normalises the server fields', () => {
  const s = normaliseViewSummary(server);
  assert.equal(s.name, 'Ana');
  assert.deepEqual(s.exercise, { exercise: 'elbow_flexion', joint: 'elbow_flexion', direction: 'positive', goal: 120, tolerance: 5 });
  assert.equal(s.exercises[0].latest, 100.2);
  assert.deepEqual(s.exercises[0].lastTimeRepetitions, [5, 5]);
  assert.equal(s.quickdashDue, true);
  assert.equal(s.painAfterMissing, true);
});

test('plain words: per exercise, last completed session, change rounded, goal', () => {
  const s = normaliseViewSummary(server);
  assert.equal(exerciseSentence(s.exercises[0]),
    'Last time, your elbow flexion reached 100 degrees, 30 degrees more than at the start. Your goal: 120 degrees. Repetitions last time: 5 + 5.');
  assert.match(exerciseSentence({ ...s.exercises[0], latestReachedGoal: true }), /You reached your goal!/);
  assert.equal(exerciseSentence({ ...s.exercises[0], latest: null }), 'Your goal for elbow flexion: 120 degrees.');
});

test('plain words: the week, a live session is live and never "last time"; Spanish', () => {
  const s = normaliseViewSummary({ ...server, live: true });
  const out = progressSentences(s);
  assert.equal(out[0], 'This week you exercised 2 times out of 4.');
  assert.match(out[1], /being recorded right now/);
  assert.equal(out.length, 3);
  assert.equal(weekSentence({ sessionsThisWeek: 4, sessionsPerWeek: 4 }), 'This week you exercised 4 times: all 4 sessions done. Well done!');
  const es = progressSentences({ ...s, language: 'es' });
  assert.match(es[2], /^La última vez, en flexión de codo llegó a 100 grados/);
  // an unprescribed exercise with no completed set is never mentioned
  const other = progressSentences({ ...s, live: false, exercises: [...s.exercises, { ...s.exercises[0], exercise: 'shoulder_abduction', prescribed: false, latest: null, first: null, sessions: 0 }] });
  assert.ok(!other.join(' ').includes('abduction'), other.join(' '));
  assert.equal(repetitionGoal(10), 'of 10');
  assert.equal(repetitionGoal(null), null);
});

test('goal zone: an amplitude in the exercise direction, never at rest', () => {
  assert.equal(inGoalZone('positive', 90, 5, 86), true);
  assert.equal(inGoalZone('positive', 90, 5, 84), false);
  assert.equal(inGoalZone('positive', 90, 5, 0), false);
  // a goal at or below the tolerance still needs a real movement
  assert.equal(inGoalZone('positive', 5, 5, 0), false);
  assert.equal(inGoalZone('positive', 5, 5, 20), true);
  assert.equal(inGoalZone('negative', 45, 5, -42), true);
  assert.equal(inGoalZone('negative', 45, 5, 42), false);
  assert.equal(inGoalZone('both', 170, 10, 0, 165), true);
  assert.equal(inGoalZone('both', 170, 10, 80, 20), false);
});
