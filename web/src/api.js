// The one module that knows the server's HTTP and WebSocket API (docs/api.md). Pages call
// the functions below and receive the normalised shapes documented on each; when the
// server's API changes, this file changes and the pages do not.

import { JOINT_KEYS as JOINT_ORDER } from './joints.js';
import { normaliseCatalogue, setCatalogue, exercises as cachedExercises } from './exercises.js';

/** Error from the API with the HTTP status and the server's message. */
export class ApiError extends Error {
  constructor(status, message) {
    super(message);
    this.status = status;
  }
}

let csrfToken = null;
/** Called when any request answers 401, so the shell can show the login page. */
let onUnauthorized = () => {};
export function setUnauthorizedHandler(fn) {
  onUnauthorized = fn;
}

/** Everything of the server's JSON API lives under this prefix (server/src/lib.rs). */
export const API = '/api/v1';

/** quiet401: a 401 is the caller's business (patient-view links), not a login prompt. */
async function request(method, path, body, { quiet401 = false } = {}) {
  path = API + path;
  const headers = { Accept: 'application/json' };
  if (body !== undefined) headers['Content-Type'] = 'application/json';
  if (method !== 'GET' && csrfToken) headers['X-CSRF-Token'] = csrfToken;
  let res;
  try {
    res = await fetch(path, {
      method,
      headers,
      credentials: 'same-origin',
      body: body === undefined ? undefined : JSON.stringify(body),
    });
  } catch (e) {
    throw new ApiError(0, 'The server cannot be reached. Check the network and try again.');
  }
  const text = await res.text();
  let data = null;
  if (text) {
    try {
      data = JSON.parse(text);
    } catch {
      data = { error: text };
    }
  }
  if (!res.ok) {
    if (res.status === 401 && !quiet401 && !path.endsWith('/auth/login')) onUnauthorized();
    const msg = (data && (data.error || data.message)) || `${res.status} ${res.statusText}`;
    throw new ApiError(res.status, msg);
  }
  return data;
}

// ---- session ---------------------------------------------------------------------------

/** @returns {Promise<{id:string, name:string, role:'physician'|'patient'|'admin', patientId?:string}>} */
export async function login(username, password) {
  const d = await request('POST', '/auth/login', { username, password });
  return normaliseMe(d);
}

export async function logout() {
  await request('POST', '/auth/logout', {});
  csrfToken = null;
}

/** The logged-in user, or null when not logged in. */
export async function me() {
  try {
    return normaliseMe(await request('GET', '/auth/me', undefined, { quiet401: true }));
  } catch (e) {
    if (e.status === 401) return null;
    throw e;
  }
}

function normaliseMe(d) {
  const u = d.user || d;
  if (d.csrf_token || d.csrf) csrfToken = d.csrf_token || d.csrf;
  return { id: String(u.id), name: u.display_name || u.username, username: u.username, role: u.role, patientId: u.patient_id ?? null };
}

// ---- patients --------------------------------------------------------------------------

/** Days without a session after which the patient list flags a patient. */
export const NO_SESSION_FLAG_DAYS = 4;
/** A ROM trend falling faster than this (deg/week, server's least-squares slope) is flagged. */
export const RANGE_DROP_FLAG_DEG_PER_WEEK = -3;

/**
 * The physician's patients with a summary each:
 * [{id, name, birthYear, lastSessionAt (ISO)|null, adherenceWeek (0..1)|null,
 *   joints:{joint:{rom, min, max, target:[lo,hi]|null, reached:boolean|null}},
 *   flags:[{kind:'no_session'|'range_dropping', text}]}]
 * The server's list has no summary (docs/web.md, Server requirements), so this asks each
 * patient's progress; fine for a physician's few dozen patients.
 */
export async function listPatients(nowMs = Date.now()) {
  const [list] = await Promise.all([request('GET', '/patients'), getExercises().catch(() => null)]);
  return Promise.all(
    list.map(async (p) => {
      const base = normalisePatient(p);
      try {
        return { ...base, ...summarise(await getProgress(base.id), nowMs) };
      } catch {
        return { ...base, lastSessionAt: null, liveSince: null, adherenceWeek: null, joints: {}, exercises: [], flags: [] };
      }
    }),
  );
}

