// Live updates: one EventSource on /api/events for the whole page, fanned out to the views.
//
// Events (docs/protocol.md): `run` carries a run summary, `metric` {run_id, metric}, `policy`
// {run_id, version, content_hash}. The browser's EventSource reconnects by itself; the badge in
// the header shows whether the stream is open.

const listeners = { run: new Set(), metric: new Set(), policy: new Set(), open: new Set() };
let source = null;

function setBadge(state) {
  const badge = document.getElementById('live');
  if (!badge) return;
  badge.dataset.state = state;
  badge.querySelector('.live-text').textContent = state;
}

function dispatch(kind, event) {
  let payload;
  try {
    payload = JSON.parse(event.data);
  } catch {
    console.warn(`ignoring a ${kind} event that is not JSON`, event.data);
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

/** Opens the event stream (once). */
export function connect() {
  if (source) return;
  source = new EventSource('/api/events');
  source.addEventListener('open', () => {
    setBadge('live');
    // After a reconnect the views refetch, since events sent meanwhile were missed.
    for (const fn of listeners.open) fn();
  });
  source.addEventListener('error', () => {
    setBadge(source.readyState === EventSource.CLOSED ? 'offline' : 'reconnecting');
  });
  for (const kind of ['run', 'metric', 'policy']) {
    source.addEventListener(kind, (event) => dispatch(kind, event));
  }
}

/**
 * Calls `fn(payload)` for every event of `kind` ('run', 'metric', 'policy', or 'open' for each
 * (re)connection) until the returned function is called.
 */
export function on(kind, fn) {
  listeners[kind].add(fn);
  return () => listeners[kind].delete(fn);
}
