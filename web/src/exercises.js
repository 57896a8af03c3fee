// The exercise catalogue (GET /api/v1/exercises, telearm-exercise's catalogue.rs): names,
// measured joints and directions. A built-in copy of the names and primary measures is the
// fallback until the server's list has loaded (api.getExercises() calls setCatalogue), so a
// page never shows a raw id.

const BUILTIN = [
  ['shoulder_flexion', 'Shoulder flexion', 'Flexión de hombro', 'shoulder_flexion', 'positive', 90],
  ['shoulder_extension', 'Shoulder extension', 'Extensión de hombro', 'shoulder_flexion', 'negative', 45],
  ['shoulder_abduction', 'Shoulder abduction', 'Abducción de hombro', 'shoulder_abduction', 'positive', 90],
  ['shoulder_rotation', 'Shoulder rotation', 'Rotación de hombro', 'shoulder_rotation', 'both', 180],
  ['elbow_flexion', 'Elbow flexion', 'Flexión de codo', 'elbow_flexion', 'positive', 140],
  ['forearm_pronation', 'Forearm pronation and supination', 'Pronación y supinación del antebrazo', 'forearm_pronation', 'both', 170],
  ['wrist_flexion', 'Wrist flexion and extension', 'Flexión y extensión de muñeca', 'wrist_flexion', 'both', 105],
  ['wrist_deviation', 'Wrist deviation', 'Desviación de muñeca', 'wrist_deviation', 'both', 45],
  ['hand_to_mouth', 'Hand to mouth', 'Mano a la boca', 'elbow_flexion', 'positive', 130],
  ['reach_forward', 'Reach forward', 'Alcanzar hacia adelante', 'shoulder_flexion', 'positive', 80],
].map(([id, en, es, joint, direction, goal]) => ({
  id, kind: id === 'hand_to_mouth' || id === 'reach_forward' ? 'functional' : 'single_joint',
  name: { en, es }, instructions: { en: '', es: '' }, startPositionText: { en: '', es: '' },
  measures: [{ joint, direction }], defaultGoalDeg: goal, defaultToleranceDeg: 5,
}));

let catalogue = BUILTIN;

/** Normalises the server's catalogue rows (pure). */
export function normaliseCatalogue(rows) {
  return rows.map((e) => ({
    id: e.id,
    kind: e.kind,
    name: e.name || { en: e.id, es: e.id },
    instructions: e.instructions || { en: '', es: '' },
    startPositionText: e.start_position_text || { en: '', es: '' },
    measures: (e.measures || []).map((m) => ({ joint: m.joint, direction: m.direction })),
    defaultGoalDeg: e.default_goal_deg ?? null,
    defaultToleranceDeg: e.default_tolerance_deg ?? null,
  }));
}

export function setCatalogue(list) {
  if (Array.isArray(list) && list.length) catalogue = list;
}

export function exercises() {
  return catalogue;
}

export function exerciseDef(id) {
  return catalogue.find((e) => e.id === id) || BUILTIN.find((e) => e.id === id) || null;
}

/** "Elbow flexion" (or the Spanish name); an unknown id in words. */
export function exerciseName(id, lang = 'en') {
  const e = exerciseDef(id);
  if (e) return e.name[lang] || e.name.en;
  const s = String(id || '').replace(/_/g, ' ');
  return s.charAt(0).toUpperCase() + s.slice(1);
}

/** The exercise's primary measure {joint, direction}, or null. */
export function primaryMeasure(id) {
  const e = exerciseDef(id);
  return e && e.measures.length ? e.measures[0] : null;
}

/** Every joint the exercise measures. */
export function measuredJoints(id) {
  const e = exerciseDef(id);
  return e ? e.measures.map((m) => m.joint) : [];
}
