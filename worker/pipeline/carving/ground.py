"""The ground under the object, and a carving box that stands on it.

Ruins, column bases and steles stand on the ground, and the ground around them is textured and
tracked as well as the object: a box over the sparse points then reaches into the ground, and the
colour test cannot carve the voxels that rest on a textured surface (every view sees the same
ground texture through them). A calibration's world frame is also arbitrary (the first camera's),
so an axis-aligned box is tilted against the ground and against the object.

Here the ground is the dominant plane of the sparse points found by RANSAC (Fischler & Bolles,
CACM 1981) among planes roughly perpendicular to *up*, the normal of the plane the camera path
lies in (a hand-held walk or an orbit around an object keeps roughly level), and refined by
least squares (the smallest principal axis of its inliers). The carving box is then set in a
frame whose z axis is the ground's normal and whose x axis is the object's longest horizontal
extent (principal axes of the object's points projected on the ground), with its floor a few
voxels above the ground: the mesh ends at the ground, the object comes out upright and the box
hugs it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

RANSAC_ITERATIONS = 2000
"""Plane hypotheses tried (three points each): finds a ground holding 15 % of the points (the
least accepted) with probability 1 − (1 − 0.15³)^2000 ≈ 0.999."""


@dataclass(frozen=True)
class GroundPlane:
    """The plane ``normal · X = offset`` (world), ``normal`` (3,) unit, pointing to the cameras."""

    normal: NDArray[np.float64]
    offset: float
    inliers: int
    """Sparse points within the inlier distance of the plane."""
    points: int
    """Sparse points examined."""
    tilt_deg: float
    """Angle between the normal and the camera path's up direction."""

    def height(self, X: ArrayLike) -> NDArray[np.float64]:
        """(N,) signed height above the plane of the (N, 3) points."""
        return np.asarray(np.asarray(X, dtype=np.float64).reshape(-1, 3) @ self.normal - self.offset)

    def report(self) -> dict[str, Any]:
        return {
            "normal": [round(float(v), 6) for v in self.normal],
            "offset": round(self.offset, 6),
            "inliers": self.inliers,
            "points": self.points,
            "tilt_from_path_deg": round(self.tilt_deg, 2),
        }


def path_up(centres: ArrayLike, ups: ArrayLike) -> NDArray[np.float64] | None:
    """(3,) unit normal of the plane the camera centres (N, 3) lie in, signed along the cameras'
    mean image-up direction (``ups`` (N, 3): each camera's −y axis in world coordinates; the
    viewing directions would not do: cameras looking up at a tall object's middle flip them);
    ``None`` when the path does not span a plane (fewer than 3 cameras, or a straight line)."""
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    if len(c) < 3:
        return None
    _, s, vt = np.linalg.svd(c - c.mean(axis=0), full_matrices=False)
    if s[1] < 0.1 * s[0] or s[2] > 0.5 * s[1]:
        return None
    up = vt[2]
    if float(np.mean(np.asarray(ups, dtype=np.float64).reshape(-1, 3) @ up)) < 0:
        up = -up
    return np.asarray(up, dtype=np.float64)


def fit_plane(points: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
    """Least-squares plane of (N, 3) points (N ≥ 3): unit normal (3,) and offset."""
    centre = points.mean(axis=0)
    normal = np.linalg.svd(points - centre, full_matrices=False)[2][2]
    return normal, float(normal @ centre)


def find_ground(
    points: ArrayLike,
    centres: ArrayLike,
    ups: ArrayLike,
    target: ArrayLike,
    tolerance: float,
    max_tilt_deg: float = 30.0,
    min_share: float = 0.15,
    seed: int = 0,
) -> GroundPlane | None:
    """The ground plane of the sparse ``points`` (N, 3) under cameras at ``centres`` (M, 3) with
    image-up directions ``ups`` (M, 3), looking at ``target`` (3,), or ``None``: the plane within
    ``max_tilt_deg`` of the path's up direction (:func:`path_up`) with the most points within
    ``tolerance`` (world units), kept when it holds at least ``min_share`` of the points, every
    camera lies above it, and it lies below the point the cameras look at (not a plinth's top)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    p = p[np.all(np.isfinite(p), axis=1)]
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    up = path_up(c, ups)
    if up is None or len(p) < 30:
        return None
    rng = np.random.default_rng(seed)
    cos_tilt = np.cos(np.radians(max_tilt_deg))
    best: NDArray[np.bool_] | None = None
    for _ in range(RANSAC_ITERATIONS):
        a, b, d = p[rng.choice(len(p), 3, replace=False)]
        n = np.cross(b - a, d - a)
        norm = float(np.linalg.norm(n))
        if norm < 1e-12:
            continue
        n /= norm
        if abs(float(n @ up)) < cos_tilt:
            continue
        inl = np.abs(p @ n - float(n @ a)) < tolerance
        if best is None or inl.sum() > best.sum():
            best = inl
    if best is None or best.sum() < max(30, min_share * len(p)):
        return None
    normal, offset = fit_plane(p[best])
    inl = np.abs(p @ normal - offset) < tolerance
    normal, offset = fit_plane(p[inl])
    if normal @ up < 0:
        normal, offset = -normal, -offset
    above = c @ normal - offset
    if np.any(above <= 0) or float(np.asarray(target, dtype=np.float64).reshape(3) @ normal) - offset <= tolerance:
        return None
    tilt = float(np.degrees(np.arccos(np.clip(normal @ up, -1.0, 1.0))))
    return GroundPlane(normal, offset, int(inl.sum()), len(p), tilt)


def box_from_ground(ground: GroundPlane, object_points: ArrayLike) -> NDArray[np.float64]:
    """(3, 3) rotation ``box_from_world`` whose rows are the box axes in world coordinates: x and y
    the principal axes of the (N, 3) object points projected on the ground (x the longest), z the
    ground's normal; right-handed."""
    z = ground.normal
    p = np.asarray(object_points, dtype=np.float64).reshape(-1, 3)
    flat = p - np.outer(p @ z, z)
    helper = np.eye(3)[int(np.argmin(np.abs(z)))]
    e1 = np.cross(z, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(z, e1)
    if len(flat) >= 3:
        uv = np.stack([flat @ e1, flat @ e2], axis=1)
        w, v = np.linalg.eigh(np.cov(uv.T))
        major = v[:, int(np.argmax(w))]
        e1 = major[0] * e1 + major[1] * e2
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(z, e1)
    return np.stack([e1, e2, z])
