"""The camera/point model shared by the stages, and its COLMAP text and binary I/O.

Format: COLMAP's sparse model (https://colmap.github.io/format.html): ``cameras.txt``
(``CAMERA_ID MODEL WIDTH HEIGHT PARAMS…``), ``images.txt`` (two lines per image:
``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME``, then ``X Y POINT3D_ID`` per keypoint, ``-1``
for none) and ``points3D.txt`` (``POINT3D_ID X Y Z R G B ERROR`` then ``IMAGE_ID POINT2D_IDX``
pairs). Poses are cam_from_world, ``x_cam = R X + t``, the rotation as the unit quaternion
``(qw, qx, qy, qz)``.

Camera model everywhere is COLMAP's ``RADIAL``: params ``(f, cx, cy, k1, k2)``; with
``(x, y) = (X_c / Z_c, Y_c / Z_c)``, ``d = 1 + k1 r² + k2 r⁴``, pixel ``u = f d x + cx``,
``v = f d y + cy``.

Pixel convention: in memory, OpenCV's (origin at the centre of the top-left pixel). COLMAP puts
the origin at the top-left *corner* of that pixel, so the files hold ``cx + 0.5``, ``cy + 0.5``
and every keypoint ``+ 0.5`` (:data:`COLMAP_PIXEL_SHIFT`); the readers subtract it again.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

COLMAP_PIXEL_SHIFT = 0.5
"""COLMAP pixel coordinate = OpenCV pixel coordinate + 0.5 (for cx, cy and every 2D point)."""

FOCAL_ASPECT_TOLERANCE = 0.01
"""Largest relative ``|fx − fy| / mean(fx, fy)`` accepted when a two-focal camera (PINHOLE,
OPENCV, a Middlebury K) is turned into RADIAL's single ``f = (fx + fy) / 2``."""

TEXT_FILES = ("cameras.txt", "images.txt", "points3D.txt")
BINARY_FILES = ("cameras.bin", "images.bin", "points3D.bin")
_STALE_FILES = ("rigs.txt", "frames.txt", *BINARY_FILES, "rigs.bin", "frames.bin")
"""Files COLMAP would read together with (or instead of) ours; :func:`write_text` removes them."""

_INVALID_POINT3D_ID = 2**64 - 1  # COLMAP's kInvalidPoint3DId (uint64 max)


# --------------------------------------------------------------------------------------------
# the model


def _array(value: ArrayLike, shape: tuple[int, ...], dtype: type, what: str) -> NDArray[Any]:
    a: NDArray[Any] = np.array(value, dtype=dtype)
    if a.size == 0 and len(shape) == 2:
        a = a.reshape(0, shape[1])
    if a.ndim != len(shape) or any(s not in (-1, n) for s, n in zip(shape, a.shape, strict=True)):
        raise ValueError(f"{what}: expected shape {shape} (-1 = any), got {a.shape}")
    return a


@dataclass(frozen=True, eq=False)
class CameraModel:
    """One intrinsics set: RADIAL params ``(f, cx, cy, k1, k2)`` (5,) float64, OpenCV pixel convention."""

    camera_id: int
    width: int
    height: int
    params: NDArray[np.float64]

    def __post_init__(self) -> None:
        object.__setattr__(self, "params", _array(self.params, (5,), np.float64, f"camera {self.camera_id} params"))

    @property
    def f(self) -> float:
        return float(self.params[0])

    @property
    def K(self) -> NDArray[np.float64]:
        """(3, 3) calibration matrix (OpenCV convention; ignores k1, k2)."""
        f, cx, cy = self.params[:3]
        return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])

    def project(self, points_cam: ArrayLike) -> NDArray[np.float64]:
        """Pixels (N, 2) float64 (OpenCV convention) of the (N, 3) camera-frame points, by the
        RADIAL model above (no check of the sign of Z)."""
        p = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        f, cx, cy, k1, k2 = (float(v) for v in self.params)
        # by coordinate, into one output: ~3× faster on large arrays than with (N, 2) temporaries
        x, y = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
        r2 = x * x + y * y
        scale = f * (1.0 + k1 * r2 + k2 * r2 * r2)
        out = np.empty((len(p), 2))
        np.multiply(scale, x, out=out[:, 0])
        np.multiply(scale, y, out=out[:, 1])
        out += (cx, cy)
        return out