/**
 * Summary of a patient from its normalised progress (pure; unit-tested): per exercise the
 * latest completed session's value against the goal, the joints only where a completed set
 * measured them, the last ended session ("latest"; a live one is `liveSince`, never latest).
 */
export function summarise(progress, nowMs) {
  const joints = {};
  const flags = [];
  for (const j of progress.joints) {
    if (!j.t.length) continue; // no completed set measured it: it is nobody's progress
    const li = j.countedIndex.at(-1);
    joints[j.key] = {
      rom: j.latest,
      min: li === undefined ? null : j.min[li],
      max: li === undefined ? null : j.max[li],
      target: j.target,
      reached: j.targetReached,
    };
  }
  const exercises = (progress.exercises || []).filter((e) => e.sessions.length || e.prescribed).map((e) => ({
    exercise: e.exercise, prescribed: e.prescribed, sessions: e.sessions.length, latest: e.latest, first: e.first, change: e.change,
    slope: e.slope, goal: e.goal, tolerance: e.tolerance, goalShare: e.goalShare, latestReachedGoal: e.latestReachedGoal,
  }));
  for (const e of exercises) {
    if (e.slope !== null && e.slope <= RANGE_DROP_FLAG_DEG_PER_WEEK && e.sessions >= 3) {
      flags.push({ kind: 'range_dropping', exercise: e.exercise, text: `${e.exercise.replace(/_/g, ' ')} dropping (${Math.round(e.slope)}°/week)` });
    }
  }
  const lastMs = progress.latestSessionAtMs ?? null;
  if (lastMs === null) flags.unshift({ kind: 'no_session', text: progress.liveSession ? 'first session live now' : 'no session yet' });
  else {
    const days = Math.floor((nowMs - lastMs) / 86400000);
    if (days >= NO_SESSION_FLAG_DAYS) flags.unshift({ kind: 'no_session', text: `no session in ${days} days` });
  }
  return {
    lastSessionAt: lastMs === null ? null : new Date(lastMs).toISOString(),
    liveSince: progress.liveSession ? progress.liveSession.startedAtMs : null,
    adherenceWeek: progress.adherence ? progress.adherence.week : null,
    joints,
    exercises,
    flags,
  };
}

export async function getPatient(id) {
  return normalisePatient(await request('GET', `/patients/${enc(id)}`));
}

/** fields: {name, birthYear?, notes?} */
export async function createPatient(fields) {
  const body = { display_name: fields.name };
  if (fields.birthYear) body.birth_year = fields.birthYear;
  if (fields.notes) body.notes = fields.notes;
  return normalisePatient(await request('POST', '/patients', body));
}

function normalisePatient(p) {
  return {
    id: String(p.id),
    name: p.display_name || `Patient ${p.id}`,
    birthYear: p.birth_year ?? null,
    notes: p.notes || '',
    side: null,
    diagnosis: p.diagnosis || '',
    icd10: p.icd10 ?? null,
    affectedSide: p.affected_side ?? null,
    dominantSide: p.dominant_side ?? null,
    language: p.language || 'en',
  };
}

/** Clinic name for the report header, or null (the server has none yet). */
export async function getClinic() {
  return null;
}

/** Sessions of a patient, newest first: [{id, side, exercise, startedAt (ISO), startedAtMs, durationS|null, live}] */
export async function listSessions(patientId) {
  const d = await request('GET', `/patients/${enc(patientId)}/sessions`);
  return d.map(normaliseSession).sort((x, y) => y.startedAtMs - x.startedAtMs);
}

function normaliseSession(s) {
  return {
    id: String(s.id),
    patientId: String(s.patient_id),
    side: s.side,
    exercise: s.exercise,
    startedAtMs: s.started_at_ms,
    startedAt: new Date(s.started_at_ms).toISOString(),
    durationS: s.ended_at_ms ? (s.ended_at_ms - s.started_at_ms) / 1000 : null,
    live: s.ended_at_ms === null || s.ended_at_ms === undefined,
    sampleRateHz: s.sample_rate_hz,
    calibrationQuality: s.calibration_quality,
    painBefore: s.pain_before ?? null,
    painAfter: s.pain_after ?? null,
  };
}

