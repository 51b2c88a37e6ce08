// Charts, drawn by uPlot. Every chart's figure carries the exact numbers it draws, as JSON in
// `data-plot` ({x, series: [{label, values}]}) and as a visually hidden table, so screen readers
// and the browser tests read what is on the canvas.

import uPlot from '../vendor/uplot/uPlot.esm.js';
import { h } from './dom.js';
import { num } from './format.js';

const AXIS = {
  stroke: '#57606a',
  font: '12px system-ui, sans-serif',
  labelFont: '600 12px system-ui, sans-serif',
  grid: { stroke: '#eaeef2', width: 1 },
  ticks: { stroke: '#d0d7de', width: 1, size: 4 },
};

/** Integer steps for an iteration axis. */
const INTEGER_INCRS = [1, 2, 5, 10, 20, 25, 50, 100, 200, 250, 500, 1000, 2000, 5000, 10000];

function padRange(_u, min, max) {
  if (min == null || max == null) return [0, 1];
  if (min === max) return [min - 1, max + 1];
  return [min, max];
}

function yRange(zero) {
  return (_u, min, max) => {
    if (min == null || max == null) return [0, 1];
    const low = zero ? Math.min(0, min) : min;
    if (low === max) return [low - Math.abs(low || 1) * 0.1, max + Math.abs(max || 1) * 0.1];
    const pad = (max - low) * 0.06;
    return [zero && low === 0 ? 0 : low - pad, max + pad];
  };
}

function plainAxis(label, extra = {}) {
  return { ...AXIS, label, labelSize: 18, ...extra };
}

function valuesFormatter(format) {
  return (_u, splits) => splits.map((v) => (v == null ? '' : format(v)));
}

/** Writes the numbers of a chart into its figure: the data-plot attribute and the hidden table. */
function exposeData(figure, table, xLabel, x, series) {
  figure.dataset.plot = JSON.stringify({
    x,
    series: series.map((s) => (s.low ? { label: s.label, values: s.values, low: s.low, high: s.high } : { label: s.label, values: s.values })),
  });
  figure.dataset.points = String(x.length);
  table.replaceChildren(
    h('caption', {}, figure.querySelector('figcaption')?.textContent ?? ''),
    h('thead', {}, h('tr', {}, h('th', { scope: 'col' }, xLabel), series.map((s) => h('th', { scope: 'col' }, s.label)))),
    h('tbody', {}, x.map((xv, i) => h('tr', {}, h('th', { scope: 'row' }, String(xv)),
      series.map((s) => h('td', {}, s.values[i] == null ? '' : String(s.values[i])))))),
  );
}

/** Keeps a uPlot chart as wide as its container. */
function fitWidth(plot, host, height) {
  const observer = new ResizeObserver(() => {
    const width = Math.max(200, Math.floor(host.clientWidth));
    if (width !== plot.width) plot.setSize({ width, height: typeof height === 'function' ? height(width) : height });
  });
  observer.observe(host);
  return observer;
}

/**
 * A line chart over a shared x axis.
 *
 * `options`: `name` (the figure's data-chart), `title`, `xLabel`, `yLabel` (with units),
 * `yFormat` (tick and legend format), `zero` (y axis from 0), `log` (log-scale y), `height`,
 * `series` ([{label, colour, dash?, width?, band?, pointsOnly?}]; `pointsOnly` draws marks without a
 * line). Returns
 * `{element, update(x, values[][]), destroy()}`; `values[i]` belongs to `series[i]`, and a
 * series with a band takes `{mean, low, high}` instead of an array.
 */
