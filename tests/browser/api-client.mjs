// The server's HTTP API as the browser tests and the screenshot script use it: one method per
// endpoint, each failing with the URL, the status and the server's message.

import { randomUUID } from 'node:crypto';

/** Seconds per control cycle. */
const CYCLE = 0.033;

/** Polls `probe` until it returns something other than null/undefined/false, or fails after `ms`. */
export async function waitFor(what, ms, probe, every = 200) {
  const deadline = Date.now() + ms;
  let last;
  for (;;) {
    try {
      const value = await probe();
      if (value != null && value !== false) return value;
    } catch (err) {
      last = err;
    }
    if (Date.now() > deadline) {
      throw new Error(`timed out after ${ms} ms waiting for ${what}${last ? ` (last error: ${last.message})` : ''}`);
    }
    await new Promise((resolve) => setTimeout(resolve, every));
  }
}

/**
 * A rotation task spec small enough that one stored episode becomes an iteration in well under a
 * second: one episode per phase, one loop of five RProp epochs, a 2-4-4-1 network.
 */
export function tinySpec(rule) {
  return {
    name: 'rotate',
    state_bounds: [{ low: 0, high: Math.PI }, { low: -2 * Math.PI, high: 2 * Math.PI }],
    actions: [[0], [Math.PI / 2], [Math.PI]],
    network: { hidden: [4, 4], hidden_activation: 'tanh', output_activation: 'sigmoid', init_scale: 1 },
    gamma: 1,
    rule,
    loops: 1,
    epochs: 5,
    episodes_per_phase: 1,
    hints: [{ state: [0, 0], repeat: 5 }],
    exploration: { epsilon: 0.1 },
    fit_start: 'fresh',
    target_range: { low: 0.005, high: 0.995 },
    max_steps: 30,
  };
}

/** The rotation task's cost of a heading error (paper Eq. 9, C = 0.01, δ = 0.1 rad). */
function rotateCost(error) {
  const t = Math.tanh((Math.abs(error) * Math.atanh(Math.sqrt(0.95))) / 0.1);
  return 0.01 * t * t;
}

/**
 * A made-up but physically consistent rotation episode: the robot turns on the spot toward its
 * target at a speed that depends on `n`, so consecutive episodes have different costs.
 */
export function rotationEpisode(n, steps = 30) {
  let heading = 0;
  const target = 1.2 + 0.3 * (n % 5);
  const omega = [Math.PI / 2, Math.PI, Math.PI / 2][n % 3];
  const states = [];
  const actions = [];
  const costs = [];
  const trace = [];
  for (let j = 0; j <= steps; j++) {
    const error = target - heading;
    const turning = j > 0 && Math.abs(error) > 0.05 ? omega : 0;
    states.push([Math.abs(error), Math.sign(error || 1) * turning]);
    trace.push([0, 0, heading, 0, 0, 0]);
    if (j === steps) break;
    const action = Math.abs(error) > 0.05 ? (omega === Math.PI ? 2 : 1) : 0;
    actions.push(action);
    heading += Math.min(Math.abs(error), (action === 0 ? 0 : omega) * CYCLE) * Math.sign(error);
    costs.push(rotateCost(target - heading));
  }
  return {
    id: randomUUID(), states, actions, costs, terminal: false, policy_version: null,
    success: Math.abs(target - heading) < 0.1, trace,
  };
}

/** The server's API, with the admin token for creating runs. */
export class Api {
  constructor(base, adminToken) {
    this.base = base.replace(/\/$/, '');
    this.adminToken = adminToken;
  }

  /** `token` defaults to the admin token, which reads need when the server's reads are private. */
  async request(method, url, { token = this.adminToken, body } = {}) {
    const headers = { Accept: 'application/json' };
    if (token) headers.Authorization = `Bearer ${token}`;
    if (body !== undefined) headers['Content-Type'] = 'application/json';
    const response = await fetch(`${this.base}${url}`, {
      method, headers, body: body === undefined ? undefined : JSON.stringify(body), signal: AbortSignal.timeout(15_000),
    });
    const text = await response.text();
    if (!response.ok) throw new Error(`${method} ${url}: HTTP ${response.status}: ${text.slice(0, 500)}`);
    try {
      return text ? JSON.parse(text) : null;
    } catch {
      throw new Error(`${method} ${url}: the answer is not JSON: ${text.slice(0, 200)}`);
    }
  }

  /** Creates a run from a full spec; returns `{id, agent_token, run}`. */
  async createRun(name, spec, seed = 1, deployment = undefined) {
    const created = await this.request('POST', '/api/runs', { token: this.adminToken, body: { name, spec, seed, deployment } });
    if (!created?.id || !created?.agent_token) throw new Error(`POST /api/runs: no id or agent_token in ${JSON.stringify(created)}`);
    return created;
  }

  /**
   * Stores synthetic rotation episode number `n` with the run's agent token, as collected with
   * `policyVersion` (the server measures each version's cost from the episodes it produced).
   */
  uploadEpisode(created, n, policyVersion = null) {
    const episode = { ...rotationEpisode(n), policy_version: policyVersion };
    return this.request('POST', `/api/runs/${created.id}/episodes`, {
      token: created.agent_token, body: { episodes: [episode] },
    });
  }

  /**
   * Stores rotation episode `n` run for `purpose` by `policyVersion`; `cost` (optional) makes
   * every cycle cost that much, `success` (optional) overrides the reported success.
   */
  uploadPurposeEpisode(created, n, { policyVersion = null, purpose, cost, success }) {
    const episode = { ...rotationEpisode(n), policy_version: policyVersion, purpose };
    if (cost != null) episode.costs = episode.costs.map(() => cost);
    if (success != null) episode.success = success;
    return this.request('POST', `/api/runs/${created.id}/episodes`, {
      token: created.agent_token, body: { episodes: [episode] },
    });
  }

  async deploymentEvents(id) {
    return (await this.request('GET', `/api/runs/${id}/deployment/events`)).events;
  }

  async runs() {
    return (await this.request('GET', '/api/runs')).runs;
  }

  run(id) {
    return this.request('GET', `/api/runs/${id}`);
  }

  async metrics(id) {
    const metrics = (await this.request('GET', `/api/runs/${id}/metrics`)).metrics;
    return metrics.slice().sort((a, b) => a.iteration - b.iteration);
  }

  async versions(id) {
    return (await this.request('GET', `/api/runs/${id}/versions`)).versions;
  }

  async policies(id) {
    const policies = (await this.request('GET', `/api/runs/${id}/policies`)).policies;
    return policies.slice().sort((a, b) => b.version - a.version);
  }

  async episodes(id, limit = 15) {
    return (await this.request('GET', `/api/runs/${id}/episodes?limit=${limit}`)).episodes;
  }

  episode(runId, episodeId) {
    return this.request('GET', `/api/runs/${runId}/episodes/${episodeId}`);
  }
}