/**
 * Progress per joint (server/src/progress.rs), column-wise per joint:
 * {sessionCount, joints:[{key, t:number[] (unix s), min[], max[], range[], reps[], quality[],
 *   countedIndex:number[] (points not flagged poor), first, latest, best, change, slope,
 *   target:[lo,hi]|null, targetReached:boolean|null, normal:[-negative, positive],
 *   normalWords:{positive, negative}}],
 *  adherence:{ratio, week (this week's done/prescribed)|null, done, prescribed, weeks:[{start, done, prescribed}]}}
 */
export async function getProgress(patientId) {
  return normaliseProgress(await request('GET', `/patients/${enc(patientId)}/progress`));
}

export function normaliseProgress(d) {
  const byKey = Object.fromEntries((d.joints || []).map((j) => [j.joint, j]));
  const joints = JOINT_ORDER.map((key) => {
    const j = byKey[key] || { points: [] };
    const pts = j.points || [];
    return {
      key,
      t: pts.map((p) => p.started_at_ms / 1000),
      min: pts.map((p) => p.min_deg),
      max: pts.map((p) => p.max_deg),
      range: pts.map((p) => p.range_deg),
      reps: pts.map((p) => p.repetitions),
      quality: pts.map((p) => p.quality),
      sessionIds: pts.map((p) => String(p.session_id)),
      countedIndex: pts.map((p, i) => (p.quality === 'poor' ? -1 : i)).filter((i) => i >= 0),
      first: j.first_range_deg ?? null,
      latest: j.latest_range_deg ?? null,
      best: j.best_range_deg ?? null,
      change: j.change_since_baseline_deg ?? null,
      slope: j.slope_deg_per_week ?? null,
      target: Array.isArray(j.target) ? [j.target[0], j.target[1]] : null,
      targetReached: j.target_reached ?? null,
      normal: j.normal ? [-j.normal.negative_deg, j.normal.positive_deg] : null,
      normalWords: j.normal ? { positive: j.normal.positive, negative: j.normal.negative } : null,
    };
  });
  const weeks = ((d.adherence && d.adherence.weeks) || []).map((w) => ({ start: w.week_start, done: w.done, prescribed: w.prescribed }));
  const cur = weeks.at(-1);
  return {
    sessionCount: d.session_count ?? 0,
    latestSessionId: d.latest_session_id ? String(d.latest_session_id) : null,
    latestSessionAtMs: d.latest_session_at_ms ?? null,
    liveSession: d.live_session ? { sessionId: String(d.live_session.session_id), startedAtMs: d.live_session.started_at_ms } : null,
    exercises: (d.exercises || []).map(normaliseExerciseProgress),
    pain: (d.pain || []).map((p) => ({ sessionId: String(p.session_id), t: p.started_at_ms / 1000, before: p.before ?? null, after: p.after ?? null })),
    quickdash: (d.quickdash || []).map((q) => ({ t: q.answered_at_ms / 1000, score: q.score, answers: q.answers || [] })),
    quickdashDue: !!d.quickdash_due,
    joints,
    adherence: {
      ratio: d.adherence ? d.adherence.ratio ?? null : null,
      week: cur && cur.prescribed > 0 ? Math.min(1, cur.done / cur.prescribed) : null,
      done: cur ? cur.done : null,
      prescribed: cur ? cur.prescribed : null,
      weeks,
    },
  };
}

/** One exercise's progress (server/src/progress.rs ExerciseProgress) in the app's names. */
function normaliseExerciseProgress(e) {
  const tr = e.trend || {};
  return {
    exercise: e.exercise,
    prescribed: !!e.prescribed,
    sessions: (e.sessions || []).map((x) => ({
      sessionId: String(x.session_id), t: x.started_at_ms / 1000, value: x.value_deg ?? null,
      sets: x.sets, setsReachingGoal: x.sets_reaching_goal, repetitions: x.repetitions,
      sparc: x.median_sparc ?? null,
      compensationShare: x.compensation_share ?? null,
      peakTrunkDeg: x.peak_trunk_deg ?? null,
    })),
    first: tr.first_deg ?? null,
    latest: tr.latest_deg ?? null,
    best: tr.best_deg ?? null,
    change: tr.change_deg ?? null,
    slope: tr.trend_deg_per_week ?? null,
    latestSessionId: e.latest_session_id ? String(e.latest_session_id) : null,
    latestAtMs: e.latest_at_ms ?? null,
    goal: e.goal_deg ?? null,
    tolerance: e.tolerance_deg ?? null,
    setsCompleted: e.sets_completed ?? 0,
    setsWithGoal: e.sets_with_goal ?? 0,
    setsReachingGoal: e.sets_reaching_goal ?? 0,
    goalShare: e.goal_share ?? null,
    latestReachedGoal: e.latest_reached_goal ?? null,
  };
}

