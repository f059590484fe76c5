"""The ``export`` stage: the coloured mesh as files others can open, and what the web viewer reads.

Outputs (all in the calibration's world frame, no axis change; see docs/workspace.md):

- ``mesh/mesh.ply``: binary little-endian PLY, float32 ``x y z`` (+ ``nx ny nz``), uchar
  ``red green blue`` (the frames' sRGB values), faces counter-clockwise seen from outside;
- ``mesh/mesh.glb``: glTF 2.0 binary, one triangle primitive with ``POSITION``, ``NORMAL``,
  ``COLOR_0`` (linear RGBA, normalised unsigned short, as glTF defines vertex colours; the sRGB
  values converted by the sRGB transfer function, IEC 61966-2-1), and per vertex the frames that
  coloured it: ``_CONTRIBUTORS_<n>`` (frame indices as float, ``-1`` none) and
  ``_CONTRIB_WEIGHTS_<n>`` (their shares), four per attribute; the job's ``provenance.json`` in
  ``asset.extras.provenance``;
- ``mesh/mesh_draco.glb``: the same mesh for the web, ``KHR_draco_mesh_compression`` (Draco
  edgebreaker, positions quantised to ``draco_position_bits``, linear ``COLOR_0`` as 8-bit;
  Draco reorders the vertices, so the viewer asks the API for a point's contributors), and
  ``mesh/mesh_coarse.glb``, a vertex-clustered level of about ``coarse_faces`` faces the viewer
  shows while the full one downloads;
- ``viewer/cameras.json``: per registered frame its pose and intrinsics (and the ground's ``up``
  when the carve stood its box on the ground);
- ``viewer/points.json``: the calibration's sparse points and colours.
"""

from __future__ import annotations

import json
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from worker.pipeline.colmap_io import Model
from worker.pipeline.configs.export import ExportConfig
from worker.pipeline.registry import ProgressFn
from worker.pipeline.runner import StageError
from worker.pipeline.stage_io import read_calibration
from worker.pipeline.workspace import read_json

SURFACE_FILE = Path("surface") / "surface.npz"
COLOUR_FILE = Path("colour") / "colour.npz"
PLY_FILE = Path("mesh") / "mesh.ply"
GLB_FILE = Path("mesh") / "mesh.glb"
DRACO_FILE = Path("mesh") / "mesh_draco.glb"
COARSE_FILE = Path("mesh") / "mesh_coarse.glb"
CAMERAS_FILE = Path("viewer") / "cameras.json"
POINTS_FILE = Path("viewer") / "points.json"

# glTF 2.0 constants
_FLOAT, _UBYTE, _USHORT, _UINT = 5126, 5121, 5123, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_TRIANGLES = 4
_DRACO = "KHR_draco_mesh_compression"


@dataclass(frozen=True)
class ColouredMesh:
    """A triangle mesh with per-vertex colour and, optionally, normals and contributors."""

    vertices: NDArray[np.float64]
    """(V, 3) world coordinates."""
    faces: NDArray[np.int64]
    """(F, 3) vertex indices, counter-clockwise seen from outside."""
    colors: NDArray[np.uint8]
    """(V, 3) sRGB."""
    normals: NDArray[np.float32] | None = None
    """(V, 3) unit normals."""
    contributors: NDArray[np.int32] | None = None
    """(V, K) frame indices by decreasing weight, ``-1`` none."""
    weights: NDArray[np.float32] | None = None
    """(V, K) their shares of the vertex's weight."""


def srgb_to_linear(srgb: NDArray[np.uint8]) -> NDArray[np.float64]:
    """Linear values in [0, 1] of 8-bit sRGB values (IEC 61966-2-1 transfer function)."""
    c = np.asarray(srgb, np.float64) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(linear: NDArray[np.floating]) -> NDArray[np.uint8]:
    """8-bit sRGB of linear values in [0, 1] (the inverse of :func:`srgb_to_linear`)."""
    c = np.clip(np.asarray(linear, np.float64), 0.0, 1.0)
    s = np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1 / 2.4) - 0.055)
    return np.asarray(np.round(255.0 * s), np.uint8)


# --------------------------------------------------------------------------------------------
# PLY


