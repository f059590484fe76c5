// The stage reports (job.stages[].metrics) drawn as plots and tables. Every report is optional
// and looked up defensively: whatever exists is drawn, the rest is skipped.
import { el } from './dom.js';
import { formatDuration, formatNumber, humanize } from './format.js';
import { barChart, lineChart } from './plots.js';

const isObj = (x) => x != null && typeof x === 'object' && !Array.isArray(x);
const isNum = (x) => typeof x === 'number' && Number.isFinite(x);
const numArray = (a) => Array.isArray(a) && a.length > 0 && a.every((x) => isNum(x) || x == null);
const isHistogram = (h) => isObj(h) && numArray(h.counts);

/** {counts, bins} of a report histogram, whose bin edges may be called bins, edges or edges_<unit>. */
function histogram(h) {
  const key = Object.keys(h).find((k) => k !== 'counts' && /^(bins|edges)(_|$)/.test(k) && numArray(h[k]));
  return { counts: h.counts, bins: key ? h[key] : null };
}

/** Metrics of the stage `name`, or of the first stage whose metrics have `key`. */
function metricsWith(stages, key, preferred) {
  const withMetrics = (stages ?? []).filter((s) => isObj(s.metrics));
  const named = withMetrics.find((s) => s.name === preferred && key in s.metrics);
  if (named) return [named.name, named.metrics];
  const any = withMetrics.find((s) => key in s.metrics);
  return any ? [any.name, any.metrics] : [null, null];
}

/** Depth-first search for the first value under a key matching `re` that passes `test`. */
function findDeep(obj, re, test, depth = 0) {
  if (!isObj(obj) || depth > 5) return null;
  for (const [k, v] of Object.entries(obj)) if (re.test(k) && test(v)) return v;
  for (const v of Object.values(obj)) {
    const r = findDeep(v, re, test, depth + 1);
    if (r != null) return r;
  }
  return null;
}

function figure(id, title, stage, plot, note) {
  return el(
    'figure',
    { class: 'report', 'data-testid': 'report', dataset: { report: id, stage: stage ?? '' } },
    el('figcaption', {}, el('span', { class: 'report-title' }, title), stage ? el('span', { class: 'muted small' }, ` · ${humanize(stage)}`) : null),
    plot,
    note ? el('p', { class: 'muted small report-note' }, note) : null,
  );
}

function tracksPerFrame(stages) {
  const [stage, m] = metricsWith(stages, 'tracks_per_frame', 'track');
  let v = m?.tracks_per_frame;
  if (isObj(v)) v = v.live_tracks ?? v.counts ?? v.values;
  if (!numArray(v)) return null;
  const mean = isNum(m.mean_tracks_per_frame) ? `mean ${formatNumber(m.mean_tracks_per_frame, 3)} per frame` : null;
  const plot = lineChart([{ name: 'live tracks', color: 'var(--accent)', points: v.map((y, i) => [i, y]) }], {
    title: 'Live tracks per frame',
    xLabel: 'frame',
    yLabel: 'tracks',
    yMin: 0,
  });
  return figure('tracks-per-frame', 'Tracks per frame', stage, plot, [mean, isNum(m.tracks) ? `${formatNumber(m.tracks)} tracks` : null].filter(Boolean).join(' · '));
}

function trackLengths(stages) {
  const [stage, m] = metricsWith(stages, 'track_length_histogram', 'track');
  const h = m?.track_length_histogram;
  if (!isHistogram(h)) return null;
  const note = isNum(m.median_track_length) ? `median ${formatNumber(m.median_track_length, 3)} frames, mean ${formatNumber(m.mean_track_length, 3)}` : null;
  return figure('track-lengths', 'Track lengths', stage, barChart(histogram(h), { title: 'Track length histogram', xLabel: 'track length (frames)', yLabel: 'tracks' }), note);
}

