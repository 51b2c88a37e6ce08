// The dashboard in a real browser against the real server.
//
//   QBATCH_URL=http://127.0.0.1:PORT QBATCH_ADMIN_TOKEN=... node tests/browser/dashboard.test.mjs
//
// Usually started by `cargo test -p qbatch-e2e --test dashboard`, which starts the server with a
// fresh database and private reads. The test creates two runs through the API, stores episodes
// until each has a few iterations, and checks in headless Chromium that a tab without the admin
// token is asked for it and then shows the runs, that the overview lists the runs, that the run
// page's learning curve has exactly one point per stored iteration with the stored values, that
// a newly stored iteration appears without a reload, that the compare view shows both runs, that
// an episode opens, and that a third run, whose first version beats the baseline on evaluation
// episodes, shows the baseline's band, the champion's curve, the trial and the deployment. Screenshots of every page go to QBATCH_ARTIFACTS
// (default target/browser-artifacts).
//
// Environment: QBATCH_URL (required), QBATCH_ADMIN_TOKEN (required), QBATCH_ARTIFACTS,
// QBATCH_CHROMIUM (default /usr/bin/chromium).

import assert from 'node:assert/strict';
import { mkdir, mkdtemp, rm } from 'node:fs/promises';
import { tmpdir } from 'node:os';
import path from 'node:path';
import { after, before, test } from 'node:test';
import { fileURLToPath } from 'node:url';

import { chromium } from 'playwright-core';

import { Api, tinySpec, waitFor } from './api-client.mjs';

const here = path.dirname(fileURLToPath(import.meta.url));
const BASE = process.env.QBATCH_URL;
const ADMIN = process.env.QBATCH_ADMIN_TOKEN;
const ARTIFACTS = process.env.QBATCH_ARTIFACTS ?? path.resolve(here, '../../target/browser-artifacts');
const CHROMIUM = process.env.QBATCH_CHROMIUM ?? '/usr/bin/chromium';
/** Iterations each run gets before the browser opens. */
const ITERATIONS_A = 3;
const ITERATIONS_B = 2;
/** Upper bound for any single wait in the browser. */
const UI_TIMEOUT = 20_000;

if (!BASE || !ADMIN) {
  console.error('set QBATCH_URL and QBATCH_ADMIN_TOKEN (the Rust test `cargo test -p qbatch-e2e --test dashboard` does)');
  process.exit(2);
}

const api = new Api(BASE, ADMIN);
let context;
let userDataDir;
let runA;
let runB;
let runC;
const pageErrors = [];

/**
 * A new tab that records uncaught errors and failed API calls of the page. The server's reads
 * are private: the tab starts with the admin token in its session storage, as if it had been
 * entered in the dashboard's token form (tested on its own below).
 */
async function newPage(viewport = { width: 1280, height: 900 }) {
  const page = await context.newPage();
  await page.addInitScript((token) => sessionStorage.setItem('qbatch-admin-token', token), ADMIN);
  await page.setViewportSize(viewport);
  page.on('pageerror', (err) => pageErrors.push(`${page.url()}: ${err.message}`));
  page.on('console', (msg) => {
    if (msg.type() === 'error') pageErrors.push(`${page.url()}: console: ${msg.text()}`);
  });
  return page;
}

/** Opens a dashboard route and waits until its view has rendered. */
async function open(page, hash) {
  await page.goto(`${BASE}/${hash}`);
  await page.waitForSelector('#view[data-ready="true"]', { timeout: UI_TIMEOUT });
  const problem = await page.locator('#view .error').allTextContents();
  assert.deepEqual(problem, [], `the page ${hash} shows an error`);
}

async function shot(page, name) {
  await page.screenshot({ path: path.join(ARTIFACTS, `${name}.png`), fullPage: true });
}

