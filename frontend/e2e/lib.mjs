// Shared by the browser scripts: argument parsing, Debian's Chromium with software WebGL
// (SwiftShader through ANGLE), one-JSON-line results, and page probes.
import fs from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import { chromium } from 'playwright-core';

export const CHROMIUM = process.env.CHROMIUM_PATH || '/usr/bin/chromium';
export const CHROMIUM_ARGS = [
  '--headless',
  '--no-sandbox',
  '--use-angle=swiftshader',
  '--enable-unsafe-swiftshader',
  '--ignore-gpu-blocklist',
  '--disable-quic',
  '--no-first-run',
  '--disable-background-networking',
  '--disable-component-update',
  '--disable-sync',
];

/** --name value / --name=value pairs (and bare positionals) → {named, positional}. */
export function parseArgs(argv) {
  const named = {};
  const positional = [];
  for (let i = 0; i < argv.length; i++) {
    const a = argv[i];
    if (a === '-h' || a === '--help') named.help = true;
    else if (a.startsWith('--')) {
      const eq = a.indexOf('=');
      if (eq > 0) named[a.slice(2, eq)] = a.slice(eq + 1);
      else named[a.slice(2)] = argv[++i];
    } else positional.push(a);
  }
  return { named, positional };
}

/** A result object printed as one JSON line at the end; exit code 0 ok, 1 failed, 2 usage, 3 no browser. */
export function makeReporter(name) {
  const result = { ok: false };
  const consoleErrors = [];
  const failedRequests = [];
  return {
    result,
    consoleErrors,
    failedRequests,
    finish(code, message) {
      if (message) result.error = message;
      if (consoleErrors.length) result.console_errors = consoleErrors.slice(0, 20);
      if (failedRequests.length) result.failed_requests = failedRequests.slice(0, 20);
      process.stdout.write(`${JSON.stringify(result)}\n`);
      if (code !== 0 && message) process.stderr.write(`${name}: FAILED: ${message}\n`);
      return code;
    },
  };
}

/** Launch Chromium with a fresh profile → {context, page, close()}; throws with a short message. */
export async function launch({ viewport = { width: 1280, height: 860 } } = {}) {
  if (!fs.existsSync(CHROMIUM)) throw new Error(`Chromium not found at ${CHROMIUM} (apt-get install -y chromium, or set CHROMIUM_PATH)`);
  const userDataDir = fs.mkdtempSync(path.join(os.tmpdir(), 'apadana-e2e-'));
  let context;
  try {
    context = await chromium.launchPersistentContext(userDataDir, {
      executablePath: CHROMIUM,
      headless: true,
      args: CHROMIUM_ARGS,
      viewport,
      acceptDownloads: true,
      timeout: 60000,
    });
  } catch (err) {
    fs.rmSync(userDataDir, { recursive: true, force: true });
    throw new Error(`could not launch Chromium: ${err.message.split('\n')[0]}`);
  }
  const page = context.pages()[0] ?? (await context.newPage());
  return {
    context,
    page,
    async close() {
      await context.close().catch(() => {});
      fs.rmSync(userDataDir, { recursive: true, force: true });
    },
  };
}

/** Launch Chromium and watch its page into the reporter `rep` (`watch`: watchPage's options)
 * → the browser, or null once `rep` has finished with exit code 3 (no browser). */
export async function launchWatched(rep, watch = {}) {
  let browser;
  try {
    browser = await launch();
  } catch (err) {
    rep.finish(3, errorLine(err));
    return null;
  }
  watchPage(browser.page, rep, watch);
  return browser;
}

/** Record console errors, page errors and failed /api/ requests into the reporter. */
export function watchPage(page, rep, { ignore = /\/events$/ } = {}) {
  page.on('console', (m) => m.type() === 'error' && rep.consoleErrors.push(m.text()));
  page.on('pageerror', (e) => rep.consoleErrors.push(`pageerror: ${e.message}`));
  page.on('requestfailed', (r) => {
    if (!ignore.test(new URL(r.url()).pathname)) rep.failedRequests.push(`${r.method()} ${r.url()} ${r.failure()?.errorText}`);
  });
  page.on('response', (r) => {
    if (r.status() >= 400 && new URL(r.url()).pathname.startsWith('/api/')) rep.failedRequests.push(`${r.request().method()} ${r.url()} -> ${r.status()}`);
  });
}

export const tid = (page, id) => page.locator(`[data-testid="${id}"]`);

/** Save a full-page screenshot when `file` is set (folders made); returns its size in bytes. */
export async function screenshot(page, file, opts = {}) {
  if (!file) return null;
  fs.mkdirSync(path.dirname(path.resolve(file)), { recursive: true });
  await page.screenshot({ path: file, fullPage: true, timeout: 15000, ...opts });
  return fs.statSync(file).size;
}

export const errorLine = (err) => (err?.message ?? String(err)).split('\n')[0];
