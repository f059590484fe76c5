"""The mesh stage (constrained elastic SurfaceNets, Gibson 1998) on analytic volumes: spheres
whose true surface is known, critical voxel configurations, decimation to a face budget."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from worker.pipeline import mesh
from worker.pipeline.configs.mesh import MeshConfig
from worker.pipeline.mesh import cluster_decimate, open_volume, surface_net, topology, vertex_normals
from worker.pipeline.runner import StageError

CENTRE = np.array([23.5, 23.2, 22.9])
RADIUS = 18.3


def _sphere(n: int = 48, centre: np.ndarray = CENTRE, radius: float = RADIUS) -> np.ndarray:
    g = np.indices((n, n, n)).astype(np.float64)
    return np.asarray(((g - centre[:, None, None, None]) ** 2).sum(axis=0) <= radius**2)


def _noop(fraction: float, message: str) -> None:
    pass


def _signed_volume(v: np.ndarray, f: np.ndarray) -> float:
    p = v[f]
    return float(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0)


def test_sphere_net_is_close_closed_and_outward() -> None:
    net = surface_net(_sphere())
    r = np.linalg.norm(net.vertices - CENTRE, axis=1)
    assert np.abs(r - RADIUS).max() < 0.6  # voxels; the blocky net (0 iterations) is off by 0.85
    assert abs(np.mean(r - RADIUS)) < 0.05
    topo = topology(net.faces, len(net.vertices))
    assert topo["closed_manifold"] and topo["euler"] == 2
    normals = vertex_normals(net.vertices, net.faces)
    assert np.all(np.einsum("ij,ij->i", normals, net.vertices - CENTRE) > 0)
    assert _signed_volume(net.vertices, net.faces) == pytest.approx(4 / 3 * np.pi * RADIUS**3, rel=0.01)
    # each node stays inside its surface cube
    assert np.all(net.vertices >= net.cube_min - 1e-9) and np.all(net.vertices <= net.cube_min + 1 + 1e-9)


def test_relaxation_smooths_and_taubin_step_stops_shrinking() -> None:
    occ = _sphere()
    rms = {}
    for iterations in (0, 10):
        d = np.linalg.norm(surface_net(occ, iterations=iterations).vertices - CENTRE, axis=1) - RADIUS
        rms[iterations] = np.sqrt(np.mean(d**2))
    assert rms[10] < 0.5 * rms[0]
    plain = np.linalg.norm(surface_net(occ, iterations=30, shrink_free=False).vertices - CENTRE, axis=1) - RADIUS
    taubin = np.linalg.norm(surface_net(occ, iterations=30, shrink_free=True).vertices - CENTRE, axis=1) - RADIUS
    assert plain.mean() < -0.1 and abs(taubin.mean()) < 0.05


def test_critical_configurations_are_repaired_into_a_manifold() -> None:
    occ = np.zeros((8, 8, 8), bool)
    occ[2, 2, 2] = occ[3, 3, 2] = True  # two voxels sharing an edge only
    occ[2, 2, 5] = occ[3, 3, 6] = True  # two voxels sharing a corner only
    raw = surface_net(occ, repair=False)
    assert topology(raw.faces, len(raw.vertices))["nonmanifold_edges"] > 0
    fixed = surface_net(occ)
    assert fixed.added_voxels > 0 and topology(fixed.faces, len(fixed.vertices))["closed_manifold"]


def test_solid_touching_the_border_is_closed() -> None:
    occ = np.zeros((10, 10, 10), bool)
    occ[:, 3:7, 3:7] = True  # a bar through the whole grid along x
    net = surface_net(occ)
    assert topology(net.faces, len(net.vertices))["closed_manifold"]
    assert net.vertices[:, 0].min() < 0 and net.vertices[:, 0].max() > 9  # capped beyond the ends


def test_vertex_clustering_meets_the_budget_and_keeps_the_shape() -> None:
    net = surface_net(_sphere())
    v, f, rep = cluster_decimate(net.vertices, net.faces, 2000)
    assert 0.8 * 2000 < len(f) <= 2000
    assert np.abs(np.linalg.norm(v - CENTRE, axis=1) - RADIUS).max() < 1.0
    assert rep.shape == (len(net.vertices),) and rep.max() == len(v) - 1
    assert _signed_volume(v, f) == pytest.approx(4 / 3 * np.pi * RADIUS**3, rel=0.03)


def _write_volume(root: Path, occ: np.ndarray, world: np.ndarray) -> None:
    (root / "carve").mkdir(parents=True, exist_ok=True)
    np.savez(root / "carve" / "volume.npz", occupancy=occ.astype(np.uint8), world_from_voxel=world)


def test_stage_maps_to_world_drops_specks_and_decimates(tmp_path: Path) -> None:
    occ = _sphere()
    occ[2:4, 2:4, 2:4] = True  # a speck far from the sphere
    voxel, origin = 0.01, np.array([1.0, -2.0, 0.5])
    world = np.diag([voxel, voxel, voxel, 1.0])
    world[:3, 3] = origin
    _write_volume(tmp_path, occ, world)
    report = mesh.run(tmp_path, tmp_path, MeshConfig(max_faces=3000, opening=0), _noop)
    with np.load(tmp_path / "surface" / "surface.npz") as z:
        v, f, n = z["vertices"], z["faces"], z["normals"]
        assert float(z["voxel_size"]) == pytest.approx(report["voxel_size"])
    assert report["dropped_components"] == 1 and report["dropped_voxels"] == 8
    assert 0.8 * 3000 < len(f) == report["faces"] <= 3000 < report["faces_full_resolution"]
    assert report["topology"]["closed_manifold"]  # resampling the volume keeps the manifold
    coarse = report["voxel_size"]
    assert coarse == pytest.approx(voxel * np.mean(report["resampled_by"]), rel=1e-3) and coarse > 1.5 * voxel
    centre = origin + voxel * CENTRE
    assert np.abs(np.linalg.norm(v - centre, axis=1) - voxel * RADIUS).max() < coarse
    assert np.all(np.einsum("ij,ij->i", n, v - centre) > 0)
    assert f.dtype == np.int32 and n.dtype == np.float32


def test_mirroring_transform_keeps_faces_outward(tmp_path: Path) -> None:
    world = np.diag([-1.0, 1.0, 1.0, 1.0])
    _write_volume(tmp_path, _sphere(), world)
    mesh.run(tmp_path, tmp_path, MeshConfig(), _noop)
    with np.load(tmp_path / "surface" / "surface.npz") as z:
        assert _signed_volume(z["vertices"], z["faces"]) > 0


def test_empty_or_missing_volume_is_a_stage_error(tmp_path: Path) -> None:
    with pytest.raises(StageError, match="carve stage"):
        mesh.run(tmp_path, tmp_path, MeshConfig(), _noop)
    _write_volume(tmp_path, np.zeros((4, 4, 4), bool), np.eye(4))
    with pytest.raises(StageError, match="empty"):
        mesh.run(tmp_path, tmp_path, MeshConfig(), _noop)


def test_open_floor_drops_only_the_cap_on_the_floor() -> None:
    occ = np.zeros((12, 12, 12), bool)
    occ[3:9, 3:9, 0:8] = True  # a block standing on the grid's floor
    net = surface_net(occ)
    opened, dropped = mesh.open_floor(net)
    assert dropped > 0 and len(opened.faces) == len(net.faces) - dropped
    topo = topology(opened.faces, len(opened.vertices))
    assert topo["boundary_edges"] > 0 and topo["nonmanifold_edges"] == 0
    assert np.array_equal(np.unique(opened.faces), np.arange(len(opened.vertices)))  # every vertex used
    under = opened.cube_min[:, 2] <= -1.0
    assert not np.all(under[opened.faces], axis=1).any()  # no face left on the floor …
    assert opened.vertices[:, 2].max() > 7 and under.any()  # … the top and the sides down to it stay
    floating = np.zeros((12, 12, 12), bool)
    floating[3:9, 3:9, 2:8] = True  # not on the floor: nothing to open
    assert mesh.open_floor(surface_net(floating))[1] == 0


def test_opening_removes_what_is_too_thin_and_keeps_the_rest() -> None:
    occ = _sphere()
    occ[23, 23, 42:48] = True  # a spike one voxel wide out of the top of the sphere
    occ[2:11, 2:11, 2:11] = True  # a block of 9³: the radius-2 octahedron fits in it
    occ[40:47, 2:5, 2:5] = True  # a bar 3 voxels thick: it does not
    opened, removed = open_volume(occ, 2)
    assert not opened[23, 23, 43:48].any() and not opened[40:47, 2:5, 2:5].any()
    assert opened[4:9, 4:9, 2:11].all() and opened[2:11, 4:9, 4:9].all()  # but near the edges
    assert not opened[2, 2, 2:11].any()  # a right-angled edge is rounded off
    assert not (opened & ~occ).any()  # an opening never adds
    assert removed == int(occ.sum() - opened.sum())
    sphere = _sphere()
    assert (sphere & ~opened).sum() < 0.01 * sphere.sum()  # the sphere keeps its shape
    again, removed_again = open_volume(opened, 2)
    assert np.array_equal(again, opened) and removed_again == 0  # idempotent
    same, none = open_volume(occ, 0)
    assert same is occ and none == 0


def test_opening_does_not_eat_a_solid_from_where_the_box_cuts_it() -> None:
    occ = np.zeros((20, 20, 20), bool)
    occ[:, :, :3] = True  # a floor 3 voxels thick, cut by the box's sides and bottom
    occ[8:12, 8:12, 3:15] = True  # a post 4 voxels wide on it
    opened, _ = open_volume(occ, 2)
    assert opened[:, :, :3].all()  # the edge padding continues it beyond the box
    assert not opened[8:12, 8:12, 6:15].any()  # the post is too thin for radius 2
    thin = np.zeros((9, 9, 9), bool)
    thin[4, 4, 2:7] = True
    kept, none = open_volume(thin, 1)
    assert kept is thin and none is None  # all of it too thin: kept rather than emptied, and said


def test_opening_auto_depends_on_how_the_volume_was_carved(tmp_path: Path) -> None:
    assert MeshConfig().opening_radius(silhouette_carved=False) == 2
    assert MeshConfig().opening_radius(silhouette_carved=True) == 0
    assert MeshConfig(opening=1).opening_radius(silhouette_carved=True) == 1
    for bad in (9, -1, True, "2"):
        with pytest.raises(ValueError, match="opening"):
            MeshConfig(opening=bad)
    occ = _sphere()
    occ[23, 23, 42:48] = True
    _write_volume(tmp_path, occ, np.eye(4))
    report = mesh.run(tmp_path, tmp_path, MeshConfig(), _noop)
    assert report["opening"]["radius"] == 2
    assert report["opening"]["voxels_removed"] >= 6 and report["dropped_components"] == 0
    np.savez(
        tmp_path / "carve" / "volume.npz",
        occupancy=occ.astype(np.uint8),
        world_from_voxel=np.eye(4),
        silhouette_carved=True,
    )
    report = mesh.run(tmp_path, tmp_path, MeshConfig(refine={"enabled": "off"}), _noop)
    assert report["opening"] == {"radius": 0, "voxels_removed": 0}


def test_the_report_says_when_the_opening_was_skipped(tmp_path: Path) -> None:
    occ = np.zeros((12, 12, 12), bool)
    occ[3:9, 5:8, 5:8] = True  # a bar 3 voxels thick: radius 2 would remove all of it
    _write_volume(tmp_path, occ, np.eye(4))
    report = mesh.run(tmp_path, tmp_path, MeshConfig(refine={"enabled": "off"}), _noop)
    assert report["opening"]["voxels_removed"] is None and "every voxel" in report["opening"]["skipped"]
    assert report["solid_voxels"] == occ.sum() and report["faces"] > 0