/** The numbers a chart draws, from its figure's data-plot attribute. */
async function plotted(page, chart) {
  const raw = await page.locator(`figure[data-chart="${chart}"]`).getAttribute('data-plot');
  assert.ok(raw, `the ${chart} chart exposes its data`);
  return JSON.parse(raw);
}

/** Stores one episode and waits for the trainer to turn it into the next iteration. */
async function addIteration(run) {
  const before = (await api.metrics(run.id)).length;
  const { policy_version: version } = await api.run(run.id);
  await api.uploadEpisode(run, before, version);
  return waitFor(`iteration ${before + 1} of run ${run.id}`, 60_000, async () => {
    const metrics = await api.metrics(run.id);
    return metrics.length > before ? metrics : null;
  });
}

before(async () => {
  await mkdir(ARTIFACTS, { recursive: true });
  runA = await api.createRun('dashboard test, Q-Batch', tinySpec('q-batch'));
  runB = await api.createRun('dashboard test, Q-learning', tinySpec('q-learning'));
  for (let i = 0; i < ITERATIONS_A; i++) await addIteration(runA);
  for (let i = 0; i < ITERATIONS_B; i++) await addIteration(runB);
  // Run C: v1 goes on trial, two baseline episodes (every cycle at 0.009 or 0.01, failing) and
  // two greedy episodes of v1 (at 0.001 or 0.0012, succeeding) promote it at the rule's minimum
  // of 2 a side: the cost difference's confidence sequence lies below 0 from there.
  runC = await api.createRun('dashboard test, deployment', tinySpec('q-batch'), 1, { min_episodes: 2, retire_episodes: 2, max_episodes: 10 });
  await api.uploadPurposeEpisode(runC, 0, { purpose: 'explore' });
  await waitFor('version 1 of run C', 60_000, async () => (await api.run(runC.id)).policy_version != null);
  // Every stored episode makes a new version here (episodes_per_phase 1), and the referee opens
  // a trial for the newest: v1's trial must be open before more episodes arrive, or a loaded
  // machine can publish v2 first and the trial, with v1's evaluation episodes, goes nowhere.
  await waitFor('the trial of version 1 of run C', 60_000,
    async () => (await api.deploymentEvents(runC.id)).some((e) => e.kind === 'trial' && e.version === 1));
  await api.uploadPurposeEpisode(runC, 1, { purpose: 'baseline', cost: 0.01, success: false });
  await api.uploadPurposeEpisode(runC, 2, { purpose: 'baseline', cost: 0.009, success: false });
  await api.uploadPurposeEpisode(runC, 3, { policyVersion: 1, purpose: 'evaluate', cost: 0.001, success: true });
  await api.uploadPurposeEpisode(runC, 4, { policyVersion: 1, purpose: 'evaluate', cost: 0.0012, success: true });
  await waitFor('the promotion of version 1 of run C', 60_000,
    async () => (await api.deploymentEvents(runC.id)).some((e) => e.kind === 'promote'));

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

test('without the token the dashboard asks for it, then shows the runs and goes live', async () => {
  // Not a `newPage`: the refused reads are expected here, and the tab has no token yet.
  const page = await context.newPage();
  await page.goto(`${BASE}/#/`);
  await page.waitForSelector('#view[data-ready="true"]', { timeout: UI_TIMEOUT });
  const form = page.locator('form.token-form');
  await form.waitFor({ timeout: UI_TIMEOUT });
  await page.waitForSelector('#live[data-state="locked"]', { timeout: UI_TIMEOUT });
  assert.equal(await page.locator(`tr[data-run-id="${runA.id}"]`).count(), 0);
  await shot(page, 'token-form');
  await form.locator('input[name="token"]').fill(ADMIN);
  await form.locator('button[type="submit"]').click();
  await page.locator(`tr[data-run-id="${runA.id}"]`).waitFor({ timeout: UI_TIMEOUT });
  await page.waitForSelector('#live[data-state="live"]', { timeout: UI_TIMEOUT });
  assert.equal(await page.evaluate(() => sessionStorage.getItem('qbatch-admin-token')), ADMIN);
  assert.equal(await page.locator('form.token-form').count(), 0);
  await page.close();
});

test('the overview lists every run with its counts and a sparkline', async () => {
  const page = await newPage();
  await open(page, '#/');
  for (const run of [runA, runB]) {
    const summary = await api.run(run.id);
    const row = page.locator(`tr[data-run-id="${run.id}"]`);
    await row.waitFor({ timeout: UI_TIMEOUT });
    assert.match(await row.textContent(), new RegExp(summary.name));
    assert.equal(await row.getAttribute('data-run-id'), run.id);
    assert.equal((await row.locator('[data-field="task"]').textContent()).trim(), summary.task);
    assert.equal(await row.locator('[data-rule]').getAttribute('data-rule'), summary.rule);
    assert.equal(await numberIn(row.locator('[data-field="episodes"]')), summary.episodes);
    assert.equal(await numberIn(row.locator('[data-field="transitions"]')), summary.transitions);
    assert.equal(await numberIn(row.locator('[data-field="iterations"]')), summary.iterations);
    const spark = JSON.parse(await row.locator('[data-chart="sparkline"]').getAttribute('data-plot'));
    const metrics = await api.metrics(run.id);
    assert.deepEqual(spark.x, metrics.map((m) => m.iteration));
    assert.deepEqual(spark.series[0].values, metrics.map((m) => m.mean_cost_per_cycle));
  }
  await shot(page, 'overview');
  await page.setViewportSize({ width: 390, height: 844 });
  await shot(page, 'overview-phone');
  await page.close();
});

test('the run page draws one point per stored iteration with the stored values', async () => {
  const metrics = await api.metrics(runA.id);
  assert.equal(metrics.length, ITERATIONS_A, 'one metric per phase');
  assert.ok(metrics.every((m) => typeof m.mean_cost_per_cycle === 'number'),
    `every iteration has a measured cost per cycle: ${JSON.stringify(metrics.map((m) => m.mean_cost_per_cycle))}`);
  const page = await newPage();
  await open(page, `#/runs/${runA.id}`);
  const curve = page.locator('figure[data-chart="learning-curve"]');
  await curve.locator('canvas').first().waitFor({ timeout: UI_TIMEOUT });
  assert.equal(await curve.getAttribute('data-points'), String(metrics.length));
  const data = await plotted(page, 'learning-curve');
  assert.deepEqual(data.x, metrics.map((m) => m.iteration));
  assert.deepEqual(data.series.map((s) => s.label), ['mean cost per cycle', 'champion (greedy)', 'quantised baseline']);
  assert.deepEqual(data.series[0].values, metrics.map((m) => m.mean_cost_per_cycle));
  // The hidden table holds the same numbers for screen readers.
  assert.equal(await curve.locator('[data-table="chart-data"] tbody tr').count(), metrics.length);

  for (const [chart, key] of [['success-rate', 'success_rate'], ['episodes', 'episodes'], ['transitions', 'transitions'],
    ['fit-loss', 'fit_loss'], ['fit-time', 'fit_seconds']]) {
    const series = await plotted(page, chart);
    assert.deepEqual(series.x, metrics.map((m) => m.iteration), `${chart}: iterations`);
    assert.deepEqual(series.series[0].values, metrics.map((m) => m[key]), `${chart}: values`);
  }
  // Every learned version with episodes is a point, measured over all of its episodes.
  const versions = (await api.versions(runA.id))
    .filter((v) => v.version != null && (v.evaluate.episodes > 0 || v.explore.episodes > 0));
  assert.ok(versions.length >= 1, 'episodes of a learned version');
  const perVersion = await plotted(page, 'version-curve');
  assert.deepEqual(perVersion.x, versions.map((v) => v.version));
  assert.deepEqual(perVersion.series.map((s) => s.label), ['greedy (evaluate)', 'exploring', 'trialled']);
  assert.deepEqual(perVersion.series[1].values, versions.map((v) => v.explore.mean_cost_per_cycle));
  const policies = await api.policies(runA.id);
  assert.equal(await page.locator('[data-table="policies"] tbody tr').count(), policies.length);
  assert.ok(policies.length >= 1, 'a policy after the first phase');
  const newest = page.locator(`[data-table="policies"] tr[data-version="${policies[0].version}"]`);
  assert.match(await newest.textContent(), new RegExp(policies[0].content_hash.replace(/^sha256:/, '').slice(0, 12)));
  const episodes = await api.episodes(runA.id);
  assert.equal(await page.locator('[data-table="episodes"] tbody tr').count(), episodes.length);
  assert.match(await page.locator('[data-section="spec"]').textContent(), /Loops K per phase\s*1/);
  await shot(page, 'run');
  await page.setViewportSize({ width: 390, height: 844 });
  await shot(page, 'run-phone');
  await page.close();
});

test('the run page draws the baseline band, the champion curve, the trials and the deployment', async () => {
  const [metrics, versions, events, run] = await Promise.all([api.metrics(runC.id), api.versions(runC.id),
    api.deploymentEvents(runC.id), api.run(runC.id)]);
  assert.equal(run.deployed_version, 1, 'version 1 is the champion');
  const baseline = versions.find((v) => v.version == null).baseline;
  assert.equal(baseline.episodes, 2);
  const page = await newPage();
  await open(page, `#/runs/${runC.id}`);
  const curve = await plotted(page, 'learning-curve');
  assert.deepEqual(curve.x, metrics.map((m) => m.iteration));
  const [, champion, band] = curve.series;
  assert.equal(band.label, 'quantised baseline');
  assert.ok(band.values.every((v) => Math.abs(v - baseline.mean_cost_per_cycle) < 1e-12), JSON.stringify(band));
  assert.ok(band.low.every((v, i) => v < band.values[i]) && band.high.every((v, i) => v > band.values[i]),
    `the baseline is a band around its mean: ${JSON.stringify(band)}`);
  // The champion's curve: from the promotion on, v1's greedy cost over all of its evaluation episodes.
  const promoted = events.find((e) => e.kind === 'promote');
  const v1 = versions.find((v) => v.version === 1).evaluate;
  assert.equal(champion.label, 'champion (greedy)');
  metrics.forEach((m, i) => {
    assert.equal(champion.values[i], m.episodes >= promoted.episodes ? v1.mean_cost_per_cycle : null, `iteration ${m.iteration}`);
  });
  const success = await plotted(page, 'success-rate');
  assert.equal(success.series[1].values.at(-1), 1, 'the champion succeeded in both evaluations');
  assert.equal(success.series[2].values[0], 0, 'the baseline failed both');
  const perVersion = await plotted(page, 'version-curve');
  const trials = perVersion.series[2];
  assert.equal(trials.label, 'trialled');
  assert.equal(trials.values[perVersion.x.indexOf(1)], v1.mean_cost_per_cycle, 'v1 is marked as trialled');
  assert.equal(await page.locator('[data-stat="deployed"]').textContent(), 'v1');
  assert.match(await page.locator('[data-stat="vs-baseline"]').textContent(), /^better/);
  assert.equal(await page.locator('[data-table="deployment-events"] tr[data-kind="promote"]').count(), 1);
  await shot(page, 'run-deployment');
  await page.close();
});

test('a newly stored iteration appears on the open run page without a reload', async () => {
  const page = await newPage();
  await open(page, `#/runs/${runA.id}`);
  await page.waitForSelector('#live[data-state="live"]', { timeout: UI_TIMEOUT });
  await page.evaluate(() => { window.__sameDocument = true; });
  const beforeCount = (await api.metrics(runA.id)).length;

  const metrics = await addIteration(runA);
  assert.equal(metrics.length, beforeCount + 1);

  await page.waitForSelector(`figure[data-chart="learning-curve"][data-points="${metrics.length}"]`, { timeout: UI_TIMEOUT });
  assert.equal(await page.evaluate(() => window.__sameDocument), true, 'the page was not reloaded');
  const data = await plotted(page, 'learning-curve');
  assert.deepEqual(data.x, metrics.map((m) => m.iteration));
  assert.deepEqual(data.series[0].values, metrics.map((m) => m.mean_cost_per_cycle));
  const summary = await waitFor('the run summary to count the new episode', UI_TIMEOUT, async () => {
    const run = await api.run(runA.id);
    return run.episodes === beforeCount + 1 ? run : null;
  });
  await page.waitForFunction((n) => document.querySelector('[data-stat="episodes"]')?.textContent.trim() === String(n),
    summary.episodes, { timeout: UI_TIMEOUT });
  await shot(page, 'run-live');
  await page.close();
});

test('the compare view overlays the curves of two runs', async () => {
  const [metricsA, metricsB] = await Promise.all([api.metrics(runA.id), api.metrics(runB.id)]);
  const page = await newPage();
  await open(page, `#/compare?runs=${runA.id},${runB.id}`);
  const figure = page.locator('figure[data-chart="compare"]');
  await figure.locator('canvas').first().waitFor({ timeout: UI_TIMEOUT });
  assert.deepEqual(JSON.parse(await figure.getAttribute('data-run-ids')), [[runA.id], [runB.id]]);
  const data = await plotted(page, 'compare');
  assert.equal(data.series.length, 2);
  const iterations = [...new Set([...metricsA, ...metricsB].map((m) => m.iteration))].sort((a, b) => a - b);
  assert.deepEqual(data.x, iterations);
  const at = (metrics) => iterations.map((i) => metrics.find((m) => m.iteration === i)?.mean_cost_per_cycle ?? null);
  assert.deepEqual(data.series[0].values, at(metricsA));
  assert.deepEqual(data.series[1].values, at(metricsB));
  assert.match(data.series[0].label, /Q-Batch/);
  assert.match(data.series[1].label, /Q-learning/);
  assert.equal(await page.locator('[data-table="compare-summary"] tbody tr').count(), 2);
  await shot(page, 'compare');

  // Mean and spread: each run is alone in its task + rule group, so the groups are the runs.
  await page.locator('.controls input[type="checkbox"]').check();
  await page.waitForFunction(() => location.hash.includes('group=1'));
  await page.waitForSelector('#view[data-ready="true"] figure[data-chart="compare"]', { timeout: UI_TIMEOUT });
  const grouped = await plotted(page, 'compare');
  assert.equal(grouped.series.length, 2);
  assert.deepEqual(grouped.series[0].values, at(metricsA));
  await page.close();
});

test('an episode of the run opens with its plots', async () => {
  const page = await newPage();
  await open(page, `#/runs/${runA.id}`);
  const episodes = await api.episodes(runA.id);
  await page.locator(`[data-table="episodes"] tr[data-episode-id="${episodes[0].id}"] a`).click();
  await page.waitForFunction(() => location.hash.includes('/episodes/'));
  await page.waitForSelector('#view[data-ready="true"][data-view="episode"] figure[data-chart="episode-cost"] canvas', { timeout: UI_TIMEOUT });
  const stored = await api.episode(runA.id, episodes[0].id);
  const cost = await plotted(page, 'episode-cost');
  assert.deepEqual(cost.series[0].values, stored.costs);
  // The test's episodes turn on the spot: a rotation task shows the heading error instead of a path.
  const heading = await plotted(page, 'heading-error');
  assert.equal(heading.x.length, stored.states.length);
  await shot(page, 'episode');
  await page.close();
});

test('no page raised an error', () => {
  assert.deepEqual(pageErrors, []);
});

async function numberIn(locator) {
  const text = (await locator.textContent()).replace(/[\s\u202f,]/g, '');
  return Number(text);
}
