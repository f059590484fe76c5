#!/usr/bin/env node
// Browser test of the upload, job and jobs pages against a running service: choose a video,
// reload the page in the middle of its tus upload, choose it again and check that it resumes
// (same upload, not restarted), follow the job live to the end, see its reports and download an
// artifact, rerun it from a stage, rerun the next stage and cancel it while it runs, find it on
// the jobs page; screenshots of each page.
// Prints one JSON line; exit 0 on success.
//
//   node e2e/upload.mjs --base-url URL --video PATH [--until track] [--shots DIR] [--timeout-ms 120000]
// Exit codes: 0 ok, 1 test failed, 2 bad usage, 3 browser could not start.
import fs from 'node:fs';
import path from 'node:path';
import { errorLine, launchWatched, makeReporter, parseArgs, screenshot, tid } from './lib.mjs';

const rep = makeReporter('e2e/upload.mjs');
const { result } = rep;
const CHUNK = 16 * 1024; // small tus chunks so that the upload is still going when the page reloads
const CHUNK_DELAY_MS = 700;
const REQUIRED_ARTIFACT = 'reports/track.json';

/** Wait for the job page to show a final state (or any error on the page). */
async function waitFinal(page, timeout) {
  const h = await page.waitForFunction(
    () => {
      const q = (id) => document.querySelector(`[data-testid="${id}"]`);
      const shown = (e) => (e && !e.hidden && e.offsetParent !== null ? e.textContent.trim() : '');
      for (const id of ['file-error', 'upload-error']) if (shown(q(id))) return { kind: 'error', where: id, text: shown(q(id)) };
      const status = q('job-status')?.dataset.status;
      if (status === 'error') return { kind: 'error', where: 'job-error', text: shown(q('job-error')) };
      if (['succeeded', 'failed', 'cancelled'].includes(status) && !q('new-upload-button')?.hidden) return { kind: 'final', status, error: shown(q('job-error')) || null };
      return null;
    },
    null,
    { timeout, polling: 200 },
  );
  const seen = await h.jsonValue();
  if (seen.kind === 'error') throw new Error(`page shows an error (${seen.where}): ${seen.text}`);
  return seen;
}

const stagesOf = (page) =>
  tid(page, 'stage-row').evaluateAll((rows) => rows.map((r) => ({ name: r.dataset.stage, status: r.dataset.status, wall_time: r.querySelector('[data-testid="stage-time"]')?.textContent.trim() || null })));

