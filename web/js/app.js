// The dashboard's entry point: hash routes to views, one live event stream for all of them.
//
// Routes:
//   #/                                   runs overview
//   #/runs/{id}                          a run's page
//   #/runs/{id}/episodes/{episode_id}    one episode's trajectory
//   #/compare?runs=a,b[&group=1][&measure=success_rate]

import { h, replace } from './dom.js';
import { connect } from './live.js';
import { setToken } from './token.js';
import * as compare from './views/compare.js';
import * as episode from './views/episode.js';
import * as overview from './views/overview.js';
import * as run from './views/run.js';

const ROUTES = [
  { pattern: /^\/?$/, name: 'overview', view: overview, nav: 'overview', title: () => 'Runs' },
  { pattern: /^\/runs\/([^/]+)\/episodes\/([^/]+)$/, name: 'episode', view: episode, nav: 'overview', params: (m) => ({ id: m[1], episodeId: m[2] }), title: () => 'Episode' },
  { pattern: /^\/runs\/([^/]+)$/, name: 'run', view: run, nav: 'overview', params: (m) => ({ id: m[1] }), title: () => 'Run' },
  { pattern: /^\/compare$/, name: 'compare', view: compare, nav: 'compare', title: () => 'Compare' },
];

const root = document.getElementById('view');
let stop = null;
let generation = 0;

function parseHash() {
  const raw = location.hash.replace(/^#/, '') || '/';
  const [path, query = ''] = raw.split('?');
  return { path, query };
}

async function route() {
  const current = ++generation;
  stop?.();
  stop = null;
  const { path, query } = parseHash();
  const match = ROUTES.map((r) => ({ r, m: path.match(r.pattern) })).find((x) => x.m);
  document.querySelectorAll('[data-nav]').forEach((a) => a.classList.toggle('active', a.dataset.nav === match?.r.nav));
  root.dataset.view = match ? match.r.name : 'missing';
  root.dataset.ready = 'false';
  if (!match) {
    replace(root, h('h1', {}, 'Not found'), h('p', {}, 'No page at ', h('code', {}, path), '. ', h('a', { href: '#/' }, 'Back to the runs.')));
    root.dataset.ready = 'true';
    return;
  }
  const params = match.r.params ? match.r.params(match.m) : {};
  for (const key of Object.keys(params)) params[key] = decodeURIComponent(params[key]);
  document.title = `${match.r.title()} · qbatch`;
  // Each visit renders into its own element, swapped in only if no newer visit began meanwhile.
  const page = h('div', { class: 'page' });
  try {
    const cleanup = await match.r.view.render(page, { ...params, query });
    if (current !== generation) {
      cleanup?.();
      return;
    }
    stop = cleanup ?? null;
    replace(root, page);
  } catch (err) {
    if (current !== generation) return;
    if (err.status === 401 || err.status === 403) {
      replace(root, tokenForm(err));
      root.dataset.ready = 'true';
      return;
    }
    console.error(err);
    replace(root, h('h1', {}, 'Could not load this page'), h('p', { class: 'error' }, err.message),
      h('p', {}, h('a', { href: '#/' }, 'Back to the runs.')));
  }
  root.dataset.ready = 'true';
}

/** The page a refused read shows: this server's reads need the admin token. */
function tokenForm(err) {
  const input = h('input', { type: 'password', name: 'token', autocomplete: 'off', required: true });
  const submit = (event) => {
    event.preventDefault();
    setToken(input.value.trim());
    connect();
    route();
  };
  return h('div', { class: 'page' },
    h('h1', {}, 'This server needs a token'),
    h('p', {}, 'Its reads are private (', h('code', {}, '--private-reads'), '). The admin token is kept for this tab only.'),
    h('p', { class: 'muted' }, err.message),
    h('form', { class: 'token-form', onsubmit: submit },
      h('label', {}, 'Admin token ', input),
      h('button', { type: 'submit' }, 'Use this token')));
}

window.addEventListener('hashchange', route);
connect();
route();