@dataclass(frozen=True, eq=False)
class ImagePose:
    """One posed image: cam_from_world ``R`` (3, 3), ``t`` (3,); keypoints ``xy`` (N, 2) float64
    (OpenCV convention) and the id of the 3D point each observes, ``point3d_ids`` (N,) int64,
    ``-1`` for none."""

    image_id: int
    name: str
    camera_id: int
    R: NDArray[np.float64]
    t: NDArray[np.float64]
    xy: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)))
    point3d_ids: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def __post_init__(self) -> None:
        what = f"image {self.image_id}"
        object.__setattr__(self, "R", _array(self.R, (3, 3), np.float64, f"{what} R"))
        object.__setattr__(self, "t", _array(self.t, (3,), np.float64, f"{what} t").reshape(3))
        object.__setattr__(self, "xy", _array(self.xy, (-1, 2), np.float64, f"{what} xy"))
        ids = _array(self.point3d_ids, (-1,), np.int64, f"{what} point3d_ids")
        if len(ids) != len(self.xy):
            raise ValueError(f"{what}: {len(self.xy)} keypoints but {len(ids)} point3d_ids")
        object.__setattr__(self, "point3d_ids", ids)

    @property
    def center(self) -> NDArray[np.float64]:
        """(3,) camera centre in world coordinates, ``C = −Rᵀ t``."""
        return np.asarray(-self.R.T @ self.t, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class Point3D:
    """A 3D point ``xyz`` (3,) float64 with its colour, mean reprojection error (px) and track
    (L, 2) int64 rows ``(image_id, keypoint index in that image)``."""

    point3d_id: int
    xyz: NDArray[np.float64]
    rgb: tuple[int, int, int] = (0, 0, 0)
    error: float = 0.0
    track: NDArray[np.int64] = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))

    def __post_init__(self) -> None:
        what = f"point {self.point3d_id}"
        object.__setattr__(self, "xyz", _array(self.xyz, (3,), np.float64, f"{what} xyz"))
        object.__setattr__(self, "track", _array(self.track, (-1, 2), np.int64, f"{what} track"))
        object.__setattr__(self, "rgb", tuple(int(c) for c in self.rgb))


@dataclass(frozen=True, eq=False)
class Model:
    """Cameras, posed images and 3D points, each keyed by its id. ``notes``: what a reader had to
    convert (e.g. a PINHOLE with fx ≠ fy averaged into RADIAL's f), for reports."""

    cameras: dict[int, CameraModel]
    images: dict[int, ImagePose]
    points: dict[int, Point3D] = field(default_factory=dict)
    notes: tuple[str, ...] = ()

    def image_by_name(self, name: str) -> ImagePose | None:
        """The image called ``name`` (exact match), or ``None``."""
        return next((im for im in self.images.values() if im.name == name), None)


# --------------------------------------------------------------------------------------------
# rotations