def write_ply(path: Path, mesh: ColouredMesh) -> None:
    """Binary little-endian PLY of the mesh (float32 positions and normals, uchar sRGB colours,
    uchar-counted int32 face lists)."""
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if mesh.normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vert = np.empty(len(mesh.vertices), dtype=fields)
    for k, name in enumerate("xyz"):
        vert[name] = mesh.vertices[:, k]
        if mesh.normals is not None:
            vert["n" + name] = mesh.normals[:, k]
    for k, name in enumerate(("red", "green", "blue")):
        vert[name] = mesh.colors[:, k]
    face = np.empty(len(mesh.faces), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    face["n"] = 3
    face["v"] = mesh.faces
    types = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", "comment apadana export", f"element vertex {len(vert)}"]
    header += [f"property {types[t]} {name}" for name, t in fields]
    header += [f"element face {len(face)}", "property list uchar int vertex_indices", "end_header"]
    with path.open("wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(vert.tobytes())
        fh.write(face.tobytes())


# --------------------------------------------------------------------------------------------
# glTF binary


@dataclass
class GltfBuilder:
    """Accumulates glTF 2.0 buffer views and accessors over one binary buffer."""

    blob: bytearray = field(default_factory=bytearray)
    views: list[dict[str, Any]] = field(default_factory=list)
    accessors: list[dict[str, Any]] = field(default_factory=list)

    def view(self, data: bytes, target: int | None = None) -> int:
        """Append ``data`` (4-byte aligned) as a buffer view; returns its index."""
        self.blob.extend(b"\0" * (-len(self.blob) % 4))
        entry: dict[str, Any] = {"buffer": 0, "byteOffset": len(self.blob), "byteLength": len(data)}
        if target is not None:
            entry["target"] = target
        self.blob.extend(data)
        self.views.append(entry)
        return len(self.views) - 1

    def accessor(
        self,
        array: NDArray[Any] | None,
        component: int,
        kind: str,
        count: int,
        target: int | None = None,
        normalized: bool = False,
        bounds: NDArray[np.floating] | None = None,
    ) -> int:
        """An accessor of ``count`` elements of ``kind`` (``SCALAR``, ``VEC3`` …); with ``array``
        its data go into a new buffer view, without (Draco) it has none. ``bounds``: the (N, 3)
        values whose min and max the accessor records (required for ``POSITION``)."""
        entry: dict[str, Any] = {"componentType": component, "count": count, "type": kind}
        if array is not None:
            entry["bufferView"] = self.view(np.ascontiguousarray(array).tobytes(), target)
        if normalized:
            entry["normalized"] = True
        if bounds is not None:
            entry["min"] = [float(x) for x in bounds.min(axis=0)]
            entry["max"] = [float(x) for x in bounds.max(axis=0)]
        self.accessors.append(entry)
        return len(self.accessors) - 1


def glb_bytes(doc: dict[str, Any], blob: bytes) -> bytes:
    """A GLB container (glTF 2.0 binary: header, JSON chunk padded with spaces, BIN chunk
    padded with zeros) of the document and its buffer."""
    if blob:
        doc["buffers"] = [{"byteLength": len(blob)}]
    text = json.dumps(doc, separators=(",", ":"), allow_nan=False).encode("utf-8")
    text += b" " * (-len(text) % 4)
    body = struct.pack("<II", len(text), 0x4E4F534A) + text
    if blob:
        padded = bytes(blob) + b"\0" * (-len(blob) % 4)
        body += struct.pack("<II", len(padded), 0x004E4942) + padded
    return struct.pack("<III", 0x46546C67, 2, 12 + len(body)) + body


def _document(builder: GltfBuilder, primitive: dict[str, Any], extras: dict[str, Any]) -> dict[str, Any]:
    asset: dict[str, Any] = {"version": "2.0", "generator": "apadana export"}
    if extras:
        asset["extras"] = extras
    doc: dict[str, Any] = {
        "asset": asset,
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": "reconstruction"}],
        "meshes": [{"name": "reconstruction", "primitives": [primitive]}],
        "materials": [
            {
                "name": "vertex colour",
                "pbrMetallicRoughness": {"baseColorFactor": [1, 1, 1, 1], "metallicFactor": 0, "roughnessFactor": 1},
                "doubleSided": True,
            }
        ],
        "accessors": builder.accessors,
        "bufferViews": builder.views,
    }
    return doc


def mesh_glb(mesh: ColouredMesh, extras: dict[str, Any]) -> bytes:
    """glTF binary of the mesh: POSITION, NORMAL, COLOR_0 (linear, unsigned short RGBA),
    contributors as custom attributes (module docstring) and uint32 indices."""
    b = GltfBuilder()
    pos = mesh.vertices.astype(np.float32)
    n = len(pos)
    attributes = {"POSITION": b.accessor(pos, _FLOAT, "VEC3", n, _ARRAY_BUFFER, bounds=pos)}
    if mesh.normals is not None:
        attributes["NORMAL"] = b.accessor(mesh.normals.astype(np.float32), _FLOAT, "VEC3", n, _ARRAY_BUFFER)
    rgba = np.full((n, 4), 65535, np.uint16)
    rgba[:, :3] = np.round(srgb_to_linear(mesh.colors) * 65535)
    attributes["COLOR_0"] = b.accessor(rgba, _USHORT, "VEC4", n, _ARRAY_BUFFER, normalized=True)
    if mesh.contributors is not None and mesh.weights is not None:
        k = mesh.contributors.shape[1]
        groups = -(-k // 4)
        ids = np.full((n, 4 * groups), -1, np.float32)
        ids[:, :k] = mesh.contributors
        shares = np.zeros((n, 4 * groups), np.float32)
        shares[:, :k] = mesh.weights
        for g in range(groups):
            part = slice(4 * g, 4 * g + 4)
            attributes[f"_CONTRIBUTORS_{g}"] = b.accessor(ids[:, part], _FLOAT, "VEC4", n, _ARRAY_BUFFER)
            attributes[f"_CONTRIB_WEIGHTS_{g}"] = b.accessor(shares[:, part], _FLOAT, "VEC4", n, _ARRAY_BUFFER)
    indices = b.accessor(mesh.faces.astype(np.uint32), _UINT, "SCALAR", 3 * len(mesh.faces), _ELEMENT_ARRAY_BUFFER)
    primitive = {"attributes": attributes, "indices": indices, "material": 0, "mode": _TRIANGLES}
    return glb_bytes(_document(b, primitive, extras), bytes(b.blob))


def draco_glb(mesh: ColouredMesh, cfg: ExportConfig, extras: dict[str, Any], normals: bool) -> bytes:
    """glTF binary with the mesh compressed by Draco (``KHR_draco_mesh_compression``):
    POSITION, COLOR_0 (linear, 8-bit RGB) and, with ``normals``, NORMAL. The Draco attribute
    ids are read back from a decode of the encoded buffer (DracoPy numbers them itself), which
    also checks that the buffer decodes to as many faces."""
    import DracoPy

    colours = np.asarray(np.round(srgb_to_linear(mesh.colors) * 255), np.uint8)
    use_normals = normals and mesh.normals is not None
    encoded = DracoPy.encode(
        mesh.vertices.astype(np.float32),
        mesh.faces.astype(np.uint32),
        quantization_bits=cfg.draco_position_bits,
        compression_level=cfg.draco_compression_level,
        colors=colours,
        normals=np.asarray(mesh.normals, np.float64) if use_normals else None,
        normal_quantization_bits=cfg.draco_normal_bits if use_normals else None,
    )
    decoded = DracoPy.decode(encoded)
    if len(decoded.faces) != len(mesh.faces):
        raise StageError(f"Draco round trip lost faces ({len(mesh.faces)} → {len(decoded.faces)})")
    ids = {int(a["attribute_type"]): int(a["unique_id"]) for a in decoded.attributes}
    b = GltfBuilder()
    n = len(decoded.points)
    view = b.view(encoded)
    bounds = np.asarray(decoded.points, np.float32)  # what a decoder gets (min/max must match)
    attributes = {"POSITION": b.accessor(None, _FLOAT, "VEC3", n, bounds=bounds)}
    draco_ids = {"POSITION": ids[0]}  # Draco attribute types: 0 position, 1 normal, 2 colour
    if use_normals:
        attributes["NORMAL"] = b.accessor(None, _FLOAT, "VEC3", n)
        draco_ids["NORMAL"] = ids[1]
    attributes["COLOR_0"] = b.accessor(None, _UBYTE, "VEC3", n, normalized=True)
    draco_ids["COLOR_0"] = ids[2]
    indices = b.accessor(None, _UINT, "SCALAR", 3 * len(decoded.faces))
    primitive = {
        "attributes": attributes,
        "indices": indices,
        "material": 0,
        "mode": _TRIANGLES,
        "extensions": {_DRACO: {"bufferView": view, "attributes": draco_ids}},
    }
    doc = _document(b, primitive, extras)
    doc["extensionsUsed"] = doc["extensionsRequired"] = [_DRACO]
    return glb_bytes(doc, bytes(b.blob))


def coarse_level(mesh: ColouredMesh, max_faces: int) -> ColouredMesh:
    """A vertex-clustered copy of about ``max_faces`` faces (Lindstrom 2000), each vertex
    coloured by the mean linear colour of the vertices it replaces."""
    from worker.pipeline.mesh import cluster_decimate, vertex_normals

    v, f, rep = cluster_decimate(mesh.vertices, mesh.faces.astype(np.int32), max_faces)
    ok = rep >= 0
    lin = srgb_to_linear(mesh.colors)[ok]
    count = np.maximum(np.bincount(rep[ok], minlength=len(v)), 1)
    mean = np.stack([np.bincount(rep[ok], weights=lin[:, c], minlength=len(v)) for c in range(3)], axis=1)
    normals = vertex_normals(v, f).astype(np.float32)
    return ColouredMesh(v, f.astype(np.int64), linear_to_srgb(mean / count[:, None]), normals)


# --------------------------------------------------------------------------------------------
# viewer files


def ground_up(root: Path) -> list[float] | None:
    """The ground's upward normal (3,) in world coordinates when the carving box stood on the
    ground (``carve/volume.npz``: ``floor_on_ground``, the box's z axis), else ``None``."""
    path = root / "carve" / "volume.npz"
    if not path.is_file():
        return None
    with np.load(path) as z:
        if "floor_on_ground" not in z.files or not bool(z["floor_on_ground"]) or "box_from_world" not in z.files:
            return None
        up = np.asarray(z["box_from_world"], np.float64)[2]
    return [round(float(x), 9) for x in up / np.linalg.norm(up)]


def camera_path(model: Model, frames: list[dict[str, Any]], up: list[float] | None = None) -> dict[str, Any]:
    """``viewer/cameras.json``: each frame with a camera in the calibration, in frame order:
    ``index``, ``name``, ``file``, ``centre`` (3), ``R`` (3 × 3 cam_from_world, rows: the
    camera's right, down, forward axes in world coordinates), ``t`` (3), ``f``, ``cx``, ``cy``
    (pixels, OpenCV convention), ``k1``, ``k2``, ``width``, ``height``; and ``up`` (3, world),
    the ground's normal, when it is known (:func:`ground_up`): the viewer stands the model on it."""
    by_name = {im.name: im for im in model.images.values()}
    out = []
    for frame in sorted(frames, key=lambda f: int(f["index"])):
        pose = by_name.get(frame["name"])
        if pose is None:
            continue
        cam = model.cameras[pose.camera_id]
        f, cx, cy, k1, k2 = (float(x) for x in cam.params)
        out.append(
            {
                "index": int(frame["index"]),
                "name": frame["name"],
                "file": frame["file"],
                "centre": [round(float(x), 7) for x in pose.center],
                "R": [[round(float(x), 9) for x in row] for row in pose.R],
                "t": [round(float(x), 7) for x in pose.t],
                "f": f,
                "cx": cx,
                "cy": cy,
                "k1": k1,
                "k2": k2,
                "width": cam.width,
                "height": cam.height,
            }
        )
    doc: dict[str, Any] = {"convention": "x_cam = R · X_world + t, centre = −Rᵀ t; OpenCV pixels", "frames": out}
    if up is not None:
        doc["up"] = up
    return doc


def sparse_points(model: Model, max_points: int) -> dict[str, Any]:
    """``viewer/points.json``: ``xyz`` (N × 3, world) and ``rgb`` (N × 3, 0–255 sRGB) of the
    calibration's points, at most ``max_points`` (evenly thinned in id order)."""
    points = [model.points[k] for k in sorted(model.points)]
    if max_points == 0:
        points = []
    elif len(points) > max_points:
        pick = np.round(np.linspace(0, len(points) - 1, max_points)).astype(int)
        points = [points[int(i)] for i in pick]
    xyz = np.array([p.xyz for p in points], np.float64).reshape(-1, 3)
    scale = float(np.max(np.abs(xyz))) if len(xyz) else 1.0
    digits = max(int(6 - np.floor(np.log10(max(scale, 1e-12)))), 0)  # ~7 significant digits
    return {"xyz": np.round(xyz, digits).tolist(), "rgb": [list(p.rgb) for p in points]}


# --------------------------------------------------------------------------------------------
# the stage


def load_mesh(root: Path) -> ColouredMesh:
    """The mesh stage's surface with the colour stage's colours and contributors."""
    for rel, stage in ((SURFACE_FILE, "mesh"), (COLOUR_FILE, "colour")):
        if not (root / rel).is_file():
            raise StageError(f"no {rel} (run the {stage} stage first)")
    with np.load(root / SURFACE_FILE) as s, np.load(root / COLOUR_FILE) as c:
        vertices = np.asarray(s["vertices"], np.float64)
        faces = np.asarray(s["faces"], np.int64)
        normals = np.asarray(s["normals"], np.float32) if "normals" in s.files else None
        colors = np.asarray(c["colors"], np.uint8)
        contributors = np.asarray(c["contributors"], np.int32) if "contributors" in c.files else None
        weights = np.asarray(c["weights"], np.float32) if "weights" in c.files else None
    if len(faces) == 0:
        raise StageError(f"{SURFACE_FILE} holds an empty mesh")
    if colors.shape != (len(vertices), 3):
        raise StageError(
            f"{COLOUR_FILE} has {len(colors)} colours for {len(vertices)} vertices (re-run the colour stage)"
        )
    return ColouredMesh(vertices, faces, colors, normals, contributors, weights)


def run(root: Path, out: Path, cfg: ExportConfig, progress: ProgressFn) -> dict[str, Any]:
    """Write the files of the module docstring under ``out``."""
    t0 = time.perf_counter()
    mesh = load_mesh(root)
    model = read_calibration(root)
    frames = read_json(root / "frames" / "index.json")["frames"] if (root / "frames" / "index.json").is_file() else []
    provenance = read_json(root / "provenance.json") if (root / "provenance.json").is_file() else None
    extras: dict[str, Any] = {"provenance": provenance} if provenance is not None else {}
    plain = ColouredMesh(
        mesh.vertices,
        mesh.faces,
        mesh.colors,
        mesh.normals if cfg.normals else None,
        mesh.contributors if cfg.contributors else None,
        mesh.weights if cfg.contributors else None,
    )
    (out / "mesh").mkdir(parents=True, exist_ok=True)
    (out / "viewer").mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    t = time.perf_counter()
    write_ply(out / PLY_FILE, plain)
    (out / GLB_FILE).write_bytes(mesh_glb(plain, extras))
    timings["ply_glb"] = time.perf_counter() - t
    progress(0.3, "PLY and GLB written")
    files = [PLY_FILE, GLB_FILE]
    coarse_faces = 0
    if cfg.draco:
        t = time.perf_counter()
        (out / DRACO_FILE).write_bytes(draco_glb(plain, cfg, extras, cfg.draco_normals))
        timings["draco"] = time.perf_counter() - t
        files.append(DRACO_FILE)
        progress(0.7, "Draco GLB written")
        if cfg.coarse_faces > 0 and 2 * cfg.coarse_faces < len(mesh.faces):
            t = time.perf_counter()
            coarse = coarse_level(mesh, cfg.coarse_faces)
            (out / COARSE_FILE).write_bytes(draco_glb(coarse, cfg, extras, cfg.draco_normals))
            timings["coarse"] = time.perf_counter() - t
            coarse_faces = len(coarse.faces)
            files.append(COARSE_FILE)
    cameras = camera_path(model, frames, ground_up(root))
    (out / CAMERAS_FILE).write_text(json.dumps(cameras, separators=(",", ":")))
    points = sparse_points(model, cfg.max_points)
    (out / POINTS_FILE).write_text(json.dumps(points, separators=(",", ":")))
    files += [CAMERAS_FILE, POINTS_FILE]
    progress(1.0, f"exported {len(mesh.faces)} faces")
    sizes = {p.as_posix(): (out / p).stat().st_size for p in files}
    report: dict[str, Any] = {
        "vertices": len(mesh.vertices),
        "faces": len(mesh.faces),
        "files": sizes,
        "cameras": len(cameras["frames"]),
        "up_from_ground": "up" in cameras,
        "points": len(points["xyz"]),
        "coarse_faces": coarse_faces,
        "provenance_in_glb": provenance is not None,
        "time_s": {**{k: round(v, 4) for k, v in timings.items()}, "total": round(time.perf_counter() - t0, 4)},
    }
    if cfg.draco:
        report["draco_bytes_per_face"] = round(sizes[DRACO_FILE.as_posix()] / len(mesh.faces), 4)
    return report
