import test from 'node:test';
import assert from 'node:assert/strict';
import { backoffMs } from '../src/live-connection.js';

test('reconnect delays double from 0.5 s and stop at 5 s', () => {
  assert.deepEqual([0, 1, 2, 3, 4, 10].map(backoffMs), [500, 1000, 2000, 4000, 5000, 5000]);
});

// A stand-in for the browser's WebSocket: records instances, closes on demand.
class FakeSocket {
  static made = [];
  constructor(url) {
    this.url = url;
    FakeSocket.made.push(this);
  }
  close() {}
}

test('a 4401 close (patient-view link ended) stops reconnecting; other closes retry', async () => {
  const { LiveConnection, CLOSE_ACCESS_ENDED } = await import('../src/live-connection.js');
  assert.equal(CLOSE_ACCESS_ENDED, 4401); // server/src/patient_view.rs
  const saved = globalThis.WebSocket;
  globalThis.WebSocket = FakeSocket;
  try {
    const states = [];
    const c = new LiveConnection('ws://x/live', { onMessage() {}, onState: (s) => states.push(s) });
    c.start();
    FakeSocket.made.at(-1).onopen();
    FakeSocket.made.at(-1).onclose({ code: 1006 });
    assert.deepEqual(states, ['connecting', 'open', 'reconnecting']);
    clearTimeout(c.timer);
    c.attempt = 0;
    c.start();
    const before = FakeSocket.made.length;
    FakeSocket.made.at(-1).onclose({ code: CLOSE_ACCESS_ENDED });
    assert.equal(states.at(-1), 'denied');
    assert.equal(c.timer === null || c.stopped, true);
    await new Promise((r) => setTimeout(r, 600)); // longer than the first back-off
    assert.equal(FakeSocket.made.length, before, 'reconnected after a 4401 close');
  } finally {
    globalThis.WebSocket = saved;
  }
});