/** The exercise catalogue (also cached for exerciseName()); the built-in copy if the server fails. */
let catalogueLoad = null;
export function getExercises() {
  if (!catalogueLoad) {
    catalogueLoad = request('GET', '/exercises').then((rows) => {
      const list = normaliseCatalogue(rows || []);
      setCatalogue(list);
      return list;
    }, (e) => {
      catalogueLoad = null;
      if (cachedExercises().length) return cachedExercises();
      throw e;
    });
  }
  return catalogueLoad;
}

/** Sets the patient's clinical context: {diagnosis, icd10|null, affectedSide|null, dominantSide|null, language}. */
export async function setClinical(patientId, c) {
  const body = {
    diagnosis: c.diagnosis || '', icd10: c.icd10 || null, affected_side: c.affectedSide || null,
    dominant_side: c.dominantSide || null, language: c.language || 'en',
  };
  return normalisePatient(await request('POST', `/patients/${enc(patientId)}/clinical`, body));
}

/** Notes, newest first: [{id, authorName, createdAtMs, body}] */
export async function listNotes(patientId) {
  const d = await request('GET', `/patients/${enc(patientId)}/notes`);
  return (d || []).map(normaliseNote).sort((x, y) => y.createdAtMs - x.createdAtMs);
}

/** Adds a note; returns the notes, newest first (the server answers with the list). */
export async function addNote(patientId, body) {
  const d = await request('POST', `/patients/${enc(patientId)}/notes`, { body });
  return (Array.isArray(d) ? d : [d]).map(normaliseNote).sort((x, y) => y.createdAtMs - x.createdAtMs);
}

function normaliseNote(n) {
  return { id: String(n.id), authorId: n.author_id ? String(n.author_id) : null, authorName: n.author_name || '', createdAtMs: n.created_at_ms, body: n.body || '' };
}

/**
 * The prescription in force (the newest), or null if none:
 * {exercises:string[], targetRepetitions:number, sessionsPerWeek:number,
 *  targets:{joint:{min:number, max:number}}, createdAtMs:number}
 */
export async function getPrescription(patientId) {
  const list = await request('GET', `/patients/${enc(patientId)}/prescriptions`);
  const newest = list.slice().sort((x, y) => y.created_at_ms - x.created_at_ms)[0];
  return newest ? normalisePrescription(newest) : null;
}

/**
 * Writes a new plan (in force from now on): p = {items:[{exercise, side, sets, repetitions,
 * goalDeg, toleranceDeg, holdS|null, restS, trunkThresholdDeg?}], sessionsPerWeek, startDate?}. The older shape
 * {exercises, targets, targetRepetitions, sessionsPerWeek} is still accepted.
 */
export async function putPrescription(patientId, p) {
  if (p.items) {
    const body = {
      items: p.items.map((it) => ({
        exercise: it.exercise, side: it.side, sets: it.sets, repetitions: it.repetitions,
        goal_deg: it.goalDeg, tolerance_deg: it.toleranceDeg, hold_s: it.holdS ?? null, rest_s: it.restS,
        ...(it.trunkThresholdDeg == null ? {} : { trunk_threshold_deg: it.trunkThresholdDeg }),
      })),
      sessions_per_week: p.sessionsPerWeek,
    };
    if (p.startDate) body.start_date = p.startDate;
    return normalisePrescription(await request('POST', `/patients/${enc(patientId)}/prescriptions`, body));
  }
  const body = {
    exercises: p.exercises,
    target_repetitions: p.targetRepetitions,
    sessions_per_week: p.sessionsPerWeek,
    targets: Object.entries(p.targets).map(([joint, t]) => ({ joint, min_deg: t.min, max_deg: t.max })),
  };
  return normalisePrescription(await request('POST', `/patients/${enc(patientId)}/prescriptions`, body));
}

