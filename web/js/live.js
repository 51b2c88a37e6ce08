// Live updates: one event stream on /api/events for the whole page, fanned out to the views.
//
// Events (docs/protocol.md): `run` carries a run summary, `metric` {run_id, metric}, `policy`
// {run_id, version, content_hash}, `deployment` a deployment event {run_id, seq, kind, ...}. The stream is read with fetch rather than EventSource, which
// cannot send the bearer token a server with private reads needs; it reconnects after a second
// when it ends or fails. The badge in the header shows whether the stream is open.

import { authHeaders } from './token.js';

const listeners = { run: new Set(), metric: new Set(), policy: new Set(), deployment: new Set(), open: new Set() };
/** Aborts the current connection; null before `connect`. */
let current = null;

const RETRY_MS = 1000;

function setBadge(state) {
  const badge = document.getElementById('live');
  if (!badge) return;
  badge.dataset.state = state;
  badge.querySelector('.live-text').textContent = state;
}

function dispatch(kind, data) {
  if (!(kind in listeners) || kind === 'open') return;
  let payload;
  try {
    payload = JSON.parse(data);
  } catch {
    console.warn(`ignoring a ${kind} event that is not JSON`, data);
    return;
  }
  for (const fn of listeners[kind]) {
    try {
      fn(payload);
    } catch (err) {
      console.error(`a ${kind} listener failed`, err);
    }
  }
}

/** One server-sent event block (the lines between blank lines): its `event` and `data`. */
function parseBlock(block) {
  let kind = 'message';
  const data = [];
  for (const line of block.split('\n')) {
    if (line === '' || line.startsWith(':')) continue;
    const colon = line.indexOf(':');
    const field = colon < 0 ? line : line.slice(0, colon);
    const value = colon < 0 ? '' : line.slice(colon + 1).replace(/^ /, '');
    if (field === 'event') kind = value;
    else if (field === 'data') data.push(value);
  }
  return data.length ? { kind, data: data.join('\n') } : null;
}

/**
 * Reads one connection until it ends; answers false when the server refuses the token (no
 * retry until `connect` is called again), throws when the connection fails.
 */
async function readStream(signal) {
  const response = await fetch('/api/events', {
    headers: { Accept: 'text/event-stream', ...authHeaders() },
    signal,
  });
  if (response.status === 401 || response.status === 403) {
    setBadge('locked');
    return false;
  }
  if (!response.ok || !response.body) {
    setBadge('reconnecting');
    return true;
  }
  setBadge('live');
  // After a reconnect the views refetch, since events sent meanwhile were missed.
  for (const fn of listeners.open) fn();
  const reader = response.body.pipeThrough(new TextDecoderStream()).getReader();
  let buffer = '';
  for (;;) {
    const { value, done } = await reader.read();
    if (done) break;
    buffer += value.replace(/\r\n?/g, '\n');
    let end;
    while ((end = buffer.indexOf('\n\n')) >= 0) {
      const event = parseBlock(buffer.slice(0, end));
      buffer = buffer.slice(end + 2);
      if (event) dispatch(event.kind, event.data);
    }
  }
  setBadge('reconnecting');
  return true;
}

async function keepReading(signal) {
  while (!signal.aborted) {
    try {
      if (!(await readStream(signal))) return;
    } catch (err) {
      if (signal.aborted) return;
      setBadge('reconnecting');
      console.warn('the event stream failed', err);
    }
    await new Promise((resolve) => setTimeout(resolve, RETRY_MS));
  }
}

/** Opens the event stream; called again (after a token is given), it starts a new connection. */
export function connect() {
  current?.abort();
  current = new AbortController();
  keepReading(current.signal);
}

/**
 * Calls `fn(payload)` for every event of `kind` ('run', 'metric', 'policy', 'deployment', or 'open' for each
 * (re)connection) until the returned function is called.
 */
export function on(kind, fn) {
  listeners[kind].add(fn);
  return () => listeners[kind].delete(fn);
}
