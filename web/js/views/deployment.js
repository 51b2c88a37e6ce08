// A run's deployment on its page: what the robots run (champion, challenger, pin, each agent),
// the champion's and the baseline's series for the learning curves, and the deployment events.

import { h, replace } from '../dom.js';
import { ago, int, num, percent, time } from '../format.js';

/** The 95 % normal quantile of the baseline band. */
const Z95 = 1.959964;

/** What an agent runs: its streamed or assigned version (the baseline has none), with its
 * assigned role when it asked for one. */
function agentRuns(a) {
  if (a.state === 'idle') return '–';
  const runs = a.purpose === 'baseline' ? 'baseline' : versionTag(a.version);
  return a.state === 'assigned' && a.role ? `${runs} (${a.role})` : runs;
}

/** The version deployed after each event: the pin, else the champion. */
function deployedAfter(events) {
  let champion = null;
  let pinned = null;
  return events.map((e) => {
    if (e.kind === 'promote' || e.kind === 'rollback') champion = e.champion;
    if (e.kind === 'pin') pinned = e.version;
    if (e.kind === 'unpin') pinned = null;
    return { episodes: e.episodes, version: pinned ?? champion };
  });
}

/** The deployed version when the run had stored `episodes` episodes. */
function deployedAt(timeline, episodes) {
  let version = null;
  for (const t of timeline) {
    if (t.episodes > episodes) break;
    version = t.version;
  }
  return version;
}

/**
 * Per iteration, the deployed version's greedy measurement (over all of its evaluation
 * episodes): `{cost, success}` arrays aligned with `metrics`.
 */
export function championSeries(metrics, events, versions) {
  const timeline = deployedAfter(events);
  const byVersion = new Map(versions.filter((v) => v.version != null).map((v) => [v.version, v.evaluate]));
  const at = metrics.map((m) => byVersion.get(deployedAt(timeline, m.episodes)) ?? null);
  return {
    cost: at.map((e) => e?.mean_cost_per_cycle ?? null),
    success: at.map((e) => e?.success_rate ?? null),
  };
}

/** The baseline episodes' measurement (stored without a version), or null without any. */
function baselineStats(versions) {
  const b = versions.find((v) => v.version == null)?.baseline;
  return b && b.episodes > 0 ? b : null;
}

/**
 * The baseline as bands over `n` points: mean cost per cycle and success rate with 95 %
 * intervals (normal, from the episodes' standard deviation and the success proportion).
 */
export function baselineBands(versions, n) {
  const b = baselineStats(versions);
  const flat = (v) => Array(n).fill(v);
  const band = (mean, half) => (mean == null || half == null
    ? { mean: flat(null), low: flat(null), high: flat(null) }
    : { mean: flat(mean), low: flat(mean - half), high: flat(mean + half) });
  if (!b) return { cost: band(null, null), success: band(null, null) };
  const costHalf = b.cost_sd == null ? null : (Z95 * b.cost_sd) / Math.sqrt(b.episodes);
  const p = b.success_rate;
  const successHalf = p == null ? null : Z95 * Math.sqrt((p * (1 - p)) / b.reported);
  return { cost: band(b.mean_cost_per_cycle, costHalf), success: band(p, successHalf) };
}

/** The trialled versions' greedy cost per cycle, at their x positions (null elsewhere). */
export function trialMarks(measuredVersions, events) {
  const trialled = new Set(events.filter((e) => e.kind === 'trial').map((e) => e.version));
  return measuredVersions.map((v) => (trialled.has(v.version) ? v.evaluate.mean_cost_per_cycle : null));
}

function versionTag(v) {
  return v == null ? '–' : `v${v}`;
}

function comparisonText(vs) {
  if (!vs) return 'not measured yet';
  const cost = vs.cost_advantage;
  const costText = cost ? `, cost per cycle ${num(cost.estimate, 3)} lower (95 % ${num(cost.low, 3)} to ${num(cost.high, 3)})` : '';
  return `${vs.verdict}: success ${percent(vs.champion_success)} vs ${percent(vs.baseline_success)}${costText}; `
    + `${int(vs.champion_episodes)} and ${int(vs.baseline_episodes)} episodes`;
}

/** The deployment card: `{element, update(run, events)}`. */
export function deploymentSection() {
  const summary = h('dl', { class: 'stats', 'data-section': 'deployment' });
  const versus = h('span', { 'data-stat': 'vs-baseline' });
  const agents = h('div', {});
  const log = h('div', {});
  const element = h('section', { class: 'card' }, h('h2', {}, 'Deployment'), summary,
    h('p', {}, h('strong', {}, 'Champion against the quantised baseline: '), versus),
    h('h3', {}, 'Agents'), agents,
    h('details', {}, h('summary', {}, h('h2', {}, 'Deployment events')), h('div', { class: 'table-wrap' }, log)));
  const stat = (label, field, value) => h('div', { class: 'stat' }, h('dt', {}, label), h('dd', { 'data-stat': field }, value));

  function update(run, events) {
    const status = run.deployment;
    const d = status?.deployment;
    const serving = d?.config?.serving ?? 'champion';
    replace(summary,
      stat('Robots run', 'deployed', versionTag(run.deployed_version)),
      stat(serving === 'newest' ? 'Serving' : 'Challenger', 'challenger', serving === 'newest' ? 'newest version' : versionTag(d?.challenger)),
      stat('Pinned', 'pinned', versionTag(d?.pinned)));
    replace(versus, comparisonText(status?.champion_vs_baseline));
    const list = status?.agents ?? [];
    replace(agents, list.length === 0 ? h('p', { class: 'muted' }, 'No agent has said hello or asked for an assignment yet.')
      : h('table', { class: 'data', 'data-table': 'agents' },
        h('thead', {}, h('tr', {}, ['Agent', 'Slot', 'State', 'Runs', 'Purpose', 'Baseline', 'Last seen'].map((t) => h('th', {}, t)))),
        h('tbody', {}, list.map((a) => h('tr', { 'data-agent': a.agent, 'data-state': a.state },
          h('td', { class: 'mono' }, a.agent), h('td', { class: 'num' }, String(a.slot)),
          h('td', {}, a.state),
          h('td', { class: 'mono' }, agentRuns(a)),
          h('td', {}, a.purpose ?? '–'),
          h('td', {}, a.has_baseline == null ? '–' : (a.has_baseline ? 'yes' : 'no')),
          h('td', { title: a.last_seen ?? '' }, a.last_seen ? ago(a.last_seen) : '–'))))));
    replace(log, events.length === 0 ? h('p', { class: 'muted' }, 'No deployment events yet.')
      : h('table', { class: 'data', 'data-table': 'deployment-events' },
        h('thead', {}, h('tr', {}, ['#', 'Event', 'Version', 'Champion', 'By', 'Episodes', 'Time'].map((t) => h('th', {}, t)))),
        h('tbody', {}, events.map((e) => h('tr', { 'data-kind': e.kind },
          h('td', { class: 'num' }, String(e.seq)), h('td', {}, e.kind), h('td', { class: 'mono' }, versionTag(e.version)),
          h('td', { class: 'mono' }, versionTag(e.champion)), h('td', {}, e.actor), h('td', { class: 'num' }, int(e.episodes)),
          h('td', {}, time(e.time)))))));
  }
  return { element, update };
}
