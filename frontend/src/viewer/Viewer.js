// The 3D viewer: three.js scene of a job's reconstruction, streamed in order — sparse points and
// the camera path first, then the coarse mesh, then the full mesh (with byte progress) — with
// orbit / pan / zoom, layer toggles, picking (distance, scale, which frames coloured a point),
// screenshots, and disposal of every GPU resource when it is closed.
//
// It knows nothing of the app shell: give it a container, a job id and the REST functions
// (defaults to src/api.js). Events: viewer.on(name, fn) with
//   'manifest' (manifest), 'layer' ({name, count}), 'progress' ({what, loaded, total}),
//   'mesh' ({level, faces, vertices, bytes}), 'first-geometry' ({ms}), 'status' (text),
//   'pick' ({tool, point}), 'measure' ({tool, a, b, length}), 'scale' (scale), 'error' (Error).
import {
  AmbientLight,
  Box3,
  Color,
  DirectionalLight,
  DoubleSide,
  Group,
  MeshBasicMaterial,
  MeshLambertMaterial,
  PerspectiveCamera,
  Raycaster,
  Scene,
  Sphere,
  Vector2,
  Vector3,
  WebGLRenderer,
} from 'three';
import { OrbitControls } from 'three/examples/jsm/controls/OrbitControls.js';
import { DRACOLoader, DRACO_GLTF_CONFIG } from 'three/examples/jsm/loaders/DRACOLoader.js';
import { GLTFLoader } from 'three/examples/jsm/loaders/GLTFLoader.js';
import * as defaultApi from '../api.js';
import { cameraAxes, cameraFrames, makeCameraPath, makeMarker, makePoints, makeSegment } from './objects.js';

/** The Draco decoder for glTF (wasm + wrapper): files of three that Vite copies into the build
 * (dist/assets/, hashed) because DRACOLoader names them with import.meta.url — no CDN. */
export const DRACO_PATH = DRACO_GLTF_CONFIG;

const CLICK_SLOP_PX = 5;

function disposeMaterial(m) {
  if (!m) return;
  for (const v of Object.values(m)) if (v && v.isTexture) v.dispose();
  m.dispose();
}

/** Dispose every geometry, material and texture under `root`. */
export function disposeObject(root) {
  root?.traverse?.((o) => {
    o.geometry?.dispose?.();
    if (Array.isArray(o.material)) o.material.forEach(disposeMaterial);
    else disposeMaterial(o.material);
  });
}

/** Robust centre (per-axis median) and radius (90th percentile distance) of position arrays
 * (each a flat (3N,) Float32Array), sampling about 5000 points in all. */
function robustSphere(arrays) {
  const total = arrays.reduce((s, a) => s + a.length / 3, 0);
  if (!total) return null;
  const step = Math.max(1, Math.floor(total / 5000));
  const xs = [];
  const ys = [];
  const zs = [];
  for (const pos of arrays) {
    for (let i = 0; i < pos.length / 3; i += step) {
      xs.push(pos[i * 3]);
      ys.push(pos[i * 3 + 1]);
      zs.push(pos[i * 3 + 2]);
    }
  }
  const med = (a) => [...a].sort((p, q) => p - q)[Math.floor(a.length / 2)];
  const c = new Vector3(med(xs), med(ys), med(zs));
  const d = xs.map((x, i) => Math.hypot(x - c.x, ys[i] - c.y, zs[i] - c.z)).sort((p, q) => p - q);
  return new Sphere(c, Math.max(d[Math.floor(d.length * 0.9)] || 0, 1e-6));
}

/** Position arrays of every mesh under `root`. */
function positionsOf(root) {
  const out = [];
  root?.traverse?.((o) => o.isMesh && out.push(o.geometry.attributes.position.array));
  return out;
}

/** Median of a list of numbers (0 when empty). */
const median = (a) => (a.length ? [...a].sort((p, q) => p - q)[Math.floor(a.length / 2)] : 0);

