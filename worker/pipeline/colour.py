"""The ``colour`` stage: one colour per mesh vertex, the weighted average of the frames that see
it (Sainz et al. 2003 §2.3), with the frames' exposure gains undone.

For each sampled view (``frames`` registered frames, evenly spread):

1. a depth map of the mesh is rendered from the view (OpenGL 4.3 through moderngl, headless EGL,
   :mod:`worker.pipeline.colour_gl`; or the NumPy reference :mod:`worker.pipeline.colour_np`,
   which gives the same result; option ``backend``).
   A mesh with more than ``depth_faces`` faces is rendered from a vertex-clustered proxy of about
   that many (a software rasteriser's time goes per triangle), its offset added to the tolerance;
2. a vertex is *visible* in the view when it projects inside the image (``border`` px margin),
   faces the camera (``cos θ ≥ min_cos``, θ between its normal and the direction to the camera)
   and its depth is at most ``depth_tolerance`` voxels, plus one pixel's worth of surface slope,
   behind the rendered depth at its pixel (so occluded views never contribute), and, with
   ``edge_test``, the 2×2 pixels of its bilinear footprint grown by ``edge_margin`` all lie on
   the same surface (no background, no farther surface: the mesh's silhouette in that view);
3. a visible vertex takes the frame's colour at its projection (bilinear), multiplied by the
   frame's exposure gain (``exposure/gains.json``, BGR), with weight
   ``cos(θ) ** angle_power / d ** distance_power`` (d: distance to the camera).

The colour is the weighted mean; vertices no view sees take their coloured neighbours' colours,
grown along the mesh for a few rings, then the nearest coloured vertex's (``fill_unseen``). For
each vertex the ``contributors`` views with the largest weights are recorded (the viewer shows
them).

Inputs: ``surface/surface.npz`` (mesh stage), ``calibration/`` (COLMAP model; images matched to
frames by name), ``frames/index.json`` + PNGs, ``exposure/gains.json`` (optional).
Output: ``colour/colour.npz``:

| array | shape, type | meaning |
|---|---|---|
| ``colors`` | (V, 3) uint8 | RGB of each vertex of ``surface.npz`` (the frames' pixel values) |
| ``contributors`` | (V, K) int32 | frame indices (``frames/index.json`` ``index``) by decreasing weight, ``-1`` pad |
| ``weights`` | (V, K) float32 | each contributor's share of the vertex's total weight |
| ``views`` | (N,) int32 | the frame indices that were sampled |
| ``seen`` | (V,) int16 | how many sampled views see each vertex (0: colour filled in or grey) |
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import sparse
from scipy.spatial import cKDTree

from worker.pipeline.colmap_io import CameraModel, ImagePose, Model
from worker.pipeline.colour_np import NumpySampler
from worker.pipeline.configs.colour import ColourConfig
from worker.pipeline.mesh import face_edges
from worker.pipeline.registry import ProgressFn
from worker.pipeline.runner import StageError
from worker.pipeline.stage_io import read_calibration, read_frames
from worker.pipeline.workspace import read_json

SURFACE_FILE = Path("surface") / "surface.npz"
COLOUR_FILE = Path("colour") / "colour.npz"
GAINS_FILE = Path("exposure") / "gains.json"
_READERS = 2
"""Threads decoding frames (PNG decoding is most of a frame's read time)."""
_READ_AHEAD = 8
"""Most frames decoded ahead of the sampler (memory: one decoded frame each)."""


@dataclass(frozen=True)
class View:
    """One frame to colour from: its index, posed camera and exposure gain (BGR)."""

    index: int
    file: Path
    camera: CameraModel
    pose: ImagePose
    gain: NDArray[np.float64]


@dataclass(frozen=True)
class Colouring:
    """Result of :func:`colour_vertices` (shapes as in ``colour/colour.npz``)."""

    colors: NDArray[np.uint8]
    contributors: NDArray[np.int32]
    weights: NDArray[np.float32]
    seen: NDArray[np.int16]
    filled: int
    timings: dict[str, float]
    proxy_faces: int
    """Faces of the mesh the depth maps were rendered from."""
    proxy_offset: float
    """Offset of that mesh from the coloured one (world units, 99th percentile)."""
    backend: str
    """The sampler that ran: ``gl`` or ``numpy``."""


def load_gains(path: Path) -> dict[int, NDArray[np.float64]]:
    """Frame index → (3,) BGR gain from ``exposure/gains.json``; ``{}`` when the file is absent."""
    if not path.is_file():
        return {}
    data = read_json(path)
    try:
        return {int(f["index"]): np.asarray(f["gain"], dtype=np.float64).reshape(3) for f in data["frames"]}
    except (KeyError, TypeError, ValueError) as e:
        raise StageError(f"{GAINS_FILE}: malformed ({e})") from e


def select_views(
    frames: list[dict[str, Any]], model: Model, count: int, gains: dict[int, NDArray[np.float64]], folder: Path
) -> list[View]:
    """The registered frames (a calibration image of the same name), ``count`` of them evenly
    spread in frame order (all when ``count`` is 0 or more than there are)."""
    by_name = {im.name: im for im in model.images.values()}
    registered = [f for f in sorted(frames, key=lambda f: int(f["index"])) if f["name"] in by_name]
    if not registered:
        raise StageError("no frame has a camera in calibration/ (frame names and image names differ)")
    if 0 < count < len(registered):
        pick = np.unique(np.round(np.linspace(0, len(registered) - 1, count)).astype(int))
        registered = [registered[int(i)] for i in pick]
    views = []
    for f in registered:
        pose = by_name[f["name"]]
        views.append(
            View(
                index=int(f["index"]),
                file=folder / f["file"],
                camera=model.cameras[pose.camera_id],
                pose=pose,
                gain=gains.get(int(f["index"]), np.ones(3)),
            )
        )
    return views


def depth_proxy(
    vertices: NDArray[np.float64],
    faces: NDArray[np.integer],
    normals: NDArray[np.float64],
    max_faces: int,
) -> tuple[NDArray[np.float64], NDArray[np.integer], float]:
    """The mesh that depth maps are rendered from: the mesh itself when it has at most
    ``max_faces`` faces (or ``max_faces`` is 0), else a vertex-clustered copy (Rossignac & Borrel
    1993, cells of edge e·√(F / max_faces), e the median edge) with about that many faces.
    Software rasterisers spend their time per triangle, and a mesh finer than the pixels gains
    nothing from its extra triangles. Each cell's representative minimises the summed quadrics
    of its vertices' tangent planes (Lindstrom 2000's placement, with the (V, 3) unit vertex
    ``normals`` as the planes instead of the faces': 12 bincounts instead of a face-quadric
    product), regularised towards the cell's mean and clamped to the box of its vertices.
    Also returns the proxy's offset from the mesh: the 99th percentile over vertices of the
    distance, along the vertex normal, to its cell's representative (added to the depth
    tolerance). Returns (P, 3) float64 vertices, (F', 3) int64 faces and the offset."""
    if max_faces <= 0 or len(faces) <= max_faces:
        return vertices, faces, 0.0
    edge = float(np.median(np.linalg.norm(vertices[faces[:, 0]] - vertices[faces[:, 1]], axis=1))) or 1.0
    size = edge * np.sqrt(len(faces) / max_faces)
    cell = np.floor((vertices - vertices.min(axis=0)) / size).astype(np.int64)
    dims = cell.max(axis=0) + 1
    key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    order = np.argsort(key, kind="stable")
    first = np.ones(len(key), bool)
    first[1:] = key[order[1:]] != key[order[:-1]]
    starts = np.flatnonzero(first)
    label = np.empty(len(key), np.int64)
    label[order] = np.cumsum(first) - 1
    n = len(starts)
    # Quadric Σ (nᵢ·(x − xᵢ))² = xᵀ A x − 2 bᵀ x + c, A = Σ nᵢ nᵢᵀ, b = Σ nᵢ (nᵢ·xᵢ).
    nrm = np.asarray(normals, np.float64)
    offs = np.einsum("ij,ij->i", nrm, vertices)
    a = np.empty((n, 3, 3))
    for r in range(3):
        for c in range(r, 3):
            a[:, r, c] = a[:, c, r] = np.bincount(label, weights=nrm[:, r] * nrm[:, c], minlength=n)
    b = np.stack([np.bincount(label, weights=nrm[:, r] * offs, minlength=n) for r in range(3)], axis=1)
    count = np.bincount(label, minlength=n).astype(np.float64)
    mean = (
        np.stack([np.bincount(label, weights=vertices[:, r], minlength=n) for r in range(3)], axis=1) / count[:, None]
    )
    eps = 1e-3 * np.trace(a, axis1=1, axis2=2) / 3.0 + 1e-18  # (A + εI) x = b + ε mean
    rep = np.linalg.solve(a + eps[:, None, None] * np.eye(3), (b + eps[:, None] * mean)[:, :, None])[:, :, 0]
    sorted_v = vertices[order]
    rep = np.clip(rep, np.minimum.reduceat(sorted_v, starts, axis=0), np.maximum.reduceat(sorted_v, starts, axis=0))
    f = label[faces]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    s = np.sort(f, axis=1)
    if n < 2**21:  # duplicates dropped; a sorted triple as one int64 key is far faster than rows
        _u, keep = np.unique((s[:, 0] * n + s[:, 1]) * n + s[:, 2], return_index=True)
    else:
        _u, keep = np.unique(s, axis=0, return_index=True)
    f = f[np.sort(keep)]
    used = np.zeros(n, bool)
    used[f.ravel()] = True
    ok = used[label]  # vertices whose cell lost every face have no representative
    offset = np.abs(np.einsum("ij,ij->i", nrm[ok], vertices[ok] - rep[label[ok]]))
    return rep, f, float(np.percentile(offset, 99)) if len(offset) else 0.0


def read_frame(view: View) -> NDArray[np.uint8]:
    """The view's (H, W, 3) uint8 BGR frame, checked against its camera's size."""
    image = cv2.imread(str(view.file), cv2.IMREAD_COLOR)
    if image is None:
        raise StageError(f"cannot read frame {view.file.name}")
    cam = view.camera
    if image.shape[:2] != (cam.height, cam.width):
        raise StageError(
            f"frame {view.file.name} is {image.shape[1]}×{image.shape[0]} but its camera is {cam.width}×{cam.height}"
        )
    return np.asarray(image, np.uint8)


def make_sampler(
    backend: str,
    depth_vertices: NDArray[np.float64],
    depth_faces: NDArray[np.integer],
    vertices: NDArray[np.float64],
    normals: NDArray[np.float64],
    contributors: int,
) -> tuple[Any, str]:
    """The per-view sampler of ``backend`` (``gl``, ``numpy``, or ``auto``: GL, NumPy when no
    headless GL 4.3 context can be created) and the name of the one made."""
    if backend in ("gl", "auto"):
        from worker.pipeline.colour_gl import GLSampler

        try:
            return GLSampler(depth_vertices, depth_faces, vertices, normals, contributors), "gl"
        except StageError:
            if backend == "gl":
                raise
    return NumpySampler(depth_vertices, depth_faces, vertices, normals, contributors), "numpy"


def colour_vertices(
    vertices: NDArray[np.float64],
    normals: NDArray[np.floating],
    faces: NDArray[np.integer],
    views: list[View],
    cfg: ColourConfig,
    voxel_size: float,
    progress: ProgressFn | None = None,
) -> Colouring:
    """Per-vertex colour as the weighted mean over the views that see each vertex (module
    docstring); images are read from ``View.file`` (BGR, as cv2 reads them), up to
    ``_READ_AHEAD`` ahead by ``_READERS`` background threads while the sampler works."""
    k = max(min(cfg.contributors, len(views)), 1)
    unit_normals = np.asarray(normals, np.float64)
    timings = {"proxy": 0.0, "setup": 0.0, "read_wait": 0.0, "views": 0.0, "finish": 0.0}
    pool = ThreadPoolExecutor(max_workers=_READERS)
    # Frames are decoded ahead (cv2 releases the GIL) while the proxy is built and the sampler works.
    pending = [pool.submit(read_frame, v) for v in views[:_READ_AHEAD]]
    sampler = None
    try:
        t0 = time.perf_counter()
        proxy_v, proxy_f, proxy_offset = depth_proxy(vertices, faces, unit_normals, cfg.depth_faces)
        tolerance = cfg.depth_tolerance * voxel_size + proxy_offset
        t1 = time.perf_counter()
        sampler, backend = make_sampler(cfg.backend, proxy_v, proxy_f, vertices, unit_normals, k)
        timings["proxy"], timings["setup"] = t1 - t0, time.perf_counter() - t1
        for j, view in enumerate(views):
            t0 = time.perf_counter()
            image = pending.pop(0).result()
            if j + _READ_AHEAD < len(views):
                pending.append(pool.submit(read_frame, views[j + _READ_AHEAD]))
            t1 = time.perf_counter()
            sampler.add_view(j, image, view.camera, view.pose, view.gain, tolerance, cfg)
            timings["read_wait"] += t1 - t0
            timings["views"] += time.perf_counter() - t1
            if progress is not None:
                progress((j + 1) / len(views), f"view {j + 1}/{len(views)}")
        t1 = time.perf_counter()
        sums = sampler.results()
        timings["views"] += time.perf_counter() - t1
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        if sampler is not None:
            sampler.release()
    t0 = time.perf_counter()
    sum_w, sum_c, top_w, top_i = sums.weight, sums.colour, sums.top_weight, sums.top_slot
    seen = np.minimum(sums.seen, np.iinfo(np.int16).max).astype(np.int16)
    bgr = np.divide(sum_c, sum_w[:, None], out=np.full_like(sum_c, np.nan), where=sum_w[:, None] > 0)
    filled = 0
    if cfg.fill_unseen and np.any(sum_w == 0) and np.any(sum_w > 0):
        bgr, filled = grow_colours(bgr, faces, vertices)
    bgr = np.nan_to_num(bgr, nan=128.0)
    colors = np.clip(np.round(bgr[:, ::-1]), 0, 255).astype(np.uint8)
    frame_ids = np.array([v.index for v in views], dtype=np.int32)
    contributors = np.where(top_i >= 0, frame_ids[np.maximum(top_i, 0)], -1).astype(np.int32)
    shares = np.divide(top_w, sum_w[:, None], out=np.zeros_like(top_w), where=sum_w[:, None] > 0).astype(np.float32)
    timings["finish"] = time.perf_counter() - t0
    timings = {key: round(v, 4) for key, v in timings.items()}
    return Colouring(colors, contributors, shares, seen, filled, timings, len(proxy_f), proxy_offset, backend)


def grow_colours(
    bgr: NDArray[np.float64], faces: NDArray[np.integer], vertices: NDArray[np.float64], rings: int = 8
) -> tuple[NDArray[np.float64], int]:
    """Fill the NaN rows of the (V, 3) colours: ``rings`` rings grown along the mesh, each
    vertex taking the mean of its coloured neighbours; what is left (large unseen patches, such
    as the closed underside of an object on the ground) takes the colour of the nearest coloured
    vertex in space. Returns the colours and the number filled."""
    n = len(bgr)
    e = face_edges(faces)
    out = bgr.copy()
    known = ~np.isnan(out[:, 0])
    start = int(np.sum(~known))
    rows = np.flatnonzero(~known)
    if len(rows) == 0 or not known.any():
        return out, 0
    # Only the edges that end at a vertex to fill matter: the rows of those vertices.
    todo = ~known
    keep = todo[e[:, 0]] | todo[e[:, 1]]
    e = e[keep]
    adj = sparse.csr_matrix(
        (np.ones(2 * len(e)), (np.concatenate([e[:, 0], e[:, 1]]), np.concatenate([e[:, 1], e[:, 0]]))), shape=(n, n)
    )
    sub = adj[rows]
    for _ in range(rings):
        values = np.where(known[:, None], out, 0.0)
        total = sub @ values
        count = sub @ known.astype(np.float64)
        new = count > 0
        if not new.any():
            break
        out[rows[new]] = total[new] / count[new, None]
        known[rows[new]] = True
        rows, sub = rows[~new], sub[np.flatnonzero(~new)]
        if len(rows) == 0:
            break
    if len(rows):
        # The nearest coloured vertex of a patch lies on its rim: search the rim only (the
        # coloured neighbours of the vertices left), or all coloured vertices for a patch with
        # no coloured neighbour.
        rim = np.unique(sub.indices)
        rim = rim[known[rim]]
        source = rim if len(rim) else np.flatnonzero(known)
        _d, nearest = cKDTree(vertices[source], balanced_tree=False).query(vertices[rows])
        out[rows] = out[source[nearest]]
        known[rows] = True
    return out, start - int(np.sum(~known))


def run(root: Path, out: Path, cfg: ColourConfig, progress: ProgressFn) -> dict[str, Any]:
    """Colour ``surface/surface.npz`` from the frames into ``colour/colour.npz`` (module docstring)."""
    t0 = time.perf_counter()
    if not (root / SURFACE_FILE).is_file():
        raise StageError(f"no mesh at {SURFACE_FILE} (run the mesh stage first)")
    with np.load(root / SURFACE_FILE) as z:
        vertices = np.asarray(z["vertices"], dtype=np.float64)
        faces = np.asarray(z["faces"], dtype=np.int64)
        normals = np.asarray(z["normals"], dtype=np.float64)
        voxel = float(z["voxel_size"]) if "voxel_size" in z.files else _median_edge(vertices, faces)
    if len(vertices) == 0 or len(faces) == 0:
        raise StageError(f"{SURFACE_FILE} holds an empty mesh")
    gains = load_gains(root / GAINS_FILE) if cfg.use_exposure else {}
    views = select_views(read_frames(root)["frames"], read_calibration(root), cfg.frames, gains, root / "frames")
    progress(0.02, f"colouring {len(vertices)} vertices from {len(views)} views")
    result = colour_vertices(vertices, normals, faces, views, cfg, voxel, lambda f, m: progress(0.02 + 0.93 * f, m))
    (out / COLOUR_FILE).parent.mkdir(parents=True, exist_ok=True)
    np.savez(
        out / COLOUR_FILE,
        colors=result.colors,
        contributors=result.contributors,
        weights=result.weights,
        views=np.array([v.index for v in views], dtype=np.int32),
        seen=result.seen,
    )
    unseen = int(np.sum(result.seen == 0))
    return {
        "vertices": len(vertices),
        "views": [v.index for v in views],
        "exposure_gains": bool(gains),
        "views_with_gain": sum(1 for v in views if v.index in gains),
        "unseen_vertices": unseen,
        "filled_vertices": result.filled,
        "grey_vertices": unseen - result.filled,
        "mean_views_per_vertex": round(float(result.seen.mean()), 3),
        "backend": result.backend,
        "depth_proxy_faces": result.proxy_faces,
        "depth_proxy_offset_voxels": round(result.proxy_offset / voxel, 4),
        "time_s": {**result.timings, "total": round(time.perf_counter() - t0, 4)},
    }


def _median_edge(vertices: NDArray[np.float64], faces: NDArray[np.integer]) -> float:
    """Median edge length of a mesh (the scale of the depth tolerance when no voxel size is known)."""
    return float(np.median(np.linalg.norm(vertices[faces[:, 0]] - vertices[faces[:, 1]], axis=1)))