def rotation_from_quaternion(q: ArrayLike) -> NDArray[np.float64]:
    """(3, 3) rotation matrix of the quaternion ``(qw, qx, qy, qz)`` (normalised first; COLMAP's
    order, Hamilton convention)."""
    w, x, y, z = _array(q, (4,), np.float64, "quaternion") / np.linalg.norm(np.asarray(q, dtype=np.float64))
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quaternion_from_rotation(R: ArrayLike) -> NDArray[np.float64]:
    """(4,) unit quaternion ``(qw, qx, qy, qz)``, ``qw ≥ 0``, of a (3, 3) rotation matrix.

    Bar-Itzhack, "New method for extracting the quaternion from a rotation matrix", J. Guidance
    2000: the eigenvector of the largest eigenvalue of a symmetric 4×4 matrix built from ``R``;
    stable for every angle and, for a slightly non-orthonormal ``R``, the quaternion of the
    nearest rotation.
    """
    m = _array(R, (3, 3), np.float64, "rotation")
    (xx, xy, xz), (yx, yy, yz), (zx, zy, zz) = m
    k = np.array(
        [
            [xx - yy - zz, yx + xy, zx + xz, zy - yz],
            [yx + xy, yy - xx - zz, zy + yz, xz - zx],
            [zx + xz, zy + yz, zz - xx - yy, yx - xy],
            [zy - yz, xz - zx, yx - xy, xx + yy + zz],
        ]
    )
    _vals, vecs = np.linalg.eigh(k / 3.0)
    x, y, z, w = vecs[:, -1]
    q = np.array([w, x, y, z])
    return -q if w < 0 else q


def nearest_rotation(M: ArrayLike) -> NDArray[np.float64]:
    """The (3, 3) rotation nearest to ``M`` in the Frobenius norm (``U Vᵀ`` of its SVD, with the
    sign of the last singular vector fixed so that det = +1)."""
    u, _s, vt = np.linalg.svd(_array(M, (3, 3), np.float64, "matrix"))
    d = np.sign(np.linalg.det(u @ vt))
    return np.asarray(u @ np.diag([1.0, 1.0, d]) @ vt, dtype=np.float64)


# --------------------------------------------------------------------------------------------
# camera models


def radial_from_colmap(model_name: str, params: Sequence[float], where: str = "") -> tuple[NDArray[np.float64], str]:
    """RADIAL params (5,) float64 in OpenCV pixel convention from a COLMAP camera model's params
    (COLMAP convention), and a note (``""`` when exact).

    Exact for SIMPLE_PINHOLE, SIMPLE_RADIAL, RADIAL; for PINHOLE and OPENCV (zero tangential terms)
    ``f = (fx + fy) / 2`` when they differ by at most :data:`FOCAL_ASPECT_TOLERANCE` (noted);
    ``ValueError`` for any other model or parameters RADIAL cannot represent.
    """
    p = [float(v) for v in params]
    counts = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8}
    if model_name not in counts:
        raise ValueError(
            f"{where}camera model {model_name} cannot be converted to RADIAL (supported: {', '.join(counts)})"
        )
    if len(p) != counts[model_name]:
        raise ValueError(f"{where}{model_name} needs {counts[model_name]} parameters, got {len(p)}")
    note = ""
    if model_name == "SIMPLE_PINHOLE":
        f, cx, cy, k1, k2 = *p, 0.0, 0.0
    elif model_name == "SIMPLE_RADIAL":
        f, cx, cy, k1, k2 = *p, 0.0
    elif model_name == "RADIAL":
        f, cx, cy, k1, k2 = p
    else:
        fx, fy, cx, cy = p[:4]
        k1, k2 = (p[4], p[5]) if model_name == "OPENCV" else (0.0, 0.0)
        if model_name == "OPENCV" and (p[6] != 0.0 or p[7] != 0.0):
            raise ValueError(f"{where}OPENCV camera with tangential distortion p1={p[6]}, p2={p[7]} is not RADIAL")
        f, note = mean_focal(fx, fy, where)
    shift = COLMAP_PIXEL_SHIFT
    return np.array([f, cx - shift, cy - shift, k1, k2], dtype=np.float64), note


def mean_focal(fx: float, fy: float, where: str = "") -> tuple[float, str]:
    """``((fx + fy) / 2, note)``; the note (``""`` if ``fx == fy``) gives their relative
    difference; ``ValueError`` beyond :data:`FOCAL_ASPECT_TOLERANCE`."""
    f = 0.5 * (fx + fy)
    if not (f > 0 and math.isfinite(f)):
        raise ValueError(f"{where}focal lengths must be positive, got fx={fx}, fy={fy}")
    rel = abs(fx - fy) / f
    if rel > FOCAL_ASPECT_TOLERANCE:
        raise ValueError(
            f"{where}fx={fx} and fy={fy} differ by {100 * rel:.2f} % (> {100 * FOCAL_ASPECT_TOLERANCE:g} %): "
            "non-square pixels cannot be represented by the single-focal RADIAL model"
        )
    return f, (f"{where}fx={fx:g} and fy={fy:g} differ by {100 * rel:.3f} %: using f={f:g}" if rel else "")