export class Viewer {
  constructor(container, { jobId, api = defaultApi, decoderPath = DRACO_PATH } = {}) {
    this.container = container;
    this.jobId = jobId;
    this.api = api;
    this.t0 = performance.now();
    this.listeners = new Map();
    this.abort = new AbortController();
    this.disposed = false;
    this.tool = 'inspect';
    this.picks = [];
    this.scale = null; // {factor, unit}
    this.manifest = null;
    this.meshLevel = null; // 'coarse' | 'full'
    this.mesh = null;
    this.points = null;
    this.cameras = null; // {group, frustums, setHighlight, frames}
    this.visible = { mesh: true, points: true, cameras: true };
    this.shading = 'lit';
    this.firstGeometryMs = null;
    this.userMoved = false;
    this.up = null;
    this._groundUp = null;
    this.framed = false;
    this.bytes = {};

    // Ask for the manifest and the small JSON layers before the (slow) WebGL set-up.
    this._early = this._fetchSparse();
    this._early.catch(() => {}); // handled in load()

    let renderer;
    try {
      renderer = new WebGLRenderer({ antialias: true, preserveDrawingBuffer: true, alpha: false, powerPreference: 'high-performance' });
    } catch (err) {
      throw new Error(`This browser cannot show 3D (WebGL is unavailable): ${err.message}`);
    }
    this.renderer = renderer;
    renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
    renderer.setClearColor(new Color(0x1d1b19));
    const canvas = renderer.domElement;
    canvas.className = 'viewer-canvas';
    canvas.dataset.testid = 'viewer-canvas';
    canvas.tabIndex = 0;
    canvas.setAttribute('aria-label', '3D view: drag to orbit, right-drag or shift-drag to pan, wheel to zoom');
    container.append(canvas);
    this.overlay = document.createElement('div');
    this.overlay.className = 'viewer-overlay';
    container.append(this.overlay);
    this.label = document.createElement('div');
    this.label.className = 'viewer-label';
    this.label.dataset.testid = 'viewer-label';
    this.label.hidden = true;
    this.overlay.append(this.label);

    this.scene = new Scene();
    this.model = new Group();
    this.model.name = 'model';
    this.annotations = new Group();
    this.annotations.name = 'annotations';
    this.scene.add(this.model, this.annotations);
    this.camera = new PerspectiveCamera(50, 1, 0.01, 1000);
    this.camera.position.set(3, 2, 3);
    this.scene.add(this.camera);
    // Intensities in three's physical units (×π of the old ones): ambient + a headlight ≈ 1 albedo.
    this.scene.add(new AmbientLight(0xffffff, 0.6 * Math.PI));
    const head = new DirectionalLight(0xffffff, 0.45 * Math.PI);
    head.position.set(0.4, 0.6, 0);
    head.target.position.set(0, 0, -1);
    this.camera.add(head, head.target);
    this.bounds = new Sphere(new Vector3(), 1);
    this._makeControls();

    this.raycaster = new Raycaster();
    this.draco = new DRACOLoader().setDecoderPath(decoderPath);
    this.gltf = new GLTFLoader().setDRACOLoader(this.draco);

    this._onResize = () => this.resize();
    this.resizeObserver = new ResizeObserver(this._onResize);
    this.resizeObserver.observe(container);
    this._down = null;
    this._onPointerDown = (e) => {
      this._down = { x: e.clientX, y: e.clientY, button: e.button };
    };
    this._onPointerUp = (e) => {
      const d = this._down;
      this._down = null;
      if (!d || d.button !== 0 || Math.hypot(e.clientX - d.x, e.clientY - d.y) > CLICK_SLOP_PX) return;
      this.pickAt(e.clientX, e.clientY);
    };
    canvas.addEventListener('pointerdown', this._onPointerDown);
    canvas.addEventListener('pointerup', this._onPointerUp);
    this.resize();
  }

  // --- events ------------------------------------------------------------------------------------
  on(name, fn) {
    if (!this.listeners.has(name)) this.listeners.set(name, new Set());
    this.listeners.get(name).add(fn);
    return () => this.listeners.get(name)?.delete(fn);
  }
  emit(name, payload) {
    for (const fn of this.listeners.get(name) ?? []) {
      try {
        fn(payload);
      } catch (err) {
        console.error(`viewer ${name} handler`, err);
      }
    }
  }

  // --- rendering ---------------------------------------------------------------------------------
  _makeControls() {
    const old = this.controls;
    const target = old ? old.target.clone() : new Vector3();
    old?.dispose();
    const c = new OrbitControls(this.camera, this.renderer.domElement);
    c.target.copy(target);
    c.enableDamping = false; // render on demand
    c.screenSpacePanning = true;
    c.addEventListener('change', () => this.requestRender());
    c.addEventListener('start', () => {
      this.userMoved = true;
    });
    c.update();
    this.controls = c;
  }

