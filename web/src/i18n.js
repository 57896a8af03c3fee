// The patient view's text in English and Spanish: one catalogue per language
// (src/i18n/en.js, src/i18n/es.js). translator('es')('hello', {name}) -> "Hola, Ana".
// The physician's app has its own pair (src/i18n/physician-en.js, physician-es.js) and
// language, chosen in its header and kept per browser (localStorage): pt('key', vars).
import en from './i18n/en.js';
import es from './i18n/es.js';
import physicianEn from './i18n/physician-en.js';
import physicianEs from './i18n/physician-es.js';

export const CATALOGUES = Object.freeze({ en, es });
export const LANGUAGES = Object.freeze(['en', 'es']);
export const PHYSICIAN_CATALOGUES = Object.freeze({ en: physicianEn, es: physicianEs });

function translatorOf(cats, lang) {
  const cat = cats[lang] || cats.en;
  return (key, vars = {}) => {
    const s = cat[key] ?? cats.en[key];
    if (s === undefined) throw new Error(`no text for ${key}`);
    return s.replace(/\{(\w+)\}/g, (m, k) => (vars[k] === undefined ? m : String(vars[k])));
  };
}

/** A t(key, vars) for the language; a missing key throws (the unit test finds them all). */
export function translator(lang) {
  return translatorOf(CATALOGUES, lang);
}

// ---- the physician's app -----------------------------------------------------------------

/** localStorage key of the physician's language in this browser. */
export const PHYSICIAN_LANGUAGE_KEY = 'telearm.physician.language';

function storedLanguage() {
  try {
    const l = globalThis.localStorage && globalThis.localStorage.getItem(PHYSICIAN_LANGUAGE_KEY);
    return LANGUAGES.includes(l) ? l : 'en';
  } catch {
    return 'en'; // storage refused (private mode, a sandbox): English
  }
}

let physicianLang = storedLanguage();
const physicianT = {};

/** The physician's app language in this browser: 'en' (default) or 'es'. */
export function physicianLanguage() {
  return physicianLang;
}

/** Sets (and remembers in this browser) the physician's app language. */
export function setPhysicianLanguage(lang) {
  if (!LANGUAGES.includes(lang)) return;
  physicianLang = lang;
  try {
    globalThis.localStorage.setItem(PHYSICIAN_LANGUAGE_KEY, lang);
  } catch {
    // not remembered; this page still switches
  }
}

/** The physician's text for key in the current language. */
export function pt(key, vars) {
  const t = (physicianT[physicianLang] ||= translatorOf(PHYSICIAN_CATALOGUES, physicianLang));
  return t(key, vars);
}

/** Locale for dates and numbers: Spanish, or the browser's own for English (as before). */
export function ptLocale() {
  return physicianLang === 'es' ? 'es' : undefined;
}

export function ptDate(iso) {
  const t = Date.parse(iso);
  if (!Number.isFinite(t)) return '–';
  return new Date(t).toLocaleDateString(ptLocale(), { year: 'numeric', month: 'short', day: 'numeric' });
}

export function ptDateTime(iso) {
  const t = Date.parse(iso);
  if (!Number.isFinite(t)) return '–';
  return new Date(t).toLocaleString(ptLocale(), { year: 'numeric', month: 'short', day: 'numeric', hour: '2-digit', minute: '2-digit' });
}

/** "3 days ago", "today" from an ISO date and a reference time (ms). */
export function ptDaysAgo(iso, nowMs = Date.now()) {
  const t = Date.parse(iso);
  if (!Number.isFinite(t)) return pt('time.never');
  const d = Math.floor((nowMs - t) / 86400000);
  if (d <= 0) return pt('time.today');
  if (d === 1) return pt('time.yesterday');
  return pt('time.daysago', { n: d });
}

/** A trend: "+4.3°/week" ("+4,3°/semana"). */
export function ptPerWeek(x) {
  if (typeof x !== 'number' || !Number.isFinite(x)) return '–';
  const n = Math.abs(x).toFixed(1);
  return pt('time.perweek', { sign: x >= 0 ? '+' : '\u2212', n: physicianLang === 'es' ? n.replace('.', ',') : n });
}

const JOINT_TEXT = {
  shoulder_flexion: 'joint.shoulder_flexion', shoulder_abduction: 'joint.shoulder_abduction', shoulder_rotation: 'joint.shoulder_rotation',
  elbow_flexion: 'joint.elbow_flexion', forearm_pronation: 'joint.forearm_pronation', wrist_flexion: 'joint.wrist_flexion', wrist_deviation: 'joint.wrist_deviation',
};

/** A joint angle's name ("Elbow flexion", "Flexión de codo"). */
export function ptJoint(key) {
  return JOINT_TEXT[key] ? pt(JOINT_TEXT[key]) : String(key).replace(/_/g, ' ');
}

/** 'left' / 'right' in words; '–' when not set. */
export function ptSide(s) {
  return s === 'left' ? pt('side.left') : s === 'right' ? pt('side.right') : '–';
}

/** A language's own name: "English", "Español". */
export function ptLanguageName(lang) {
  return lang === 'es' ? pt('language.es') : pt('language.en');
}

/** An API error's text: the server's message, or the physician's words when there was no answer. */
export function ptError(e) {
  if (e && e.status === 0) return pt('app.error.network');
  return e && e.message ? e.message : String(e);
}

/** The error box of src/dom.js, with ptError's text. */
export function ptErrorBox(e) {
  const p = document.createElement('p');
  p.className = 'error';
  p.setAttribute('role', 'alert');
  p.textContent = ptError(e);
  return p;
}
