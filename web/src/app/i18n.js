// The patient app's texts: one catalogue per language (src/i18n/app-en.js, app-es.js);
// test/app-i18n.test.js fails on a key missing in a language or never used here.
import en from '../i18n/app-en.js';
import es from '../i18n/app-es.js';

export const APP_CATALOGUES = Object.freeze({ en, es });
export const APP_LANGUAGES = Object.freeze(['en', 'es']);

/**
 * t(key, vars) for the language (English for an unknown one); a missing key throws. With
 * `vars.n === 1` the key's singular, `KEY.one`, is used where the catalogue has one
 * ("1 item is saved", not "1 items are saved").
 */
export function appTranslator(lang) {
  const cat = APP_CATALOGUES[lang] || en;
  return (key, vars = {}) => {
    const one = vars.n === 1 ? cat[`${key}.one`] ?? en[`${key}.one`] : undefined;
    const s = one ?? cat[key] ?? en[key];
    if (s === undefined) throw new Error(`no text for ${key}`);
    return s.replace(/\{(\w+)\}/g, (m, k) => (vars[k] === undefined ? m : String(vars[k])));
  };
}