  resize() {
    if (this.disposed) return;
    const w = Math.max(1, this.container.clientWidth);
    const h = Math.max(1, this.container.clientHeight);
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.requestRender();
  }

  requestRender() {
    if (this.disposed || this._frame) return;
    this._frame = requestAnimationFrame(() => {
      this._frame = null;
      this.render();
    });
  }

  render() {
    if (this.disposed) return;
    this.renderer.render(this.scene, this.camera);
    this._placeLabel();
    if (this.firstGeometryMs == null && this._hasGeometryOnScreen()) {
      this.firstGeometryMs = performance.now() - this.t0;
      performance.mark('apadana:viewer-first-geometry');
      this.emit('first-geometry', { ms: this.firstGeometryMs, sinceNavigationMs: performance.now() });
    }
  }

  _hasGeometryOnScreen() {
    return [this.mesh, this.points, this.cameras?.group].some((o) => o && o.visible && o.parent);
  }

  _placeLabel() {
    if (!this._labelAt || this.label.hidden) return;
    const p = this._labelAt.clone().project(this.camera);
    const behind = p.z > 1;
    const w = this.container.clientWidth;
    const h = this.container.clientHeight;
    this.label.style.transform = `translate(${((p.x + 1) / 2) * w}px, ${((1 - p.y) / 2) * h}px) translate(-50%, -130%)`;
    this.label.style.visibility = behind ? 'hidden' : 'visible';
  }

  // --- loading -------------------------------------------------------------------------------------
  /** The manifest, then the camera path and sparse points JSON (in parallel):
   * {manifest, cameras: json|Error|null, points: json|Error|null}. */
  async _fetchSparse() {
    const { signal } = this.abort;
    const manifest = await this.api.getViewerManifest(this.jobId, { signal });
    const get = (url) => (url ? this.api.getJson(url, { signal }).catch((err) => err) : null);
    const [cameras, points] = await Promise.all([get(manifest?.cameras), get(manifest?.points)]);
    return { manifest, cameras, points };
  }

  /** Load everything in streaming order. Resolves when the best available level is shown. */
  async load() {
    const { signal } = this.abort;
    this.emit('status', 'Asking the server what can be shown…');
    const { manifest, cameras, points } = await this._early;
    if (this.disposed) return;
    this.manifest = manifest;
    if (manifest?.scale?.factor) this.scale = { factor: manifest.scale.factor, unit: manifest.scale.unit || 'm' };
    this.emit('manifest', manifest);
    if (!manifest || !(manifest.mesh || manifest.mesh_coarse || manifest.points || manifest.cameras)) {
      this.emit('status', 'Nothing to show yet: the job has produced no cameras, points or mesh.');
      return;
    }
    for (const [json, add] of [
      [cameras, (j) => this._addCameras(j)],
      [points, (j) => this._addPoints(j)],
    ]) {
      if (json instanceof Error) {
        if (json.name !== 'AbortError') this.emit('error', json);
      } else if (json) add(json);
    }
    this._frame0();

    let coarseShown = null;
    if (manifest.mesh_coarse && manifest.mesh_coarse !== manifest.mesh) {
      this.emit('status', 'Loading a coarse mesh…');
      try {
        const { buffer, bytes } = await this.api.fetchBytes(manifest.mesh_coarse, {
          signal,
          onProgress: (loaded, total) => this.emit('progress', { what: 'mesh_coarse', loaded, total }),
        });
        this.bytes.mesh_coarse = bytes;
        // Parse while the full mesh downloads.
        coarseShown = this._parseGlb(buffer).then((obj) => {
          if (this.disposed || this.meshLevel === 'full') return disposeObject(obj);
          this._setMesh(obj, 'coarse', bytes);
        });
      } catch (err) {
        if (err?.name === 'AbortError') return;
        this.emit('error', err);
      }
    }
    if (manifest.mesh) {
      this.emit('status', 'Loading the mesh…');
      try {
        const { buffer, bytes } = await this.api.fetchBytes(manifest.mesh, {
          signal,
          onProgress: (loaded, total) => this.emit('progress', { what: 'mesh', loaded, total }),
        });
        this.bytes.mesh = bytes;
        this.emit('status', 'Decoding the mesh…');
        const obj = await this._parseGlb(buffer);
        if (this.disposed) return disposeObject(obj);
        await coarseShown?.catch(() => {});
        this._setMesh(obj, 'full', bytes);
      } catch (err) {
        if (err?.name === 'AbortError') return;
        this.emit('error', err);
      }
    } else {
      await coarseShown?.catch((err) => this.emit('error', err));
    }
    if (!this.disposed) this.emit('status', '');
  }