function normalisePrescription(d) {
  const targets = {};
  for (const t of d.targets || []) targets[t.joint] = { min: t.min_deg, max: t.max_deg };
  return {
    exercises: d.exercises || [],
    targetRepetitions: d.target_repetitions ?? null,
    sessionsPerWeek: d.sessions_per_week ?? null,
    targets,
    createdAtMs: d.created_at_ms ?? null,
    startDate: d.start_date ?? null,
    items: (d.items || []).map((it) => ({
      exercise: it.exercise, side: it.side, sets: it.sets, repetitions: it.repetitions,
      goalDeg: it.goal_deg, toleranceDeg: it.tolerance_deg, holdS: it.hold_s ?? null, restS: it.rest_s ?? 0,
      trunkThresholdDeg: it.trunk_threshold_deg ?? null,
    })),
  };
}

/** @returns {Promise<{code:string, expiresAt:string}>} */
export async function createPairing(patientId) {
  const d = await request('POST', `/patients/${enc(patientId)}/pairing-codes`, {});
  return { code: d.code, expiresAt: new Date(d.expires_at_ms).toISOString() };
}

/**
 * A session with its ROM (GET /sessions/{id}/rom):
 * {...session, durationS, sampleCount, quality:{flag, reasons[]}, field (normaliseField),
 *  rom:{joint:{min, max, range, rawMin, rawMax, reps, peaks[], repList[], target, timeInTargetS}}}
 */
export async function getSession(sessionId) {
  return normaliseSessionRom(await request('GET', `/sessions/${enc(sessionId)}/rom`));
}

/**
 * The server's SessionWithRom (server/src/rom.rs) in the app's names. `repList` holds the
 * server's repetitions (telearm-motion's detector), each {startS, peakS, endS, peakDeg},
 * times in s on the session clock (the samples' t), for the chart marks.
 */
export function normaliseSessionRom(d) {
  const rom = {};
  for (const j of d.rom.joints || []) {
    rom[j.joint] = {
      min: j.min_deg, max: j.max_deg, range: j.range_deg, rawMin: j.raw_min_deg, rawMax: j.raw_max_deg,
      reps: j.repetitions, peaks: j.repetition_peaks_deg || [],
      repList: (j.repetition_list || []).map((r) => ({ startS: r.start_s, peakS: r.peak_s, endS: r.end_s, peakDeg: r.peak_deg })),
      target: j.target ?? null, timeInTargetS: j.time_in_target_s ?? null,
    };
  }
  return {
    ...normaliseSession(d.session),
    sets: (d.rom.sets || []).map(normaliseSet),
    durationS: d.rom.duration_s,
    sampleCount: d.rom.sample_count,
    quality: { flag: d.rom.quality.flag, reasons: d.rom.quality.reasons || [], calibration: d.rom.quality.calibration_quality },
    rom,
    field: normaliseField(d.rom.field),
  };
}

/**
 * The magnetic-trust report (server/src/rom/field.rs): whether the agent could measure it
 * (measured: 'reported' | 'no_magnetometer' | 'older_agent' | 'unknown'), spans [{segment, kind, startS,
 * endS, sigmaDeg, correctionDeg|null, joints[]}] in time order, and per angle touched
 * {joint: {rejectedS, bentS, worstSigmaDeg}}.
 */
export function normaliseField(f) {
  const spans = ((f && f.spans) || []).map((x) => ({
    segment: x.segment, kind: x.kind, startS: x.start_s, endS: x.end_s,
    sigmaDeg: x.peak_heading_sigma_deg, correctionDeg: x.peak_correction_deg ?? null, joints: x.joints || [],
  }));
  const joints = {};
  for (const j of (f && f.joints) || []) joints[j.joint] = { rejectedS: j.rejected_s, bentS: j.bent_s, worstSigmaDeg: j.worst_heading_sigma_deg };
  return { measured: (f && f.measured) || 'reported', spans, joints };
}

