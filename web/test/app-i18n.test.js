// The patient app's catalogues (src/i18n/app-en.js, app-es.js): the same keys in both, none
// empty, the same placeholders; every key the app's source uses exists and every key in
// the catalogues is used by it (a missing or unused key fails).
import test from 'node:test';
import assert from 'node:assert/strict';
import fs from 'node:fs';
import path from 'node:path';
import { fileURLToPath } from 'node:url';
import { APP_CATALOGUES, appTranslator } from '../src/app/i18n.js';

const APP = path.join(path.dirname(fileURLToPath(import.meta.url)), '..', 'src', 'app');
const code = fs.readdirSync(APP).filter((f) => f.endsWith('.js')).map((f) => fs.readFileSync(path.join(APP, f), 'utf8')).join('\n');
// keys are always written out literally ('pain.none'); a quoted dotted name whose first
// part is one of the catalogue's namespaces counts as a use (DOM tags like 'p.lead' do not)
const NAMESPACES = new Set(Object.keys(APP_CATALOGUES.en).map((k) => k.split('.')[0]));
const used = new Set([...code.matchAll(/'([a-z0-9_]+(?:\.[a-z0-9_]+)+)'/g)].map((m) => m[1]).filter((k) => NAMESPACES.has(k.split('.')[0])));

test('English and Spanish have the same keys, none empty', () => {
  const en = Object.keys(APP_CATALOGUES.en);
  const es = Object.keys(APP_CATALOGUES.es);
  assert.deepEqual(es.filter((k) => !en.includes(k)), [], 'keys only in app-es.js');
  assert.deepEqual(en.filter((k) => !es.includes(k)), [], 'keys missing from app-es.js');
  for (const [lang, cat] of Object.entries(APP_CATALOGUES)) {
    for (const [k, v] of Object.entries(cat)) assert.ok(typeof v === 'string' && v.trim(), `${lang} ${k} is empty`);
  }
});

test('every key the app uses exists, and every key is used', () => {
  const keys = new Set(Object.keys(APP_CATALOGUES.en));
  assert.deepEqual([...used].filter((k) => !keys.has(k)), [], 'keys used by src/app but not in the catalogues');
  // a singular (KEY.one) is used wherever its key is; it has no key of its own
  const usedKey = (k) => used.has(k) || (k.endsWith('.one') && used.has(k.slice(0, -4)));
  assert.deepEqual([...keys].filter((k) => !usedKey(k)), [], 'keys in the catalogues that src/app never uses');
  assert.deepEqual([...keys].filter((k) => k.endsWith('.one') && !keys.has(k.slice(0, -4))), [], 'a singular without its plural');
});

test('placeholders match between the languages and get filled', () => {
  const ph = (s) => [...s.matchAll(/\{(\w+)\}/g)].map((m) => m[1]).sort().join(',');
  for (const k of Object.keys(APP_CATALOGUES.en)) assert.equal(ph(APP_CATALOGUES.es[k]), ph(APP_CATALOGUES.en[k]), `placeholders of ${k}`);
  assert.equal(appTranslator('es')('set.count', { count: 4, reps: 10 }), '4 de 10');
  assert.equal(appTranslator('en')('set.count', { count: 4, reps: 10 }), '4 of 10');
  assert.equal(appTranslator('fr')('set.of', { n: 1, total: 2 }), 'Set 1 of 2', 'unknown language: English');
  assert.throws(() => appTranslator('en')('no.such.key'));
  // one item is one, in both languages; other counts take the plural
  assert.equal(appTranslator('en')('upload.offline', { n: 1 }), 'no connection right now; 1 item is saved and will be sent later');
  assert.equal(appTranslator('en')('upload.offline', { n: 0 }), 'no connection right now; 0 items are saved and will be sent later');
  assert.equal(appTranslator('es')('problem.queued', { n: 1 }), 'Su ejercicio continúa. 1 elemento está guardado en esta computadora y se enviará más tarde.');
  assert.equal(appTranslator('en')('home.item', { n: 1, reps: 3, goal: 80 }), '1 set of 3 · goal 80°');
  assert.equal(appTranslator('es')('home.item', { n: 2, reps: 3, goal: 80 }), '2 series de 3 · meta 80°');
  assert.equal(appTranslator('es')('summary.queued', { n: 3 }), 'Quedan 3 elementos por enviar. Se enviarán solos cuando vuelva la conexión.');
});

test('Spanish speaks to the patient as usted, not tú', () => {
  // the informal imperatives and pronouns a translator slips into
  const tu = /\b(tú|tu brazo|tus|puedes|haz|pon|mantén|levanta|gira|escribe|pulsa|tienes|estás)\b/i;
  for (const [k, v] of Object.entries(APP_CATALOGUES.es)) assert.ok(!tu.test(v), `${k}: "${v}"`);
});
