"""The photo-consistent refinement of the mesh (worker.pipeline.refine): a textured sphere,
meshed from a volume carved too fat, comes back to its true radius; a textureless one stays put;
the parts (parabolic peak, screened-Laplacian smoothing) on exact inputs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.scenes import Spheres, TexturedSpheres, ring_cameras
from worker.pipeline import mesh, refine, threadpool
from worker.pipeline.configs.mesh import MeshConfig, RefineConfig
from worker.pipeline.mesh import surface_net

RADIUS = 0.8
VOXEL = 0.04


def fat_sphere_mesh(extra_voxels: float) -> tuple[np.ndarray, np.ndarray]:
    """SurfaceNet of a sphere of radius RADIUS + extra_voxels · VOXEL, in world units."""
    n = 56
    lo = np.full(3, -(n - 1) / 2 * VOXEL)
    occ = Spheres(np.zeros((1, 3)), np.array([RADIUS + extra_voxels * VOXEL])).occupancy(lo, VOXEL, (n, n, n))
    net = surface_net(occ.astype(bool))
    return net.vertices * VOXEL + lo, net.faces


def views_of(scene: Spheres, count: int = 16) -> list[refine.RefineView]:
    camera, poses = ring_cameras(count)
    return [refine.RefineView(camera, p, scene.render(camera, p)) for p in poses]


def radius_error_voxels(vertices: np.ndarray) -> np.ndarray:
    return (np.linalg.norm(vertices, axis=1) - RADIUS) / VOXEL


@pytest.fixture(scope="module")
def fat_mesh() -> tuple[np.ndarray, np.ndarray]:
    return fat_sphere_mesh(2.5)


def test_textured_sphere_comes_back_to_its_radius(fat_mesh: tuple[np.ndarray, np.ndarray]) -> None:
    vertices, faces = fat_mesh
    before = radius_error_voxels(vertices)
    assert np.median(before) > 2.0  # the input is fat by 2.5 voxels
    out, report = refine.refine_surface(
        vertices, faces, views_of(TexturedSpheres(np.zeros((1, 3)), np.array([RADIUS]))), RefineConfig(), VOXEL
    )
    after = radius_error_voxels(out)
    seen = np.abs(vertices[:, 2]) < 0.4  # the ring cameras face the sphere's middle band (±30°)
    assert abs(np.median(after[seen])) < 0.2, np.median(after[seen])
    assert np.percentile(np.abs(after[seen]), 90) < 0.6
    assert report["passes"][0]["confident_share"] > 0.5
    assert report["moved_inward_voxels"]["median"] > 1.5
    hist = report["offset_histogram"]
    assert sum(hist["counts"]) == len(vertices) and len(hist["edges_voxels"]) == len(hist["counts"]) + 1
    peak = int(np.argmax(hist["counts"]))  # most vertices moved the 2.5 voxels the sphere was too fat
    assert hist["edges_voxels"][peak] <= 2.5 <= hist["edges_voxels"][peak + 1] + 0.5


def test_textureless_sphere_stays_put(fat_mesh: tuple[np.ndarray, np.ndarray]) -> None:
    class Plain(Spheres):
        def albedo(self, points: np.ndarray) -> np.ndarray:
            return np.full((len(points), 3), 140.0)

    vertices, faces = fat_mesh
    out, report = refine.refine_surface(
        vertices, faces, views_of(Plain(np.zeros((1, 3)), np.array([RADIUS]))), RefineConfig(), VOXEL
    )
    assert report["passes"][0]["confident_share"] == 0.0
    assert np.max(np.linalg.norm(out - vertices, axis=1)) < 0.05 * VOXEL


def test_best_offset_is_the_parabola_peak() -> None:
    offsets = np.arange(-4, 6.01, 0.75)
    peaks = np.array([0.3, -1.1, 2.6])
    score = 0.9 - 0.1 * (offsets[None, :] - peaks[:, None]) ** 2
    partners = np.repeat(np.array([[3], [3], [1]]), len(offsets), axis=1)
    best, confidence = refine.best_offsets(score, partners, offsets, 0.15)
    np.testing.assert_allclose(best, peaks, atol=1e-9)
    assert confidence[0] > 0.5 and confidence[2] == 0.0  # one partner view: no confidence


def test_smoothing_fills_unscored_vertices_and_keeps_agreeing_ones(fat_mesh: tuple[np.ndarray, np.ndarray]) -> None:
    vertices, faces = fat_mesh
    n = len(vertices)
    rng = np.random.default_rng(0)
    weight = np.where(rng.random(n) < 0.3, 1.0, 0.0)
    out = refine.smooth_offsets(np.full(n, 0.1), weight, faces, 1.0)
    np.testing.assert_allclose(out, 0.1, atol=0.015)  # the unscored follow their neighbours
    cap = np.where(vertices[:, 2] > 0.5, 1.0, 0.0)
    out = refine.smooth_offsets(np.full(n, 0.1), cap, faces, 1.0)
    assert np.all(np.abs(out[cap > 0] - 0.1) < 0.02)
    assert np.all(np.abs(out[vertices[:, 2] < -0.5]) < 0.005)  # far from any confident vertex: stays
    spike = np.zeros(n)
    spike[0] = 1.0  # one confident outlier among confident zeros is outvoted
    out = refine.smooth_offsets(spike, np.ones(n), faces, 4.0)
    assert abs(out[0]) < 0.3


def test_sample_matches_bilinear_interpolation() -> None:
    rng = np.random.default_rng(1)
    image = rng.random((40, 50, 3)).astype(np.float32) * 255
    uv = rng.uniform([0, 0], [48.9, 38.9], size=(5000, 2))
    x0, y0 = np.floor(uv).astype(int).T
    fx, fy = (uv[:, 0] - x0)[:, None], (uv[:, 1] - y0)[:, None]
    want = (image[y0, x0] * (1 - fx) + image[y0, x0 + 1] * fx) * (1 - fy) + (
        image[y0 + 1, x0] * (1 - fx) + image[y0 + 1, x0 + 1] * fx
    ) * fy
    np.testing.assert_allclose(refine.sample(image, uv), want, atol=0.1)


@pytest.mark.parametrize("hull", [False, True])
def test_mesh_stage_refines_unless_the_volume_is_a_visual_hull(tmp_path: Path, hull: bool) -> None:
    from tests.test_colour_export import _workspace

    root = _workspace(tmp_path, None)  # frames and cameras of two spheres, their exact volume
    with np.load(root / "carve" / "volume.npz") as z:
        arrays = {k: z[k] for k in z.files}
    np.savez(root / "carve" / "volume.npz", **arrays, silhouette_carved=np.bool_(hull))
    report = mesh.run(root, root, MeshConfig(), lambda f, m: None)
    if hull:
        assert "silhouette" in report["refine"]["skipped"]
        forced = mesh.run(root, root, MeshConfig(refine=RefineConfig(enabled="on")), lambda f, m: None)
        assert forced["refine"]["views"] == 12
    else:
        assert report["refine"]["views"] == 12 and len(report["refine"]["passes"]) == 1
    off = mesh.run(root, root, MeshConfig(refine=RefineConfig(enabled="off")), lambda f, m: None)
    assert off["refine"] == {"skipped": "off"}


def test_mesh_stage_without_cameras_skips_the_refinement(tmp_path: Path) -> None:
    (tmp_path / "carve").mkdir()
    n = 24
    occ = Spheres(np.zeros((1, 3)), np.array([0.3])).occupancy(np.full(3, -0.46), VOXEL, (n, n, n))
    np.savez(tmp_path / "carve" / "volume.npz", occupancy=occ, world_from_voxel=np.diag([VOXEL] * 3 + [1.0]))
    report = mesh.run(tmp_path, tmp_path, MeshConfig(), lambda f, m: None)
    assert "no calibration" in report["refine"]["skipped"]


def test_a_view_that_sees_nothing_is_harmless(fat_mesh: tuple[np.ndarray, np.ndarray]) -> None:
    vertices, faces = fat_mesh
    scene = TexturedSpheres(np.zeros((1, 3)), np.array([RADIUS]))
    views = views_of(scene, 8)
    away = views[0].pose
    flip = np.diag([-1.0, 1.0, -1.0])  # turned 180° about its y axis: the sphere is behind it
    turned = type(away)(99, "away.png", away.camera_id, flip @ away.R, flip @ away.t)
    views.append(refine.RefineView(views[0].camera, turned, scene.render(views[0].camera, turned)))
    cos, masks, _backend = refine.view_cosines(
        vertices, faces, mesh.vertex_normals(vertices, faces), views, RefineConfig(), VOXEL
    )
    assert not cos[:, -1].any() and not masks[-1].any()
    assert cos[:, :-1].any()


def test_gl_and_numpy_depth_maps_refine_alike(fat_mesh: tuple[np.ndarray, np.ndarray]) -> None:
    vertices, faces = fat_mesh
    views = views_of(TexturedSpheres(np.zeros((1, 3)), np.array([RADIUS])), 8)
    out = {}
    for backend in ("gl", "numpy"):
        out[backend], report = refine.refine_surface(vertices, faces, views, RefineConfig(backend=backend), VOXEL)
        assert report["passes"][0]["backend"] == backend
    moved = np.linalg.norm(out["gl"] - vertices, axis=1)
    assert np.median(moved) > 1.5 * VOXEL
    assert np.percentile(np.linalg.norm(out["gl"] - out["numpy"], axis=1), 99) < 0.05 * VOXEL


def test_white_balance_between_views_does_not_matter(fat_mesh: tuple[np.ndarray, np.ndarray]) -> None:
    vertices, faces = fat_mesh
    views = views_of(TexturedSpheres(np.zeros((1, 3)), np.array([RADIUS])))
    for k, view in enumerate(views[1::2]):  # every other view: its own gain and offset per channel
        img = view.image.astype(np.float64)
        img *= np.array([0.6, 1.0, 0.8]) + 0.05 * k
        img += np.array([0.0, 10.0, 20.0])
        view.image[:] = np.clip(np.round(img), 0, 255).astype(np.uint8)
    out, report = refine.refine_surface(vertices, faces, views, RefineConfig(), VOXEL)
    band = np.abs(vertices[:, 2]) < 0.4
    assert abs(np.median(radius_error_voxels(out)[band])) < 0.2
    assert report["passes"][0]["confident_share"] > 0.5


def test_an_open_rim_stays_and_fewer_than_two_views_change_nothing(fat_mesh: tuple[np.ndarray, np.ndarray]) -> None:
    vertices, faces = fat_mesh
    keep = np.all(vertices[faces][:, :, 2] > -0.3, axis=1)  # the sphere cut open below
    cut = faces[keep]
    rim = refine.boundary_vertices(cut, len(vertices))
    assert rim.any() and np.all(vertices[rim, 2] < -0.2)
    out, _report = refine.refine_surface(
        vertices, cut, views_of(TexturedSpheres(np.zeros((1, 3)), np.array([RADIUS]))), RefineConfig(), VOXEL
    )
    assert np.max(np.linalg.norm(out[rim] - vertices[rim], axis=1)) < 0.05 * VOXEL
    assert np.median(np.linalg.norm(out - vertices, axis=1)) > 1.5 * VOXEL  # the rest did move
    one = views_of(TexturedSpheres(np.zeros((1, 3)), np.array([RADIUS])), 1)
    same, report = refine.refine_surface(vertices, faces, one, RefineConfig(), VOXEL)
    assert np.array_equal(same, vertices) and "skipped" in report


def test_chunks_on_worker_threads_refine_as_one_thread(
    fat_mesh: tuple[np.ndarray, np.ndarray], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The patch scores of many chunks on worker threads give the vertices of one chunk on one thread."""
    vertices, faces = fat_mesh
    views = views_of(TexturedSpheres(np.zeros((1, 3)), np.array([RADIUS])), 8)
    out = []
    for threads, chunk in ((1, 1_000_000), (3, 97)):
        monkeypatch.setattr(threadpool, "THREADS", threads)
        monkeypatch.setattr(refine, "_CHUNK", chunk)
        out.append(refine.refine_surface(vertices, faces, views, RefineConfig(), VOXEL)[0])
    assert np.abs(out[0] - vertices).max() > VOXEL  # it did move them
    np.testing.assert_array_equal(out[0], out[1])
