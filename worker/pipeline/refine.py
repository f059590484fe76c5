"""Photo-consistent refinement of the carved surface: every mesh vertex moves along its normal to
the depth where the views that see it agree best.

Carving keeps a voxel as long as its views agree, and views agree on a voxel a little off the
surface too (its footprint still covers the surface behind it), so the carved solid is fatter
than the object by a voxel or two wherever the test is blunt. This step sharpens it, as the patch
refinement of PMVS (Furukawa & Ponce 2010) and the depth search of plane-sweep stereo (Collins
1996) do, over the mesh's own normals:

1. **Visibility**: a depth map of the mesh (its vertex-clustered proxy,
   :func:`worker.pipeline.colour.depth_proxy`) is rendered from each of ``views`` frames (by the
   colour stage's samplers: OpenGL through moderngl/EGL, or the NumPy reference rasteriser,
   option ``backend``); a vertex sees a view when it faces it
   (``cos θ ≥ min_cos``), projects inside the image and is not behind the depth map. Each vertex
   keeps its ``views_per_vertex`` most frontal views; the first is the *reference*.
2. **Depth search**: for offsets ``s`` from ``-outward`` to ``inward`` voxels (step ``step``),
   a ``patch × patch`` grid on the tangent plane at ``x − s n`` (spacing ``spacing`` voxels) is
   sampled in every kept view (bilinear); the score of ``s`` is the mean normalised
   cross-correlation (NCC, each colour channel normalised on its own, so exposure and white
   balance do not matter) between the reference's patch and the others'. A view's patch that
   comes within ``silhouette_margin`` voxels of the mesh's outline in that view (its silhouette,
   or an inner occluding edge) does not count at that offset: the silhouette's edge would correlate between views. The best offset is
   refined by a parabola through its neighbours. Scores are computed for one vertex per cell of
   ``cell`` voxels (the rest follow through step 3).
3. **Regularisation**: a vertex's *confidence* is its best score times its contrast (best minus
   median score, less ``min_contrast``, ×4), both clipped to [0, 1]; 0 with fewer than two
   partner views at the peak or fewer than three offsets scored. (A smooth shading gradient
   correlates well at every offset: a flat curve.) The offsets are the minimiser of
   ``Σ cᵢ (sᵢ − bᵢ)² + λ Σ_edges (sᵢ − sⱼ)² + ε Σ sᵢ²`` (screened Laplacian, conjugate
   gradients; ``smoothing`` = λ), so textureless patches (no confidence) follow their neighbours
   within a few edges, single wrong peaks are outvoted, and the vertices of an open rim (the
   mesh's cut on the ground) stay put.
4. The vertices move by ``s`` along their normals; steps 1–3 repeat ``iterations`` times.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import sparse
from scipy.sparse.linalg import cg

from worker.pipeline.colmap_io import CameraModel, ImagePose
from worker.pipeline.colour import depth_proxy, make_sampler, read_frame, select_views
from worker.pipeline.colour_np import project
from worker.pipeline.configs.mesh import RefineConfig
from worker.pipeline.mesh import face_edges, vertex_normals
from worker.pipeline.stage_io import read_calibration, read_frames
from worker.pipeline.threadpool import thread_map

_MAP_WIDTH = 1024
"""cv2.remap takes maps under 32,767 rows and columns: samples go in rows of this many."""
_FLAT_LEVELS = 2.0
"""Patch standard deviations below this (grey levels; sensor noise) count as this much: the NCC
of flat, noisy patches stays near 0 instead of correlating noise."""
_PINNED = 100.0
"""Weight that holds a boundary vertex at offset 0 in the smoothing."""
_REACH_EDGES = 8.0
"""How far (mesh edges) the smoothing carries a confident vertex's offset into unconfident ones."""
_CHUNK = 4000
"""Vertices scored at once by one worker thread (memory: chunk × views × offsets × patch² × 3
float32, ~85 MB with the defaults, and as much again for the samples as they are read; times
:data:`~worker.pipeline.threadpool.THREADS` chunks in flight)."""


@dataclass(frozen=True)
class RefineView:
    """One frame the refinement compares: its camera, cam_from_world pose and (H, W, 3) uint8
    image (any channel order, the same for every view)."""

    camera: CameraModel
    pose: ImagePose
    image: NDArray[np.uint8]