# --------------------------------------------------------------------------------------------
# text format


def _num(x: float) -> str:
    """Shortest text that reads back as the same float64."""
    return repr(float(x))


def write_text(model: Model, folder: Path) -> None:
    """Write ``model`` as a COLMAP text model (``cameras.txt`` with RADIAL cameras, ``images.txt``
    with the keypoints line, ``points3D.txt``) into ``folder`` (created), shifting pixel
    coordinates by +0.5 into COLMAP's convention; numbers are written to full float64 precision.

    Removes ``rigs.txt``, ``frames.txt`` and ``*.bin`` model files left in ``folder``, which
    COLMAP would otherwise read with (or instead of) these. ``ValueError`` on an image whose
    camera is missing, a name that is empty or has whitespace (COLMAP splits lines on spaces), a
    keypoint or track that refers to a missing point/image/keypoint.
    """
    _check(model)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    s = COLMAP_PIXEL_SHIFT
    cams = [
        "# Camera list with one line of data per camera:",
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
        f"# Number of cameras: {len(model.cameras)}",
    ]
    for cid, cam in sorted(model.cameras.items()):
        f, cx, cy, k1, k2 = cam.params
        cams.append(f"{cid} RADIAL {cam.width} {cam.height} {' '.join(map(_num, (f, cx + s, cy + s, k1, k2)))}")
    n_obs = sum(int(np.sum(im.point3d_ids >= 0)) for im in model.images.values())
    mean_obs = n_obs / len(model.images) if model.images else 0.0
    ims = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
        f"# Number of images: {len(model.images)}, mean observations per image: {mean_obs:g}",
    ]
    for iid, im in sorted(model.images.items()):
        pose = (*quaternion_from_rotation(im.R), *im.t)
        ims.append(f"{iid} {' '.join(map(_num, pose))} {im.camera_id} {im.name}")
        xy = (np.asarray(im.xy, np.float64) + s).tolist()  # Python floats: repr is _num
        ims.append(" ".join(f"{x!r} {y!r} {pid}" for (x, y), pid in zip(xy, im.point3d_ids.tolist(), strict=True)))
    lengths = [len(p.track) for p in model.points.values()]
    pts = [
        "# 3D point list with one line of data per point:",
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
        f"# Number of points: {len(model.points)}, mean track length: {np.mean(lengths) if lengths else 0:g}",
    ]
    for pid, p in sorted(model.points.items()):
        track = " ".join(map(str, p.track.ravel().tolist()))
        pts.append(f"{pid} {' '.join(map(_num, p.xyz))} {' '.join(map(str, p.rgb))} {_num(p.error)} {track}".rstrip())
    for stale in _STALE_FILES:
        (folder / stale).unlink(missing_ok=True)
    for name, lines in zip(TEXT_FILES, (cams, ims, pts), strict=True):
        (folder / name).write_text("\n".join(lines) + "\n")