  async _parseGlb(buffer) {
    const gltf = await this.gltf.parseAsync(buffer, '');
    const root = gltf.scene;
    root.traverse((o) => {
      if (!o.isMesh) return;
      const g = o.geometry;
      const old = o.material;
      if (!g.attributes.normal) g.computeVertexNormals();
      o.userData.hasColour = Boolean(g.attributes.color);
      o.material = this._surfaceMaterial(o.userData.hasColour);
      if (Array.isArray(old)) old.forEach(disposeMaterial);
      else disposeMaterial(old);
      g.computeBoundingSphere();
      g.computeBoundingBox();
    });
    return root;
  }

  _surfaceMaterial(hasColour) {
    const opts = { vertexColors: hasColour, side: DoubleSide };
    if (!hasColour) opts.color = 0xb8b0a4;
    return this.shading === 'unlit' ? new MeshBasicMaterial(opts) : new MeshLambertMaterial(opts);
  }

  _setMesh(obj, level, bytes) {
    if (this.mesh) {
      this.model.remove(this.mesh);
      disposeObject(this.mesh);
    }
    this.mesh = obj;
    this.meshLevel = level;
    obj.name = `mesh-${level}`;
    obj.visible = this.visible.mesh;
    this.model.add(obj);
    let faces = 0;
    let vertices = 0;
    obj.traverse((o) => {
      if (!o.isMesh) return;
      const g = o.geometry;
      vertices += g.attributes.position.count;
      faces += (g.index ? g.index.count : g.attributes.position.count) / 3;
    });
    performance.mark(`apadana:viewer-mesh-${level}`);
    if (!this.framed) this._frame0();
    else if (!this.userMoved) this._fitView(robustSphere(positionsOf(obj)));
    this.emit('mesh', { level, faces, vertices, bytes });
    this.requestRender();
  }

  _addPoints(json) {
    if (this.disposed) return;
    const pts = makePoints(json);
    if (!pts) return;
    this.points = pts;
    pts.visible = this.visible.points;
    if (this.framed) this.model.add(pts); // else added once the view is chosen
    this.emit('layer', { name: 'points', count: pts.geometry.attributes.position.count });
    this.requestRender();
  }

  _addCameras(json) {
    if (this.disposed) return;
    const frames = cameraFrames(json);
    if (!frames.length) return;
    this._cameraFrames = frames;
    const up = Array.isArray(json?.up) && json.up.length === 3 ? new Vector3(...json.up.map(Number)) : null;
    this._groundUp = up && Number.isFinite(up.lengthSq()) && up.lengthSq() > 1e-12 ? up.normalize() : null;
    this.emit('layer', { name: 'cameras', count: frames.length, frames });
  }

  /** Choose the view (and the scale of the frustums) from what has arrived so far. */
  _frame0() {
    if (this.framed) return;
    const frames = this._cameraFrames ?? [];
    const centres = frames.map((f) => new Vector3(...f.centre));
    let sphere = robustSphere(positionsOf(this.mesh)) ?? (this.points ? robustSphere([this.points.geometry.attributes.position.array]) : null);
    if (!sphere && centres.length) {
      sphere = new Box3().setFromPoints(centres).getBoundingSphere(new Sphere());
      sphere.radius = Math.max(sphere.radius * 0.5, 1e-3);
    }
    if (!sphere) return;
    this.framed = true;

    // Up: the ground's normal when the carve found the ground, else the mean of the cameras'
    // "up" (−y of each camera, OpenCV convention), which leans with the path on an open arc.
    const up = new Vector3();
    if (this._groundUp) up.copy(this._groundUp);
    else for (const f of frames) up.sub(cameraAxes(f).down);
    if (up.lengthSq() < 1e-8) up.set(0, 1, 0);
    this.up = up.normalize();

    if (frames.length) {
      // Frustums a few camera steps deep, and at most a tenth of the way to the object.
      const steps = centres.slice(1).map((c, i) => c.distanceTo(centres[i]));
      const reach = median(centres.map((c) => c.distanceTo(sphere.center))) || sphere.radius;
      const depth = Math.max(Math.min(3 * median(steps) || Infinity, 0.1 * reach, sphere.radius * 0.5), reach * 1e-3);
      this.cameras = { ...makeCameraPath(frames, depth), frames };
      this.cameras.group.visible = this.visible.cameras;
      this.model.add(this.cameras.group);
    }
    if (this.points && !this.points.parent) this.model.add(this.points);
    this._fitView(sphere);
  }

