// The one module that knows the server's HTTP and WebSocket API (docs/api.md). Pages call
// the functions below and receive the normalised shapes documented on each; when the
// server's API changes, this file changes and the pages do not.

import { JOINT_KEYS as JOINT_ORDER, NORMAL_RANGE_DEG } from './joints.js';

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

async function request(method, path, body) {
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
    if (res.status === 401 && !path.endsWith('/auth/login')) onUnauthorized();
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
    return normaliseMe(await request('GET', '/auth/me'));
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

/**
 * @returns {Promise<Array<{id:string, name:string, side:string, lastSessionAt:string|null,
 *   adherenceWeek:number|null, joints:Object<string,{rom:number|null,target:number|null}>,
 *   flags:Array<{kind:string, text:string}>}>>}
 */
export async function listPatients() {
  const d = await request('GET', '/patients');
  return (d.patients || d).map(normalisePatient);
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
    name: p.display_name || p.name || `Patient ${p.id}`,
    birthYear: p.birth_year ?? null,
    side: p.side || null,
    lastSessionAt: p.last_session_at ?? null,
    adherenceWeek: p.adherence_week ?? null,
    joints: p.latest_rom || p.joints || {},
    flags: (p.flags || []).map((f) => (typeof f === 'string' ? { kind: f, text: f } : f)),
    raw: p,
  };
}

/** Clinic name etc. for the report header: {name}. */
export async function getClinic() {
  const d = await request('GET', '/clinic');
  return { name: d.name || d.clinic_name || null };
}

/**
 * Sessions of a patient, newest first:
 * [{id, startedAt (ISO), durationS|null, exercise|null, reps|null, rom:{joint: deg}}]
 */
export async function listSessions(patientId) {
  const d = await request('GET', `/patients/${enc(patientId)}/sessions`);
  return (d.sessions || d).map(normaliseSessionSummary);
}

function normaliseSessionSummary(s) {
  const rom = {};
  for (const [k, v] of Object.entries(s.rom || {})) rom[k] = typeof v === 'number' ? v : v && (v.rom ?? v.range);
  return {
    id: String(s.id),
    side: s.side || null,
    startedAt: s.started_at_ms ? new Date(s.started_at_ms).toISOString() : s.started_at,
    durationS: s.ended_at_ms && s.started_at_ms ? (s.ended_at_ms - s.started_at_ms) / 1000 : s.duration_s ?? null,
    exercise: s.exercise ?? null,
    reps: s.reps ?? s.repetitions ?? null,
    rom,
  };
}

/**
 * Per-joint ROM over time, targets and normal ranges:
 * {joints:[{key, t:number[] (unix s), rom:number[], target:number|null, normal:[lo,hi]|null}],
 *  adherence:{week:number|null, sessionsThisWeek:number|null, plannedPerWeek:number|null,
 *             weeks:[{start, sessions, adherence}]}|null}
 */
export async function getProgress(patientId) {
  const d = await request('GET', `/patients/${enc(patientId)}/progress`);
  return normaliseProgress(d);
}

export function normaliseProgress(d) {
  const src = d.joints || {};
  const entries = Array.isArray(src) ? src.map((j) => [j.joint || j.key, j]) : Object.entries(src);
  const byKey = Object.fromEntries(entries);
  const joints = JOINT_ORDER.map((key) => {
    const j = byKey[key] || {};
    const pts = j.points || j.sessions || [];
    return {
      key,
      t: pts.map((p) => (typeof p.t === 'number' ? p.t : Date.parse(p.date || p.started_at) / 1000)),
      rom: pts.map((p) => (typeof p.rom === 'number' ? p.rom : p.rom_deg ?? null)),
      target: j.target ?? j.target_deg ?? null,
      normal: j.normal || j.normal_range || NORMAL_RANGE_DEG[key] || null,
    };
  });
  const a = d.adherence || null;
  return {
    joints,
    adherence: a && {
      week: a.week ?? a.this_week ?? null,
      sessionsThisWeek: a.sessions_this_week ?? null,
      plannedPerWeek: a.planned_per_week ?? null,
      weeks: (a.weeks || []).map((w) => ({ start: w.start, sessions: w.sessions, adherence: w.adherence })),
    },
  };
}

/**
 * The prescription in force (the newest), or null if none:
 * {exercises:string[], targetRepetitions:number, sessionsPerWeek:number,
 *  targets:{joint:{min:number, max:number}}, createdAtMs:number}
 */
