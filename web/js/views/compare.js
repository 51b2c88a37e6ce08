// Compare: the learning curves of several runs on one chart (the dashboard's version of the
// paper's Fig. 7), each run on its own or, for runs sharing task and rule, as mean and spread.

import { getMetrics, listRuns } from '../api.js';
import { lineChart } from '../charts.js';
import { h, replace, ruleBadge } from '../dom.js';
import { int, num, paletteColour, percent, ruleColour, ruleLabel } from '../format.js';
import { on } from '../live.js';

const MEASURES = {
  mean_cost_per_cycle: { label: 'mean cost per cycle', axis: 'mean cost per cycle', format: (v) => num(v, 3) },
  success_rate: { label: 'success rate', axis: 'success (%)', format: (v) => num(v * 100, 3) },
};

/** Parses `runs=a,b&group=1&measure=...` from the hash's query. */
function parseQuery(query) {
  const params = new URLSearchParams(query ?? '');
  const ids = (params.get('runs') ?? '').split(',').map((s) => s.trim()).filter(Boolean);
  const measure = MEASURES[params.get('measure')] ? params.get('measure') : 'mean_cost_per_cycle';
  return { ids: [...new Set(ids)], group: params.get('group') === '1', measure };
}

function hashFor({ ids, group, measure }) {
  const params = new URLSearchParams();
  if (ids.length) params.set('runs', ids.join(','));
  if (group) params.set('group', '1');
  if (measure !== 'mean_cost_per_cycle') params.set('measure', measure);
  const q = params.toString().replace(/%2C/g, ',');
  return `#/compare${q ? `?${q}` : ''}`;
}

/** The union of iterations of all curves, ascending. */
function iterations(curves) {
  return [...new Set(curves.flatMap((c) => c.metrics.map((m) => m.iteration)))].sort((a, b) => a - b);
}

function valuesAt(x, metrics, key) {
  const byIteration = new Map(metrics.map((m) => [m.iteration, m[key]]));
  return x.map((i) => (byIteration.get(i) == null ? null : Number(byIteration.get(i))));
}

/** Mean, min and max per iteration over the runs that have a value there. */
export function aggregate(x, columns) {
  const mean = [];
  const low = [];
  const high = [];
  x.forEach((_, i) => {
    const v = columns.map((c) => c[i]).filter((value) => value != null);
    mean.push(v.length ? v.reduce((a, b) => a + b, 0) / v.length : null);
    low.push(v.length ? Math.min(...v) : null);
    high.push(v.length ? Math.max(...v) : null);
  });
  return { mean, low, high };
}

/** The first iteration whose success rate is at least `level`, or null. */
function firstSuccess(metrics, level = 0.95) {
  return metrics.find((m) => m.success_rate != null && m.success_rate >= level)?.iteration ?? null;
}

function summaryTable(curves) {
  return h('table', { class: 'data', 'data-table': 'compare-summary' },
    h('thead', {}, h('tr', {}, h('th', {}, 'Run'), h('th', {}, 'Task'), h('th', {}, 'Rule'), h('th', { class: 'num' }, 'Iterations'),
      h('th', { class: 'num' }, 'Latest cost / cycle'), h('th', { class: 'num' }, 'Best cost / cycle'), h('th', { class: 'num' }, 'Best success'),
      h('th', { class: 'num', title: 'first iteration with a success rate of at least 95 %' }, 'First ≥ 95 %'))),
    h('tbody', {}, curves.map(({ run, metrics, shown: colour }) => {
      const costs = metrics.map((m) => m.mean_cost_per_cycle).filter((v) => v != null);
      const successes = metrics.map((m) => m.success_rate).filter((v) => v != null);
      return h('tr', { 'data-run-id': run.id },
        h('td', {}, h('span', { class: 'swatch', style: `--c:${colour}` }), h('a', { href: `#/runs/${encodeURIComponent(run.id)}` }, run.name || run.id)),
        h('td', {}, run.task), h('td', {}, ruleBadge(run.rule, ruleLabel(run.rule), ruleColour(run.rule))),
        h('td', { class: 'num' }, int(metrics.length)),
        h('td', { class: 'num' }, num(costs[costs.length - 1], 4)),
        h('td', { class: 'num' }, num(costs.length ? Math.min(...costs) : null, 4)),
        h('td', { class: 'num' }, percent(successes.length ? Math.max(...successes) : null)),
        h('td', { class: 'num' }, int(firstSuccess(metrics))));
    })));
}

/** Colours: a rule's own colour for its first run, palette colours for further runs of that rule. */
function assignColours(runs) {
  const seen = new Map();
  let extra = 2;
  return runs.map((run) => {
    const n = seen.get(run.rule) ?? 0;
    seen.set(run.rule, n + 1);
    return n === 0 ? ruleColour(run.rule) : paletteColour(extra++);
  });
}