def _check(model: Model) -> None:
    """``ValueError`` unless the model's cross references hold (see :func:`write_text`)."""
    point_ids = np.fromiter(model.points.keys(), np.int64, len(model.points))
    for iid, im in model.images.items():
        if im.camera_id not in model.cameras:
            raise ValueError(f"image {iid} ({im.name}) refers to camera {im.camera_id}, which is not in the model")
        if not im.name or any(c.isspace() for c in im.name):
            raise ValueError(f"image {iid}: name {im.name!r} is empty or contains whitespace (COLMAP cannot read it)")
        observed = im.point3d_ids[im.point3d_ids >= 0]
        missing = observed[~np.isin(observed, point_ids)]
        if len(missing):
            raise ValueError(
                f"image {iid} ({im.name}) observes 3D points not in the model: {sorted(set(missing.tolist()))[:5]}"
            )
    if not model.points:
        return
    tracks = [p.track for p in model.points.values()]
    elements = np.concatenate(tracks)  # (sum L, 2) rows (image id, keypoint index)
    owner = np.repeat(point_ids, [len(t) for t in tracks])
    ids = np.array(sorted(model.images), np.int64)
    keypoints = np.array([len(model.images[int(i)].xy) for i in ids], np.int64)
    slot = np.searchsorted(ids, elements[:, 0])
    known = slot < len(ids)
    known[known] = ids[slot[known]] == elements[known, 0]
    count = np.zeros(len(elements), np.int64)  # keypoints of each element's image (0: no image)
    count[known] = keypoints[slot[known]]
    bad = (elements[:, 1] < 0) | (elements[:, 1] >= count)
    if bad.any():
        first = int(np.argmax(bad))
        iid, k = elements[first]
        raise ValueError(f"point {owner[first]}: track element ({iid}, {k}) refers to no keypoint of the model")


def _data_lines(path: Path) -> Iterator[tuple[int, str]]:
    """``(line number, text)`` of each line of ``path`` that is neither blank nor a comment."""
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if line.strip() and not line.lstrip().startswith("#"):
            yield number, line


def read_text(folder: Path) -> Model:
    """Read the COLMAP text model in ``folder`` (cameras.txt, images.txt, points3D.txt; the
    latter may be absent), converting cameras to RADIAL (:func:`radial_from_colmap`) and pixel
    coordinates to OpenCV's convention. ``rigs.txt``/``frames.txt`` are ignored (images.txt holds
    each image's cam_from_world). ``ValueError`` naming the file and line on malformed input."""
    folder = Path(folder)
    for name in TEXT_FILES[:2]:
        if not (folder / name).is_file():
            raise ValueError(f"{folder}: no {name} (not a COLMAP text model)")
    s = COLMAP_PIXEL_SHIFT
    notes: list[str] = []
    cameras: dict[int, CameraModel] = {}
    path = folder / "cameras.txt"
    for number, line in _data_lines(path):
        where = f"{path}:{number}: "
        try:
            fields = line.split()
            cid, model_name, width, height = int(fields[0]), fields[1], int(fields[2]), int(fields[3])
            params, note = radial_from_colmap(model_name, [float(v) for v in fields[4:]], where)
        except (IndexError, ValueError) as e:
            raise ValueError(e if str(e).startswith(where) else f"{where}{e}") from e
        if note:
            notes.append(note)
        cameras[cid] = CameraModel(cid, width, height, params)

    images: dict[int, ImagePose] = {}
    path = folder / "images.txt"
    lines = path.read_text().splitlines()
    k = 0
    while k < len(lines):
        line, number = lines[k], k + 1
        k += 1
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        points_line = lines[k] if k < len(lines) else ""
        k += 1
        where = f"{path}:{number}: "
        try:
            fields = line.split()
            if len(fields) != 10:
                raise ValueError(
                    f"expected 10 fields (IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME), got {len(fields)}"
                )
            values = np.array([float(v) for v in fields[1:8]])
            obs = points_line.split()
            if len(obs) % 3:
                raise ValueError(f"keypoint line {number + 1} has {len(obs)} fields, not a multiple of 3")
            xy = np.array([[float(u), float(v)] for u, v in zip(obs[0::3], obs[1::3], strict=True)]).reshape(-1, 2) - s
            ids = np.array([int(v) for v in obs[2::3]], dtype=np.int64)
            image = ImagePose(
                int(fields[0]), fields[9], int(fields[8]), rotation_from_quaternion(values[:4]), values[4:], xy, ids
            )
        except (IndexError, ValueError) as e:
            raise ValueError(f"{where}{e}") from e
        if image.camera_id not in cameras:
            raise ValueError(f"{where}image {image.image_id} refers to camera {image.camera_id}, not in cameras.txt")
        images[image.image_id] = image

    points: dict[int, Point3D] = {}
    path = folder / "points3D.txt"
    if path.is_file():
        for number, line in _data_lines(path):
            try:
                fields = line.split()
                track = np.array([int(v) for v in fields[8:]], dtype=np.int64)
                if len(fields) < 8 or len(track) % 2:
                    raise ValueError("expected POINT3D_ID X Y Z R G B ERROR then (IMAGE_ID, POINT2D_IDX) pairs")
                rgb = (int(fields[4]), int(fields[5]), int(fields[6]))
                pid = int(fields[0])
                points[pid] = Point3D(
                    pid, np.array([float(v) for v in fields[1:4]]), rgb, float(fields[7]), track.reshape(-1, 2)
                )
            except (IndexError, ValueError) as e:
                raise ValueError(f"{path}:{number}: {e}") from e
    return Model(cameras, images, points, tuple(notes))