export async function getPrescription(patientId) {
  const d = await request('GET', `/patients/${enc(patientId)}/prescriptions`);
  const list = (Array.isArray(d) ? d : d.prescriptions || []).slice().sort((x, y) => y.created_at_ms - x.created_at_ms);
  return list.length ? normalisePrescription(list[0]) : null;
}

/** Writes a new prescription (it replaces the one in force from now on). */
export async function putPrescription(patientId, p) {
  const body = {
    exercises: p.exercises,
    target_repetitions: p.targetRepetitions,
    sessions_per_week: p.sessionsPerWeek,
    targets: Object.entries(p.targets).map(([joint, t]) => ({ joint, min_deg: t.min, max_deg: t.max })),
  };
  const d = await request('POST', `/patients/${enc(patientId)}/prescriptions`, body);
  return d && d.id ? normalisePrescription(d) : null;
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
  };
}

/** @returns {Promise<{code:string, expiresAt:string|null}>} */
export async function createPairing(patientId) {
  const d = await request('POST', `/patients/${enc(patientId)}/pairing-codes`, {});
  const exp = d.expires_at_ms ? new Date(d.expires_at_ms).toISOString() : d.expires_at ?? null;
  return { code: d.code, expiresAt: exp };
}

/**
 * {id, patientId, patientName, side, startedAt, durationS, exercise, reps, repTimes:number[] (s),
 *  romTable:{joint:{min,max,rom}}}
 */
export async function getSession(sessionId) {
  const s = await request('GET', `/sessions/${enc(sessionId)}`);
  const romTable = {};
  for (const [k, v] of Object.entries(s.rom || {})) {
    romTable[k] = typeof v === 'number' ? { min: null, max: null, rom: v } : { min: v.min ?? null, max: v.max ?? null, rom: v.rom ?? v.range ?? null };
  }
  return {
    ...normaliseSessionSummary(s),
    patientId: String(s.patient_id),
    patientName: s.patient_name ?? null,
    side: s.side || 'right',
    repTimes: (s.repetitions_at || s.rep_times || []).map(Number),
    romTable,
  };
}

/**
 * Samples of a session, column-wise:
 * {t: number[] (s), angles:{joint:number[]}, segments: Array<{thorax,upper_arm,forearm,hand}>|null}
 */
export async function getSessionSamples(sessionId) {
  const d = await request('GET', `/sessions/${enc(sessionId)}/samples`);
  if (Array.isArray(d.t)) return { t: d.t, angles: d.angles || {}, segments: d.segments || null };
  const rows = d.samples || d;
  const angles = Object.fromEntries(JOINT_ORDER.map((k) => [k, rows.map((r) => (r.angles ? r.angles[k] : r[k]) ?? null)]));
  const segments = rows.length && rows[0].segments ? rows.map((r) => r.segments) : null;
  return { t: rows.map((r) => r.t), angles, segments };
}

export function exportUrl(patientId, kind) {
  return `${API}/patients/${enc(patientId)}/${kind === 'fhir' ? 'fhir' : 'rom.csv'}`;
}

// ---- live ------------------------------------------------------------------------------

export function liveUrl(patientId) {
  const proto = location.protocol === 'https:' ? 'wss:' : 'ws:';
  return `${proto}//${location.host}${API}/patients/${enc(patientId)}/live`;
}

/**
 * Normalises one live message into one of
 *   {type:'samples', samples:[{t (s since session start), wallMs (agent wall clock, ms)|null,
 *     angles:{joint:deg}, segments:{thorax,upper_arm,forearm,hand}|null, reps:number|null}]}
 *   {type:'status', online:boolean, exercise:{joint,min,max}|null}
 * or null for messages the view ignores.
 */
export function parseLiveMessage(text) {
  let m;
  try {
    m = JSON.parse(text);
  } catch {
    return null;
  }
  if (!m || typeof m !== 'object') return null;
  if (m.type === 'sample') {
    return { type: 'samples', samples: [{ t: m.t, wallMs: m.sent_at_ms ?? null, angles: m.angles || {}, segments: m.segments || null, reps: m.reps ?? null }] };
  }
  if (m.type === 'status') return { type: 'status', online: !!m.online, exercise: m.exercise || null };
  return null;
}

function enc(x) {
  return encodeURIComponent(String(x));
}
