// Forward kinematics against hand-worked poses from docs/joint-angles.md.
import test from 'node:test';
import assert from 'node:assert/strict';
import { segmentsFromAngles } from '../src/fk.js';
import { rotateVec } from '../src/frames.js';

const close = (a, b, eps = 1e-9) => {
  for (let i = 0; i < b.length; i++) assert.ok(Math.abs(a[i] - b[i]) < eps, `${a} vs ${b}`);
};
const hang = (q) => rotateVec(q, [0, -1, 0]); // direction the segment hangs along, in ENU

test('all angles zero: every segment hangs down (ENU -z)', () => {
  const s = segmentsFromAngles({});
  for (const k of ['upper_arm', 'forearm', 'hand']) close(hang(s[k]), [0, 0, -1]);
});

test('facing north: flexion 90 points the arm north, abduction 90 points the right arm east', () => {
  close(hang(segmentsFromAngles({ shoulder_flexion: 90 }).upper_arm), [0, 1, 0]);
  close(hang(segmentsFromAngles({ shoulder_abduction: 90 }).upper_arm), [1, 0, 0]);
  // left arm mirrored: abduction raises it to the patient's left = west
  close(hang(segmentsFromAngles({ shoulder_abduction: 90 }, 'left').upper_arm), [-1, 0, 0]);
  // extension (negative flexion) 30: arm backward (south) and down
  close(hang(segmentsFromAngles({ shoulder_flexion: -30 }).upper_arm), [0, -0.5, -Math.cos(Math.PI / 6)]);
});

test('elbow flexion 90 with the arm hanging points the forearm forward (north)', () => {
  const s = segmentsFromAngles({ elbow_flexion: 90 });
  close(hang(s.upper_arm), [0, 0, -1]);
  close(hang(s.forearm), [0, 1, 0]);
});

test('oblique elevation shares e between flexion and abduction (e cos p, e sin p)', () => {
  // e = 60 deg in the plane p = 45 deg: flexion = abduction = 60 cos 45
  const f = 60 * Math.SQRT1_2;
  const d = hang(segmentsFromAngles({ shoulder_flexion: f, shoulder_abduction: f }).upper_arm);
  const e = Math.acos(-d[2]) * 180 / Math.PI;
  assert.ok(Math.abs(e - 60) < 1e-9, `elevation ${e}`);
  close([d[0], d[1]], [Math.sin(Math.PI / 3) * Math.SQRT1_2, Math.sin(Math.PI / 3) * Math.SQRT1_2]);
});

test('pronation with the elbow at 90: the thumb (segment +X) turns from up to medial (palm down)', () => {
  // elbow 90, thumb up: the forearm frame's +X points up; pronation 90 turns the palm down
  // and the thumb toward the body's midline (west for the right arm facing north).
  const thumbUp = rotateVec(segmentsFromAngles({ elbow_flexion: 90 }).forearm, [1, 0, 0]);
  close(thumbUp, [0, 0, 1]);
  const thumb = rotateVec(segmentsFromAngles({ elbow_flexion: 90, forearm_pronation: 90 }).forearm, [1, 0, 0]);
  close(thumb, [-1, 0, 0]);
});