def workspace_views(root: Path, count: int) -> list[RefineView] | None:
    """``count`` registered frames of the job workspace ``root``, evenly spread (as the colour
    stage picks them), with their cameras; ``None`` when it has no ``calibration/`` or frames."""
    if not (root / "calibration").is_dir() or not (root / "frames" / "index.json").is_file():
        return None
    views = select_views(read_frames(root)["frames"], read_calibration(root), count, {}, root / "frames")
    images = thread_map(read_frame, views)
    return [RefineView(v.camera, v.pose, img) for v, img in zip(views, images, strict=True)]


def view_cosines(
    vertices: NDArray[np.float64],
    faces: NDArray[np.integer],
    normals: NDArray[np.float64],
    views: list[RefineView],
    cfg: RefineConfig,
    voxel: float,
) -> tuple[NDArray[np.float32], list[NDArray[np.uint8]], str]:
    """(V, N) float32: ``cos θ`` between each vertex's normal and its direction to each view
    where the view sees the vertex (in front, inside the image with a margin of a few pixels,
    not occluded by the mesh), 0 where it does not; each view's (H, W) :func:`coverage`; and the
    backend that rendered the depth maps (``gl`` or ``numpy``)."""
    proxy_v, proxy_f, offset = depth_proxy(vertices, faces, normals, cfg.depth_faces)
    sampler, backend = make_sampler(cfg.backend, proxy_v, proxy_f, vertices, normals, 1)
    try:
        cos, masks = _view_cosines(sampler, vertices, normals, views, cfg, voxel, 2.0 * voxel + offset)
    finally:
        sampler.release()
    return cos, masks, backend


def _view_cosines(
    sampler: Any,
    vertices: NDArray[np.float64],
    normals: NDArray[np.float64],
    views: list[RefineView],
    cfg: RefineConfig,
    voxel: float,
    tolerance: float,
) -> tuple[NDArray[np.float32], list[NDArray[np.uint8]]]:
    """:func:`view_cosines` with the depth maps of ``sampler`` (the colour stage's GL or NumPy
    sampler over the depth proxy)."""
    border = 2.0 + cfg.patch
    out = np.zeros((len(vertices), len(views)), np.float32)
    masks: list[NDArray[np.uint8]] = []
    for j, view in enumerate(views):
        cam, pose = view.camera, view.pose
        depth = sampler.depth_map(cam, pose)
        to_eye = pose.center - vertices
        cos = np.einsum("ij,ij->i", normals, to_eye) / np.linalg.norm(to_eye, axis=1)
        uv, z = project(cam, pose, vertices)
        ok = (cos >= cfg.min_cos) & (z > 0)
        ok &= (uv[:, 0] >= border) & (uv[:, 1] >= border)
        ok &= (uv[:, 0] <= cam.width - 1 - border) & (uv[:, 1] <= cam.height - 1 - border)
        idx = np.flatnonzero(ok)
        pix = np.floor(uv[idx] + 0.5).astype(np.int64)
        seen = ~(z[idx] > depth[pix[:, 1], pix[:, 0]] + tolerance)
        out[idx[seen], j] = cos[idx[seen]]
        front = z[z > 0]
        outline_px = cfg.silhouette_margin * voxel * cam.f / float(np.median(front)) if len(front) else 0.0
        masks.append(coverage(depth, outline_px, cfg.depth_jump * voxel))
    return out, masks


def coverage(depth: NDArray[np.float32], margin: float, jump: float) -> NDArray[np.uint8]:
    """(H, W) uint8: 255 where a patch may be sampled in a view with the (H, W) depth map
    (``inf``: no surface), 0 within ``margin`` pixels of the mesh's outline in it — its silhouette
    against the background, and its inner occluding edges (neighbouring pixels whose depths
    differ by more than ``jump``) — and on the image's outer pixel ring (samples beyond the image
    then interpolate towards 0). A patch across such an edge mixes two surfaces, and the edge
    correlates between views; the margin allows for the carved mesh being fatter than the
    object, whose outline therefore lies inside the mesh's."""
    r = max(int(np.ceil(margin)), 1)
    finite = np.isfinite(depth)
    d = np.where(finite, depth, np.float32(1e9)).astype(np.float32)
    square = np.ones((3, 3), np.uint8)
    edge = (cv2.dilate(d, square) - cv2.erode(d, square) > jump) | ~finite
    near = cv2.dilate(edge.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8))
    out = np.where(near == 0, np.uint8(255), np.uint8(0))
    out[[0, -1], :] = 0
    out[:, [0, -1]] = 0
    return out


