// Number, time and label formatting, and the colours that stand for each update rule.

/** One colour per update rule, used everywhere a rule is drawn. */
export const RULE_COLOURS = {
  'q-batch': '#1f6feb',
  'q-learning': '#d9480f',
};

/** Extra colours for a third and later curve of the same rule in a comparison. */
const PALETTE = ['#1f6feb', '#d9480f', '#2f9e44', '#9c36b5', '#e67700', '#0c8599', '#c2255c', '#5c7cfa'];

/** The colour of an update rule (grey for an unknown one). */
export function ruleColour(rule) {
  return RULE_COLOURS[rule] ?? '#6e7781';
}

/** The i-th colour of the general palette. */
export function paletteColour(i) {
  return PALETTE[i % PALETTE.length];
}

/** Human label of an update rule. */
export function ruleLabel(rule) {
  return { 'q-batch': 'Q-Batch', 'q-learning': 'Q-learning' }[rule] ?? String(rule ?? '?');
}

/** An integer with thin thousands separators, or an en dash for none. */
export function int(value) {
  if (value == null || !Number.isFinite(Number(value))) return '–';
  return Math.round(Number(value)).toLocaleString('en-US').replace(/,/g, '\u202f');
}

/** A number with `digits` significant digits (no exponent for everyday magnitudes). */
export function num(value, digits = 4) {
  if (value == null || !Number.isFinite(value)) return '–';
  if (value === 0) return '0';
  const abs = Math.abs(value);
  if (abs >= 1e5 || abs < 1e-4) return value.toExponential(digits - 1).replace(/\.?0+e/, 'e');
  return Number(value.toPrecision(digits)).toString();
}

/** A fraction in [0, 1] as a percentage. */
export function percent(value) {
  if (value == null || !Number.isFinite(value)) return '–';
  return `${(value * 100).toFixed(value === 1 || value === 0 ? 0 : 1)} %`;
}

/** Seconds with a unit suited to their size. */
export function seconds(value) {
  if (value == null || !Number.isFinite(value)) return '–';
  if (value < 1) return `${(value * 1000).toFixed(0)} ms`;
  if (value < 120) return `${value.toFixed(value < 10 ? 2 : 1)} s`;
  return `${(value / 60).toFixed(1)} min`;
}

/** An RFC 3339 time as a short local date and time; the exact value stays in the title. */
export function time(rfc3339) {
  if (!rfc3339) return '–';
  const date = new Date(rfc3339);
  if (Number.isNaN(date.getTime())) return String(rfc3339);
  return date.toLocaleString('en-GB', {
    year: 'numeric', month: 'short', day: '2-digit', hour: '2-digit', minute: '2-digit', second: '2-digit',
  });
}

/** How long ago an RFC 3339 time was, e.g. "3 min ago". */
export function ago(rfc3339) {
  const then = new Date(rfc3339).getTime();
  if (Number.isNaN(then)) return '–';
  const s = Math.max(0, (Date.now() - then) / 1000);
  if (s < 60) return `${Math.floor(s)} s ago`;
  if (s < 3600) return `${Math.floor(s / 60)} min ago`;
  if (s < 86400) return `${Math.floor(s / 3600)} h ago`;
  return `${Math.floor(s / 86400)} d ago`;
}

/** The first characters of a content hash (the full hash belongs in a title attribute). */
export function shortHash(hash) {
  if (!hash) return '–';
  return String(hash).replace(/^sha256:/, '').slice(0, 12);
}
