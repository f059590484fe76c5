"""Small inputs the tests generate: textured videos with known motion, image sets, zips."""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from worker.pipeline.sfm.reconstruction import Reconstruction
    from worker.pipeline.sfm.tracks import TrackTable


def texture(height: int, width: int, seed: int = 0) -> np.ndarray:
    """A (H, W, 3) uint8 random texture with structure at several scales (good corners)."""
    import cv2

    rng = np.random.default_rng(seed)
    img = np.zeros((height, width, 3), np.float32)
    for scale in (4, 16, 48):
        small = rng.random((height // scale + 2, width // scale + 2, 3)).astype(np.float32)
        img += cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)[:height, :width]
    img = (img - img.min()) / (img.max() - img.min())
    return (img * 255).astype(np.uint8)


def homography_at(k: int) -> np.ndarray:
    """The known (3, 3) homography that maps texture pixels to frame ``k`` pixels."""
    angle = np.deg2rad(0.4 * k)
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 40 + 1.5 * k], [s, c, 30 + 0.8 * k], [1e-5 * k, 0, 1]])


def render_frames(n: int, size: tuple[int, int] = (320, 240), seed: int = 0) -> list[np.ndarray]:
    """``n`` (H, W, 3) uint8 frames of a texture moving under :func:`homography_at`."""
    import cv2

    w, h = size
    tex = texture(h + 200, w + 200, seed)
    return [
        cv2.warpPerspective(tex, np.linalg.inv(homography_at(k)), (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        for k in range(n)
    ]


def make_textured_video(path: Path, frames: int = 30, fps: float = 15.0, size: tuple[int, int] = (320, 240)) -> Path:
    """Write an MPEG-4 (mp4v) video of :func:`render_frames` to ``path`` with the real encoder."""
    import cv2

    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"mp4v"), fps, size)
    assert writer.isOpened(), "OpenCV's FFmpeg MPEG-4 encoder is unavailable"
    for frame in render_frames(frames, size):
        writer.write(frame)
    writer.release()
    return path


def write_images(folder: Path, frames: list[np.ndarray], names: list[str]) -> Path:
    """Write frames as PNG files with the given names."""
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    for frame, name in zip(frames, names, strict=True):
        cv2.imwrite(str(folder / name), frame)
    return folder


def zip_folder(folder: Path, path: Path) -> Path:
    """Zip every file of ``folder`` (flat) into ``path``."""
    with zipfile.ZipFile(path, "w") as zf:
        for p in sorted(folder.iterdir()):
            zf.write(p, p.name)
    return path


# ----------------------------------------------------------------------------------------------
# A small 3D scene with exact cameras: a textured cube on a textured ground plane, seen by a
# camera orbiting it. Convex cube above the ground: drawing the ground first, then the cube's
# front faces, is an exact visibility order, so each face is one homography warp.

CUBE_CORNERS = np.array([[x, y, z] for z in (0.0, 1.0) for y in (-0.5, 0.5) for x in (-0.5, 0.5)])
CUBE_FACES = ((0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3))
GROUND = np.array([[-3.0, -3.0, 0.0], [3.0, -3.0, 0.0], [3.0, 3.0, 0.0], [-3.0, 3.0, 0.0]])


