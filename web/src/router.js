// Hash routing (#/patients/12): the server only has to serve index.html at "/" and the
// assets; deep links survive a reload without a server-side fallback route.

/** Matches "/patients/:id/live" against "/patients/7/live" -> {id: "7"} or null. */
export function matchRoute(pattern, path) {
  const p = pattern.split('/').filter(Boolean);
  const s = path.split('?')[0].split('/').filter(Boolean);
  if (p.length !== s.length) return null;
  const params = {};
  for (let i = 0; i < p.length; i++) {
    if (p[i].startsWith(':')) params[p[i].slice(1)] = decodeURIComponent(s[i]);
    else if (p[i] !== s[i]) return null;
  }
  return params;
}

/** Query parameters of a hash path ("/me?token=abc") as an object. */
export function hashQuery(path) {
  const i = path.indexOf('?');
  return i < 0 ? {} : Object.fromEntries(new URLSearchParams(path.slice(i + 1)));
}

export function currentPath() {
  const h = location.hash.replace(/^#/, '');
  return h || '/';
}

export function go(path) {
  if (currentPath() === path) window.dispatchEvent(new HashChangeEvent('hashchange'));
  else location.hash = '#' + path;
}

/**
 * The pairing link the patient's app opens (`telearm-agent app --pair-link URL`):
 * `telearm://pair?server=ORIGIN&code=CODE`, both values percent-encoded.
 */
export function pairingLink(serverOrigin, code) {
  return `telearm://pair?server=${encodeURIComponent(serverOrigin)}&code=${encodeURIComponent(code)}`;
}