async function main() {
  const { named, positional } = parseArgs(process.argv.slice(2));
  const baseUrl = named['base-url'] ?? positional[0];
  const video = named.video ? path.resolve(named.video) : null;
  const until = named.until ?? 'track';
  const shots = named.shots ? path.resolve(named.shots) : null;
  const timeoutMs = Number(named['timeout-ms'] ?? 120000);
  if (named.help || !baseUrl || !video) {
    process.stderr.write('usage: node e2e/upload.mjs --base-url URL --video PATH [--until track] [--shots DIR] [--timeout-ms 120000]\n');
    return rep.finish(2, named.help ? null : '--base-url and --video are required');
  }
  if (!fs.existsSync(video)) return rep.finish(2, `video not found: ${video}`);
  Object.assign(result, { base_url: baseUrl, video, until });
  const size = fs.statSync(video).size;
  // aborted chunks at the reload are expected
  const browser = await launchWatched(rep, { ignore: /\/events$|\/api\/v1\/uploads\// });
  if (!browser) return 3;
  const { page } = browser;
  const t0 = Date.now();
  const deadline = t0 + timeoutMs;
  const left = () => Math.max(1000, deadline - Date.now());
  const creations = [];
  const acked = [];
  page.on('response', (r) => {
    const u = new URL(r.url());
    if (!u.pathname.startsWith('/api/v1/uploads')) return;
    if (r.request().method() === 'POST') creations.push(r.headers().location ?? r.status());
    if (r.request().method() === 'PATCH' && r.status() === 204) acked.push(Number(r.headers()['upload-offset']));
  });
  let code = 1;
  let message = null;
  try {
    await page.goto(baseUrl, { waitUntil: 'load', timeout: 30000 });
    await page.evaluate((n) => localStorage.setItem('apadana.upload.chunkBytes', String(n)), CHUNK);
    await page.reload({ waitUntil: 'load' });
    await tid(page, 'file-input').waitFor({ state: 'attached', timeout: 10000 });

    // Options: stop after `until` (the draft is kept in localStorage, so it survives the reload).
    await tid(page, 'options-block').evaluate((d) => {
      d.open = true;
    });
    await page.waitForFunction((u) => [...document.querySelectorAll('[data-testid="option-until"] option')].some((o) => o.value === u), until, { timeout: 10000 });
    await tid(page, 'option-until').selectOption(until);
    result.option_fields = await page.locator('[data-testid="options-block"] [data-testid="option-field"]').count();
    await page.locator('[data-testid="option-stage"][data-stage="ingest"]').evaluate((d) => {
      d.open = true; // one stage's fields shown, with their explanations
    });
    if (shots) await screenshot(page, path.join(shots, 'upload-page.png'));

    // A file the page must refuse before sending anything (checked by content).
    const bogus = path.join(path.dirname(video), 'not-a-video.mp4');
    fs.writeFileSync(bogus, 'this is text, not a video\n'.repeat(20));
    await tid(page, 'file-input').setInputFiles(bogus);
    await tid(page, 'file-error').waitFor({ state: 'visible', timeout: 5000 });
    result.refused_message = (await tid(page, 'file-error').innerText()).trim();
    if (creations.length) throw new Error('the refused file was sent to the server');

    // Slow the chunks down, start the upload, reload after two chunks arrived.
    await page.route('**/api/v1/uploads/*', async (route) => {
      if (route.request().method() === 'PATCH') await new Promise((r) => setTimeout(r, CHUNK_DELAY_MS));
      await route.continue().catch(() => {});
    });
    await tid(page, 'file-input').setInputFiles(video);
    const t1 = Date.now();
    while (acked.length < 2) {
      if (Date.now() - t1 > 20000) throw new Error(`upload did not start (acked chunks: ${acked.length})`);
      await page.waitForTimeout(50);
    }
    result.uploaded_before_reload = acked.at(-1);
    if (!(result.uploaded_before_reload < size)) throw new Error('the upload finished before the reload: nothing to resume');
    result.upload_stats = (await tid(page, 'upload-stats').innerText()).trim();
    if (shots) await screenshot(page, path.join(shots, 'upload-progress.png'), { fullPage: false });
    await page.reload({ waitUntil: 'load' });
    await tid(page, 'pending-upload').first().waitFor({ state: 'visible', timeout: 10000 });
    result.pending_offset = Number(await tid(page, 'pending-upload').first().getAttribute('data-offset'));
    if (!(result.pending_offset >= result.uploaded_before_reload)) throw new Error(`after the reload the server holds ${result.pending_offset} bytes, fewer than ${result.uploaded_before_reload}`);
    await page.unroute('**/api/v1/uploads/*');
    await tid(page, 'file-input').setInputFiles(video);
    await page.waitForFunction(() => document.querySelector('[data-testid="upload-panel"]')?.dataset.resumedFrom, null, { timeout: 10000 });
    result.resumed_from = Number(await tid(page, 'upload-panel').getAttribute('data-resumed-from'));
    result.upload_creations = creations.length;

    // The job page follows the job to the end.
    await page.waitForURL(/#\/jobs\/[0-9a-f]+$/, { timeout: left() });
    const seen = await waitFinal(page, left());
    result.job_id = (await tid(page, 'job-id').textContent())?.trim();
    result.job_status = seen.status;
    result.stages = await stagesOf(page);
    if (seen.status !== 'succeeded') throw new Error(`job ${result.job_id} ended ${seen.status}: ${seen.error ?? ''}`);
    if (result.resumed_from < result.uploaded_before_reload || creations.length !== 1) {
      throw new Error(`the upload restarted (resumed at ${result.resumed_from}, ${creations.length} uploads created)`);
    }
    await page.locator(`[data-testid="artifact-link"][data-path="${REQUIRED_ARTIFACT}"]`).waitFor({ state: 'attached', timeout: 15000 }).catch(() => {});
    result.reports = await tid(page, 'report').evaluateAll((fs_) => fs_.map((f) => f.dataset.report));
    result.artifacts = await tid(page, 'artifact-link').evaluateAll((as) => as.map((a) => a.dataset.path));
    const href = await page.locator(`[data-testid="artifact-link"][data-path="${REQUIRED_ARTIFACT}"]`).getAttribute('href', { timeout: 1000 }).catch(() => null);
    if (!href) throw new Error(`no artifact link for ${REQUIRED_ARTIFACT}`);
    const r = await page.request.get(new URL(href, page.url()).href);
    result.track_json_status = r.status();
    const report = await r.json();
    result.track_report_tracks = report.tracks;
    if (shots) await screenshot(page, path.join(shots, 'job-page.png'));

    // Rerun from the last stage: the job runs again and ends again.
    const last = result.stages.filter((s) => s.status === 'succeeded').at(-1).name;
    await tid(page, 'rerun-stage').selectOption(last);
    const before = await page.evaluate(() => document.querySelector('[data-testid="job-status"]').dataset.status);
    await tid(page, 'rerun-button').click();
    await page.waitForFunction((b) => document.querySelector('[data-testid="job-status"]')?.dataset.status !== b || document.querySelector('[data-testid="new-upload-button"]')?.hidden, before, { timeout: 30000 });
    const again = await waitFinal(page, left());
    result.rerun = { from: last, status: again.status };
    if (again.status !== 'succeeded') throw new Error(`rerun from ${last} ended ${again.status}: ${again.error ?? ''}`);

    // Cancel: rerun the next stage and cancel it while it runs; the page shows it cancelled.
    const next = result.stages[result.stages.findIndex((x) => x.name === last) + 1]?.name;
    if (next) {
      await tid(page, 'rerun-stage').selectOption(next);
      await tid(page, 'rerun-until').selectOption(next);
      await tid(page, 'rerun-button').click();
      await page.waitForFunction(
        (n) => document.querySelector(`[data-testid="stage-row"][data-stage="${n}"]`)?.dataset.status === 'running',
        next,
        { timeout: 30000, polling: 100 },
      );
      await tid(page, 'cancel-button').click();
      const cancelled = await waitFinal(page, Math.min(left(), 90000));
      result.cancel = { stage: next, status: cancelled.status, message: cancelled.error };
      if (cancelled.status !== 'cancelled') throw new Error(`cancelling ${next} ended ${cancelled.status}: ${cancelled.error ?? ''}`);
    }

    // The jobs page lists it.
    await tid(page, 'nav-jobs').click();
    await page.locator(`[data-testid="job-row"][data-job-id="${result.job_id}"]`).waitFor({ timeout: 10000 });
    result.jobs_row_status = await page.locator(`[data-testid="job-row"][data-job-id="${result.job_id}"]`).getAttribute('data-status');
    if (shots) await screenshot(page, path.join(shots, 'jobs-page.png'));
    result.ok = true;
    code = 0;
  } catch (err) {
    message = err.name === 'TimeoutError' ? `timed out: ${errorLine(err)}` : errorLine(err);
    if (shots) await screenshot(page, path.join(shots, 'failure.png')).catch(() => {});
  } finally {
    result.elapsed_s = Math.round((Date.now() - t0) / 100) / 10;
    await browser.close();
  }
  return rep.finish(code, message);
}

main().then(
  (code) => process.exit(code),
  (err) => process.exit(rep.finish(1, `unexpected: ${err?.stack ?? err}`)),
);
