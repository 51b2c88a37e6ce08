// A run's page: its learning curve (mean cost per cycle per iteration, the paper's Fig. 7
// measure) with the deployed champion's and the quantised baseline's, the per-version curve with the
// trials, the deployment, the further training series, its policy versions, its spec and its
// recent episodes.

import { getDeploymentEvents, getEpisodes, getMetrics, getPolicies, getRun, getVersions } from '../api.js';
import { lineChart } from '../charts.js';
import { h, replace, ruleBadge, trainerBadge } from '../dom.js';
import { int, num, percent, ruleColour, ruleLabel, seconds, shortHash, time } from '../format.js';
import { on } from '../live.js';
import { baselineBands, championSeries, deploymentSection, trialMarks } from './deployment.js';
import { specSection } from './spec.js';

const EPISODES_PAGE = 15;
/** Policy versions listed before the "show all" switch. */
const POLICIES_SHOWN = 8;
/** Why a version is the best, in the words of docs/deployment.md ("The best version"). */
const BEST_BASIS = { measured: 'measured best', champion: 'the champion', newest: 'newest, nothing measured' };

function stat(label, field) {
  const value = h('dd', { 'data-stat': field }, '–');
  return { element: h('div', { class: 'stat' }, h('dt', {}, label), value), value };
}

/** The deployed champion's greedy measurement, and the quantised baseline's band, on the iteration charts. */
const CHAMPION = { label: 'champion (greedy)', colour: '#1971c2', width: 2.5 };
const BASELINE = { label: 'quantised baseline', colour: '#868e96', dash: [3, 3], band: true };

function metricCharts(colour) {
  return {
    cost: lineChart({
      name: 'learning-curve', title: 'Learning curve: mean cost per cycle of the collected episodes, the deployed champion and the quantised baseline',
      xLabel: 'iteration', yLabel: 'mean cost per cycle', zero: true, height: 300,
      series: [{ label: 'mean cost per cycle', colour }, CHAMPION, BASELINE],
    }),
    versions: lineChart({
      name: 'version-curve', title: 'Per version: mean cost per cycle over all of its episodes, trials marked',
      xLabel: 'policy version', yLabel: 'mean cost per cycle', zero: true, height: 240,
      series: [{ label: 'greedy (evaluate)', colour: '#1971c2' }, { label: 'exploring', colour, dash: [6, 4] },
        { label: 'trialled', colour: '#e8590c', pointsOnly: true }],
    }),
    success: lineChart({
      name: 'success-rate', title: 'Success rate', xLabel: 'iteration', yLabel: 'success (%)', zero: true,
      yFormat: (v) => `${num(v * 100, 3)}`, height: 200,
      series: [{ label: 'success rate', colour: '#2f9e44' }, CHAMPION, BASELINE],
    }),
    episodes: lineChart({
      name: 'episodes', title: 'Episodes trained on', xLabel: 'iteration', yLabel: 'episodes', zero: true,
      yFormat: int, height: 200, series: [{ label: 'episodes', colour: '#6e7781' }],
    }),
    transitions: lineChart({
      name: 'transitions', title: 'Transitions trained on', xLabel: 'iteration', yLabel: 'transitions', zero: true,
      yFormat: int, height: 200, series: [{ label: 'transitions', colour: '#6e7781' }],
    }),
    loss: lineChart({
      name: 'fit-loss', title: 'Fit loss (last loop, mean squared error)', xLabel: 'iteration', yLabel: 'loss', log: true,
      height: 200, series: [{ label: 'fit loss', colour: '#9c36b5' }],
    }),
    fitTime: lineChart({
      name: 'fit-time', title: 'Fit time per phase', xLabel: 'iteration', yLabel: 'time (s)', zero: true,
      height: 200, series: [{ label: 'fit time', colour: '#0c8599' }],
    }),
  };
}

/** The per-version curve: one point per published version with episodes of either purpose. */
function drawVersions(chart, versions, events) {
  const measured = versions.filter((v) => v.version != null && (v.evaluate.episodes > 0 || v.explore.episodes > 0));
  chart.update(measured.map((v) => v.version),
    [measured.map((v) => v.evaluate.mean_cost_per_cycle), measured.map((v) => v.explore.mean_cost_per_cycle),
      trialMarks(measured, events)]);
}