function reprojection(stages) {
  const candidates = (stages ?? []).filter((s) => isObj(s.metrics));
  candidates.sort((a, b) => (b.name === 'calibrate') - (a.name === 'calibrate'));
  for (const s of candidates) {
    const re = findDeep(s.metrics, /reproj/i, (v) => isHistogram(v) || isHistogram(v?.histogram));
    if (!re) continue;
    const h = histogram(isHistogram(re) ? re : re.histogram);
    const facts = isObj(re)
      ? Object.entries(re)
          .filter(([k, v]) => isNum(v) && k !== 'histogram')
          .map(([k, v]) => `${k.replace(/_/g, ' ')} ${formatNumber(v, 3)}`)
          .join(' · ')
      : '';
    return figure('reprojection', 'Reprojection error', s.name, barChart(h, { title: 'Reprojection error histogram', xLabel: 'error (px)', yLabel: 'observations' }), facts);
  }
  return null;
}

function exposure(stages) {
  const [stage, m] = metricsWith(stages, 'series', 'exposure');
  let s = m?.series;
  if (Array.isArray(s) && s.every(isObj)) {
    // a list of {frame, exposure_r, …} rows → columns
    s = Object.fromEntries(['frame', 'exposure_r', 'exposure_g', 'exposure_b'].map((k) => [k, s.map((r) => r[k])]));
  }
  if (!isObj(s)) return null;
  const chans = [
    ['exposure_r', 'red', '#d0473c'],
    ['exposure_g', 'green', '#3f9a4f'],
    ['exposure_b', 'blue', '#3b6ea5'],
  ].filter(([k]) => numArray(s[k]));
  if (!chans.length) return null;
  const frames = numArray(s.frame) ? s.frame : null;
  const series = chans.map(([k, name, color]) => ({ name, color, points: s[k].map((y, i) => [frames ? frames[i] : i, y]) }));
  const range = numArray(m.exposure_range) ? `gains ${formatNumber(m.exposure_range[0], 3)} – ${formatNumber(m.exposure_range[1], 3)}` : null;
  return figure('exposure', 'Exposure gains per frame', stage, lineChart(series, { title: 'Exposure gain per frame and channel', xLabel: 'frame', yLabel: 'gain' }), range);
}

function carveSweeps(stages) {
  const [stage, m] = metricsWith(stages, 'carved_per_sweep', 'carve');
  let carved = m?.carved_per_sweep;
  const per = Array.isArray(m?.per_sweep) && m.per_sweep.every(isObj) ? m.per_sweep : null;
  if (!numArray(carved) && per) carved = per.map((x) => x.carved ?? null);
  if (!numArray(carved)) return null;
  const h = { bins: carved.map((_, i) => i + 1), counts: carved.map((x) => x ?? 0) };
  const total = carved.reduce((a, b) => a + (b ?? 0), 0);
  const dirs = per ? ` (directions ${per.map((x) => x.direction ?? '?').join(' ')})` : '';
  const facts = [`${formatNumber(total)} voxels carved in ${carved.length} sweeps${dirs}`];
  if (isNum(m.solid_voxels)) facts.push(`${formatNumber(m.solid_voxels)} solid voxels left`);
  if (m.converged != null) facts.push(m.converged ? 'converged' : 'not converged');
  return figure('carve-sweeps', 'Voxels carved per sweep', stage, barChart(h, { title: 'Voxels carved per sweep', xLabel: 'sweep', yLabel: 'voxels carved' }), facts.join(' · '));
}

function meshRefinement(stages) {
  const [stage, m] = metricsWith(stages, 'refine', 'mesh');
  const r = m?.refine;
  if (!isObj(r) || !isHistogram(r.offset_histogram)) return null;
  const facts = [];
  const pass = Array.isArray(r.passes) && isObj(r.passes[0]) ? r.passes[0] : null;
  if (isNum(pass?.confident_share)) facts.push(`${formatNumber(100 * pass.confident_share, 3)} % of the scored vertices confident`);
  if (isNum(r.moved_inward_voxels?.median)) facts.push(`median ${formatNumber(r.moved_inward_voxels.median, 3)} voxels inward`);
  if (isNum(r.views)) facts.push(`${r.views} views`);
  const plot = barChart(histogram(r.offset_histogram), { title: 'How far the refinement moved the vertices', xLabel: 'offset (voxels, + inward)', yLabel: 'vertices' });
  return figure('mesh-refine', 'Surface refinement', stage, plot, facts.join(' · '));
}

