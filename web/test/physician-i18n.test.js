// The physician's app's two catalogues (src/i18n/physician-en.js, physician-es.js): the
// same keys and placeholders, none empty, every key used by the physician's source files
// and every key those files use present (a missing or unused key fails), and no overlap
// with the patient view's keys (the two tests read some of the same files).
import test from 'node:test';
import assert from 'node:assert/strict';
import fs from 'node:fs';
import path from 'node:path';
import { fileURLToPath } from 'node:url';
import { CATALOGUES, PHYSICIAN_CATALOGUES, pt, setPhysicianLanguage, physicianLanguage, ptPerWeek, ptJoint, ptDaysAgo } from '../src/i18n.js';

const SRC = path.join(path.dirname(fileURLToPath(import.meta.url)), '..', 'src');
const FILES = ['pages/login.js', 'pages/patients.js', 'pages/patient.js', 'pages/session.js', 'pages/live.js', 'pages/report.js', 'main.js', 'live.js', 'i18n.js'];
const code = FILES.map((f) => fs.readFileSync(path.join(SRC, f), 'utf8')).join('\n');
const keys = Object.keys(PHYSICIAN_CATALOGUES.en);
const prefixes = new Set(keys.map((k) => k.split('.')[0]));
// keys are written out literally (pt('plan.save'), ['patient.col.first', ...]): every quoted
// dotted string with one of the catalogues' prefixes is a use
const used = new Set([...code.matchAll(/'([a-z][a-z0-9_]*(?:\.[a-z0-9_]+)+)'/g)].map((m) => m[1]).filter((k) => prefixes.has(k.split('.')[0])));

test('English and Spanish have the same keys, none empty', () => {
  const en = Object.keys(PHYSICIAN_CATALOGUES.en);
  const es = Object.keys(PHYSICIAN_CATALOGUES.es);
  assert.deepEqual(es.filter((k) => !en.includes(k)), [], 'keys only in physician-es.js');
  assert.deepEqual(en.filter((k) => !es.includes(k)), [], 'keys missing from physician-es.js');
  for (const [lang, cat] of Object.entries(PHYSICIAN_CATALOGUES)) {
    for (const [k, v] of Object.entries(cat)) assert.ok(typeof v === 'string' && v.trim(), `${lang} ${k} is empty`);
  }
});

test('every key is used by the physician\'s pages and every key used exists', () => {
  const have = new Set(keys);
  assert.deepEqual([...used].filter((k) => !have.has(k)), [], 'keys used but not in the catalogues');
  assert.deepEqual(keys.filter((k) => !used.has(k)), [], 'keys in the catalogues that no code uses');
  // no key is built at run time (pt(`x.${y}`)): the test could not see it
  assert.deepEqual([...code.matchAll(/\bpt\(\s*`/g)].length, 0, 'a key built with a template string');
});

test('the physician\'s and the patient view\'s keys do not share a prefix', () => {
  const patient = new Set(Object.keys(CATALOGUES.en).map((k) => k.split('.')[0]));
  assert.deepEqual([...prefixes].filter((p) => patient.has(p)), []);
});

test('placeholders are the same in both languages and get filled', () => {
  const ph = (s) => [...s.matchAll(/\{(\w+)\}/g)].map((m) => m[1]).sort().join(',');
  for (const k of keys) assert.equal(ph(PHYSICIAN_CATALOGUES.es[k]), ph(PHYSICIAN_CATALOGUES.en[k]), `placeholders of ${k}`);
  assert.equal(physicianLanguage(), 'en', 'English is the default');
  assert.equal(pt('liveview.set', { name: 'Elbow flexion', n: 2, of: 3 }), 'Elbow flexion, set 2 of 3');
  setPhysicianLanguage('es');
  try {
    assert.equal(pt('liveview.set', { name: 'Flexión de codo', n: 2, of: 3 }), 'Flexión de codo, serie 2 de 3');
    assert.equal(ptPerWeek(4.3), '+4,3°/semana');
    assert.equal(ptJoint('elbow_flexion'), 'Flexión de codo');
    assert.equal(ptDaysAgo(new Date(Date.UTC(2026, 0, 1)).toISOString(), Date.UTC(2026, 0, 4, 12)), 'hace 3 días');
    setPhysicianLanguage('xx'); // not a language: ignored
    assert.equal(physicianLanguage(), 'es');
  } finally {
    setPhysicianLanguage('en');
  }
  assert.equal(ptPerWeek(-3), '\u22123.0°/week');
  assert.throws(() => pt('no.such.key'));
});
