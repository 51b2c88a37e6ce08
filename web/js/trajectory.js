// The path of a stored episode in world coordinates, drawn like the paper's Figs. 9 and 12: the
// robot's path with a square every third of a second (10 control cycles of 33 ms), the ball's path
// with a circle at the same instants, outlined in black while the robot holds the ball.

import uPlot from '../vendor/uplot/uPlot.esm.js';
import { h } from './dom.js';
import { num } from './format.js';

/** Control cycle length in seconds. */
export const CYCLE_SECONDS = 0.033;
/** A mark every this many cycles (a third of a second). */
export const MARK_EVERY = 10;

const ROBOT = '#3b5bdb';
const BALL = '#f08c00';

/** True when the robot or the ball moves by more than a few centimetres in this trace. */
export function traceMoves(trace) {
  if (!Array.isArray(trace) || trace.length < 2) return false;
  const spread = (col) => {
    const v = trace.map((r) => r[col]).filter(Number.isFinite);
    return v.length ? Math.max(...v) - Math.min(...v) : 0;
  };
  return Math.max(spread(0), spread(1), spread(3), spread(4)) > 0.05;
}

/** The rows of the trace at every MARK_EVERY-th cycle, split by `keep(row)`. */
function marks(trace, xCol, yCol, keep = () => true) {
  const xs = [];
  const ys = [];
  for (let i = 0; i < trace.length; i += MARK_EVERY) {
    if (keep(trace[i])) {
      xs.push(trace[i][xCol]);
      ys.push(trace[i][yCol]);
    }
  }
  return [xs, ys];
}

/** uPlot path builder for marks of one shape: 'square' or 'circle', `size` CSS pixels across. */
function markPaths(shape, size) {
  return (u, seriesIdx) => {
    const [xs, ys] = u.data[seriesIdx];
    const path = new Path2D();
    const r = (size / 2) * uPlot.pxRatio;
    for (let i = 0; i < xs.length; i++) {
      if (!Number.isFinite(xs[i]) || !Number.isFinite(ys[i])) continue;
      const cx = u.valToPos(xs[i], 'x', true);
      const cy = u.valToPos(ys[i], 'y', true);
      if (shape === 'square') path.rect(cx - r, cy - r, 2 * r, 2 * r);
      else {
        path.moveTo(cx + r, cy);
        path.arc(cx, cy, r, 0, 2 * Math.PI);
      }
    }
    return { stroke: path, fill: path };
  };
}

/** Sets both axes to the same metres per pixel, around all drawn points. */
function equalAspect(u, bounds) {
  const { width, height } = u.bbox;
  if (!width || !height) return;
  const [x0, x1, y0, y1] = bounds;
  let sx = Math.max(x1 - x0, 1);
  let sy = Math.max(y1 - y0, 1);
  const perPixel = Math.max(sx / width, sy / height) * 1.12;
  sx = perPixel * width;
  sy = perPixel * height;
  const cx = (x0 + x1) / 2;
  const cy = (y0 + y1) / 2;
  u.batch(() => {
    u.setScale('x', { min: cx - sx / 2, max: cx + sx / 2 });
    u.setScale('y', { min: cy - sy / 2, max: cy + sy / 2 });
  });
}

/**
 * The trajectory figure of one episode. `trace` rows are
 * [robot_x, robot_y, robot_theta, ball_x, ball_y, engaged01]; `withBall` draws the ball too.
 */
export function trajectoryChart({ trace, withBall }) {
  const host = h('div', { class: 'chart-host trajectory-host' });
  const robotPath = [trace.map((r) => r[0]), trace.map((r) => r[1])];
  const robotMarks = marks(trace, 0, 1);
  const series = [
    {},
    { label: 'robot path', stroke: ROBOT, width: 2, paths: uPlot.paths.linear(), points: { show: false } },
    { label: `robot, every ${(MARK_EVERY * CYCLE_SECONDS).toFixed(2)} s`, stroke: '#fff', fill: ROBOT, width: 1, paths: markPaths('square', 9), points: { show: false } },
  ];
  const data = [null, robotPath, robotMarks];
  const plotted = {
    robot_path: robotPath,
    robot_marks: robotMarks,
  };
  if (withBall) {
    const ballPath = [trace.map((r) => r[3]), trace.map((r) => r[4])];
    const free = marks(trace, 3, 4, (r) => !(r[5] > 0.5));
    const held = marks(trace, 3, 4, (r) => r[5] > 0.5);
    series.push(
      { label: 'ball path', stroke: BALL, width: 1.5, dash: [6, 4], paths: uPlot.paths.linear(), points: { show: false } },
      { label: 'ball, free', stroke: BALL, fill: `${BALL}cc`, width: 1, paths: markPaths('circle', 9), points: { show: false } },
      { label: 'ball, held', stroke: '#000', fill: BALL, width: 2, paths: markPaths('circle', 9), points: { show: false } },
    );
    data.push(ballPath, free, held);
    Object.assign(plotted, { ball_path: ballPath, ball_free_marks: free, ball_held_marks: held });
  }
  const all = data.slice(1).flatMap((d) => d[0].map((x, i) => [x, d[1][i]])).filter((p) => p.every(Number.isFinite));
  const bounds = all.length
    ? [Math.min(...all.map((p) => p[0])), Math.max(...all.map((p) => p[0])), Math.min(...all.map((p) => p[1])), Math.max(...all.map((p) => p[1]))]
    : [-1, 1, -1, 1];
  const heightFor = (width) => Math.round(Math.min(620, Math.max(300, width * 0.7)));
  const figure = h('figure', { class: 'chart', 'data-chart': 'trajectory', 'data-plot': JSON.stringify(plotted), 'data-points': String(trace.length) },
    h('figcaption', {}, 'Trajectory in the world frame'), host);

  let plot = null;
  let observer = null;
  const mount = () => {
    const width = Math.max(260, Math.floor(host.clientWidth || 600));
    const axis = (label) => ({
      label, stroke: '#57606a', font: '12px system-ui, sans-serif', labelFont: '600 12px system-ui, sans-serif',
      grid: { stroke: '#eaeef2', width: 1 }, ticks: { stroke: '#d0d7de', width: 1, size: 4 },
      values: (_u, splits) => splits.map((v) => num(v, 3)),
    });
    plot = new uPlot({
      mode: 2,
      width,
      height: heightFor(width),
      series,
      scales: { x: { time: false, auto: false, min: bounds[0], max: bounds[1] }, y: { auto: false, min: bounds[2], max: bounds[3] } },
      axes: [axis('x (m)'), { ...axis('y (m)'), size: 56 }],
      legend: { live: false },
      cursor: { show: false, drag: { x: false, y: false } },
      hooks: { ready: [(u) => equalAspect(u, bounds)] },
    }, data, host);
    observer = new ResizeObserver(() => {
      const w = Math.max(260, Math.floor(host.clientWidth));
      if (w !== plot.width) {
        plot.setSize({ width: w, height: heightFor(w) });
        equalAspect(plot, bounds);
      }
    });
    observer.observe(host);
  };
  return {
    element: figure,
    /** Draws the chart; call once the figure is in the document, so it knows its width. */
    mount,
    destroy() {
      observer?.disconnect();
      plot?.destroy();
    },
  };
}