export function lineChart(options) {
  const {
    name, title, xLabel, yLabel, series, height = 260, zero = false, log = false,
    yFormat = (v) => num(v, 3), xFormat = (v) => String(v), integerX = true,
  } = options;
  const host = h('div', { class: 'chart-host' });
  // A table's height cannot be forced to 1px, so the hidden table sits in a hidden box.
  const table = h('table', { 'data-table': 'chart-data' });
  const figure = h('figure', { class: 'chart', 'data-chart': name }, h('figcaption', {}, title), host,
    h('div', { class: 'visually-hidden' }, table));

  let plot = null;
  let observer = null;
  let useLog = log;
  let builtShape = null;
  // Lowest and highest drawn value: set on every update, read by the y range.
  let extent = [null, null];
  const linearY = yRange(zero);

  function build(x, values) {
    const uSeries = [{ label: xLabel, value: (_u, v) => (v == null ? '–' : xFormat(v)) }];
    const data = [x];
    const bands = [];
    const many = x.length <= (integerX ? 120 : 40);
    series.forEach((s, i) => {
      const v = values[i];
      const line = {
        label: s.label,
        stroke: s.colour,
        width: s.width ?? 2,
        dash: s.dash,
        spanGaps: true,
        points: { show: many || s.pointsOnly, size: s.band ? 4 : 6, fill: '#fff', width: 1.5 },
        value: (_u, val) => (val == null ? '–' : yFormat(val)),
      };
      if (s.pointsOnly) {
        line.spanGaps = false;
        line.paths = () => null;
        line.points = { show: true, size: 9, stroke: s.colour, fill: s.colour, width: 1 };
      }
      if (s.band) {
        const base = uSeries.length;
        // The band's edges are series of their own; their legend rows are hidden (class u-band-edge).
        const edge = (which) => ({
          label: `${s.label} ${which}`, class: 'u-band-edge', stroke: 'transparent', width: 0, points: { show: false }, spanGaps: true,
          value: (_u, val) => (val == null ? '–' : yFormat(val)),
        });
        uSeries.push(line, edge('max'), edge('min'));
        data.push(v.mean, v.high, v.low);
        bands.push({ series: [base + 1, base + 2], fill: `${s.colour}26` });
      } else {
        uSeries.push(line);
        data.push(v);
      }
    });
    // The y range covers every drawn value, band edges included.
    const drawn = data.slice(1).flat().filter((v) => v != null && Number.isFinite(v));
    extent = drawn.length ? [Math.min(...drawn), Math.max(...drawn)] : [null, null];
    const width = Math.max(200, Math.floor(host.clientWidth || 600));
    const opts = {
      width,
      height,
      series: uSeries,
      bands,
      scales: {
        x: { time: false, range: padRange },
        y: useLog ? { distr: 3 } : {
          range: (u, min, max) => linearY(u, extent[0] ?? min, extent[1] ?? max),
        },
      },
      axes: [
        plainAxis(xLabel, integerX ? { incrs: INTEGER_INCRS, values: valuesFormatter(xFormat) } : { values: valuesFormatter(xFormat) }),
        plainAxis(yLabel, { size: 64, values: valuesFormatter(yFormat) }),
      ],
      legend: { live: true },
      cursor: { drag: { x: true, y: false } },
    };
    // Same axes and the same kind of marks as before: only the data changes.
    const shape = `${useLog}|${many}`;
    if (plot && shape === builtShape) {
      plot.setData(data);
      return;
    }
    plot?.destroy();
    observer?.disconnect();
    host.replaceChildren();
    plot = new uPlot(opts, data, host);
    builtShape = shape;
    observer = fitWidth(plot, host, height);
  }

  function update(x, values) {
    // A log axis cannot show values <= 0: fall back to a linear one when such a value appears.
    if (log) {
      const flat = values.flatMap((v) => (Array.isArray(v) ? v : [v.mean, v.low, v.high].flat()));
      useLog = flat.every((v) => v == null || v > 0);
    }
    const exposed = series.map((s, i) => (s.band
      ? { label: s.label, values: values[i].mean, low: values[i].low, high: values[i].high }
      : { label: s.label, values: values[i] }));
    exposeData(figure, table, xLabel, x, exposed);
    build(x, values);
  }

  return {
    element: figure,
    update,
    destroy() {
      observer?.disconnect();
      plot?.destroy();
    },
  };
}

/** A small learning-curve sparkline without axes; its numbers are in `data-plot` like a chart's. */
export function sparkline({ name, label, colour, x, values, width = 132, height = 34 }) {
  const host = h('span', { class: 'spark', 'data-chart': name, role: 'img' });
  const show = () => {
    host.dataset.plot = JSON.stringify({ x, series: [{ label, values }] });
    host.dataset.points = String(x.length);
    const finite = values.filter((v) => v != null);
    host.setAttribute('aria-label', finite.length
      ? `${label}: ${finite.length} iterations, latest ${num(finite[finite.length - 1], 3)}`
      : `${label}: no iterations yet`);
  };
  show();
  let plot = null;
  const draw = () => {
    plot?.destroy();
    host.querySelector('.spark-empty')?.remove();
    if (x.length === 0) {
      host.append(h('span', { class: 'spark-empty' }, 'no iterations yet'));
      return;
    }
    plot = new uPlot({
      width,
      height,
      pxAlign: false,
      cursor: { show: false },
      legend: { show: false },
      select: { show: false },
      scales: { x: { time: false, range: padRange }, y: { range: yRange(false) } },
      axes: [{ show: false }, { show: false }],
      series: [{}, { stroke: colour, width: 1.5, spanGaps: true, fill: `${colour}1a`, points: { show: x.length === 1, size: 4, fill: colour } }],
    }, [x, values], host);
  };
  draw();
  return {
    element: host,
    /** Appends or replaces the value of one iteration and redraws. */
    set(iteration, value) {
      const at = x.indexOf(iteration);
      if (at >= 0) values[at] = value;
      else {
        x.push(iteration);
        values.push(value);
        const order = x.map((v, i) => [v, values[i]]).sort((a, b) => a[0] - b[0]);
        x.splice(0, x.length, ...order.map((p) => p[0]));
        values.splice(0, values.length, ...order.map((p) => p[1]));
      }
      show();
      draw();
    },
  };
}
