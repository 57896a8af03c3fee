// The patient view's text in English and Spanish: one catalogue per language
// (src/i18n/en.js, src/i18n/es.js). translator('es')('hello', {name}) -> "Hola, Ana".
import en from './i18n/en.js';
import es from './i18n/es.js';

export const CATALOGUES = Object.freeze({ en, es });
export const LANGUAGES = Object.freeze(['en', 'es']);

/** A t(key, vars) for the language; a missing key throws (the unit test finds them all). */
export function translator(lang) {
  const cat = CATALOGUES[lang] || en;
  return (key, vars = {}) => {
    const s = cat[key] ?? en[key];
    if (s === undefined) throw new Error(`no text for ${key}`);
    return s.replace(/\{(\w+)\}/g, (m, k) => (vars[k] === undefined ? m : String(vars[k])));
  };
}
