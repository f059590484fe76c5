"""The colour and export stages on an analytic scene: two spheres with a smooth colour field,
ray-cast exactly from twelve known cameras (RADIAL, k1 ≠ 0), meshed from their voxelisation by
the real mesh stage; colours against the true field, GL against the NumPy reference, exposure
gains undone, and the exported files read back by trimesh and DracoPy."""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from tests.scenes import TWO_SPHERES, ring_cameras
from worker.pipeline import colour, export, mesh
from worker.pipeline.colmap_io import Model, Point3D, write_text
from worker.pipeline.configs.colour import ColourConfig
from worker.pipeline.configs.export import ExportConfig
from worker.pipeline.configs.mesh import MeshConfig, RefineConfig
from worker.pipeline.provenance import record_stage
from worker.pipeline.runner import StageError
from worker.pipeline.stage_io import read_calibration

VOXEL = 0.025
MESH = MeshConfig(refine=RefineConfig(enabled="off"))
"""The mesh options of the workspace: the exact SurfaceNet (these tests colour and export; the
refinement is tested in test_refine.py)."""
LO = np.array([-0.9, -0.9, -0.9])
SHAPE = (96, 84, 74)
VIEWS = 12
GAINS = np.linspace(1.0, 1.6, VIEWS)
"""Per-frame exposure gain (all channels) baked into the frames of the ``exposed`` workspace
(frames darkened, so that none clips)."""


def _noop(fraction: float, message: str) -> None:
    pass


def _workspace(root: Path, gains: np.ndarray | None) -> Path:
    """Frames, index, calibration and carve volume of the two-sphere scene; with ``gains`` each
    frame is divided by its gain and ``exposure/gains.json`` records it."""
    camera, poses = ring_cameras(VIEWS)
    (root / "frames").mkdir(parents=True)
    frames = []
    for i, pose in enumerate(poses):
        image = TWO_SPHERES.render(camera, pose)
        if gains is not None:
            image = np.clip(np.round(image / gains[i]), 0, 255).astype(np.uint8)
        cv2.imwrite(str(root / "frames" / pose.name), image)
        frames.append({"index": i, "file": pose.name, "name": pose.name, "frame_number": i + 1})
    index = {"source": "images", "width": camera.width, "height": camera.height, "frames": frames}
    (root / "frames" / "index.json").write_text(json.dumps(index))
    rng = np.random.default_rng(0)
    points = {k: Point3D(k, rng.normal(size=3) * 0.5, (k % 256, 100, 200)) for k in range(1, 51)}
    write_text(Model({1: camera}, {p.image_id: p for p in poses}, points), root / "calibration")
    if gains is not None:
        entries = [{"index": i, "name": p.name, "gain": [float(gains[i])] * 3} for i, p in enumerate(poses)]
        (root / "exposure").mkdir()
        (root / "exposure" / "gains.json").write_text(
            json.dumps({"reference": 0, "channels": "bgr", "frames": entries})
        )
    world = np.diag([VOXEL, VOXEL, VOXEL, 1.0])
    world[:3, 3] = LO
    (root / "carve").mkdir()
    np.savez(root / "carve" / "volume.npz", occupancy=TWO_SPHERES.occupancy(LO, VOXEL, SHAPE), world_from_voxel=world)
    report = mesh.run(root, root, MESH, _noop)
    record_stage(root, "mesh", {"config": MESH.model_dump(mode="json"), **report})
    return root


