"""NumPy reference of the colour stage's per-view kernels (the GL ones are in
:mod:`worker.pipeline.colour_gl`): a depth-map rasteriser and the per-vertex colour sampler.

Both follow the GL pipeline exactly where it matters, so that the two give the same colours:

- **Rasteriser**: vertices are projected with the RADIAL camera model (distortion applied per
  vertex, then straight edges in the image, as GL draws them); a pixel (u, v) (OpenCV
  convention, pixel centres at integers) is covered when its centre lies inside the projected
  triangle; its depth is the perspective-correct interpolation of the camera-frame depth
  ``z = 1 / Σ λᵢ / zᵢ`` (λ the screen-space barycentric coordinates), the nearest surface kept.
  Triangles with a corner closer than ``near`` are dropped (GL clips them; the colour stage's
  ``near`` lies in front of the whole mesh, so none are).
- **Sampler**: the tests and weight of :mod:`worker.pipeline.colour` (facing, inside the image,
  depth test with tolerance plus one pixel of slope; optionally the edge test: none of the 2×2
  pixels of the bilinear footprint, grown by ``edge_margin`` pixels, is background or a farther
  surface, allowing ``edge_margin + 2`` pixels of slope),
  bilinear colour at the projection, the
  top-K contributors by weight (ties keep the earlier view).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from worker.pipeline.colmap_io import CameraModel, ImagePose
from worker.pipeline.configs.colour import ColourConfig

_CHUNK_PIXELS = 4_000_000
"""Most candidate (triangle, pixel) pairs the rasteriser holds at once."""


@dataclass(frozen=True)
class Sums:
    """What a sampler accumulated over its views."""

    weight: NDArray[np.float64]
    """(V,) total weight of each vertex."""
    colour: NDArray[np.float64]
    """(V, 3) weighted sum of the BGR samples."""
    top_weight: NDArray[np.float32]
    """(V, K) the largest weights, decreasing (0: none)."""
    top_slot: NDArray[np.int32]
    """(V, K) the view slots of those weights (``-1``: none)."""
    seen: NDArray[np.int32]
    """(V,) number of views that saw each vertex."""


def project(
    camera: CameraModel, pose: ImagePose, points: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(N, 2) pixels (RADIAL model, OpenCV convention) and (N,) camera-frame depths of (N, 3)
    world points (pixels are meaningless where the depth is ≤ 0)."""
    p = points @ pose.R.T + pose.t
    z = p[:, 2].copy()
    p[:, 2] = np.where(z > 0, z, 1.0)
    return camera.project(p), z


