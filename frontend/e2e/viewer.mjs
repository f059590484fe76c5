#!/usr/bin/env node
// Browser test of the 3D viewer of a finished job: the mesh streams in, the canvas is not blank,
// the camera path and sparse points are drawn and togglable, set a scale from two picked points
// and a typed length, measure another distance and check the number, ask which frames coloured a
// point, take a screenshot, and check that leaving the page frees the GPU resources.
// Prints one JSON line; exit 0 on success.
//
//   node e2e/viewer.mjs --base-url URL --job ID [--screenshot PATH] [--job-shot PATH] [--jobs-shot PATH] [--timeout-ms 60000] [--distance 2.5]
import fs from 'node:fs';
import { errorLine, launchWatched, makeReporter, parseArgs, screenshot, tid } from './lib.mjs';

const rep = makeReporter('e2e/viewer.mjs');
const { result } = rep;

/** Luminance statistics of the WebGL canvas (it keeps its drawing buffer), in the page. */
function canvasStats() {
  const c = document.querySelector('[data-testid="viewer-canvas"]');
  const w = c.width;
  const h = c.height;
  const off = document.createElement('canvas');
  off.width = w;
  off.height = h;
  const g = off.getContext('2d', { willReadFrequently: true });
  g.drawImage(c, 0, 0);
  const d = g.getImageData(0, 0, w, h).data;
  const bg = [d[0], d[1], d[2]];
  let n = 0;
  let sum = 0;
  let sum2 = 0;
  let notBg = 0;
  for (let i = 0; i < d.length; i += 16) {
    const y = 0.2126 * d[i] + 0.7152 * d[i + 1] + 0.0722 * d[i + 2];
    sum += y;
    sum2 += y * y;
    n += 1;
    if (Math.abs(d[i] - bg[0]) + Math.abs(d[i + 1] - bg[1]) + Math.abs(d[i + 2] - bg[2]) > 12) notBg += 1;
  }
  const mean = sum / n;
  return { width: w, height: h, mean, variance: sum2 / n - mean * mean, covered: notBg / n };
}

/** Share of sampled pixels that differ between two renders (as data URLs are heavy, hash in page). */
async function pixels(page) {
  return page.evaluate(() => {
    const c = document.querySelector('[data-testid="viewer-canvas"]');
    window.apadanaDebug.viewer.render();
    const off = document.createElement('canvas');
    off.width = c.width;
    off.height = c.height;
    const g = off.getContext('2d', { willReadFrequently: true });
    g.drawImage(c, 0, 0);
    return Array.from(g.getImageData(0, 0, c.width, c.height).data.filter((_, i) => i % 8 === 0));
  });
}
const changed = (a, b) => a.reduce((n, v, i) => n + (Math.abs(v - b[i]) > 10 ? 1 : 0), 0) / a.length;

/** Client pixels over the mesh (from the viewer's own ray caster), well apart from each other. */
function meshPixels(count) {
  const v = window.apadanaDebug.viewer;
  const r = v.renderer.domElement.getBoundingClientRect();
  const hits = [];
  for (let gy = 0.3; gy <= 0.7001; gy += 0.05) {
    for (let gx = 0.25; gx <= 0.75001; gx += 0.05) {
      const x = r.left + gx * r.width;
      const y = r.top + gy * r.height;
      const hit = v.surfacePointAt(x, y);
      if (hit && hit.on === 'mesh') hits.push({ x, y, p: hit.point.toArray() });
    }
  }
  // greedy: the pairs (0,1), (2,3)… are far apart on screen
  const out = [];
  const pool = [...hits];
  while (out.length < count && pool.length) {
    const a = pool.shift();
    pool.sort((p, q) => Math.hypot(q.x - a.x, q.y - a.y) - Math.hypot(p.x - a.x, p.y - a.y));
    const b = pool.shift();
    if (b) out.push(a, b);
  }
  return out.slice(0, count);
}

async function pickPair(page, tool, [a, b]) {
  await tid(page, `tool-${tool}`).click();
  await page.mouse.click(a.x, a.y);
  await page.mouse.click(b.x, b.y);
  await page.waitForFunction(
    (t) => document.querySelector('[data-testid="measure-result"]')?.dataset.tool === t,
    tool,
    { timeout: 5000 },
  );
  return tid(page, 'measure-result').evaluate((e) => ({ ...e.dataset, text: e.textContent.trim() }));
}