/** One set of a session (server/src/rom.rs SetResult). */
function normaliseSet(x) {
  const a = x.analysis || {};
  const g = a.goal || null;
  return {
    index: x.set_index, exercise: x.exercise, side: x.side, source: x.source,
    startS: x.start_s, endS: x.end_s ?? null, completed: !!x.completed,
    setNumber: x.set_number ?? null, plannedSets: x.planned_sets ?? null, plannedRepetitions: x.planned_repetitions ?? null,
    agentRepetitions: x.agent_repetitions ?? null, repetitions: x.repetition_count ?? 0,
    peakDeg: a.peak_deg ?? null,
    repList: (a.repetitions || []).map((r) => ({ startS: r.start_s, peakS: r.peak_s, endS: r.end_s, peakDeg: r.peak_deg, amplitudeDeg: r.amplitude_deg })),
    measures: (a.measures || []).map((m) => ({ joint: m.joint, direction: m.direction, min: m.min_deg, max: m.max_deg, range: m.range_deg, extent: m.extent_deg })),
    goal: g ? { goalDeg: g.goal_deg, toleranceDeg: g.tolerance_deg, reached: !!g.reached, repetitionsReaching: g.repetitions_reaching } : null,
  };
}

/**
 * Samples of a session, column-wise:
 * {t: number[] (s since start), angles:{joint:number[]}, segments:[{thorax,upper_arm,forearm,hand}]}
 */
export async function getSessionSamples(sessionId) {
  const rows = await request('GET', `/sessions/${enc(sessionId)}/samples`);
  return samplesToColumns(rows);
}

export function samplesToColumns(rows) {
  const angles = Object.fromEntries(JOINT_ORDER.map((k) => [k, new Float64Array(rows.length)]));
  const t = new Float64Array(rows.length);
  const segments = new Array(rows.length);
  rows.forEach((r, i) => {
    t[i] = r.t_us / 1e6;
    JOINT_ORDER.forEach((k, j) => {
      angles[k][i] = r.angles_deg[j];
    });
    segments[i] = orientationsToSegments(r.orientations);
  });
  return { t, angles, segments };
}

function orientationsToSegments(o) {
  return o ? { thorax: o[0], upper_arm: o[1], forearm: o[2], hand: o[3] } : null;
}

export function exportUrl(patientId, kind) {
  return `${API}/patients/${enc(patientId)}/${kind === 'fhir' ? 'fhir' : 'rom.csv'}`;
}

/** Per-session downloads: 'stream' (every sample) or 'rom' (the ROM table), CSV. */
export function sessionExportUrl(sessionId, kind) {
  return `${API}/sessions/${enc(sessionId)}/${kind === 'stream' ? 'stream.csv' : 'rom.csv'}`;
}

// ---- patient view (server/src/patient_view.rs) ------------------------------------------

/**
 * Links the physician gave out for a patient, newest first:
 * [{id, createdAtMs, expiresAtMs, revokedAtMs|null, lastUsedAtMs|null, active}]
 */
export async function listPatientLinks(patientId, nowMs = Date.now()) {
  const d = await request('GET', `/patients/${enc(patientId)}/patient-view-links`);
  return d.map((l) => ({
    id: String(l.id),
    createdAtMs: l.created_at_ms,
    expiresAtMs: l.expires_at_ms,
    revokedAtMs: l.revoked_at_ms ?? null,
    lastUsedAtMs: l.last_used_at_ms ?? null,
    active: (l.revoked_at_ms === null || l.revoked_at_ms === undefined) && l.expires_at_ms > nowMs,
  }));
}

/** A new link (the token is shown this once): {id, url (absolute), expiresAtMs}. */
export async function createPatientLink(patientId, validDays) {
  const d = await request('POST', `/patients/${enc(patientId)}/patient-view-links`, validDays ? { valid_days: validDays } : {});
  return { id: String(d.id), url: d.url || `${location.origin}${d.path}`, expiresAtMs: d.expires_at_ms };
}

export async function revokePatientLink(patientId, linkId) {
  await request('POST', `/patients/${enc(patientId)}/patient-view-links/${enc(linkId)}/revoke`, {});
}

function normaliseViewer(d) {
  return { name: d.display_name, expiresAtMs: d.expires_at_ms, linkExpiresAtMs: d.link_expires_at_ms };
}

