#!/usr/bin/env node
// Viewer benchmark (issue 5): bytes on the wire per face of the streamed mesh, and the time from
// opening the viewer (the click on “Open the 3D viewer”) to the first geometry on screen and to
// the full mesh, over several cold loads (HTTP cache off) of a finished job. Writes JSON.
//
//   node e2e/bench.mjs --base-url URL --job ID [--repeats 5] [--out ../bench/viewer.json] [--screenshot PNG]
import fs from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import { errorLine, launchWatched, makeReporter, parseArgs, screenshot, tid } from './lib.mjs';

const rep = makeReporter('e2e/bench.mjs');
const { result } = rep;
const median = (a) => [...a].sort((p, q) => p - q)[Math.floor(a.length / 2)];

async function oneLoad(page, cdp, baseUrl, jobId) {
  const wire = new Map(); // requestId → {url, bytes}
  const onResponse = (e) => wire.set(e.requestId, { url: e.response.url, bytes: 0 });
  const onFinished = (e) => {
    const w = wire.get(e.requestId);
    if (w) w.bytes = e.encodedDataLength;
  };
  cdp.on('Network.responseReceived', onResponse);
  cdp.on('Network.loadingFinished', onFinished);
  await page.goto(`${baseUrl}/#/jobs/${jobId}`, { waitUntil: 'load', timeout: 30000 });
  await tid(page, 'open-viewer').waitFor({ state: 'visible', timeout: 15000 });
  wire.clear();
  // The clock starts when the click reaches the page (not when Playwright starts to act).
  await page.evaluate(() => {
    document.addEventListener(
      'click',
      () => {
        window.__openedAt = performance.now();
      },
      { capture: true, once: true },
    );
  });
  await tid(page, 'open-viewer').click();
  await page.waitForFunction(
    () => {
      const v = document.querySelector('[data-testid="viewer"]');
      if (v?.dataset.state === 'error') throw new Error(document.querySelector('[data-testid="viewer-error"]')?.textContent);
      return v?.dataset.state === 'ready' && v.dataset.meshLevel === 'full';
    },
    null,
    { timeout: 60000, polling: 50 },
  );
  const t = await page.evaluate(() => {
    const mark = (n) => performance.getEntriesByName(n).at(-1)?.startTime ?? NaN;
    return {
      first_geometry_ms: mark('apadana:viewer-first-geometry') - window.__openedAt,
      first_mesh_ms: mark('apadana:viewer-mesh-coarse') - window.__openedAt,
      full_mesh_ms: mark('apadana:viewer-mesh-full') - window.__openedAt,
      faces: Number(document.querySelector('[data-testid="viewer"]').dataset.meshFaces),
    };
  });
  cdp.off('Network.responseReceived', onResponse);
  cdp.off('Network.loadingFinished', onFinished);
  const bytesOf = (re) => [...wire.values()].filter((w) => re.test(new URL(w.url).pathname)).reduce((s, w) => s + w.bytes, 0);
  return {
    ...t,
    wire_bytes: {
      mesh: bytesOf(/\/mesh\/mesh_draco\.glb$|\/mesh\/mesh\.glb$/),
      coarse: bytesOf(/\/mesh\/mesh_coarse\.glb$/),
      cameras_points: bytesOf(/\/viewer\/(cameras|points)\.json$/),
      decoder: bytesOf(/\/assets\/draco_/),
      viewer_code: bytesOf(/\/assets\/page-.*\.(js|css)$/),
      all: [...wire.values()].reduce((s, w) => s + w.bytes, 0),
    },
  };
}

async function main() {
  const { named } = parseArgs(process.argv.slice(2));
  const baseUrl = named['base-url'];
  const jobId = named.job;
  const repeats = Number(named.repeats ?? 5);
  const out = named.out ? path.resolve(named.out) : null;
  if (named.help || !baseUrl || !jobId) {
    process.stderr.write('usage: node e2e/bench.mjs --base-url URL --job ID [--repeats 5] [--out ../bench/viewer.json] [--screenshot PNG]\n');
    return rep.finish(2, named.help ? null : '--base-url and --job are required');
  }
  const browser = await launchWatched(rep);
  if (!browser) return 3;
  const { page, context } = browser;
  let code = 1;
  let message = null;
  try {
    const cdp = await context.newCDPSession(page);
    await cdp.send('Network.enable');
    await cdp.send('Network.setCacheDisabled', { cacheDisabled: true });
    const runs = [];
    for (let i = 0; i < repeats; i++) runs.push(await oneLoad(page, cdp, baseUrl, jobId));
    const faces = runs[0].faces;
    const meshBytes = runs[0].wire_bytes.mesh;
    Object.assign(result, {
      job_id: jobId,
      faces,
      mesh_wire_bytes: meshBytes,
      bytes_per_face: meshBytes / faces,
      coarse_wire_bytes: runs[0].wire_bytes.coarse,
      first_geometry_ms_median: median(runs.map((r) => r.first_geometry_ms)),
      first_mesh_ms_median: median(runs.map((r) => r.first_mesh_ms).filter(Number.isFinite)) ?? null,
      full_mesh_ms_median: median(runs.map((r) => r.full_mesh_ms)),
      repeats,
      runs,
      bars: { bytes_per_face_max: 3, first_geometry_ms_max: 1000 },
      host: { cpus: os.cpus().length, load1: os.loadavg()[0], browser: 'Chromium headless, SwiftShader WebGL', note: 'localhost, HTTP cache off' },
    });
    if (named.screenshot) await screenshot(page, named.screenshot);
    result.ok = true;
    code = 0;
  } catch (err) {
    message = errorLine(err);
  } finally {
    await browser.close();
  }
  if (out && code === 0) {
    fs.mkdirSync(path.dirname(out), { recursive: true });
    fs.writeFileSync(out, `${JSON.stringify(result, null, 2)}\n`);
  }
  return rep.finish(code, message);
}

main().then(
  (code) => process.exit(code),
  (err) => process.exit(rep.finish(1, `unexpected: ${err?.stack ?? err}`)),
);
