// The runs overview: every run with its task, rule, counts, newest policy, trainer state and a
// sparkline of its learning curve; counts and curves move live.

import { getMetrics, listRuns } from '../api.js';
import { sparkline } from '../charts.js';
import { h, replace, ruleBadge, trainerBadge } from '../dom.js';
import { ago, int, num, ruleColour, ruleLabel, time } from '../format.js';
import { on } from '../live.js';

function policyCell(run) {
  if (run.policy_version == null) return h('span', { class: 'muted' }, 'none yet');
  const best = run.best_version != null && run.best_version !== run.policy_version
    ? h('span', { class: 'muted small' }, ` (best v${run.best_version})`) : null;
  return h('span', {}, h('span', { class: 'mono' }, `v${run.policy_version}`), best);
}

function lastCost(metrics) {
  for (let i = metrics.length - 1; i >= 0; i--) {
    if (metrics[i].mean_cost_per_cycle != null) return metrics[i].mean_cost_per_cycle;
  }
  return null;
}

/** One table row per run; `row.update(run)` and `row.metric(m)` apply live events. */
function runRow(run, metrics, selected, onSelect) {
  const colour = ruleColour(run.rule);
  const spark = sparkline({
    name: 'sparkline',
    label: 'mean cost per cycle',
    colour,
    x: metrics.map((m) => m.iteration),
    values: metrics.map((m) => m.mean_cost_per_cycle ?? null),
  });
  const cells = {
    episodes: h('td', { class: 'num', 'data-field': 'episodes', 'data-label': 'Episodes' }),
    transitions: h('td', { class: 'num', 'data-field': 'transitions', 'data-label': 'Transitions' }),
    iterations: h('td', { class: 'num', 'data-field': 'iterations', 'data-label': 'Iterations' }),
    policy: h('td', { 'data-field': 'policy', 'data-label': 'Policy' }),
    trainer: h('td', { 'data-field': 'trainer', 'data-label': 'Trainer' }),
    cost: h('td', { class: 'num', 'data-field': 'cost', 'data-label': 'Cost / cycle' }),
  };
  const checkbox = h('input', {
    type: 'checkbox', 'aria-label': `select ${run.name} for comparison`, checked: selected.has(run.id),
    onchange: (e) => onSelect(run.id, e.target.checked),
  });
  const tr = h('tr', { 'data-run-id': run.id },
    h('td', { class: 'select' }, checkbox),
    h('td', { class: 'name', 'data-label': 'Run' },
      h('a', { href: `#/runs/${encodeURIComponent(run.id)}` }, run.name || run.id),
      h('div', { class: 'muted small', title: time(run.created_at) }, `created ${ago(run.created_at)}`)),
    h('td', { 'data-field': 'task', 'data-label': 'Task' }, run.task),
    h('td', { 'data-label': 'Rule' }, ruleBadge(run.rule, ruleLabel(run.rule), colour)),
    cells.episodes, cells.transitions, cells.iterations, cells.policy, cells.trainer,
    h('td', { class: 'spark-cell', 'data-label': 'Learning curve' }, spark.element),
    cells.cost,
  );
  const state = { metrics: metrics.slice() };
  const update = (r) => {
    replace(cells.episodes, int(r.episodes));
    replace(cells.transitions, int(r.transitions));
    replace(cells.iterations, int(r.iterations));
    replace(cells.policy, policyCell(r));
    replace(cells.trainer, trainerBadge(r.trainer));
  };
  const showCost = () => replace(cells.cost, num(lastCost(state.metrics), 3));
  update(run);
  showCost();
  return {
    element: tr,
    update,
    metric(m) {
      const at = state.metrics.findIndex((x) => x.iteration === m.iteration);
      if (at >= 0) state.metrics[at] = m;
      else state.metrics.push(m);
      state.metrics.sort((a, b) => a.iteration - b.iteration);
      spark.set(m.iteration, m.mean_cost_per_cycle ?? null);
      showCost();
    },
  };
}

/** Renders the overview into `root`; returns the function that stops its live updates. */
export async function render(root) {
  const selected = new Set();
  const compareLink = h('a', { class: 'button', href: '#/compare', 'aria-disabled': 'true' }, 'Compare selected');
  const onSelect = (id, checked) => {
    if (checked) selected.add(id);
    else selected.delete(id);
    compareLink.href = `#/compare?runs=${[...selected].map(encodeURIComponent).join(',')}`;
    compareLink.setAttribute('aria-disabled', selected.size < 1 ? 'true' : 'false');
  };
  const tbody = h('tbody', {});
  const empty = h('p', { class: 'empty' }, 'No runs yet. Create one with ', h('code', {}, 'POST /api/runs'), ' (see docs/protocol.md).');
  const count = h('span', { class: 'muted' });
  replace(root,
    h('section', { class: 'page-head' },
      h('div', {}, h('h1', {}, 'Runs'), h('p', { class: 'muted' }, 'Every learning experiment on this server. ', count)),
      compareLink),
    h('div', { class: 'table-wrap' },
      h('table', { class: 'runs', 'data-table': 'runs' },
        h('thead', {}, h('tr', {},
          h('th', { class: 'select' }, h('span', { class: 'visually-hidden' }, 'Select')),
          h('th', {}, 'Run'), h('th', {}, 'Task'), h('th', {}, 'Rule'),
          h('th', { class: 'num' }, 'Episodes'), h('th', { class: 'num' }, 'Transitions'),
          h('th', { class: 'num' }, 'Iterations'), h('th', {}, 'Policy'), h('th', {}, 'Trainer'),
          h('th', {}, 'Learning curve'), h('th', { class: 'num', title: 'mean cost per cycle of the latest iteration' }, 'Cost / cycle'))),
        tbody)),
    empty);

  const rows = new Map();
  const addRow = async (run, { top = false } = {}) => {
    if (rows.has(run.id)) return;
    rows.set(run.id, null);
    let metrics = [];
    try {
      metrics = await getMetrics(run.id);
    } catch (err) {
      console.warn(err);
    }
    const row = runRow(run, metrics, selected, onSelect);
    rows.set(run.id, row);
    if (top) tbody.prepend(row.element);
    else tbody.append(row.element);
    empty.hidden = true;
    count.textContent = `${rows.size} run${rows.size === 1 ? '' : 's'}.`;
  };

  const load = async () => {
    const runs = await listRuns();
    runs.sort((a, b) => String(b.created_at).localeCompare(String(a.created_at)));
    for (const run of runs) {
      if (rows.get(run.id)) rows.get(run.id).update(run);
      else await addRow(run);
    }
    empty.hidden = rows.size > 0;
    root.querySelector('.runs').dataset.loaded = 'true';
  };
  await load();

  const stops = [
    on('run', (run) => {
      if (rows.get(run.id)) rows.get(run.id).update(run);
      else addRow(run, { top: true });
    }),
    on('metric', ({ run_id: runId, metric }) => rows.get(runId)?.metric(metric)),
    on('open', () => load().catch((err) => console.warn(err))),
  ];
  return () => stops.forEach((stop) => stop());
}