/** Exchanges a link token for this browser's patient-view session: {name, expiresAtMs, linkExpiresAtMs}. */
export async function openPatientLink(token) {
  return normaliseViewer(await request('POST', '/patient-view/open', { token }, { quiet401: true }));
}

/** The patient-view session of this browser, or null (none, revoked or expired). */
export async function patientViewer() {
  try {
    return normaliseViewer(await request('GET', '/patient-view/me', undefined, { quiet401: true }));
  } catch (e) {
    if (e.status === 401) return null;
    throw e;
  }
}

export async function patientViewLogout() {
  await request('POST', '/patient-view/logout', {}, { quiet401: true });
}

/**
 * What the patient page shows (the same shape from both sources below):
 * {name, language:'en'|'es', side, exercise:{exercise, joint, direction, goal, tolerance}|null,
 *  targetRepetitions|null, sessionsPerWeek|null, sessionsThisWeek, sessionCount, live,
 *  exercises:[{exercise, prescribed, sets, repetitions, goal, tolerance, sessions, first,
 *    latest, best, change, latestReachedGoal, lastTimeRepetitions:number[]}],
 *  painAfterMissing: boolean, quickdashDue, quickdashLatest|null}
 * "latest" and "last time" are the last completed session: the server never counts a live one.
 */
export async function getPatientViewSummary() {
  return normaliseViewSummary(await request('GET', '/patient-view/summary', undefined, { quiet401: true }));
}

export function normaliseViewSummary(d) {
  const ex = d.exercise;
  return {
    name: d.display_name,
    language: d.language === 'es' ? 'es' : 'en',
    side: d.side ?? null,
    exercise: ex ? { exercise: ex.exercise, joint: ex.joint, direction: ex.direction, goal: ex.goal_deg ?? null, tolerance: ex.tolerance_deg ?? null } : null,
    targetRepetitions: d.target_repetitions ?? null,
    sessionsPerWeek: d.sessions_per_week ?? null,
    sessionsThisWeek: d.sessions_this_week ?? 0,
    sessionCount: d.session_count ?? 0,
    live: !!d.live,
    exercises: (d.exercises || []).map((e) => ({
      exercise: e.exercise,
      prescribed: !!e.prescribed,
      sets: e.sets ?? null,
      repetitions: e.repetitions ?? null,
      goal: e.goal_deg ?? null,
      tolerance: e.tolerance_deg ?? null,
      sessions: e.sessions ?? 0,
      first: e.first_deg ?? null,
      latest: e.latest_deg ?? null,
      best: e.best_deg ?? null,
      change: e.change_deg ?? null,
      latestReachedGoal: e.latest_reached_goal ?? null,
      lastTimeRepetitions: e.last_time_repetitions || [],
    })),
    // the last ended session has no pain-after rating (the server names no session: the
    // patient view never shows session ids; older servers sent pain_after_missing_for)
    painAfterMissing: !!(d.pain_after_missing ?? d.pain_after_missing_for),
    quickdashDue: !!d.quickdash_due,
    quickdashLatest: d.quickdash_latest ?? null,
  };
}

/**
 * The same summary from the physician's own routes (the "Patient view" tab shown on a
 * clinic tablet): patient, normalised prescription, progress and sessions (newest first).
 * The patient's own forms (pain, QuickDASH) are the patient's to fill: not offered here.
 */
export function viewSummaryFromPhysicianData(patient, pres, progress, sessions, exercise) {
  const items = pres ? pres.items : [];
  return {
    name: patient.name,
    language: patient.language === 'es' ? 'es' : 'en',
    side: items[0] ? items[0].side : sessions[0] ? sessions[0].side : null,
    exercise,
    targetRepetitions: items[0] ? items[0].repetitions : pres ? pres.targetRepetitions : null,
    sessionsPerWeek: pres ? pres.sessionsPerWeek : null,
    sessionsThisWeek: progress && progress.adherence.done !== null ? progress.adherence.done : 0,
    sessionCount: progress ? progress.sessionCount : 0,
    live: !!(progress && progress.liveSession),
    exercises: progress
      ? progress.exercises.filter((e) => e.sessions.length || e.prescribed).map((e) => {
        const it = items.find((i) => i.exercise === e.exercise);
        const last = e.sessions.at(-1);
        return {
          exercise: e.exercise, prescribed: e.prescribed, sets: it ? it.sets : null, repetitions: it ? it.repetitions : null,
          goal: e.goal, tolerance: e.tolerance, sessions: e.sessions.length, first: e.first, latest: e.latest, best: e.best,
          change: e.change, latestReachedGoal: e.latestReachedGoal, lastTimeRepetitions: last ? [last.repetitions] : [],
        };
      })
      : [],
    painAfterMissing: false,
    quickdashDue: false,
    quickdashLatest: progress && progress.quickdash.length ? progress.quickdash.at(-1).score : null,
  };
}