def sample(image: NDArray[Any], uv: NDArray[np.floating]) -> NDArray[np.float32]:
    """(N, C) bilinear samples of an (H, W, C) image (uint8: OpenCV's fixed-point interpolation,
    rounded to whole levels; float32) at (N, 2) pixel positions (pixel centres at integers;
    positions outside repeat the border)."""
    n = len(uv)
    padded = np.zeros((n + (-n) % _MAP_WIDTH, 2), np.float32)
    padded[:n] = uv
    maps = padded.reshape(-1, _MAP_WIDTH, 2)
    out = cv2.remap(image, maps, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.asarray(out.reshape(-1, image.shape[2])[:n], np.float32)


def tangent_frames(normals: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Two (V, 3) unit vectors spanning each normal's tangent plane."""
    helper = np.where(np.abs(normals[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    u = np.cross(normals, helper)
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
    return u, np.cross(normals, u)


def patch_pixels(
    view: RefineView,
    centres: NDArray[np.float64],
    along_u: NDArray[np.float64],
    along_w: NDArray[np.float64],
    ga: NDArray[np.float32],
    gb: NDArray[np.float32],
) -> NDArray[np.float32]:
    """(N·P, 2) pixels of the patches centred at (N, 3) world points, their samples at
    ``centre + ga·along_u + gb·along_w`` ((P,) coefficients; (N, 3) tangent vectors): the
    projection is linearised over each patch (its centre and two edge points projected, the rest
    by their differences), exact to well under a pixel for patches of a few voxels."""
    cam, pose = view.camera, view.pose
    c, _z = project(cam, pose, centres)
    du = project(cam, pose, centres + along_u)[0] - c
    dw = project(cam, pose, centres + along_w)[0] - c
    c32, du32, dw32 = (a.astype(np.float32)[:, None, :] for a in (c, du, dw))
    uv = c32 + ga[None, :, None] * du32 + gb[None, :, None] * dw32
    return np.asarray(uv.reshape(-1, 2), np.float32)


def offset_scores(
    points: NDArray[np.float64],
    normals: NDArray[np.float64],
    chosen: NDArray[np.intp],
    views: list[RefineView],
    layers: list[NDArray[np.uint8]],
    offsets: NDArray[np.float64],
    grid: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
    """Multi-view NCC of tangent-plane patches at each offset (module docstring, step 2).

    ``points`` (M, 3) and unit ``normals`` (M, 3); ``chosen`` (M, K) view indices, reference
    first, ``-1`` for none; ``layers`` the views' (H, W, 4) uint8 images with their
    :func:`coverage` (0 / 255) as a fourth channel; ``offsets`` (S,) world lengths inward; ``grid`` (P, 2) patch sample positions on the tangent plane (world lengths). Returns
    (M, S) float64 mean NCC over the partner views whose patches (and the reference's) lie on
    the mesh (−1 where none does) and (M, S) the number of those partners."""
    m, k = chosen.shape
    s, p = len(offsets), len(grid)
    u, w = tangent_frames(normals)
    centres = (points[:, None, :] - offsets[None, :, None] * normals[:, None, :]).reshape(-1, 3)  # (M·S, 3)
    reach = float(np.max(np.abs(grid))) or 1.0
    ends = [np.repeat(d, s, axis=0) * reach for d in (u, w)]
    ga, gb = (grid[:, a].astype(np.float32) / reach for a in (0, 1))
    patches = np.zeros((m, k, s, p, 3), np.float32)
    on_mesh = np.zeros((m, k, s), bool)
    for slot in range(k):
        column = chosen[:, slot]
        for j in np.unique(column[column >= 0]):
            rows = np.flatnonzero(column == j)
            flat = (rows[:, None] * s + np.arange(s)).ravel()
            uv = patch_pixels(views[j], centres[flat], ends[0][flat], ends[1][flat], ga, gb)
            got = sample(layers[j], uv).reshape(len(rows), s, p, 4)
            patches[rows, slot] = got[..., :3]
            on_mesh[rows, slot] = got[..., 3].min(axis=2) >= 255  # every sample wholly on the mesh
    patches -= patches.mean(axis=3, keepdims=True)
    norms = np.sqrt(np.einsum("mkspc,mkspc->mksc", patches, patches))  # per channel
    norms = np.maximum(norms, _FLAT_LEVELS * np.sqrt(p))  # a flat channel correlates weakly
    ncc = np.einsum("mspc,mkspc->mksc", patches[:, 0], patches[:, 1:]) / (norms[:, :1] * norms[:, 1:])
    ncc = ncc.mean(axis=3)  # (M, K − 1, S): the channels' NCC averaged
    partner = on_mesh[:, 1:] & on_mesh[:, :1]  # (M, K − 1, S); unchosen slots are never on it
    count = partner.sum(axis=1)
    score = np.where(count > 0, np.sum(ncc * partner, axis=1) / np.maximum(count, 1), -1.0)
    return score.astype(np.float64), count


def best_offsets(
    score: NDArray[np.float64], partners: NDArray[np.intp], offsets: NDArray[np.float64], min_contrast: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per row of the (M, S) scores (−1: not scored) and (M, S) partner counts: the best offset
    (parabola through the peak and its two neighbours) and its confidence (module docstring,
    step 3; the contrast is taken over the scored offsets)."""
    m, s = score.shape
    rows = np.arange(m)
    i = np.argmax(score, axis=1)
    peak = score[rows, i]
    left, right = score[rows, np.maximum(i - 1, 0)], score[rows, np.minimum(i + 1, s - 1)]
    curve = left - 2 * peak + right
    inner = (i > 0) & (i < s - 1) & (curve < 0)
    inner &= (partners[rows, np.maximum(i - 1, 0)] > 0) & (partners[rows, np.minimum(i + 1, s - 1)] > 0)
    shift = np.where(inner, 0.5 * (left - right) / np.where(inner, curve, -1.0), 0.0)
    step = offsets[1] - offsets[0] if s > 1 else 0.0
    best = offsets[i] + np.clip(shift, -0.5, 0.5) * step
    scored = partners > 0
    ranked = np.sort(np.where(scored, score, np.inf), axis=1)  # the median of the scored ones
    count = scored.sum(axis=1)
    median = 0.5 * (ranked[rows, np.maximum(count - 1, 0) // 2] + ranked[rows, np.maximum(count, 1) // 2])
    contrast = np.where(count > 0, peak - median, 0.0)
    enough = (partners[rows, i] >= 2) & (count >= 3)
    confidence = np.clip(peak, 0, 1) * np.clip((contrast - min_contrast) * 4, 0, 1) * enough
    return best, confidence


def scored_offsets(
    points: NDArray[np.float64],
    normals: NDArray[np.float64],
    chosen: NDArray[np.intp],
    views: list[RefineView],
    layers: list[NDArray[np.uint8]],
    offsets: NDArray[np.float64],
    grid: NDArray[np.float64],
    min_contrast: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(M,) best offsets and (M,) confidences (:func:`best_offsets` of :func:`offset_scores`, same
    arguments) of the (M, 3) ``points``, in chunks of :data:`_CHUNK` points (bounding the patch
    arrays' memory) on worker threads (:func:`~worker.pipeline.threadpool.thread_map`: OpenCV's
    remap and NumPy's large array loops release the GIL; the same result as one thread)."""

    def score(part: slice) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        found, partners = offset_scores(points[part], normals[part], chosen[part], views, layers, offsets, grid)
        return best_offsets(found, partners, offsets, min_contrast)

    done = thread_map(score, [slice(start, start + _CHUNK) for start in range(0, len(points), _CHUNK)])
    if not done:
        return np.zeros(0), np.zeros(0)
    return np.concatenate([b for b, _ in done]), np.concatenate([c for _, c in done])


def smooth_offsets(
    target: NDArray[np.float64], weight: NDArray[np.float64], faces: NDArray[np.integer], smoothing: float
) -> NDArray[np.float64]:
    """(V,) offsets minimising ``Σ wᵢ (sᵢ − tᵢ)² + λ Σ_edges (sᵢ − sⱼ)² + ε Σ sᵢ²`` (screened
    Laplacian over the mesh's edges, λ = ``smoothing``), by Jacobi-preconditioned conjugate
    gradients. ε = max(λ, 10⁻³) / ``_REACH_EDGES``² lets an offset spread about that many edges
    from the confident vertices: farther vertices stay where they are."""
    n = len(target)
    e = face_edges(faces)
    adj = sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    adj = ((adj + adj.T) > 0).astype(np.float64)
    laplacian = sparse.diags(np.asarray(adj.sum(axis=1)).ravel()) - adj
    a = (sparse.diags(weight + max(smoothing, 1e-3) / _REACH_EDGES**2) + smoothing * laplacian).tocsr()
    diag = a.diagonal()
    pre = sparse.diags(1.0 / diag)
    s, _info = cg(a, weight * target, x0=np.zeros(n), M=pre, rtol=1e-6, maxiter=400)
    return np.asarray(s, np.float64)


def boundary_vertices(faces: NDArray[np.integer], n: int) -> NDArray[np.bool_]:
    """(n,) bool: the vertices on a boundary edge (one used by a single face) of the mesh."""
    e = np.sort(face_edges(faces), axis=1)
    key, count = np.unique(e[:, 0] * n + e[:, 1], return_counts=True)
    out = np.zeros(n, bool)
    once = key[count == 1]
    out[once // n] = True
    out[once % n] = True
    return out


def representatives(vertices: NDArray[np.float64], cell: float) -> NDArray[np.intp]:
    """Indices of one vertex per occupied cube of side ``cell`` (the first in index order);
    every vertex when ``cell`` is 0."""
    if cell <= 0:
        return np.arange(len(vertices))
    key = np.floor((vertices - vertices.min(axis=0)) / cell).astype(np.int64)
    _u, first = np.unique(key, axis=0, return_index=True)
    return np.sort(first)


def refine_surface(
    vertices: NDArray[np.float64],
    faces: NDArray[np.integer],
    views: list[RefineView],
    cfg: RefineConfig,
    voxel: float,
) -> tuple[NDArray[np.float64], dict[str, Any]]:
    """Refined (V, 3) float64 vertices of the mesh (``faces`` (F, 3)), and figures for the report
    (module docstring)."""
    v = np.asarray(vertices, np.float64).copy()
    f = np.asarray(faces, np.int64)
    if len(views) < 2:  # nothing to compare
        return v, {"skipped": f"{len(views)} view(s): at least 2 are needed", "views": len(views)}
    pinned = boundary_vertices(f, len(v))
    offsets = np.arange(-cfg.outward, cfg.inward + 1e-9, cfg.step) * voxel
    g = (np.arange(cfg.patch) - (cfg.patch - 1) / 2) * cfg.spacing * voxel
    grid = np.stack([a.ravel() for a in np.meshgrid(g, g)], axis=1)
    passes: list[dict[str, Any]] = []
    moved = np.zeros(len(v))
    for _ in range(cfg.iterations):
        t0 = time.perf_counter()
        normals = vertex_normals(v, f)
        cos, masks, backend = view_cosines(v, f, normals, views, cfg, voxel)
        layers = [np.dstack([view.image, mask]) for view, mask in zip(views, masks, strict=True)]  # (H, W, 4) uint8
        reps = representatives(v, cfg.cell * voxel)
        if len(reps) > cfg.max_scored:  # a fine mesh: coarser cells (a surface's count goes as 1/cell²)
            reps = representatives(v, max(cfg.cell, 1.0) * voxel * np.sqrt(len(reps) / cfg.max_scored))
        k = min(cfg.views_per_vertex, len(views))
        order = np.argsort(-cos[reps], axis=1, kind="stable")[:, :k]
        chosen = np.where(np.take_along_axis(cos[reps], order, axis=1) > 0, order, -1)
        t1 = time.perf_counter()
        target, weight = np.zeros(len(v)), np.zeros(len(v))
        target[reps], weight[reps] = scored_offsets(
            v[reps], normals[reps], chosen, views, layers, offsets, grid, cfg.min_contrast
        )
        confident = float(np.mean(weight[reps] > 0.1))
        target[pinned], weight[pinned] = 0.0, _PINNED  # an open rim (the cut on the ground) stays
        t2 = time.perf_counter()
        s = smooth_offsets(target, weight, f, cfg.smoothing)
        s = np.clip(s, offsets[0], offsets[-1])
        v -= s[:, None] * normals
        moved += s
        passes.append(
            {
                "backend": backend,
                "scored_vertices": len(reps),
                "confident_share": round(confident, 4),
                "median_offset_voxels": round(float(np.median(s)) / voxel, 4),
                "p90_abs_offset_voxels": round(float(np.percentile(np.abs(s), 90)) / voxel, 4),
                "time_s": {
                    "visibility": round(t1 - t0, 3),
                    "scores": round(t2 - t1, 3),
                    "smooth": round(time.perf_counter() - t2, 3),
                },
            }
        )
    edges = np.arange(-np.ceil(cfg.outward), np.ceil(cfg.inward) + 0.26, 0.5)
    counts, _ = np.histogram(np.clip(moved / voxel, edges[0], edges[-1]), bins=edges)
    report = {
        "views": len(views),
        "passes": passes,
        "offset_histogram": {"edges_voxels": [float(e) for e in edges], "counts": counts.tolist()},
        "moved_inward_voxels": {
            "median": round(float(np.median(moved)) / voxel, 4),
            "p10": round(float(np.percentile(moved, 10)) / voxel, 4),
            "p90": round(float(np.percentile(moved, 90)) / voxel, 4),
        },
    }
    return v, report
