// The run's task spec, as a readable summary and the exact JSON.

import { h } from '../dom.js';
import { int, num, ruleLabel } from '../format.js';

const vec = (v) => `⟨${v.map((x) => num(x, 3)).join(', ')}⟩`;

/** The summary rows of a spec: [label, value] pairs, leaving out fields the spec lacks. */
export function specFacts(spec) {
  if (!spec || typeof spec !== 'object') return [];
  const net = spec.network ?? {};
  const inputs = (spec.state_bounds?.length ?? 0) + (spec.actions?.[0]?.length ?? 0);
  const rows = [
    ['Task', spec.name],
    ['Update rule', spec.rule && ruleLabel(spec.rule)],
    ['State bounds', spec.state_bounds?.map((b) => `[${num(b.low, 3)}, ${num(b.high, 3)}]`).join('  ')],
    ['Actions', spec.actions?.map(vec).join('  ')],
    ['Network', net.hidden && `${[inputs, ...net.hidden, 1].join('-')}, ${net.hidden_activation ?? '?'} hidden, ${net.output_activation ?? '?'} output, init ±${num(net.init_scale, 3)}/√fan-in`],
    ['Discount γ', spec.gamma != null && num(spec.gamma, 4)],
    ['Loops K per phase', spec.loops != null && int(spec.loops)],
    ['RProp epochs E per fit', spec.epochs != null && int(spec.epochs)],
    ['Episodes per phase', spec.episodes_per_phase != null && int(spec.episodes_per_phase)],
    ['Episode length', spec.max_steps != null && `${int(spec.max_steps)} cycles (${num(spec.max_steps * 0.033, 3)} s)`],
    ['Exploration', spec.exploration && `ε-greedy, ε = ${num(spec.exploration.epsilon, 3)}`],
    ['Fit start', spec.fit_start],
    ['Target range', spec.target_range && `[${num(spec.target_range.low, 3)}, ${num(spec.target_range.high, 3)}]`],
    ['Hints to goal', spec.hints && (spec.hints.length ? spec.hints.map((hint) => `${vec(hint.state)} × ${int(hint.repeat)}`).join('  ') : 'none')],
  ];
  return rows.filter(([, value]) => value != null && value !== false && value !== '');
}

/** The spec card. */
export function specSection(spec) {
  return h('section', { class: 'card', 'data-section': 'spec' },
    h('h2', {}, 'Task spec'),
    h('dl', { class: 'facts' }, specFacts(spec).map(([k, v]) => [h('dt', {}, k), h('dd', {}, String(v))])),
    h('details', {}, h('summary', {}, 'Exact spec (JSON)'), h('pre', { class: 'json' }, JSON.stringify(spec, null, 2))));
}
