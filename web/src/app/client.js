// The patient app's only link to the agent: the local JSON API and the event WebSocket of
// docs/patient-app-api.md. No DOM here except what is passed in (testable in node).
import { LiveConnection } from '../live-connection.js';

export const TOKEN_KEY = 'telearm.app.token';

/**
 * The per-run token: from the page's URL (`?token=`), else the copy kept in
 * sessionStorage, so a reload (or a URL without it) keeps working. Stores what it found.
 * @param {string} search location.search
 * @param {{getItem(k:string):string|null, setItem(k:string,v:string):void}|null} storage
 * @returns {string|null}
 */
export function readToken(search, storage) {
  const fromUrl = new URLSearchParams(search || '').get('token');
  if (fromUrl) {
    try { storage?.setItem(TOKEN_KEY, fromUrl); } catch { /* storage disabled: the URL keeps it */ }
    return fromUrl;
  }
  try { return storage?.getItem(TOKEN_KEY) || null; } catch { return null; }
}

/** Pairing prefill from a pairing link: `?server=...&code=...`. */
export function pairingPrefill(search) {
  const q = new URLSearchParams(search || '');
  return { server: q.get('server') || '', code: q.get('code') || '' };
}

/** An answer of the agent's API that is an error: `code` and a patient's `message`. */
export class AgentError extends Error {
  constructor(status, code, message) {
    super(message);
    this.status = status;
    this.code = code;
  }
}

/** The WebSocket URL of the event stream for a page at `loc` (location-like). */
export function eventsUrl(loc, token) {
  const scheme = loc.protocol === 'https:' ? 'wss:' : 'ws:';
  return `${scheme}//${loc.host}/api/events?token=${encodeURIComponent(token)}`;
}

export class AgentClient {
  /**
   * @param {string} token
   * @param {{fetch?: typeof fetch, base?: string}} opts
   */
  constructor(token, { fetch: f = globalThis.fetch.bind(globalThis), base = '' } = {}) {
    this.token = token;
    this.fetch = f;
    this.base = base;
  }

  /** One API call; resolves to the JSON answer, rejects with an AgentError. */
  async call(method, path, body) {
    let res;
    try {
      res = await this.fetch(this.base + path, {
        method,
        headers: { 'X-Telearm-Token': this.token, Accept: 'application/json', ...(body === undefined ? {} : { 'Content-Type': 'application/json' }) },
        body: body === undefined ? undefined : JSON.stringify(body),
      });
    } catch {
      throw new AgentError(0, 'agent_gone', null);
    }
    let data = null;
    try { data = await res.json(); } catch { data = null; }
    if (!res.ok) {
      const e = data && data.error;
      throw new AgentError(res.status, (e && e.code) || 'internal', (e && e.message) || null);
    }
    return data;
  }

  state() { return this.call('GET', '/api/state'); }
  setLanguage(language) { return this.call('POST', '/api/language', { language }); }
  pair(server, code) { return this.call('POST', '/api/pair', { server, code }); }
  startCalibration() { return this.call('POST', '/api/calibration/start', {}); }
  cancelCalibration() { return this.call('POST', '/api/calibration/cancel', {}); }
  startSession(painBefore) { return this.call('POST', '/api/session/start', { pain_before: painBefore }); }
  skipRest() { return this.call('POST', '/api/session/skip', {}); }
  stopSession() { return this.call('POST', '/api/session/stop', {}); }
  finishSession(painAfter) { return this.call('POST', '/api/session/finish', { pain_after: painAfter }); }
  closeSummary() { return this.call('POST', '/api/summary/close', {}); }

  /**
   * The event stream, reconnecting by itself (0.5 s doubling to 5 s). onEvent gets each
   * parsed message; onLink 'connecting' | 'open' | 'reconnecting' | 'closed'.
   */
  events(url, onEvent, onLink) {
    const conn = new LiveConnection(url, {
      onMessage: (text) => {
        let m;
        try { m = JSON.parse(text); } catch { return; }
        if (m && typeof m.type === 'string') onEvent(m);
      },
      onState: onLink,
    });
    conn.start();
    return conn;
  }
}