def rasterise_depth(
    vertices: NDArray[np.float64],
    faces: NDArray[np.integer],
    camera: CameraModel,
    pose: ImagePose,
    near: float,
) -> NDArray[np.float32]:
    """(H, W) float32 camera-frame depth of the nearest surface at each pixel centre, ``inf``
    where no triangle covers it (both sides of every triangle drawn); see the module docstring."""
    w, h = camera.width, camera.height
    uv, z = project(camera, pose, vertices)
    f = np.asarray(faces, np.int64)
    f = f[np.all(z[f] > near, axis=1)]
    q = uv[f]  # (F, 3, 2)
    lo = np.maximum(np.ceil(q.min(axis=1)), 0).astype(np.int64)
    hi = np.minimum(np.floor(q.max(axis=1)), [w - 1, h - 1]).astype(np.int64)
    nx, ny = np.maximum(hi[:, 0] - lo[:, 0] + 1, 0), np.maximum(hi[:, 1] - lo[:, 1] + 1, 0)
    count = nx * ny
    depth = np.full(h * w, np.inf, np.float32)
    bounds = np.searchsorted(np.cumsum(count), np.arange(_CHUNK_PIXELS, int(count.sum()), _CHUNK_PIXELS))
    for chunk in np.split(np.arange(len(f)), bounds):
        c = count[chunk]
        tri = np.repeat(chunk, c)
        local = np.arange(int(c.sum())) - np.repeat(np.cumsum(c) - c, c)
        px = lo[tri, 0] + local % nx[tri]
        py = lo[tri, 1] + local // nx[tri]
        a, b, d = q[tri, 0], q[tri, 1], q[tri, 2]
        area = (b[:, 0] - a[:, 0]) * (d[:, 1] - a[:, 1]) - (d[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
        ok = area != 0
        safe = np.where(ok, area, 1.0)
        l1 = ((px - a[:, 0]) * (d[:, 1] - a[:, 1]) - (d[:, 0] - a[:, 0]) * (py - a[:, 1])) / safe
        l2 = ((b[:, 0] - a[:, 0]) * (py - a[:, 1]) - (px - a[:, 0]) * (b[:, 1] - a[:, 1])) / safe
        l0 = 1.0 - l1 - l2
        inside = ok & (l0 >= 0) & (l1 >= 0) & (l2 >= 0)
        zt = z[f[tri[inside]]]  # (n, 3)
        inv = l0[inside] / zt[:, 0] + l1[inside] / zt[:, 1] + l2[inside] / zt[:, 2]
        np.minimum.at(depth, py[inside] * w + px[inside], (1.0 / inv).astype(np.float32))
    return depth.reshape(h, w)


def bilinear(image: NDArray[np.uint8], uv: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, C) bilinear samples of the (H, W, C) image at (N, 2) pixel positions (pixel centres
    at integers); the positions must lie in ``[0, W − 1] × [0, H − 1]``."""
    h, w = image.shape[:2]
    x0 = np.clip(np.floor(uv[:, 0]).astype(np.int64), 0, w - 2)
    y0 = np.clip(np.floor(uv[:, 1]).astype(np.int64), 0, h - 2)
    fx, fy = (uv[:, 0] - x0)[:, None], (uv[:, 1] - y0)[:, None]
    img = image.astype(np.float64)
    top = img[y0, x0] * (1 - fx) + img[y0, x0 + 1] * fx
    bottom = img[y0 + 1, x0] * (1 - fx) + img[y0 + 1, x0 + 1] * fx
    return np.asarray(top * (1 - fy) + bottom * fy, np.float64)


def near_plane(corners: NDArray[np.float64], pose: ImagePose) -> float:
    """The depth-map near plane: half the nearest positive depth of the mesh's (8, 3) box corners."""
    z = corners @ pose.R[2] + pose.t[2]
    return max(float(z[z > 0].min()) * 0.5, 1e-6) if np.any(z > 0) else 1e-6


def box_corners(points: NDArray[np.float64]) -> NDArray[np.float64]:
    """(8, 3) corners of the axis-aligned box of (N, 3) points."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    return np.array([[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[m][2]] for i in (0, 1) for j in (0, 1) for m in (0, 1)])


class NumpySampler:
    """The NumPy reference of :class:`worker.pipeline.colour_gl.GLSampler` (same interface)."""

    def __init__(
        self,
        depth_vertices: NDArray[np.float64],
        depth_faces: NDArray[np.integer],
        vertices: NDArray[np.float64],
        normals: NDArray[np.float64],
        contributors: int,
    ) -> None:
        self.depth_vertices, self.depth_faces = depth_vertices, depth_faces
        self.corners = box_corners(depth_vertices)
        self.vertices, self.normals = vertices, normals
        n, k = len(vertices), contributors
        self.sum_w = np.zeros(n)
        self.sum_c = np.zeros((n, 3))
        self.top_w = np.zeros((n, k), np.float32)
        self.top_i = np.full((n, k), -1, np.int32)
        self.seen = np.zeros(n, np.int32)

    def depth_map(self, camera: CameraModel, pose: ImagePose) -> NDArray[np.float32]:
        """(H, W) float32 depth map of a view (``inf`` where there is no surface)."""
        return rasterise_depth(self.depth_vertices, self.depth_faces, camera, pose, near_plane(self.corners, pose))

    def add_view(
        self,
        slot: int,
        image: NDArray[np.uint8],
        camera: CameraModel,
        pose: ImagePose,
        gain: NDArray[np.float64],
        tolerance: float,
        cfg: ColourConfig,
    ) -> None:
        """Add the view's colour samples (BGR ``image`` times ``gain``) to every vertex it sees."""
        depth = self.depth_map(camera, pose)
        to_eye = pose.center - self.vertices
        d = np.linalg.norm(to_eye, axis=1)
        c = np.einsum("ij,ij->i", self.normals, to_eye) / d
        uv, z = project(camera, pose, self.vertices)
        b = float(cfg.border)
        ok = (c >= max(cfg.min_cos, 1e-6)) & (z > 0)
        ok &= (
            (uv[:, 0] >= b) & (uv[:, 1] >= b) & (uv[:, 0] <= camera.width - 1 - b) & (uv[:, 1] <= camera.height - 1 - b)
        )
        idx = np.flatnonzero(ok)
        pix = np.floor(uv[idx] + 0.5).astype(np.int64)
        zmap = depth[np.clip(pix[:, 1], 0, camera.height - 1), np.clip(pix[:, 0], 0, camera.width - 1)]
        ci = c[idx]
        slope = z[idx] / camera.f * np.sqrt(np.maximum(1.0 - ci * ci, 0.0)) / ci
        visible = ~(z[idx] > zmap + tolerance + slope)  # occluded (inf: no surface, never occluded)
        if cfg.edge_test:  # the bilinear footprint, grown by edge_margin, must lie on this surface
            m = cfg.edge_margin
            x0, y0 = np.floor(uv[idx, 0]).astype(np.int64), np.floor(uv[idx, 1]).astype(np.int64)
            far = np.zeros(len(idx), np.float32)
            for dy in range(-m, m + 2):
                for dx in range(-m, m + 2):
                    y = np.clip(y0 + dy, 0, camera.height - 1)
                    far = np.maximum(far, depth[y, np.clip(x0 + dx, 0, camera.width - 1)])
            visible &= far <= z[idx] + tolerance + (m + 2) * slope
        idx = idx[visible]
        colour = bilinear(image, uv[idx]) * gain
        w = c[idx] ** cfg.angle_power * d[idx] ** -cfg.distance_power
        self.sum_w[idx] += w
        self.sum_c[idx] += w[:, None] * colour
        self.seen[idx] += 1
        # Insert into the top-K lists: the new weight goes after equal ones (stable sort).
        tw = np.concatenate([self.top_w[idx], w[:, None].astype(np.float32)], axis=1)
        ti = np.concatenate([self.top_i[idx], np.full((len(idx), 1), slot, np.int32)], axis=1)
        order = np.argsort(-tw, axis=1, kind="stable")[:, :-1]
        self.top_w[idx] = np.take_along_axis(tw, order, axis=1)
        self.top_i[idx] = np.take_along_axis(ti, order, axis=1)

    def results(self) -> Sums:
        return Sums(self.sum_w, self.sum_c, self.top_w, self.top_i, self.seen)

    def release(self) -> None:
        """Nothing to release (the GL sampler's interface)."""