/** Renders the compare view into `root`; returns the function that stops its live updates. */
export async function render(root, { query }) {
  const options = parseQuery(query);
  const runs = await listRuns();
  runs.sort((a, b) => String(a.task).localeCompare(String(b.task)) || String(a.rule).localeCompare(String(b.rule))
    || String(a.created_at).localeCompare(String(b.created_at)));
  const known = new Map(runs.map((r) => [r.id, r]));
  const chosen = options.ids.filter((id) => known.has(id));
  const missing = options.ids.filter((id) => !known.has(id));

  const go = (change) => {
    location.hash = hashFor({ ...options, ids: chosen, ...change });
  };
  const picker = h('fieldset', { class: 'picker' }, h('legend', {}, 'Runs'),
    runs.length ? runs.map((run) => h('label', { class: 'pick' },
      h('input', {
        type: 'checkbox', value: run.id, checked: chosen.includes(run.id),
        onchange: (e) => go({ ids: e.target.checked ? [...chosen, run.id] : chosen.filter((id) => id !== run.id) }),
      }),
      h('span', { class: 'swatch', style: `--c:${ruleColour(run.rule)}` }),
      h('span', {}, run.name || run.id), h('span', { class: 'muted small' }, ` ${run.task} · ${ruleLabel(run.rule)} · ${int(run.iterations)} it.`)))
      : h('p', { class: 'muted' }, 'No runs on this server yet.'));
  // One-click comparisons: for each task with runs of both rules, all its runs as mean and spread.
  const tasks = [...new Set(runs.map((r) => r.task))].filter((task) => new Set(runs.filter((r) => r.task === task).map((r) => r.rule)).size > 1);
  const presets = tasks.length ? h('div', { class: 'presets' }, tasks.map((task) => h('a', {
    class: 'button secondary small', 'data-preset': task,
    href: hashFor({ ids: runs.filter((r) => r.task === task).map((r) => r.id), group: true, measure: options.measure }),
  }, `${task}: Q-Batch vs Q-learning`))) : null;
  const controls = h('div', { class: 'controls' }, presets,
    h('label', {}, 'Measure ', h('select', { onchange: (e) => go({ measure: e.target.value }) },
      Object.entries(MEASURES).map(([key, m]) => h('option', { value: key, selected: key === options.measure }, m.label)))),
    h('label', { class: 'toggle' }, h('input', { type: 'checkbox', checked: options.group, onchange: (e) => go({ group: e.target.checked }) }),
      ' Mean and spread (min to max) of runs sharing task and rule'));

  const chartHolder = h('section', { class: 'card' });
  const summaryHolder = h('section', { class: 'card' });
  replace(root,
    h('section', { class: 'page-head' }, h('div', {}, h('h1', {}, 'Compare'),
      h('p', { class: 'muted' }, 'Learning curves of several runs on one chart, e.g. Q-Batch against Q-learning on the same task (the paper’s Fig. 7).'))),
    missing.length ? h('p', { class: 'error' }, `Unknown run${missing.length > 1 ? 's' : ''}: ${missing.join(', ')}`) : null,
    h('div', { class: 'compare-layout' }, h('aside', { class: 'card' }, controls, picker), h('div', { class: 'compare-main' }, chartHolder, summaryHolder)));

  const curves = await Promise.all(chosen.map(async (id, i) => ({ run: known.get(id), metrics: await getMetrics(id), colour: null, i })));
  assignColours(curves.map((c) => c.run)).forEach((colour, i) => { curves[i].colour = colour; });
  const measure = MEASURES[options.measure];
  let chart = null;

  const draw = () => {
    chart?.destroy();
    if (!curves.length) {
      replace(chartHolder, h('p', { class: 'empty' }, 'Choose runs on the left to draw their curves.'));
      replace(summaryHolder);
      summaryHolder.hidden = true;
      return;
    }
    const x = iterations(curves);
    let series;
    let values;
    if (options.group) {
      const groups = new Map();
      for (const c of curves) {
        const key = `${c.run.task}|${c.run.rule}`;
        if (!groups.has(key)) groups.set(key, []);
        groups.get(key).push(c);
      }
      const entries = [...groups.values()];
      const colours = assignColours(entries.map((g) => g[0].run));
      // Summary rows take the colour of their group's curve.
      entries.forEach((g, i) => g.forEach((c) => { c.shown = colours[i]; }));
      series = entries.map((g, i) => ({
        label: `${g[0].run.task} · ${ruleLabel(g[0].run.rule)} (${g.length === 1 ? '1 run' : `mean of ${g.length} runs`})`,
        colour: colours[i], band: g.length > 1, runIds: g.map((c) => c.run.id),
      }));
      values = entries.map((g, i) => {
        const columns = g.map((c) => valuesAt(x, c.metrics, options.measure));
        return series[i].band ? aggregate(x, columns) : columns[0];
      });
    } else {
      curves.forEach((c) => { c.shown = c.colour; });
      series = curves.map((c) => ({ label: `${c.run.name || c.run.id} (${ruleLabel(c.run.rule)})`, colour: c.colour, runIds: [c.run.id] }));
      values = curves.map((c) => valuesAt(x, c.metrics, options.measure));
    }
    chart = lineChart({
      name: 'compare', title: `Compared: ${measure.label} per iteration`, xLabel: 'iteration', yLabel: measure.axis,
      zero: true, height: 360, yFormat: measure.format, series,
    });
    chart.element.dataset.runIds = JSON.stringify(series.map((s) => s.runIds));
    replace(chartHolder, chart.element);
    chart.update(x, values);
    summaryHolder.hidden = false;
    replace(summaryHolder, h('h2', {}, 'Summary'), h('div', { class: 'table-wrap' }, summaryTable(curves)));
  };
  draw();

  const stops = [
    on('metric', ({ run_id: runId, metric }) => {
      const c = curves.find((curve) => curve.run.id === runId);
      if (!c) return;
      const at = c.metrics.findIndex((m) => m.iteration === metric.iteration);
      if (at >= 0) c.metrics[at] = metric;
      else c.metrics.push(metric);
      c.metrics.sort((a, b) => a.iteration - b.iteration);
      draw();
    }),
    on('run', (run) => {
      const c = curves.find((curve) => curve.run.id === run.id);
      if (c) c.run = run;
    }),
  ];
  return () => {
    stops.forEach((stop) => stop());
    chart?.destroy();
  };
}
