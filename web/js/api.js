// Reads from the server's JSON API (docs/protocol.md). Every function returns parsed JSON or
// throws an ApiError whose message says which URL failed and why.

import { authHeaders } from './token.js';

/** A failed request: the URL, the HTTP status (0 when the server was unreachable) and the message. */
export class ApiError extends Error {
  constructor(url, status, message) {
    super(`${url}: ${message}`);
    this.url = url;
    this.status = status;
  }
}

async function getJson(url) {
  let response;
  try {
    response = await fetch(url, { headers: { Accept: 'application/json', ...authHeaders() } });
  } catch (err) {
    throw new ApiError(url, 0, `server unreachable (${err.message})`);
  }
  if (!response.ok) {
    let message = `HTTP ${response.status}`;
    try {
      const body = await response.json();
      // The server's error envelope: {"error": "<code>", "detail": "<what is wrong>"}.
      const detail = body?.detail ?? body?.error;
      if (detail) message += ` ${detail}`;
    } catch {
      // Not JSON: the status line says enough.
    }
    throw new ApiError(url, response.status, message);
  }
  return response.json();
}

const enc = encodeURIComponent;

/** Every run's summary. */
export async function listRuns() {
  return (await getJson('/api/runs')).runs ?? [];
}

/** One run's summary. */
export function getRun(id) {
  return getJson(`/api/runs/${enc(id)}`);
}

/** A run's learning-curve metrics, one entry per iteration, oldest first. */
export async function getMetrics(id) {
  const metrics = (await getJson(`/api/runs/${enc(id)}/metrics`)).metrics ?? [];
  return metrics.slice().sort((a, b) => a.iteration - b.iteration);
}

/** Every version of a run measured per purpose over all of its episodes, oldest first. */
export async function getVersions(id) {
  return (await getJson(`/api/runs/${enc(id)}/versions`)).versions ?? [];
}

/** A run's deployment events (trials, promotions, retirements, pins, rollbacks), oldest first. */
export async function getDeploymentEvents(id) {
  return (await getJson(`/api/runs/${enc(id)}/deployment/events`)).events ?? [];
}

/** A run's policy versions, newest first. */
export async function getPolicies(id) {
  const policies = (await getJson(`/api/runs/${enc(id)}/policies`)).policies ?? [];
  return policies.slice().sort((a, b) => b.version - a.version);
}

/** A page of a run's stored episodes, newest first; `before` is an episode index. */
export async function getEpisodes(id, { limit = 20, before = null } = {}) {
  const params = new URLSearchParams({ limit: String(limit) });
  if (before != null) params.set('before', String(before));
  return (await getJson(`/api/runs/${enc(id)}/episodes?${params}`)).episodes ?? [];
}

/** One stored episode with its states, actions, costs and (for simulated runs) its world trace. */
export function getEpisode(runId, episodeId) {
  return getJson(`/api/runs/${enc(runId)}/episodes/${enc(episodeId)}`);
}
