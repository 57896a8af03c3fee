// Faults for the patient's-app journey (e2e/app.mjs): the clinic's network going away
// (a TCP proxy between the agent and the server that the test cuts and restores) and the
// board's USB cable (the agent's `POST /api/simulate/cable`), and the check that the
// server holds every sample the board made while the cable was in.
import net from 'node:net';

/**
 * A TCP proxy on 127.0.0.1 in front of `target` ("http://127.0.0.1:PORT"): the agent is
 * paired with `base`, so everything it sends the clinic passes here. `cut()` resets every
 * open connection and every new one (the network is down), `restore()` lets them through.
 */
export async function startProxy(target) {
  const { hostname, port } = new URL(target);
  const open = new Set();
  let down = false;
  const server = net.createServer((client) => {
    if (down) {
      client.resetAndDestroy();
      return;
    }
    const upstream = net.connect({ host: hostname, port: Number(port) });
    const pair = { client, upstream };
    open.add(pair);
    const close = () => {
      open.delete(pair);
      client.destroy();
      upstream.destroy();
    };
    client.on('error', close).on('close', close);
    upstream.on('error', close).on('close', close);
    client.pipe(upstream);
    upstream.pipe(client);
  });
  await new Promise((resolve, reject) => server.listen(0, '127.0.0.1', resolve).once('error', reject));
  const base = `http://127.0.0.1:${server.address().port}`;
  return {
    base,
    cut() {
      down = true;
      for (const { client, upstream } of open) {
        client.resetAndDestroy();
        upstream.destroy();
      }
      open.clear();
    },
    restore() {
      down = false;
    },
    close: () => new Promise((resolve) => {
      for (const { client, upstream } of open) {
        client.destroy();
        upstream.destroy();
      }
      server.close(() => resolve());
    }),
  };
}

/**
 * The stored session's sample times (us) against the board's 100 Hz: strictly increasing,
 * 10 ms apart except where the cable was out. Returns `{ samples, gaps: [{ from_us, to_us,
 * missing }], badSteps }`: `badSteps` counts steps that are neither 10 ms nor a gap of
 * whole samples (a duplicate, a step back, a sample off the board's grid).
 */
export function sampleGaps(times) {
  const gaps = [];
  let badSteps = 0;
  for (let i = 1; i < times.length; i++) {
    const d = times[i] - times[i - 1];
    if (Math.abs(d - 10000) <= 1) continue;
    if (d > 10000) gaps.push({ from_us: times[i - 1], to_us: times[i], missing: Math.round(d / 10000) - 1 });
    else badSteps += 1;
  }
  return { samples: times.length, gaps, badSteps };
}
