// WebSocket with reconnection for the live view (no DOM, testable in node).

/** Reconnect delay after the n-th failed attempt: 0.5 s doubling, capped at 5 s. */
export function backoffMs(attempt) {
  return Math.min(5000, 500 * 2 ** Math.max(0, attempt));
}

/**
 * Close code of the patient-view relay when the link was withdrawn or expired
 * (server/src/patient_view.rs CLOSE_ACCESS_ENDED): reconnecting cannot help.
 */
export const CLOSE_ACCESS_ENDED = 4401;

/** WebSocket with automatic reconnection. States: connecting, open, reconnecting, closed, denied. */
export class LiveConnection {
  constructor(url, { onMessage, onState }) {
    this.url = url;
    this.onMessage = onMessage;
    this.onState = onState;
    this.attempt = 0;
    this.stopped = false;
    this.timer = null;
    this.ws = null;
  }
  start() {
    this.stopped = false;
    this.#open();
  }
  #open() {
    this.onState(this.attempt === 0 ? 'connecting' : 'reconnecting');
    let ws;
    try {
      ws = new WebSocket(this.url);
    } catch {
      this.#retry();
      return;
    }
    this.ws = ws;
    ws.onopen = () => {
      this.attempt = 0;
      this.onState('open');
    };
    ws.onmessage = (ev) => {
      if (typeof ev.data === 'string') this.onMessage(ev.data);
    };
    ws.onclose = (ev) => {
      this.ws = null;
      if (this.stopped) return;
      if (ev && ev.code === CLOSE_ACCESS_ENDED) {
        this.stopped = true;
        this.onState('denied');
        return;
      }
      this.#retry();
    };
    ws.onerror = () => {}; // onclose follows and schedules the retry
  }
  #retry() {
    this.onState('reconnecting');
    this.timer = setTimeout(() => this.#open(), backoffMs(this.attempt++));
  }
  stop() {
    this.stopped = true;
    clearTimeout(this.timer);
    if (this.ws) this.ws.close();
    this.ws = null;
    this.onState('closed');
  }
}