function drawMetrics(charts, { metrics, versions, events }) {
  const x = metrics.map((m) => m.iteration);
  const col = (key) => metrics.map((m) => (m[key] == null ? null : Number(m[key])));
  const champion = championSeries(metrics, events, versions);
  const baseline = baselineBands(versions, metrics.length);
  charts.cost.update(x, [col('mean_cost_per_cycle'), champion.cost, baseline.cost]);
  charts.success.update(x, [col('success_rate'), champion.success, baseline.success]);
  charts.episodes.update(x, [col('episodes')]);
  charts.transitions.update(x, [col('transitions')]);
  charts.loss.update(x, [col('fit_loss')]);
  charts.fitTime.update(x, [col('fit_seconds')]);
}

function metricsTable(metrics) {
  return h('table', { class: 'data', 'data-table': 'metrics' },
    h('thead', {}, h('tr', {}, ['Iteration', 'Policy', 'Episodes', 'Transitions', 'Cost / cycle', 'Success', 'Fit loss', 'Fit time', 'Time']
      .map((t, i) => h('th', { class: i === 1 || i === 8 ? null : 'num' }, t)))),
    h('tbody', {}, metrics.slice().reverse().map((m) => h('tr', { class: m.diverged ? 'diverged' : null, title: m.diverged ? 'the fit diverged in this iteration' : null },
      h('td', { class: 'num' }, int(m.iteration), m.diverged ? h('span', { class: 'flag' }, ' diverged') : null),
      h('td', { class: 'mono' }, m.policy_version == null ? '–' : `v${m.policy_version}`),
      h('td', { class: 'num' }, int(m.episodes)),
      h('td', { class: 'num' }, int(m.transitions)),
      h('td', { class: 'num' }, num(m.mean_cost_per_cycle, 4)),
      h('td', { class: 'num' }, percent(m.success_rate)),
      h('td', { class: 'num' }, num(m.fit_loss, 3)),
      h('td', { class: 'num' }, seconds(m.fit_seconds)),
      h('td', {}, time(m.time))))));
}

function policiesTable(run, policies, expanded, onToggle) {
  if (!policies.length) return h('p', { class: 'muted' }, 'No policy yet: the first appears after the first learning phase.');
  const toggle = policies.length > POLICIES_SHOWN
    ? h('button', { type: 'button', class: 'button secondary', onclick: onToggle },
      expanded ? 'Show the newest only' : `Show all ${policies.length} versions`)
    : null;
  return h('div', { class: expanded ? 'table-wrap expanded' : 'table-wrap' }, h('table', { class: 'data', 'data-table': 'policies' },
    h('thead', {}, h('tr', {}, h('th', { class: 'num' }, 'Version'), h('th', {}, 'Content hash'), h('th', { class: 'num' }, 'Iteration'),
      h('th', { class: 'num', title: 'episodes collected with this version' }, 'Episodes'),
      h('th', { class: 'num', title: 'mean cost per cycle of the episodes collected with this version' }, 'Cost / cycle'), h('th', {}, 'Created'))),
    h('tbody', {}, policies.map((p, i) => h('tr', { 'data-version': p.version, class: i >= POLICIES_SHOWN ? 'more-row' : null },
      h('td', { class: 'num mono' }, `v${p.version}`,
        p.version === run.policy_version ? h('span', { class: 'tag' }, 'newest') : null,
        p.version === run.best_version ? h('span', { class: 'tag tag-best' }, 'best') : null),
      h('td', { class: 'mono', title: p.content_hash }, shortHash(p.content_hash)),
      h('td', { class: 'num' }, int(p.iteration)),
      h('td', { class: 'num' }, int(p.episodes)),
      h('td', { class: 'num' }, num(p.mean_cost_per_cycle, 4)),
      h('td', {}, time(p.created_at)))))), toggle);
}