def orbit_cameras(
    n: int,
    step_deg: float = 3.0,
    radius: float = 4.0,
    height: float = 2.0,
    focal: float = 420.0,
    size: tuple[int, int] = (480, 360),
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``n`` cameras ``(K (3, 3), R (3, 3), t (3,))`` (cam_from_world, x ~ K (R X + t)) on a circle
    around the cube, looking at its centre, ``step_deg`` apart."""
    w, h = size
    K = np.array([[focal, 0, (w - 1) / 2], [0, focal, (h - 1) / 2], [0, 0, 1.0]])
    target = np.array([0.0, 0.0, 0.5])
    cams = []
    for k in range(n):
        a = np.deg2rad(20 + step_deg * k)
        centre = np.array([radius * np.cos(a), radius * np.sin(a), height])
        z = target - centre
        z /= np.linalg.norm(z)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])
        cams.append((K, R, -R @ centre))
    return cams


def _project(K: np.ndarray, R: np.ndarray, t: np.ndarray, X: np.ndarray) -> np.ndarray:
    x = (K @ (R @ X.T + t[:, None])).T
    return x[:, :2] / x[:, 2:3]


def render_orbit(
    n: int, size: tuple[int, int] = (480, 360), step_deg: float = 3.0, seed: int = 3
) -> tuple[list[np.ndarray], list[tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """Frames (H, W, 3) uint8 of the cube scene and their exact cameras."""
    import cv2

    w, h = size
    cams = orbit_cameras(n, step_deg, size=size)
    tex_px = 512
    square = np.array([[0, 0], [tex_px - 1, 0], [tex_px - 1, tex_px - 1], [0, tex_px - 1]], np.float64)
    ground_tex = texture(tex_px, tex_px, seed)
    face_tex = [texture(tex_px, tex_px, seed + 1 + i) for i in range(6)]
    frames = []
    for K, R, t in cams:
        img = np.full((h, w, 3), 40, np.uint8)
        centre = -R.T @ t
        quads = [(GROUND, ground_tex)]
        for face, tex in zip(CUBE_FACES, face_tex, strict=True):
            corners = CUBE_CORNERS[list(face)]
            normal = np.cross(corners[1] - corners[0], corners[3] - corners[0])
            if normal @ (corners[0] - centre) < 0:  # facing the camera
                quads.append((corners, tex))
        for corners, tex in quads:
            pix = _project(K, R, t, corners)
            H = cv2.getPerspectiveTransform(square.astype(np.float32), pix.astype(np.float32))
            warped = cv2.warpPerspective(tex, H, (w, h), flags=cv2.INTER_LINEAR)
            mask = cv2.warpPerspective(np.full(tex.shape[:2], 255, np.uint8), H, (w, h), flags=cv2.INTER_NEAREST)
            img[mask > 0] = warped[mask > 0]
        frames.append(img)
    return frames, cams


def make_orbit_video(path: Path, frames: int = 30, fps: float = 15.0) -> Path:
    """An MPEG-4 video of :func:`render_orbit` (the real encoder)."""
    import cv2

    images, _ = render_orbit(frames)
    h, w = images[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"mp4v"), fps, (w, h))
    assert writer.isOpened(), "OpenCV's FFmpeg MPEG-4 encoder is unavailable"
    for frame in images:
        writer.write(frame)
    writer.release()
    return path


# ----------------------------------------------------------------------------------------------
# Synthetic structure from motion: known cameras and points, their exact (or noisy) projections
# as a track table. No images: the tests of the calibrator's parts start from the tracks.


def look_at(centres: np.ndarray, target: np.ndarray, up: tuple[float, float, float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """(N, 3, 3) cam_from_world rotations of cameras at ``centres`` (N, 3) looking at ``target``
    (3,), image x to the right of the view direction and y towards ``-up`` (OpenCV camera axes)."""
    z = np.asarray(target, np.float64) - np.asarray(centres, np.float64)
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    x = np.cross(z, np.asarray(up, np.float64))
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return np.stack([x, np.cross(z, x), z], axis=1)


class SfmScene:
    """Points and cameras with one shared RADIAL camera (pixels in OpenCV's convention).

    ``params`` (5,) f, cx, cy, k1, k2; ``R`` (F, 3, 3) and ``t`` (F, 3) cam_from_world
    (``x_cam = R X + t``); ``points`` (P, 3); ``size`` (width, height) in pixels."""

    def __init__(
        self, params: np.ndarray, R: np.ndarray, t: np.ndarray, points: np.ndarray, size: tuple[int, int]
    ) -> None:
        self.params, self.R, self.t, self.points, self.size = params, R, t, points, size

    @property
    def n_frames(self) -> int:
        return len(self.R)

    def centres(self) -> np.ndarray:
        """(F, 3) camera centres ``C = −Rᵀ t``."""
        return -np.einsum("fji,fj->fi", self.R, self.t)

    def project(self, frames: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) pixels and (N,) depths of ``points[k]`` (indices) seen by ``frames[k]``."""
        from worker.pipeline.sfm.bundle import project, rvecs_from_rotations

        X = self.points[points]
        xc = np.einsum("nij,nj->ni", self.R[frames], X) + self.t[frames]
        uv = project(self.params, rvecs_from_rotations(self.R[frames]), self.t[frames], X)
        return uv, xc[:, 2]

    def visibility(self, margin_px: float = 2.0) -> np.ndarray:
        """(F, P) bool: the point is in front of the camera and inside the image."""
        f, p = (
            g.reshape(-1) for g in np.meshgrid(np.arange(self.n_frames), np.arange(len(self.points)), indexing="ij")
        )
        uv, depth = self.project(f, p)
        w, h = self.size
        inside = (uv[:, 0] > margin_px) & (uv[:, 0] < w - 1 - margin_px) & (uv[:, 1] > margin_px)
        inside &= uv[:, 1] < h - 1 - margin_px
        return (inside & (depth > 0)).reshape(self.n_frames, len(self.points))

    def tracks(self, noise_px: float = 0.0, seen: np.ndarray | None = None, seed: int = 0) -> TrackTable:
        """A :class:`~worker.pipeline.sfm.tracks.TrackTable` with track id = point index and an
        observation wherever ``seen`` (F, P) bool (default :meth:`visibility`), with Gaussian noise
        of ``noise_px`` per coordinate. Points seen fewer than twice still get an id (no rows)."""
        from worker.pipeline.sfm.tracks import TrackTable

        seen = self.visibility() if seen is None else seen
        p, f = np.nonzero(seen.T)  # sorted by (point, frame)
        uv, _ = self.project(f, p)
        uv = uv + np.random.default_rng(seed).normal(0.0, noise_px, uv.shape) if noise_px > 0 else uv
        return TrackTable(track=p.astype(np.int64), frame=f.astype(np.int64), xy=uv, n_frames=self.n_frames)


def arc_scene(
    n_frames: int = 12,
    step_deg: float = 5.0,
    n_points: int = 400,
    radius: float = 6.0,
    focal: float = 800.0,
    size: tuple[int, int] = (1000, 750),
    k: tuple[float, float] = (0.0, 0.0),
    half_width: float = 1.5,
    seed: int = 0,
) -> SfmScene:
    """Cameras ``step_deg`` apart on a horizontal arc of ``radius`` at height 1.5 (with a small
    vertical wobble, so that no two views are coplanar with the ring) looking at the origin, and
    ``n_points`` uniform in [−``half_width``, ``half_width``]³."""
    rng = np.random.default_rng(seed)
    a = np.deg2rad(step_deg * np.arange(n_frames))
    centres = np.stack([radius * np.cos(a), radius * np.sin(a), 1.5 + 0.2 * np.sin(2.1 * np.arange(n_frames))], axis=1)
    R = look_at(centres, np.zeros(3))
    t = -np.einsum("fij,fj->fi", R, centres)
    w, h = size
    params = np.array([focal, (w - 1) / 2.0, (h - 1) / 2.0, *k])
    return SfmScene(params, R, t, rng.uniform(-half_width, half_width, (n_points, 3)), size)


ORBIT_SIZE = (1000, 750)
"""Image size of :func:`rising_orbit`."""


def rising_orbit(
    offset_px: tuple[float, float], focal: float = 800.0, radius: float = 6.0, k: tuple[float, float] = (0.0, 0.0)
) -> SfmScene:
    """A closed orbit of 36 views 10° apart, rising and falling by ±radius/6 about a height of
    radius/4 (at one height the vertical principal point trades against the common tilt), looking
    at points in a 3 × 3 × 3 cube, the principal point ``offset_px`` (dx, dy) from the image centre,
    radial distortion ``k`` (k1, k2); images :data:`ORBIT_SIZE`."""
    a = np.deg2rad(10.0 * np.arange(36))
    height = radius * (0.25 + np.sin(2.0 * a) / 6.0)
    centres = np.stack([radius * np.cos(a), radius * np.sin(a), height], axis=1)
    R = look_at(centres, np.zeros(3))
    t = -np.einsum("fij,fj->fi", R, centres)
    points = np.random.default_rng(3).uniform(-1.5, 1.5, (400, 3))
    centre = np.array([(ORBIT_SIZE[0] - 1) / 2.0, (ORBIT_SIZE[1] - 1) / 2.0])
    params = np.array([focal, *(centre + np.asarray(offset_px)), *k])
    return SfmScene(params, R, t, points, ORBIT_SIZE)


def centred_start(scene: SfmScene, table: TrackTable) -> Reconstruction:
    """The true reconstruction with the principal point moved to the image centre and no radial
    distortion, then adjusted with f free (what the calibration has before its principal-point and
    distortion rules run)."""
    from worker.pipeline.sfm.adjust import adjust
    from worker.pipeline.sfm.reconstruction import Reconstruction

    recon = Reconstruction.empty(table, scene.params)
    for f in range(scene.n_frames):
        recon.set_pose(f, scene.R[f], scene.t[f])
    recon.points[:] = scene.points
    recon.has_point[:] = True
    w, h = scene.size
    recon.params[1:] = [(w - 1) / 2.0, (h - 1) / 2.0, 0.0, 0.0]
    adjust(table, recon, None, refine=frozenset({"f"}), fixed_frames=[0], max_nfev=60)
    return recon
