// One stored episode: its trajectory in the world (robot, and ball for the ball tasks), or for
// the rotation task, where the robot turns on the spot, its heading error over time; and its
// cost per control cycle.

import { getEpisode, getRun } from '../api.js';
import { lineChart } from '../charts.js';
import { h, replace } from '../dom.js';
import { int, num } from '../format.js';
import { CYCLE_SECONDS, MARK_EVERY, traceMoves, trajectoryChart } from '../trajectory.js';

const BALL_TASKS = new Set(['dribble', 'pass']);
const DEG = 180 / Math.PI;

function timeAxis(n) {
  return Array.from({ length: n }, (_, i) => Number((i * CYCLE_SECONDS).toFixed(3)));
}

/** The heading error |θe| in degrees per state, for the rotation task (null for other tasks). */
function headingError(episode, task) {
  // The rotation task observes ⟨|θe|, sign(θe)·ω⟩: the first state component is the heading error.
  if (task !== 'rotate' || !Array.isArray(episode.states)) return null;
  return episode.states.map((s) => (Number.isFinite(s?.[0]) ? s[0] * DEG : null));
}

function stat(label, value) {
  return h('div', { class: 'stat' }, h('dt', {}, label), h('dd', {}, value));
}

/** Renders episode `episodeId` of run `id` into `root`. */
export async function render(root, { id, episodeId }) {
  const [run, episode] = await Promise.all([getRun(id), getEpisode(id, episodeId)]);
  const steps = episode.actions?.length ?? 0;
  const costs = episode.costs ?? [];
  const meanCost = costs.length ? costs.reduce((a, b) => a + b, 0) / costs.length : null;
  const charts = [];
  const body = [];

  const trace = Array.isArray(episode.trace) ? episode.trace : null;
  const withBall = BALL_TASKS.has(run.task);
  if (trace && traceMoves(trace)) {
    const chart = trajectoryChart({ trace, withBall });
    charts.push(chart);
    body.push(h('section', { class: 'card' }, chart.element,
      h('p', { class: 'muted small legend-note' },
        `Squares mark the robot and circles the ball every ${MARK_EVERY} cycles (${num(MARK_EVERY * CYCLE_SECONDS, 2)} s)`,
        withBall ? '; a circle outlined in black means the robot holds the ball.' : '.')));
  }
  const heading = headingError(episode, run.task);
  if (heading) {
    const chart = lineChart({
      name: 'heading-error', title: 'Heading error |θe| over time', xLabel: 'time (s)', yLabel: '|θe| (°)', zero: true,
      integerX: false, xFormat: (v) => num(v, 3), yFormat: (v) => num(v, 3), height: 280,
      series: [{ label: '|θe|', colour: '#3b5bdb' }],
    });
    chart.update(timeAxis(heading.length), [heading]);
    charts.push(chart);
    body.push(h('section', { class: 'card' }, chart.element));
  }
  if (!body.length) {
    body.push(h('p', { class: 'muted card' }, 'This episode has no world trace to draw (only simulated agents record one).'));
  }
  const costChart = lineChart({
    name: 'episode-cost', title: 'Cost per control cycle', xLabel: 'time (s)', yLabel: 'cost', zero: true,
    integerX: false, xFormat: (v) => num(v, 3), height: 200, series: [{ label: 'cost', colour: '#d9480f' }],
  });
  // Cost c_{j+1} is paid on the transition from s_j, so it belongs at the end of cycle j.
  costChart.update(timeAxis(costs.length + 1).slice(1), [costs]);
  charts.push(costChart);

  replace(root,
    h('p', { class: 'crumbs' }, h('a', { href: '#/' }, 'Runs'), ' / ', h('a', { href: `#/runs/${encodeURIComponent(id)}` }, run.name || id), ' / ',
      `episode #${episode.index}`),
    h('section', { class: 'page-head' }, h('div', {}, h('h1', {}, `Episode #${episode.index}`),
      h('p', { class: 'muted' }, `${run.task} · ${episode.policy_version == null ? 'initial policy' : `policy v${episode.policy_version}`}`))),
    h('dl', { class: 'stats' },
      stat('Steps', `${int(steps)} (${num(steps * CYCLE_SECONDS, 3)} s)`),
      stat('Mean cost', num(meanCost, 4)),
      stat('Summed cost', num(costs.reduce((a, b) => a + b, 0), 4)),
      stat('Success', episode.success == null ? '–' : (episode.success ? 'yes' : 'no')),
      stat('End', episode.terminal ? 'terminal state' : 'time limit')),
    body,
    h('section', { class: 'card' }, costChart.element));
  for (const chart of charts) chart.mount?.();
  return () => charts.forEach((c) => c.destroy());
}