# --------------------------------------------------------------------------------------------
# binary models (through pycolmap)


def from_pycolmap(reconstruction: Any) -> Model:
    """Our :class:`Model` of a ``pycolmap.Reconstruction`` (cameras converted as in
    :func:`radial_from_colmap`, pixels shifted to OpenCV's convention); images without a pose
    are left out (noted)."""
    s = COLMAP_PIXEL_SHIFT
    notes: list[str] = []
    cameras: dict[int, CameraModel] = {}
    for cid, cam in reconstruction.cameras.items():
        params, note = radial_from_colmap(cam.model.name, list(cam.params), f"camera {cid}: ")
        if note:
            notes.append(note)
        cameras[int(cid)] = CameraModel(int(cid), int(cam.width), int(cam.height), params)
    images: dict[int, ImagePose] = {}
    for iid, im in reconstruction.images.items():
        if not im.has_pose:
            notes.append(f"image {iid} ({im.name}) has no pose: left out")
            continue
        pose = im.cam_from_world()
        pts = list(im.points2D)
        xy = np.array([p.xy for p in pts], dtype=np.float64).reshape(-1, 2) - s
        ids = [-1 if p.point3D_id == _INVALID_POINT3D_ID else int(p.point3D_id) for p in pts]
        images[int(iid)] = ImagePose(
            int(iid),
            im.name,
            int(im.camera_id),
            pose.rotation.matrix(),
            pose.translation,
            xy,
            np.array(ids, dtype=np.int64),
        )
    points: dict[int, Point3D] = {}
    for pid, p in reconstruction.points3D.items():
        track = [(e.image_id, e.point2D_idx) for e in p.track.elements]
        rgb = (int(p.color[0]), int(p.color[1]), int(p.color[2]))
        points[int(pid)] = Point3D(int(pid), p.xyz, rgb, float(p.error), np.array(track, dtype=np.int64).reshape(-1, 2))
    return Model(cameras, images, points, tuple(notes))


def read_model(folder: Path) -> Model:
    """Read a COLMAP model folder: binary (``cameras.bin`` …, through pycolmap, imported here)
    when present — COLMAP's own preference — else text. ``ValueError`` when it holds neither."""
    folder = Path(folder)
    if all((folder / n).is_file() for n in BINARY_FILES[:2]):
        import pycolmap

        reconstruction = pycolmap.Reconstruction()
        try:
            reconstruction.read_binary(str(folder))
        except Exception as e:  # pycolmap raises plain RuntimeError/ValueError on corrupt files
            raise ValueError(f"{folder}: cannot read the binary COLMAP model: {e}") from e
        return from_pycolmap(reconstruction)
    if all((folder / n).is_file() for n in TEXT_FILES[:2]):
        return read_text(folder)
    raise ValueError(f"{folder}: not a COLMAP model (needs cameras.txt + images.txt or cameras.bin + images.bin)")