  /** Look at `sphere` from behind and a little above the cameras (their mean side, 1.8 times
   * as far), so that the object sits in the middle with the camera path in front of it. */
  _fitView(sphere) {
    if (!sphere) return;
    this.bounds = sphere;
    const target = sphere.center.clone();
    const up = this.up ?? new Vector3(0, 1, 0);
    const centres = (this._cameraFrames ?? []).map((f) => new Vector3(...f.centre));
    const side = centres.reduce((m, c) => m.add(c), new Vector3()).sub(target.clone().multiplyScalar(centres.length));
    let dir = new Vector3(1, 0.6, 1).normalize();
    if (side.lengthSq() > 1e-12) dir = side.normalize().addScaledVector(up, 0.25).normalize();
    const cams = median(centres.map((c) => c.distanceTo(target)));
    const fit = Math.max(sphere.radius * 1.15, 1e-3);
    const dist = Math.max(fit / Math.sin((this.camera.fov * Math.PI) / 360), cams * 1.8);
    this.camera.up.copy(up);
    this.camera.position.copy(target).addScaledVector(dir, dist);
    this.camera.near = Math.max(fit * 1e-3, 1e-5);
    this.camera.far = dist + Math.max(fit, cams) * 20;
    this.camera.updateProjectionMatrix();
    this._home = { position: this.camera.position.clone(), target: target.clone(), up: up.clone() };
    this._makeControls();
    this.controls.target.copy(target);
    this.controls.maxDistance = (dist + cams) * 20;
    this.controls.update();
    this.markerRadius = sphere.radius * 0.012;
    this.requestRender();
  }

  // --- controls ------------------------------------------------------------------------------------
  resetView() {
    if (!this._home) return;
    this.camera.up.copy(this._home.up);
    this.camera.position.copy(this._home.position);
    this.controls.target.copy(this._home.target);
    this.controls.update();
    this.requestRender();
  }

  setVisible(layer, on) {
    this.visible[layer] = Boolean(on);
    const obj = layer === 'mesh' ? this.mesh : layer === 'points' ? this.points : this.cameras?.group;
    if (obj) obj.visible = Boolean(on);
    this.requestRender();
  }

  setShading(mode) {
    this.shading = mode === 'unlit' ? 'unlit' : 'lit';
    this.mesh?.traverse((o) => {
      if (!o.isMesh) return;
      const old = o.material;
      o.material = this._surfaceMaterial(o.userData.hasColour);
      disposeMaterial(old);
    });
    this.requestRender();
  }

  setTool(tool) {
    this.tool = tool;
    this.picks = [];
    this.clearAnnotations();
  }

  setScale(scale) {
    this.scale = scale?.factor ? { factor: scale.factor, unit: scale.unit || 'm' } : null;
    this._updateLabel();
  }

  /** The distance between two model points in the scale's unit (or model units without one). */
  lengthOf(a, b) {
    const model = a.distanceTo(b);
    return this.scale ? { value: model * this.scale.factor, unit: this.scale.unit, model } : { value: model, unit: null, model };
  }

  highlightFrames(indices) {
    this.cameras?.setHighlight(indices);
    this.requestRender();
  }