function episodeRows(runId, episodes) {
  return episodes.map((e) => h('tr', { 'data-episode-id': e.id },
    h('td', { class: 'num' }, h('a', { href: `#/runs/${encodeURIComponent(runId)}/episodes/${encodeURIComponent(e.id)}` }, `#${e.index}`)),
    h('td', { class: 'num' }, int(e.steps)),
    h('td', { class: 'num' }, num(e.mean_cost, 4)),
    h('td', {}, e.success == null ? '–' : (e.success ? h('span', { class: 'ok' }, 'yes') : h('span', { class: 'bad' }, 'no'))),
    h('td', {}, e.terminal ? 'terminal' : 'time limit'),
    h('td', { class: 'mono' }, e.policy_version == null ? 'initial' : `v${e.policy_version}`),
    h('td', {}, time(e.created_at))));
}

/** Renders run `id` into `root`; returns the function that stops its live updates. */
export async function render(root, { id }) {
  const [run, metrics, policies, episodes, versions, events] = await Promise.all([
    getRun(id), getMetrics(id), getPolicies(id), getEpisodes(id, { limit: EPISODES_PAGE }), getVersions(id),
    getDeploymentEvents(id),
  ]);
  const colour = ruleColour(run.rule);
  const state = { run, metrics, policies, versions, events, oldestIndex: null, allPolicies: false };
  const deployment = deploymentSection();

  const title = h('h1', {});
  const badges = h('div', { class: 'badges' });
  const stats = {
    iterations: stat('Iterations', 'iterations'), episodes: stat('Episodes', 'episodes'),
    transitions: stat('Transitions', 'transitions'), policy: stat('Newest policy', 'policy'),
    best: stat('Best policy', 'best'), cost: stat('Latest cost / cycle', 'cost'),
  };
  const charts = metricCharts(colour);
  const metricsHolder = h('div', {});
  const policiesHolder = h('div', {});
  const episodesBody = h('tbody', {});
  const more = h('button', { type: 'button', class: 'button secondary' }, 'Older episodes');

  const showRun = () => {
    const r = state.run;
    replace(title, r.name || r.id);
    replace(badges, h('span', { class: 'task' }, r.task), ruleBadge(r.rule, ruleLabel(r.rule), colour), trainerBadge(r.trainer),
      r.trainer?.detail ? h('span', { class: 'muted small' }, r.trainer.detail) : null,
      r.seed != null ? h('span', { class: 'muted small' }, `seed ${r.seed}`) : null);
    replace(stats.iterations.value, int(r.iterations));
    replace(stats.episodes.value, int(r.episodes));
    replace(stats.transitions.value, int(r.transitions));
    replace(stats.policy.value, r.policy_version == null ? '–' : `v${r.policy_version}`);
    replace(stats.best.value, r.best == null ? '–' : `v${r.best.version}`,
      r.best == null ? null : h('span', { class: 'muted small' }, ` ${BEST_BASIS[r.best.basis] ?? r.best.basis}`));
    deployment.update(r, state.events);
  };
  const showMetrics = () => {
    drawMetrics(charts, state);
    const last = [...state.metrics].reverse().find((m) => m.mean_cost_per_cycle != null);
    replace(stats.cost.value, num(last?.mean_cost_per_cycle, 3));
    replace(metricsHolder, state.metrics.length ? metricsTable(state.metrics) : h('p', { class: 'muted' }, 'No iterations yet.'));
  };
  const showPolicies = () => replace(policiesHolder, policiesTable(state.run, state.policies, state.allPolicies, () => {
    state.allPolicies = !state.allPolicies;
    showPolicies();
  }));
  const showEpisodes = (page, { append }) => {
    if (!append) episodesBody.replaceChildren();
    episodesBody.append(...episodeRows(id, page));
    if (page.length) state.oldestIndex = Math.min(...page.map((e) => e.index), state.oldestIndex ?? Infinity);
    more.hidden = page.length < EPISODES_PAGE;
  };
  more.addEventListener('click', async () => {
    more.disabled = true;
    try {
      showEpisodes(await getEpisodes(id, { limit: EPISODES_PAGE, before: state.oldestIndex }), { append: true });
    } finally {
      more.disabled = false;
    }
  });

  replace(root,
    h('p', { class: 'crumbs' }, h('a', { href: '#/' }, 'Runs'), ' / ', h('span', { class: 'mono' }, id)),
    h('section', { class: 'page-head' }, h('div', {}, title, badges),
      h('a', { class: 'button secondary', href: `#/compare?runs=${encodeURIComponent(id)}` }, 'Compare with…')),
    h('dl', { class: 'stats' }, Object.values(stats).map((s) => s.element)),
    h('section', { class: 'card' }, charts.cost.element),
    deployment.element,
    h('section', { class: 'card' }, charts.versions.element),
    h('section', { class: 'grid' }, [charts.success, charts.episodes, charts.transitions, charts.loss, charts.fitTime]
      .map((c) => h('div', { class: 'card' }, c.element))),
    h('section', { class: 'card' }, h('h2', {}, 'Policy versions'), policiesHolder),
    h('section', { class: 'card' }, h('h2', {}, 'Recent episodes'),
      h('div', { class: 'table-wrap' }, h('table', { class: 'data', 'data-table': 'episodes' },
        h('thead', {}, h('tr', {}, h('th', { class: 'num' }, 'Episode'), h('th', { class: 'num' }, 'Steps'), h('th', { class: 'num' }, 'Mean cost'),
          h('th', {}, 'Success'), h('th', {}, 'End'), h('th', {}, 'Policy'), h('th', {}, 'Stored'))),
        episodesBody)), more),
    h('section', { class: 'card' }, h('details', {}, h('summary', {}, h('h2', {}, 'Every iteration')), h('div', { class: 'table-wrap' }, metricsHolder))),
    specSection(run.spec));
  showRun();
  showMetrics();
  showPolicies();
  showEpisodes(episodes, { append: false });
  drawVersions(charts.versions, versions, events);
  root.querySelector('[data-chart="learning-curve"]').dataset.runId = id;

  // Live: several events can arrive together; refetch episodes at most every second.
  let episodesTimer = null;
  const refreshEpisodes = () => {
    if (episodesTimer) return;
    episodesTimer = setTimeout(async () => {
      episodesTimer = null;
      try {
        const [page, latest, events] = await Promise.all([getEpisodes(id, { limit: EPISODES_PAGE }), getVersions(id),
          getDeploymentEvents(id)]);
        showEpisodes(page, { append: false });
        state.versions = latest;
        state.events = events;
        drawVersions(charts.versions, latest, events);
        showMetrics();
        deployment.update(state.run, events);
      } catch (err) {
        console.warn(err);
      }
    }, 1000);
  };
  const refreshPolicies = async () => {
    try {
      state.policies = await getPolicies(id);
      showPolicies();
    } catch (err) {
      console.warn(err);
    }
  };
  const stops = [
    on('run', (r) => {
      if (r.id !== id) return;
      const moreEpisodes = r.episodes !== state.run.episodes;
      state.run = r;
      showRun();
      showPolicies();
      if (moreEpisodes) refreshEpisodes();
    }),
    on('metric', ({ run_id: runId, metric }) => {
      if (runId !== id) return;
      const at = state.metrics.findIndex((m) => m.iteration === metric.iteration);
      if (at >= 0) state.metrics[at] = metric;
      else state.metrics.push(metric);
      state.metrics.sort((a, b) => a.iteration - b.iteration);
      showMetrics();
    }),
    on('policy', ({ run_id: runId }) => {
      if (runId === id) refreshPolicies();
    }),
    on('deployment', ({ run_id: runId }) => {
      if (runId === id) refreshEpisodes();
    }),
    on('open', async () => {
      try {
        [state.run, state.metrics] = await Promise.all([getRun(id), getMetrics(id)]);
        showRun();
        showMetrics();
        refreshPolicies();
        refreshEpisodes();
      } catch (err) {
        console.warn(err);
      }
    }),
  ];
  return () => {
    stops.forEach((stop) => stop());
    clearTimeout(episodesTimer);
    Object.values(charts).forEach((c) => c.destroy());
  };
}
