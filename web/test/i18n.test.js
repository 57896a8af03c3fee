// The patient view's two catalogues: the same keys, none empty, every key used by the
// patient-view code and every key the code uses present (a missing or unused key fails).
import test from 'node:test';
import assert from 'node:assert/strict';
import fs from 'node:fs';
import path from 'node:path';
import { fileURLToPath } from 'node:url';
import { CATALOGUES, translator } from '../src/i18n.js';

const SRC = path.join(path.dirname(fileURLToPath(import.meta.url)), '..', 'src');
const USERS = ['pages/self.js', 'plainwords.js', 'live.js', 'main.js'];
const code = USERS.map((f) => fs.readFileSync(path.join(SRC, f), 'utf8')).join('\n');
// keys are written out literally ('qd.q7', t('gauge.in')); collect every quoted string that looks like one
const used = new Set([...code.matchAll(/'([a-z0-9]+(?:\.[a-z0-9]+)+|hello|aim|logout)'/g)].map((m) => m[1]));

test('English and Spanish have the same keys, none empty', () => {
  const en = Object.keys(CATALOGUES.en).sort();
  const es = Object.keys(CATALOGUES.es).sort();
  assert.deepEqual(es.filter((k) => !en.includes(k)), [], 'keys only in es.js');
  assert.deepEqual(en.filter((k) => !es.includes(k)), [], 'keys missing from es.js');
  for (const [lang, cat] of Object.entries(CATALOGUES)) {
    for (const [k, v] of Object.entries(cat)) assert.ok(typeof v === 'string' && v.trim(), `${lang} ${k} is empty`);
  }
});

test('every key is used by the patient view and every key used exists', () => {
  const keys = new Set(Object.keys(CATALOGUES.en));
  const missing = [...used].filter((k) => !keys.has(k) && /^(page|section|lang|left|link|back|week|first|live|ex|reps|aim|angles|gauge|set|state|pain|qd)\./.test(k));
  assert.deepEqual(missing, [], 'keys used but not in the catalogues');
  const unused = [...keys].filter((k) => !used.has(k));
  assert.deepEqual(unused, [], 'keys in the catalogues that no code uses');
});

test('placeholders are the same in both languages and get filled', () => {
  const ph = (s) => [...s.matchAll(/\{(\w+)\}/g)].map((m) => m[1]).sort().join(',');
  for (const k of Object.keys(CATALOGUES.en)) assert.equal(ph(CATALOGUES.es[k]), ph(CATALOGUES.en[k]), `placeholders of ${k}`);
  assert.equal(translator('es')('hello', { name: 'Ana' }), 'Hola, Ana');
  assert.throws(() => translator('en')('no.such.key'));
});

test('QuickDASH: 11 items, each with five answers', () => {
  for (const cat of Object.values(CATALOGUES)) {
    for (let i = 1; i <= 11; i++) assert.ok(cat[`qd.q${i}`], `item ${i}`);
    for (const k of Object.keys(cat).filter((x) => x.startsWith('qd.a.'))) assert.equal(cat[k].split('|').length, 5, k);
  }
});
