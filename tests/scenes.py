"""Analytic scenes for the mesh, colour and export tests: spheres with a smooth colour field,
their occupancy volumes, and exact ray-cast images from known cameras (RADIAL model)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from worker.pipeline.colmap_io import CameraModel, ImagePose

BACKGROUND = 20
"""Grey level of the background of the rendered images."""


@dataclass(frozen=True)
class Spheres:
    """Solid spheres (centres (S, 3), radii (S,)) with the colour field :meth:`albedo`."""

    centres: NDArray[np.float64]
    radii: NDArray[np.float64]

    def albedo(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        """(N, 3) RGB in [0, 255] of (N, 3) surface points: a smooth field, varying by about
        40 levels per unit length, so a vertex off the surface by 0.01 errs by < 1 level."""
        x, y, z = points.T
        return np.stack(
            [
                128 + 90 * np.sin(2.1 * x + 0.3),
                128 + 90 * np.sin(1.7 * y - 0.5 + 0.8 * z),
                128 + 90 * np.cos(1.3 * z + 0.9 * x),
            ],
            axis=1,
        )

    def nearest_surface(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        """(N, 3) nearest point on the union's spheres (the one whose surface is closest)."""
        d = points[:, None, :] - self.centres[None]
        r = np.linalg.norm(d, axis=2)
        k = np.argmin(np.abs(r - self.radii[None]), axis=1)
        i = np.arange(len(points))
        return self.centres[k] + d[i, k] / r[i, k, None] * self.radii[k, None]

    def occupancy(self, lo: NDArray[np.float64], voxel: float, shape: tuple[int, int, int]) -> NDArray[np.uint8]:
        """(X, Y, Z) uint8 volume, voxel (i, j, k) centred at ``lo + voxel · (i, j, k)``."""
        g = [lo[a] + voxel * np.arange(shape[a]) for a in range(3)]
        out = np.zeros(shape, bool)
        for c, r in zip(self.centres, self.radii, strict=True):
            d2 = (
                (g[0][:, None, None] - c[0]) ** 2
                + (g[1][None, :, None] - c[1]) ** 2
                + (g[2][None, None, :] - c[2]) ** 2
            )
            out |= d2 <= r * r
        return out.astype(np.uint8)

    def render(self, camera: CameraModel, pose: ImagePose) -> NDArray[np.uint8]:
        """(H, W, 3) uint8 **BGR** image (as cv2 reads it): the nearest sphere hit of each pixel
        centre's ray, coloured by :meth:`albedo` (no shading), background grey."""
        f, cx, cy, k1, k2 = camera.params
        u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
        xd, yd = (u.ravel() - cx) / f, (v.ravel() - cy) / f
        x, y = xd.copy(), yd.copy()
        for _ in range(20):  # undistort by fixed-point iteration
            r2 = x * x + y * y
            d = 1 + k1 * r2 + k2 * r2 * r2
            x, y = xd / d, yd / d
        rays = np.stack([x, y, np.ones_like(x)], axis=1) @ pose.R  # world directions (Rᵀ · ray)
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        origin = pose.center
        best = np.full(len(rays), np.inf)
        for c, r in zip(self.centres, self.radii, strict=True):
            oc = origin - c
            b = rays @ oc
            disc = b * b - (oc @ oc - r * r)
            t = -b - np.sqrt(np.maximum(disc, 0))
            best = np.where((disc > 0) & (t > 0) & (t < best), t, best)
        hit = np.isfinite(best)
        img = np.full((len(rays), 3), BACKGROUND, np.float64)
        img[hit] = self.albedo(origin + best[hit, None] * rays[hit])
        rgb = np.clip(np.round(img), 0, 255).astype(np.uint8).reshape(camera.height, camera.width, 3)
        return np.ascontiguousarray(rgb[:, :, ::-1])


def ring_cameras(
    n: int, radius: float = 4.0, height: float = 1.5, size: tuple[int, int] = (320, 240), k1: float = -0.04
) -> tuple[CameraModel, list[ImagePose]]:
    """One RADIAL camera and ``n`` poses (cam_from_world) on a circle around the origin, looking
    at it, evenly spread over 360°."""
    w, h = size
    camera = CameraModel(1, w, h, np.array([0.9 * w, (w - 1) / 2, (h - 1) / 2, k1, 0.0]))
    poses = []
    for k in range(n):
        a = 2 * np.pi * k / n
        centre = np.array([radius * np.cos(a), radius * np.sin(a), height])
        z = -centre / np.linalg.norm(centre)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        poses.append(ImagePose(k + 1, f"frame_{k + 1:05d}.png", 1, R, -R @ centre))
    return camera, poses


TWO_SPHERES = Spheres(centres=np.array([[0.0, 0.0, 0.0], [0.9, 0.6, 0.3]]), radii=np.array([0.8, 0.45]))
"""A large and a small sphere, overlapping, so each hides part of the other from some views."""


@dataclass(frozen=True)
class TexturedSpheres(Spheres):
    """:class:`Spheres` with a fine texture (stripes a few pixels wide in the ring cameras'
    images), which a photo-consistency test can lock onto."""

    def albedo(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        x, y, z = points.T
        a = np.sin(41 * x + 7 * z) * np.sin(37 * y - 11 * z) + 0.5 * np.sin(53 * z + 23 * x - 17 * y)
        return np.stack([128 + 70 * a, 120 + 60 * np.sin(47 * y + 31 * z), 128 - 60 * a], axis=1)