/** Scalar leaves of an object as [dotted key, value] (short numeric arrays joined). */
function flatten(obj, prefix = '', out = [], depth = 0) {
  if (!isObj(obj) || depth > 3) return out;
  for (const [k, v] of Object.entries(obj)) {
    const key = prefix ? `${prefix}.${k}` : k;
    if (isObj(v)) flatten(v, key, out, depth + 1);
    else if (Array.isArray(v)) {
      if (v.length <= 6 && v.every((x) => x == null || typeof x !== 'object')) out.push([key, v]);
    } else out.push([key, v]);
  }
  return out;
}

const cell = (v, key = '') => {
  if (v == null) return '—';
  if (typeof v === 'boolean') return v ? 'yes' : 'no';
  if (Array.isArray(v)) return v.map((x) => cell(x)).join(', ');
  if (isNum(v) && /(^|_)(wall_)?time(_s)?$|_s$|seconds/.test(key)) return formatDuration(v);
  return isNum(v) ? formatNumber(v, 4) : String(v);
};

function crosscheck(stages) {
  const s = (stages ?? []).find((x) => x.name === 'crosscheck' && isObj(x.metrics));
  const m = s?.metrics ?? metricsWith(stages, 'pycolmap', 'crosscheck')[1];
  if (!isObj(m)) return null;
  const stage = s?.name ?? 'crosscheck';
  const blocks = [];
  const ours = isObj(m.ours) ? m.ours : null;
  const py = isObj(m.pycolmap) ? m.pycolmap : null;
  if (ours || py) {
    const a = new Map(flatten(ours ?? {}));
    const b = new Map(flatten(py ?? {}));
    const keys = [...new Set([...a.keys(), ...b.keys()])];
    blocks.push(
      el(
        'table',
        { class: 'kv-table', 'data-testid': 'crosscheck-table' },
        el('thead', {}, el('tr', {}, el('th', {}, ''), el('th', {}, 'ours'), el('th', {}, 'pycolmap'))),
        el('tbody', {}, keys.map((k) => el('tr', { dataset: { key: k } }, el('th', {}, k.replace(/_/g, ' ')), el('td', {}, cell(a.get(k), k)), el('td', {}, cell(b.get(k), k))))),
      ),
    );
  }
  const skip = new Set(['ours', 'pycolmap', 'warnings', 'stage', 'key', 'started_at', 'wall_time_s', 'config']);
  const rest = flatten(Object.fromEntries(Object.entries(m).filter(([k]) => !skip.has(k))));
  if (rest.length) {
    blocks.push(
      el(
        'table',
        { class: 'kv-table', 'data-testid': 'crosscheck-comparison' },
        el('thead', {}, el('tr', {}, el('th', {}, 'comparison'), el('th', {}, ''))),
        el('tbody', {}, rest.map(([k, v]) => el('tr', { dataset: { key: k } }, el('th', {}, k.replace(/_/g, ' ')), el('td', {}, cell(v, k))))),
      ),
    );
  }
  if (!blocks.length) return null;
  return figure('crosscheck', 'Cross-check with pycolmap', stage, el('div', { class: 'kv-tables' }, blocks), m.skipped ? `skipped: ${m.skipped}` : null);
}

const BUILDERS = [tracksPerFrame, trackLengths, reprojection, exposure, carveSweeps, meshRefinement, crosscheck];

/** Report figures for the job's stages (an empty list when none has a plottable report). */
export function reportFigures(stages) {
  const out = [];
  for (const build of BUILDERS) {
    try {
      const f = build(stages);
      if (f) out.push(f);
    } catch (err) {
      console.warn('report', build.name, err); // a malformed report must not break the page
    }
  }
  return out;
}

/** A signature of the reports' inputs, to redraw only when a stage report changed. */
export function reportSignature(stages) {
  return (stages ?? []).map((s) => `${s.name}:${s.status}:${s.finished_at ?? ''}:${isObj(s.metrics) ? 1 : 0}`).join('|');
}