/** The patient's QuickDASH answers (11 x 1..5 or null) -> {score}. */
export async function postQuickDash(answers) {
  return request('POST', '/patient-view/quickdash', { answers }, { quiet401: true });
}

/** The patient's pain 0..10 before or after their last ended session. */
export async function postPain(phase, score) {
  return request('POST', '/patient-view/pain', { phase, score }, { quiet401: true });
}

export async function postLanguage(language) {
  return request('POST', '/patient-view/language', { language }, { quiet401: true });
}

export function patientViewLiveUrl() {
  const proto = location.protocol === 'https:' ? 'wss:' : 'ws:';
  return `${proto}//${location.host}${API}/patient-view/live`;
}

// ---- live ------------------------------------------------------------------------------

export function liveUrl(patientId) {
  const proto = location.protocol === 'https:' ? 'wss:' : 'ws:';
  return `${proto}//${location.host}${API}/patients/${enc(patientId)}/live`;
}

/**
 * Normalises one live message (server/src/live.rs) into one of
 *   {type:'samples', sessionId, samples:[{t (s since session start), angles:{joint:deg},
 *     segments:{thorax,upper_arm,forearm,hand}}]}
 *   {type:'session_started', sessionId, side, exercise, startedAtMs|null}
 *   {type:'session_ended', sessionId}
 *   {type:'skipped', messages}
 *   {type:'relay', state:'reconnecting'|'connected'} (several server instances: the
 *     server lost / regained its connection to the relay between them)
 * or null for anything else.
 */
export function parseLiveMessage(text) {
  let m;
  try {
    m = JSON.parse(text);
  } catch {
    return null;
  }
  if (!m || typeof m !== 'object') return null;
  switch (m.type) {
    case 'samples':
      return {
        type: 'samples',
        sessionId: String(m.session_id),
        samples: (m.samples || []).map((s) => {
          const angles = {};
          JOINT_ORDER.forEach((k, j) => {
            angles[k] = s.angles_deg[j];
          });
          return { t: s.t_us / 1e6, tUs: s.t_us, angles, segments: orientationsToSegments(s.orientations) };
        }),
        catchUp: !!m.catch_up,
      };
    case 'session_started':
      return { type: 'session_started', sessionId: String(m.session_id), side: m.side, exercise: m.exercise, startedAtMs: m.started_at_unix_ms ?? null, catchUp: !!m.catch_up };
    case 'set_started': {
      const p = m.plan;
      return {
        type: 'set_started', sessionId: String(m.session_id), setIndex: m.set_index, exercise: m.exercise, side: m.side,
        t: m.t_us / 1e6, tUs: m.t_us, catchUp: !!m.catch_up,
        plan: p ? { setNumber: p.set_number, sets: p.sets, repetitions: p.repetitions, goal: p.goal_deg, tolerance: p.tolerance_deg, itemIndex: p.item_index } : null,
      };
    }
    case 'set_ended':
      return { type: 'set_ended', sessionId: String(m.session_id), setIndex: m.set_index, t: m.t_us / 1e6, repetitions: m.repetitions ?? null, agentRepetitions: m.agent_repetitions ?? null };
    case 'session_ended':
      return { type: 'session_ended', sessionId: String(m.session_id) };
    case 'skipped':
      return { type: 'skipped', messages: m.messages };
    case 'relay':
      return { type: 'relay', state: m.state === 'connected' ? 'connected' : 'reconnecting' };
    default:
      return null;
  }
}

function enc(x) {
  return encodeURIComponent(String(x));
}
