// The figure's camera per exercise, checked against the movement itself: the
// demonstration's joint-angle path (figure.js demoAngles) through the documented forward
// kinematics (fk.js) and the display pose (frames.js) gives the path of a point on the
// hand; the plane that path lies in must face the camera (the view looks across the
// plane, not along it). And the figure: both arms, hands with five digits, no gap at the
// elbow.
import test from 'node:test';
import assert from 'node:assert/strict';
import * as THREE from 'three';
import { segmentsFromAngles } from '../src/fk.js';
import { armPose, enuToThreeQuat, headingCorrection, rotateVec, BODY } from '../src/frames.js';
import { EXERCISE_VIEW, VIEWS, buildFigure, cameraFor, demoAngles, demoPhase, viewForExercise } from '../src/figure.js';
import { exercises } from '../src/exercises.js';

const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const unit = (v) => { const n = Math.hypot(...v); return v.map((x) => x / n); };
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];

/** A point on the hand (a little forward of its middle) in the display world at phase s. */
function handPoint(exercise, side, s) {
  const seg = segmentsFromAngles(demoAngles(exercise, null, s), side);
  const heading = headingCorrection(enuToThreeQuat(seg.thorax));
  const pose = armPose(seg, side, heading);
  const off = rotateVec(pose.hand.q, [0.05, -0.09, 0]);
  return [pose.hand.p[0] + off[0], pose.hand.p[1] + off[1], pose.hand.p[2] + off[2]];
}

/** Normal of the plane through the hand point at the start, half way and the goal. */
function movementNormal(exercise, side) {
  const [p0, p1, p2] = [0, 0.5, 1].map((s) => handPoint(exercise, side, s));
  return unit(cross(sub(p1, p0), sub(p2, p0)));
}

test('every catalogue exercise has a view, and each view looks across its movement plane (within 30 deg)', () => {
  const ids = exercises().map((e) => e.id);
  assert.equal(ids.length, 10);
  assert.deepEqual(Object.keys(EXERCISE_VIEW).sort(), [...ids].sort());
  for (const side of ['right', 'left']) {
    for (const id of ids) {
      const { position, target } = cameraFor(viewForExercise(id), side);
      const look = unit(sub(target, position));
      const n = movementNormal(id, side);
      const c = Math.abs(dot(look, n));
      assert.ok(c > Math.cos((30 * Math.PI) / 180), `${id} (${side}): view ${viewForExercise(id)} is ${(Math.acos(c) * 180 / Math.PI).toFixed(0)} deg off the plane's normal`);
    }
  }
});

test('the old default view reads a forward raise as nearly in its own plane; the side view does not', () => {
  // the bug the issue names: from the three-quarter front view, flexion and abduction
  // both sweep across the screen
  const n = movementNormal('shoulder_flexion', 'right');
  const q = cameraFor('three_quarter', 'right');
  const s = cameraFor('side', 'right');
  const off = (cam) => Math.acos(Math.abs(dot(unit(sub(cam.target, cam.position)), n))) * 180 / Math.PI;
  assert.ok(off(q) > 60, `three-quarter view ${off(q).toFixed(0)} deg`);
  assert.ok(off(s) < 15, `side view ${off(s).toFixed(0)} deg`);
  // the side view is from the measured arm's side: right arm at -x, camera at -x
  assert.ok(cameraFor('side', 'right').position[0] < 0 && cameraFor('side', 'left').position[0] > 0);
});

test('unknown exercises get the default view; every view is known', () => {
  assert.equal(viewForExercise('juggling'), 'three_quarter');
  assert.equal(viewForExercise(undefined), 'three_quarter');
  for (const v of Object.values(EXERCISE_VIEW)) assert.ok(VIEWS.includes(v), v);
});

test('the demonstration goes from the start posture to the goal and back', () => {
  assert.equal(demoAngles('shoulder_flexion', 120, 0).shoulder_flexion, 0);
  assert.equal(demoAngles('shoulder_flexion', 120, 1).shoulder_flexion, 120);
  assert.equal(demoAngles('shoulder_extension', 40, 1).shoulder_flexion, -40);
  // two-sided: the goal is the whole arc, swung half each way, from the elbow-bent posture
  const r0 = demoAngles('shoulder_rotation', 120, 0), r1 = demoAngles('shoulder_rotation', 120, 1);
  assert.deepEqual([r0.shoulder_rotation, r1.shoulder_rotation, r0.elbow_flexion], [-60, 60, 90]);
  // default goal from the catalogue when the plan has none
  assert.equal(demoAngles('elbow_flexion', null, 1).elbow_flexion, 140);
  assert.equal(demoPhase(0), 0);
  assert.ok(Math.abs(demoPhase(2) - 1) < 1e-12);
  for (const k of Object.keys(demoAngles('nope', 10, 0.5))) assert.equal(demoAngles('nope', 10, 0.5)[k], 0);
});

function meshes(obj) {
  const out = [];
  obj.traverse((o) => { if (o.isMesh) out.push(o); });
  return out;
}

test('the figure: head, both arms, hands with a thumb and four fingers, no gap at the elbow', () => {
  for (const side of ['right', 'left']) {
    const f = buildFigure(side);
    // measured hand: palm + 4 fingers + thumb
    assert.equal(meshes(f.hand).length, 6);
    // thorax group: torso, yoke, 2 shoulder balls, hips, neck, head, hair, nose + resting arm
    // (upper, elbow, fore, wrist, hand of 6)
    assert.equal(meshes(f.thorax).length, 9 + 4 + 6);
    // each limb capsule covers its joints: its bounding box reaches a radius beyond the
    // distal joint (and above the proximal one), so the rounded ends overlap at any angle
    for (const [g, len] of [[f.upper_arm, BODY.upperArm], [f.forearm, BODY.forearm]]) {
      const capsule = g.children.find((c) => c.isMesh && c.geometry.type === 'CapsuleGeometry');
      capsule.geometry.computeBoundingBox();
      const bb = capsule.geometry.boundingBox.clone().translate(capsule.position);
      const r = capsule.geometry.parameters.radius;
      assert.ok(Math.abs(bb.max.y - r) < 1e-6, `top at +r, got ${bb.max.y}`);
      assert.ok(Math.abs(bb.min.y + len + r) < 1e-6, `bottom at -(len + r), got ${bb.min.y}`);
    }
    // at 140 deg of elbow flexion the forearm's start and the upper arm's end still meet
    const pose = armPose(segmentsFromAngles({ elbow_flexion: 140 }, side), side);
    const elbowFromUpper = new THREE.Vector3(0, -BODY.upperArm, 0)
      .applyQuaternion(new THREE.Quaternion(pose.upper_arm.q[1], pose.upper_arm.q[2], pose.upper_arm.q[3], pose.upper_arm.q[0]))
      .add(new THREE.Vector3(...pose.upper_arm.p));
    assert.ok(elbowFromUpper.distanceTo(new THREE.Vector3(...pose.forearm.p)) < 1e-9);
  }
});
