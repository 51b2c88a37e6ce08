// Every URL the demo prints opens the page it names, in headless Chromium.
//
//   QBATCH_LINKS='[{"kind":"overview","url":"..."},{"kind":"run","id":"...","task":"rotate","url":"..."}]' \
//     node tests/browser/printed-links.test.mjs
//
// Started by `cargo test -p qbatch-e2e --test demo_links`, which runs `qbatch-demo` and passes
// the URLs it printed. The overview must list every printed run; a run's URL must show that run's
// page (its id in the crumbs, its task, the learning-curve chart). Every page must load without
// an error in the console (which is where Chromium reports a Content-Security-Policy violation)
// and with its stylesheet applied. Screenshots go to QBATCH_ARTIFACTS as printed-link-*.png.
//
// Environment: QBATCH_LINKS (required), QBATCH_ARTIFACTS, QBATCH_CHROMIUM (default
// /usr/bin/chromium).

import assert from 'node:assert/strict';
import { mkdir, mkdtemp, rm } from 'node:fs/promises';
import { tmpdir } from 'node:os';
import path from 'node:path';
import { after, before, test } from 'node:test';
import { fileURLToPath } from 'node:url';

import { chromium } from 'playwright-core';

const here = path.dirname(fileURLToPath(import.meta.url));
const ARTIFACTS = process.env.QBATCH_ARTIFACTS ?? path.resolve(here, '../../target/browser-artifacts');
const CHROMIUM = process.env.QBATCH_CHROMIUM ?? '/usr/bin/chromium';
const UI_TIMEOUT = 20_000;

if (!process.env.QBATCH_LINKS) {
  console.error('set QBATCH_LINKS (the Rust test `cargo test -p qbatch-e2e --test demo_links` does)');
  process.exit(2);
}
const LINKS = JSON.parse(process.env.QBATCH_LINKS);
const RUNS = LINKS.filter((l) => l.kind === 'run');

let context;
let userDataDir;

before(async () => {
  await mkdir(ARTIFACTS, { recursive: true });
  userDataDir = await mkdtemp(path.join(tmpdir(), 'qbatch-chromium-'));
  context = await chromium.launchPersistentContext(userDataDir, {
    executablePath: CHROMIUM,
    headless: true,
    args: ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
      '--disable-background-networking', '--disable-component-update', '--disable-sync'],
    timeout: 30_000,
  });
});

after(async () => {
  await context?.close();
  if (userDataDir) await rm(userDataDir, { recursive: true, force: true });
});

/** Opens `url` in a new tab, waits for the view, and returns the tab and its console errors. */
async function visit(url) {
  const page = await context.newPage();
  await page.setViewportSize({ width: 1280, height: 900 });
  const errors = [];
  page.on('pageerror', (err) => errors.push(err.message));
  page.on('console', (msg) => {
    if (msg.type() === 'error') errors.push(msg.text());
  });
  await page.goto(url);
  await page.waitForSelector('#view[data-ready="true"]', { timeout: UI_TIMEOUT });
  // The stylesheet applied: the top bar is laid out as a flex row, not as unstyled blocks.
  assert.equal(await page.locator('header.topbar').evaluate((el) => getComputedStyle(el).display), 'flex',
    `${url}: style.css is applied`);
  assert.deepEqual(await page.locator('#view .error').allTextContents(), [], `${url} shows an error`);
  return { page, errors };
}

test('the printed dashboard URL opens the overview with every printed run', async () => {
  const overview = LINKS.filter((l) => l.kind === 'overview');
  assert.equal(overview.length, 1, 'the demo prints one dashboard URL');
  const { page, errors } = await visit(overview[0].url);
  assert.equal(await page.locator('#view').getAttribute('data-view'), 'overview');
  for (const run of RUNS) {
    await page.locator(`tr[data-run-id="${run.id}"]`).waitFor({ timeout: UI_TIMEOUT });
  }
  await page.screenshot({ path: path.join(ARTIFACTS, 'printed-link-overview.png'), fullPage: true });
  assert.deepEqual(errors, []);
  await page.close();
});

test('every printed run URL opens that run\'s page', async () => {
  assert.ok(RUNS.length >= 1, 'the demo prints a URL per run');
  for (const run of RUNS) {
    const { page, errors } = await visit(run.url);
    assert.equal(await page.locator('#view').getAttribute('data-view'), 'run', run.url);
    assert.equal((await page.locator('.crumbs .mono').textContent()).trim(), run.id, `${run.url}: the run's id`);
    const curve = page.locator('figure[data-chart="learning-curve"]');
    await curve.waitFor({ timeout: UI_TIMEOUT });
    assert.equal(await curve.getAttribute('data-run-id'), run.id);
    assert.match(await page.locator('[data-section="spec"]').textContent(), new RegExp(run.task, 'i'));
    await page.screenshot({ path: path.join(ARTIFACTS, `printed-link-run-${run.task}.png`), fullPage: true });
    assert.deepEqual(errors, [], `${run.url}: no console errors`);
    await page.close();
  }
});

test('a run page\'s path without the fragment leads to the same page', async () => {
  const run = RUNS[0];
  const origin = new URL(run.url).origin;
  const { page, errors } = await visit(`${origin}/runs/${run.id}`);
  assert.equal(new URL(page.url()).hash, `#/runs/${run.id}`);
  assert.equal((await page.locator('.crumbs .mono').textContent()).trim(), run.id);
  assert.deepEqual(errors, []);
  await page.close();
});
