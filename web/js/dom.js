// A tiny element builder, so views read as the markup they produce, and text never becomes HTML.

/**
 * Creates an element: `h('a', {href: '#/', class: 'x'}, 'text', child)`. Attributes whose value
 * is null, undefined or false are left out; `on*` function attributes become listeners; `dataset`
 * takes an object; `style` is set through the CSSOM (the page's CSP allows no style attributes).
 * Children may be strings, numbers, nodes, arrays or null.
 */
export function h(tag, attrs = {}, ...children) {
  const el = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs ?? {})) {
    if (value == null || value === false) continue;
    if (key.startsWith('on') && typeof value === 'function') {
      el.addEventListener(key.slice(2).toLowerCase(), value);
    } else if (key === 'dataset') {
      Object.assign(el.dataset, value);
    } else if (key === 'style') {
      // Through the CSSOM: the server's Content-Security-Policy refuses style attributes.
      el.style.cssText = String(value);
    } else if (value === true) {
      el.setAttribute(key, '');
    } else {
      el.setAttribute(key, String(value));
    }
  }
  append(el, children);
  return el;
}

function append(el, children) {
  for (const child of children) {
    if (child == null || child === false) continue;
    if (Array.isArray(child)) append(el, child);
    else el.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
}

/** Replaces all children of `el`. */
export function replace(el, ...children) {
  el.replaceChildren();
  append(el, children);
}

/** A small pill showing the trainer's state. */
export function trainerBadge(trainer) {
  const state = trainer?.state ?? 'idle';
  return h('span', { class: `badge badge-${state}`, title: trainer?.detail ?? null, 'data-trainer': state }, state);
}

/** A pill in the colour of an update rule. */
export function ruleBadge(rule, label, colour) {
  return h('span', { class: 'rule', style: `--rule:${colour}`, 'data-rule': rule }, label);
}