@pytest.fixture(scope="module")
def plain(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _workspace(tmp_path_factory.mktemp("plain"), None)


@pytest.fixture(scope="module")
def exposed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _workspace(tmp_path_factory.mktemp("exposed"), GAINS)


def _colour(root: Path, **options: Any) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    report = colour.run(root, root, ColourConfig(**options), _noop)
    with np.load(root / "colour" / "colour.npz") as z:
        return report, {k: z[k] for k in z.files}


def _surface(root: Path) -> dict[str, np.ndarray]:
    with np.load(root / "surface" / "surface.npz") as z:
        return {k: z[k] for k in z.files}


def _errors(root: Path, colors: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """(N,) largest channel error (levels) of the seen vertices against the true colour field."""
    v = _surface(root)["vertices"]
    truth = TWO_SPHERES.albedo(TWO_SPHERES.nearest_surface(v))
    return np.asarray(np.abs(colors.astype(np.float64) - truth).max(axis=1)[seen > 0])


@pytest.mark.parametrize("backend", ["gl", "numpy"])
def test_colours_match_the_true_field(plain: Path, backend: str) -> None:
    report, c = _colour(plain, backend=backend)
    assert report["backend"] == backend
    err = _errors(plain, c["colors"], c["seen"])
    assert len(err) > 0.75 * len(c["seen"])  # the bottom of the spheres is not seen from above
    assert err.mean() < 1.5
    assert np.percentile(err, 99) < 6
    assert report["grey_vertices"] == 0  # the unseen ones were filled from their neighbours


def test_gl_and_numpy_reference_agree(plain: Path) -> None:
    _r, gl = _colour(plain, backend="gl")
    _r, ref = _colour(plain, backend="numpy")
    diff = np.abs(gl["colors"].astype(int) - ref["colors"].astype(int)).max(axis=1)
    assert np.mean(diff <= 1) > 0.999
    assert np.mean(gl["seen"] == ref["seen"]) > 0.999
    assert np.mean(gl["contributors"][:, 0] == ref["contributors"][:, 0]) > 0.995
    # Weights where both see the vertex from as many views (a silhouette edge within GL's
    # 1/256-pixel vertex snapping of a pixel centre can flip one view of a vertex).
    same = gl["seen"] == ref["seen"]
    assert np.abs(gl["weights"][same] - ref["weights"][same]).max() < 0.1


def test_depth_proxy_is_close_to_the_mesh(plain: Path) -> None:
    """The clustered proxy has about the faces asked for and lies within a voxel of the mesh."""
    s = _surface(plain)
    v, f, n = s["vertices"], s["faces"], s["normals"]
    pv, pf, offset = colour.depth_proxy(v, f, n, 8_000)
    assert 0.5 * 8_000 < len(pf) < 1.5 * 8_000
    assert 0 < offset < VOXEL
    assert pf.min() >= 0 and pf.max() < len(pv)
    assert np.all(pv[np.unique(pf)] >= v.min(axis=0) - 1e-9) and np.all(pv[np.unique(pf)] <= v.max(axis=0) + 1e-9)
    # each proxy vertex used lies within one cell of the mesh's surface
    d, _i = cKDTree(v).query(pv[np.unique(pf)])
    edge = np.median(np.linalg.norm(v[f[:, 0]] - v[f[:, 1]], axis=1)) * np.sqrt(len(f) / 8_000)
    assert d.max() < edge * np.sqrt(3)
    assert colour.depth_proxy(v, f, n, len(f))[1] is f  # small enough: the mesh itself


def test_gl_depth_maps_match_the_reference_rasteriser(plain: Path) -> None:
    """Depth maps rendered into the GL sampler's atlas (any row band) equal the NumPy ones."""
    from worker.pipeline.colour_gl import GLSampler
    from worker.pipeline.colour_np import NumpySampler

    s = _surface(plain)
    v, f, n = s["vertices"], s["faces"], s["normals"]
    views = colour.select_views(
        json.loads((plain / "frames" / "index.json").read_text())["frames"],
        read_calibration(plain),
        4,
        {},
        plain / "frames",
    )
    gl, ref = GLSampler(v, f, v, n, 2), NumpySampler(v, f, v, n, 2)
    try:
        for j, view in enumerate(views):  # view j's depth map goes to band j (j views pending)
            a, b = gl.depth_map(view.camera, view.pose), ref.depth_map(view.camera, view.pose)
            gl.add_view(j, colour.read_frame(view), view.camera, view.pose, view.gain, 2 * VOXEL, ColourConfig())
            covered = np.isfinite(a) & np.isfinite(b)
            assert np.mean(np.isfinite(a) == np.isfinite(b)) > 0.999
            assert covered.sum() > 0.05 * a.size
            assert np.percentile(np.abs(a[covered] - b[covered]), 99.9) < 1e-4 * b[covered].max()
        assert gl.results().seen.max() == len(views)
    finally:
        gl.release()


def test_gl_batches_give_the_one_dispatch_result(plain: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The GL sampler samples its views in batches (one dispatch each): five views a batch (three
    batches for twelve views) give the colours, counts and contributors of one batch."""
    from worker.pipeline import colour_gl

    _r, one = _colour(plain, backend="gl")
    monkeypatch.setattr(colour_gl, "_BATCH", 5)
    _r, five = _colour(plain, backend="gl")
    np.testing.assert_array_equal(five["colors"], one["colors"])
    np.testing.assert_array_equal(five["seen"], one["seen"])
    np.testing.assert_array_equal(five["contributors"], one["contributors"])
    np.testing.assert_allclose(five["weights"], one["weights"], atol=1e-6)


def test_edge_test_keeps_the_background_out(plain: Path) -> None:
    """Without the silhouette test, samples next to the silhouette blend in the background."""
    _r, on = _colour(plain, backend="numpy")
    _r, off = _colour(plain, backend="numpy", edge_test=False)
    assert np.percentile(_errors(plain, off["colors"], off["seen"]), 99) > 2 * np.percentile(
        _errors(plain, on["colors"], on["seen"]), 99
    )


def test_contributors_are_frames_that_face_the_vertex(plain: Path) -> None:
    _r, c = _colour(plain, backend="numpy", contributors=3)
    s = _surface(plain)
    top, w = c["contributors"], c["weights"]
    assert top.shape == (len(s["vertices"]), 3)
    seen = c["seen"] > 0
    assert np.all(top[seen, 0] >= 0) and np.all(top[~seen] == -1)
    assert np.all(np.diff(w[seen], axis=1) <= 1e-6) and np.all(w.sum(axis=1) <= 1 + 1e-5)
    _camera, poses = ring_cameras(VIEWS)
    centres = np.array([p.center for p in poses])
    to_cam = centres[top[seen, 0]] - s["vertices"][seen]
    assert np.all(np.einsum("ij,ij->i", s["normals"][seen], to_cam) > 0)


def test_exposure_gains_are_undone(exposed: Path) -> None:
    r_on, on = _colour(exposed, backend="numpy")
    r_off, off = _colour(exposed, backend="numpy", use_exposure=False)
    assert r_on["exposure_gains"] and r_on["views_with_gain"] == VIEWS and not r_off["exposure_gains"]
    err_on = _errors(exposed, on["colors"], on["seen"]).mean()
    assert err_on < 2.0  # only the 8-bit rounding of the darkened frames is lost
    assert _errors(exposed, off["colors"], off["seen"]).mean() > 3 * err_on


def test_colour_without_a_mesh_is_a_stage_error(tmp_path: Path) -> None:
    with pytest.raises(StageError, match="mesh stage"):
        colour.run(tmp_path, tmp_path, ColourConfig(), _noop)


# --------------------------------------------------------------------------------------------
# export


@pytest.fixture(scope="module")
def exported(plain: Path) -> tuple[Path, dict[str, Any]]:
    colour.run(plain, plain, ColourConfig(), _noop)
    return plain, export.run(plain, plain, ExportConfig(coarse_faces=5000), _noop)


def _glb_json(data: bytes) -> tuple[dict[str, Any], bytes]:
    magic, version, length = struct.unpack_from("<III", data)
    assert (magic, version, length) == (0x46546C67, 2, len(data))
    n, kind = struct.unpack_from("<II", data, 12)
    assert kind == 0x4E4F534A
    doc = json.loads(data[20 : 20 + n])
    m, kind = struct.unpack_from("<II", data, 20 + n)
    assert kind == 0x004E4942
    return doc, data[28 + n : 28 + n + m]


def test_ply_reads_back_with_colours(exported: tuple[Path, dict[str, Any]]) -> None:
    root, _report = exported
    s = _surface(root)
    with np.load(root / "colour" / "colour.npz") as z:
        colors = z["colors"]
    m = trimesh.load(str(root / "mesh" / "mesh.ply"), process=False)
    assert isinstance(m, trimesh.Trimesh)
    np.testing.assert_allclose(m.vertices, s["vertices"], atol=1e-6)
    np.testing.assert_array_equal(m.faces, s["faces"])
    assert isinstance(m.visual, trimesh.visual.ColorVisuals) and m.visual.kind == "vertex"
    np.testing.assert_array_equal(np.asarray(m.visual.vertex_colors)[:, :3], colors)
    assert m.is_watertight and m.is_winding_consistent and m.volume > 0  # outward faces


def test_glb_reads_back_with_linear_colours_and_provenance(exported: tuple[Path, dict[str, Any]]) -> None:
    root, _report = exported
    s = _surface(root)
    with np.load(root / "colour" / "colour.npz") as z:
        colors, contributors = z["colors"], z["contributors"]
    data = (root / "mesh" / "mesh.glb").read_bytes()
    doc, blob = _glb_json(data)
    assert doc["asset"]["extras"]["provenance"]["options"]["mesh"] == MESH.model_dump(mode="json")
    prim = doc["meshes"][0]["primitives"][0]
    assert {"POSITION", "NORMAL", "COLOR_0", "_CONTRIBUTORS_0", "_CONTRIB_WEIGHTS_0"} <= set(prim["attributes"])
    acc = doc["accessors"][prim["attributes"]["_CONTRIBUTORS_0"]]
    view = doc["bufferViews"][acc["bufferView"]]
    ids = np.frombuffer(blob, np.float32, acc["count"] * 4, view["byteOffset"]).reshape(-1, 4)
    np.testing.assert_array_equal(ids, contributors)
    scene = trimesh.load(str(root / "mesh" / "mesh.glb"), process=False)
    assert isinstance(scene, trimesh.Scene)
    (m,) = scene.geometry.values()
    np.testing.assert_allclose(m.vertices, s["vertices"], atol=1e-6)
    np.testing.assert_array_equal(m.faces, s["faces"])
    rgba = np.asarray(m.visual.vertex_attributes["color"])  # with a material, trimesh keeps COLOR_0 raw
    assert rgba.dtype == np.uint16 and np.all(rgba[:, 3] == 65535)
    np.testing.assert_array_equal(export.linear_to_srgb(rgba[:, :3] / 65535.0), colors)


def _draco(path: Path) -> tuple[dict[str, Any], Any]:
    import DracoPy

    doc, blob = _glb_json(path.read_bytes())
    prim = doc["meshes"][0]["primitives"][0]
    ext = prim["extensions"]["KHR_draco_mesh_compression"]
    view = doc["bufferViews"][ext["bufferView"]]
    assert doc["extensionsRequired"] == ["KHR_draco_mesh_compression"]
    return doc, DracoPy.decode(blob[view["byteOffset"] : view["byteOffset"] + view["byteLength"]])


def test_draco_glb_decodes_to_the_mesh(exported: tuple[Path, dict[str, Any]]) -> None:
    root, report = exported
    s = _surface(root)
    with np.load(root / "colour" / "colour.npz") as z:
        colors = z["colors"]
    doc, m = _draco(root / "mesh" / "mesh_draco.glb")
    prim = doc["meshes"][0]["primitives"][0]
    assert doc["accessors"][prim["indices"]]["count"] == 3 * len(s["faces"]) == 3 * len(m.faces)
    position = doc["accessors"][prim["attributes"]["POSITION"]]
    assert position["count"] == len(m.points)
    np.testing.assert_allclose(
        [position["min"], position["max"]], [m.points.min(axis=0), m.points.max(axis=0)], atol=1e-6
    )
    # Vertices are reordered but each is within the quantisation step of an original one.
    extent = float(np.max(s["vertices"].max(axis=0) - s["vertices"].min(axis=0)))
    d, nearest = cKDTree(s["vertices"]).query(m.points)
    assert d.max() <= extent / 2**14
    srgb = export.linear_to_srgb(np.asarray(m.colors)[:, :3] / 255.0).astype(int)
    assert np.median(np.abs(srgb - colors[nearest])) <= 1
    size = (root / "mesh" / "mesh_draco.glb").stat().st_size
    assert report["draco_bytes_per_face"] == pytest.approx(size / len(s["faces"]), abs=1e-4)
    assert report["draco_bytes_per_face"] < 3.5  # small meshes pay the header; bench: 400 k faces
    coarse_doc, coarse = _draco(root / "mesh" / "mesh_coarse.glb")
    assert 0.8 * 5000 < len(coarse.faces) <= 5000 and report["coarse_faces"] == len(coarse.faces)
    assert coarse_doc["asset"]["extras"]["provenance"]


def test_viewer_files(exported: tuple[Path, dict[str, Any]]) -> None:
    root, report = exported
    cams = json.loads((root / "viewer" / "cameras.json").read_text())
    camera, poses = ring_cameras(VIEWS)
    assert [f["index"] for f in cams["frames"]] == list(range(VIEWS)) and report["cameras"] == VIEWS
    for f, pose in zip(cams["frames"], poses, strict=True):
        np.testing.assert_allclose(f["centre"], pose.center, atol=1e-6)
        np.testing.assert_allclose(np.array(f["R"]) @ np.array(f["centre"]) + np.array(f["t"]), 0, atol=1e-5)
        assert (f["f"], f["width"], f["height"], f["name"]) == (camera.f, camera.width, camera.height, pose.name)
    pts = json.loads((root / "viewer" / "points.json").read_text())
    assert len(pts["xyz"]) == len(pts["rgb"]) == 50 == report["points"]
    thin = export.sparse_points(Model({}, {}, {k: Point3D(k, np.full(3, k * 0.1)) for k in range(1, 101)}), 10)
    assert len(thin["xyz"]) == 10 and thin["xyz"][0] == [0.1] * 3 and thin["xyz"][-1] == [10.0] * 3


def test_cameras_carry_the_ground_up_only_when_the_box_stood_on_it(tmp_path: Path) -> None:
    assert export.ground_up(tmp_path) is None  # no carve at all
    (tmp_path / "carve").mkdir()
    rotation = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0]])  # z row not unit
    np.savez(tmp_path / "carve" / "volume.npz", box_from_world=rotation, floor_on_ground=np.bool_(False))
    assert export.ground_up(tmp_path) is None  # a box along given axes: no ground
    np.savez(tmp_path / "carve" / "volume.npz", box_from_world=rotation, floor_on_ground=np.bool_(True))
    assert export.ground_up(tmp_path) == [0.0, 1.0, 0.0]
    doc = export.camera_path(Model({}, {}), [], export.ground_up(tmp_path))
    assert doc["up"] == [0.0, 1.0, 0.0] and "up" not in export.camera_path(Model({}, {}), [])


def test_export_refuses_colours_of_another_mesh(tmp_path: Path, exported: tuple[Path, dict[str, Any]]) -> None:
    root, _report = exported
    for rel in ("surface", "calibration", "frames"):
        (tmp_path / rel).symlink_to(root / rel)
    (tmp_path / "colour").mkdir()
    np.savez(tmp_path / "colour" / "colour.npz", colors=np.zeros((3, 3), np.uint8))
    with pytest.raises(StageError, match="re-run the colour stage"):
        export.run(tmp_path, tmp_path / "out", ExportConfig(), _noop)