  // --- picking -------------------------------------------------------------------------------------
  /** The surface point under a client pixel: the mesh if shown, else the sparse points. */
  surfacePointAt(clientX, clientY) {
    const rect = this.renderer.domElement.getBoundingClientRect();
    const ndc = new Vector2(((clientX - rect.left) / rect.width) * 2 - 1, -((clientY - rect.top) / rect.height) * 2 + 1);
    this.raycaster.setFromCamera(ndc, this.camera);
    if (this.mesh && this.mesh.visible) {
      const hit = this.raycaster.intersectObject(this.mesh, true)[0];
      if (hit) return { point: hit.point.clone(), on: 'mesh', face: hit.faceIndex };
    }
    if (this.points && this.points.visible) {
      this.raycaster.params.Points.threshold = this.bounds.radius * 0.01;
      const hit = this.raycaster.intersectObject(this.points, false)[0];
      if (hit) {
        const p = new Vector3().fromBufferAttribute(this.points.geometry.attributes.position, hit.index);
        return { point: p, on: 'points', index: hit.index };
      }
    }
    return null;
  }

  pickAt(clientX, clientY) {
    if (!this.tool) return null;
    const hit = this.surfacePointAt(clientX, clientY);
    if (!hit) {
      this.emit('pick', { tool: this.tool, point: null });
      return null;
    }
    if (this.tool === 'inspect') {
      this.clearAnnotations();
      this._marker(hit.point, 0x1bc0f0);
      this.emit('pick', { tool: this.tool, point: hit.point, on: hit.on });
    } else {
      if (this.picks.length >= 2) {
        this.picks = [];
        this.clearAnnotations();
      }
      this.picks.push(hit.point);
      this._marker(hit.point);
      this.emit('pick', { tool: this.tool, point: hit.point, on: hit.on, n: this.picks.length });
      if (this.picks.length === 2) {
        const [a, b] = this.picks;
        this.annotations.add(makeSegment(a, b));
        this._labelAt = a.clone().add(b).multiplyScalar(0.5);
        this._updateLabel();
        this.emit('measure', { tool: this.tool, a: a.clone(), b: b.clone(), ...this.lengthOf(a, b) });
      }
    }
    this.requestRender();
    return hit;
  }

  _updateLabel() {
    if (this.picks.length !== 2) {
      this.label.hidden = true;
      return;
    }
    const { value, unit } = this.lengthOf(this.picks[0], this.picks[1]);
    this.label.textContent = unit ? `${value.toFixed(3)} ${unit}` : `${value.toFixed(3)} (model units)`;
    this.label.hidden = false;
    this.requestRender();
  }

  _marker(p, colour) {
    const m = makeMarker(this.markerRadius || this.bounds.radius * 0.012, colour);
    m.position.copy(p);
    this.annotations.add(m);
  }

  clearAnnotations() {
    for (const o of [...this.annotations.children]) {
      this.annotations.remove(o);
      disposeObject(o);
    }
    this.label.hidden = true;
    this._labelAt = null;
    this.requestRender();
  }

  // --- output --------------------------------------------------------------------------------------
  /** A PNG data URL of the current view. */
  screenshot() {
    this.render();
    return this.renderer.domElement.toDataURL('image/png');
  }

  info() {
    const mem = this.renderer.info.memory;
    return {
      meshLevel: this.meshLevel,
      points: this.points?.geometry.attributes.position.count ?? 0,
      cameras: this._cameraFrames?.length ?? 0,
      firstGeometryMs: this.firstGeometryMs,
      bytes: { ...this.bytes },
      gpu: { geometries: mem.geometries, textures: mem.textures },
    };
  }

  /** Free everything: stop loading, listeners, GPU buffers, the WebGL context. Returns the GPU
   * memory counters after disposal (0 geometries / textures when nothing leaked). */
  dispose() {
    if (this.disposed) return this.disposal;
    this.disposed = true;
    this.abort.abort();
    if (this._frame) cancelAnimationFrame(this._frame);
    this.resizeObserver.disconnect();
    const canvas = this.renderer.domElement;
    canvas.removeEventListener('pointerdown', this._onPointerDown);
    canvas.removeEventListener('pointerup', this._onPointerUp);
    this.controls.dispose();
    disposeObject(this.scene);
    this.scene.clear();
    this.draco.dispose();
    this.renderer.renderLists.dispose();
    const mem = this.renderer.info.memory;
    this.disposal = { geometries: mem.geometries, textures: mem.textures };
    this.renderer.dispose();
    this.renderer.forceContextLoss();
    canvas.remove();
    this.overlay.remove();
    this.listeners.clear();
    return this.disposal;
  }
}