async function main() {
  const { named } = parseArgs(process.argv.slice(2));
  const baseUrl = named['base-url'];
  const jobId = named.job;
  if (named.help || !baseUrl || !jobId) {
    process.stderr.write('usage: node e2e/viewer.mjs --base-url URL --job ID [--screenshot PATH] [--job-shot PATH] [--jobs-shot PATH] [--timeout-ms 60000] [--distance 2.5]\n');
    return rep.finish(2, named.help ? null : '--base-url and --job are required');
  }
  const timeoutMs = Number(named['timeout-ms'] ?? 60000);
  const distance = Number(named.distance ?? 2.5);
  Object.assign(result, { base_url: baseUrl, job_id: jobId });
  const browser = await launchWatched(rep);
  if (!browser) return 3;
  const { page } = browser;
  let code = 1;
  let message = null;
  try {
    // The job page of the finished job: every report drawn, a link to the viewer.
    await page.goto(`${baseUrl}/#/jobs/${jobId}`, { waitUntil: 'load', timeout: 30000 });
    await tid(page, 'open-viewer').waitFor({ state: 'visible', timeout: 15000 });
    await page.waitForFunction(() => document.querySelectorAll('[data-testid="report"]').length >= 3, null, { timeout: 10000 }).catch(() => {});
    result.reports = await tid(page, 'report').evaluateAll((f) => f.map((e) => e.dataset.report));
    result.report_svg_elements = await page.locator('[data-testid="report"] svg *').count();
    if (named['job-shot']) await screenshot(page, named['job-shot']);

    const t0 = Date.now();
    await tid(page, 'open-viewer').click();
    const viewer = tid(page, 'viewer');
    const state = await page.waitForFunction(
      () => {
        const v = document.querySelector('[data-testid="viewer"]');
        if (!v) return null;
        if (v.dataset.state === 'error') return { error: document.querySelector('[data-testid="viewer-error"]')?.textContent };
        return v.dataset.state === 'ready' && v.dataset.meshLevel === 'full' ? { ok: true } : null;
      },
      null,
      { timeout: timeoutMs, polling: 100 },
    );
    const s = await state.jsonValue();
    if (s.error) throw new Error(`viewer error: ${s.error}`);
    result.loaded_ms = Date.now() - t0;
    const ds = await viewer.evaluate((e) => ({ ...e.dataset }));
    Object.assign(result, {
      first_geometry_ms: Number(ds.firstGeometryMs),
      mesh_faces: Number(ds.meshFaces),
      mesh_bytes: Number(ds.meshBytes),
      cameras: Number(ds.cameras ?? 0),
      points: Number(ds.points ?? 0),
    });
    result.info = await page.evaluate(() => window.apadanaDebug.viewer.info());
    result.canvas = await page.evaluate(canvasStats);
    if (!(result.canvas.variance > 20 && result.canvas.covered > 0.02)) throw new Error(`the canvas looks blank: ${JSON.stringify(result.canvas)}`);

    // The camera path is drawn: hiding it changes pixels; showing it again restores them.
    const withCams = await pixels(page);
    await tid(page, 'toggle-cameras').uncheck();
    const noCams = await pixels(page);
    await tid(page, 'toggle-cameras').check();
    result.camera_pixels = changed(withCams, noCams);
    result.camera_objects = await page.evaluate(() => {
      const c = window.apadanaDebug.viewer.cameras;
      return c ? { frustum_vertices: c.frustums.geometry.attributes.position.count, path: Boolean(c.group.getObjectByName('camera-path')) } : null;
    });
    if (!result.camera_objects || result.camera_objects.frustum_vertices !== 16 * result.cameras) throw new Error(`no camera frustums: ${JSON.stringify(result.camera_objects)}`);
    if (!(result.camera_pixels > 0.0005)) throw new Error(`the camera path is not visible (${result.camera_pixels} of pixels change when hidden)`);

    // Sparse points (when the calibration has any): hidden under the full mesh, shown on demand.
    if (result.points > 0) {
      const before = await pixels(page);
      await tid(page, 'toggle-points').check();
      result.point_pixels = changed(before, await pixels(page));
      await tid(page, 'toggle-points').uncheck();
      if (!(result.point_pixels > 0)) throw new Error('showing the sparse points changed no pixel');
    }

    // Scale from one known length, then a second distance in that unit.
    const spots = await page.evaluate(meshPixels, 12);
    if (spots.length < 4) throw new Error(`found only ${spots.length} pixels over the mesh to pick`);
    const first = await pickPair(page, 'scale', spots.slice(0, 2));
    await tid(page, 'scale-distance').fill(String(distance));
    await tid(page, 'scale-unit').selectOption('m');
    await tid(page, 'scale-apply').click();
    await page.waitForFunction(() => document.querySelector('[data-testid="scale-info"]')?.dataset.factor, null, { timeout: 5000 });
    const factor = Number(await tid(page, 'scale-info').getAttribute('data-factor'));
    const expectedFactor = distance / Number(first.model);
    result.scale = { model_length: Number(first.model), distance, factor, expected_factor: expectedFactor };
    if (!(Math.abs(factor - expectedFactor) <= 1e-6 * expectedFactor)) throw new Error(`scale factor ${factor}, expected ${expectedFactor}`);
    const second = await pickPair(page, 'measure', spots.slice(2, 4));
    const a = JSON.parse(second.a);
    const b = JSON.parse(second.b);
    const model = Math.hypot(a[0] - b[0], a[1] - b[1], a[2] - b[2]);
    const shown = Number.parseFloat(second.text.replace(/[^0-9.eE+-]/g, ' ').trim().split(/\s+/)[0]);
    result.measure = { text: second.text, model_length: model, shown, expected: model * factor, unit: second.unit };
    const decimals = (second.text.match(/\.(\d+)/)?.[1].length ?? 0);
    const scaleOfText = /\bcm\b/.test(second.text) ? 100 : /\bmm\b/.test(second.text) ? 1000 : 1;
    if (second.unit !== 'm') throw new Error(`measured in '${second.unit}', expected m`);
    if (!(Math.abs(shown / scaleOfText - model * factor) <= 0.6 * 10 ** -decimals / scaleOfText + 1e-6 * model * factor)) {
      throw new Error(`measured “${second.text}”, expected ${model * factor} m`);
    }

    // Which frames coloured a point (the first picked spot that some frame saw).
    await tid(page, 'tool-inspect').click();
    result.inspect_tries = 0;
    result.contributors = [];
    for (const spot of spots) {
      result.inspect_tries += 1;
      await page.mouse.click(spot.x, spot.y);
      await page.waitForFunction(() => {
        const c = document.querySelector('[data-testid="viewer"]')?.dataset.contributors;
        return c && c !== 'loading';
      }, null, { timeout: 10000 });
      result.contributors = await tid(page, 'contributor').evaluateAll((li) => li.map((e) => ({ frame: Number(e.dataset.frame), weight: Number(e.dataset.weight) })));
      result.inspected_point = spot.p;
      if (result.contributors.length) break;
    }
    if (!result.contributors.length) throw new Error(`no contributing frames shown: ${await tid(page, 'contributors-status').textContent()}`);
    const ws = result.contributors.map((c) => c.weight);
    if (ws.some((w, i) => w <= 0 || (i && w > ws[i - 1]))) throw new Error(`contributor weights not positive and best-first: ${ws}`);
    await page.waitForFunction(() => [...document.querySelectorAll('[data-testid="contributor"] img')].some((i) => i.complete && i.naturalWidth > 0), null, { timeout: 10000 });

    if (named.screenshot) result.screenshot_bytes = await screenshot(page, named.screenshot);

    // The screenshot button downloads a PNG of the view.
    const [download] = await Promise.all([page.waitForEvent('download', { timeout: 10000 }), tid(page, 'screenshot-button').click()]);
    const png = fs.readFileSync(await download.path());
    result.screenshot_button = { name: download.suggestedFilename(), bytes: png.length, png: png.subarray(1, 4).toString() === 'PNG' };
    if (!result.screenshot_button.png || png.length < 10000) throw new Error(`the screenshot button gave ${JSON.stringify(result.screenshot_button)}`);

    // The scale is stored by the job: a reload shows it.
    await page.reload({ waitUntil: 'load' });
    await page.waitForFunction(() => document.querySelector('[data-testid="scale-info"]')?.dataset.factor, null, { timeout: 15000 });
    result.scale.after_reload = Number(await tid(page, 'scale-info').getAttribute('data-factor'));
    if (Math.abs(result.scale.after_reload - factor) > 1e-9 * factor) throw new Error(`scale after reload ${result.scale.after_reload} ≠ ${factor}`);

    // Leaving the viewer frees every geometry and texture.
    await tid(page, 'viewer-back').click();
    await page.waitForFunction(() => window.apadanaDebug?.lastDisposal, null, { timeout: 5000 });
    result.disposal = await page.evaluate(() => window.apadanaDebug.lastDisposal);
    if (result.disposal.geometries !== 0 || result.disposal.textures !== 0) throw new Error(`GPU resources left after leaving: ${JSON.stringify(result.disposal)}`);
    if (named['jobs-shot']) {
      await tid(page, 'nav-jobs').click();
      await page.locator(`[data-testid="job-row"][data-job-id="${jobId}"]`).waitFor({ timeout: 10000 });
      await screenshot(page, named['jobs-shot']);
    }
    result.ok = true;
    code = 0;
  } catch (err) {
    message = err.name === 'TimeoutError' ? `timed out: ${errorLine(err)}` : errorLine(err);
    if (named.screenshot) await screenshot(page, named.screenshot).catch(() => {});
  } finally {
    await browser.close();
  }
  return rep.finish(code, message);
}

main().then(
  (code) => process.exit(code),
  (err) => process.exit(rep.finish(1, `unexpected: ${err?.stack ?? err}`)),
);
