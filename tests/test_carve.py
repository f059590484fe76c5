"""The carve stage: GPU kernels (OpenGL compute on llvmpipe over EGL) against their NumPy
reference, the group-count limit, carving a rendered sphere with exact cameras against the true
shape, exposure gains, the silhouette pre-carve, bad input, and (with the data sets) dinoSparseRing
against its object masks."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from tests.fixtures import write_images
from worker.pipeline import carve
from worker.pipeline.carving import shaders
from worker.pipeline.carving.gl import CMD_A, LENGTH_A, MAX_GROUPS, GLCarver
from worker.pipeline.carving.kernels_numpy import NumpyCarver, neighbour_bits, project, slice_voxels, voxel_centres
from worker.pipeline.carving.sweep import KernelParams, SliceCounts, run_sweeps, slice_plane
from worker.pipeline.carving.views import CarveView, camera_table
from worker.pipeline.carving.volume import Grid, grid_for_box
from worker.pipeline.colmap_io import CameraModel, ImagePose, Model, write_text
from worker.pipeline.configs.carve import CarveConfig
from worker.pipeline.inputs import import_source
from worker.pipeline.runner import StageError, run_stage
from worker.pipeline.stage_io import read_calibration, read_frames
from worker.pipeline.workspace import Workspace

RADIUS = 0.5
"""Radius of the test sphere (centred on the origin)."""

BOX = ((-0.8, -0.8, -0.8), (0.8, 0.8, 0.8))

FEW_VIEWS_FRACTION = 0.5
"""``free_fraction`` for the sphere's 12 views: a voxel is seen by about 5 of them, and the default
0.6 would ask 3 of its 4 partners to agree (the tests' voxels are coarse: 5 cm against 12 cm
paint cells)."""


# --------------------------------------------------------------------------------------------
# a ray-traced scene with exact cameras: a sphere painted with random colour cells in front of a
# backdrop of random colour cells (by ray direction), so that a voxel off the sphere sees a
# different colour from every view


def look_at(centre: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """cam_from_world ``R`` (3, 3), ``t`` (3,) of a camera at ``centre`` looking at the origin."""
    z = -centre / np.linalg.norm(centre)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return R, -R @ centre


def sphere_scene(
    n: int,
    size: tuple[int, int] = (200, 150),
    focal: float = 260.0,
    seed: int = 0,
    levels: tuple[int, int] = (0, 256),
    backdrop: tuple[int, int] | None = None,
) -> tuple[list[NDArray[np.uint8]], list[CarveView], list[NDArray[np.bool_]]]:
    """``n`` BGR frames (H, W, 3) uint8 on a ring of cameras at alternating heights, their views
    and the sphere's true masks (H, W) bool; the cells' colours are drawn from ``levels``
    (low, high) in every channel, the backdrop's from ``backdrop`` (``None``: ``levels``)."""
    rng = np.random.default_rng(seed)
    palette = rng.integers(*levels, (97, 3)).astype(np.uint8)
    back = palette if backdrop is None else rng.integers(*backdrop, (97, 3)).astype(np.uint8)
    w, h = size
    cx, cy = (w - 1) / 2, (h - 1) / 2
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays_cam = np.stack([(uu - cx) / focal, (vv - cy) / focal, np.ones_like(uu)], -1).reshape(-1, 3)
    images, views, masks = [], [], []
    for k in range(n):
        a = 2 * np.pi * k / n
        C = np.array([3 * np.cos(a), 3 * np.sin(a), 0.9 if k % 2 else -0.6])
        R, t = look_at(C)
        d = rays_cam @ R
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        b = d @ C
        disc = b * b - (C @ C - RADIUS**2)
        hit = disc > 0
        P = C + (-b - np.sqrt(np.maximum(disc, 0)))[:, None] * d
        cell = np.floor(P / 0.12).astype(np.int64)
        key = (cell[:, 0] * 73856093 ^ cell[:, 1] * 19349663 ^ cell[:, 2] * 83492791) % 97
        az = np.floor((np.arctan2(d[:, 1], d[:, 0]) + np.pi) / np.deg2rad(6)).astype(np.int64)
        el = np.floor((np.arcsin(np.clip(d[:, 2], -1, 1)) + np.pi / 2) / np.deg2rad(6)).astype(np.int64)
        image = np.where(hit[:, None], palette[key], back[(az * 31 + el * 7 + 5) % 97]).reshape(h, w, 3)
        images.append(np.ascontiguousarray(image))
        masks.append(hit.reshape(h, w))
        views.append(CarveView(k, f"v{k:02d}.png", R, t, np.array([focal, cx, cy, 0.0, 0.0]), w, h, np.ones(3)))
    return images, views, masks


def true_sphere(grid: Grid) -> NDArray[np.bool_]:
    """(X, Y, Z) bool: voxel centres inside the sphere."""
    centres = grid.centres(np.argwhere(np.ones(grid.dims, dtype=bool))).reshape(*grid.dims, 3)
    return np.asarray(np.linalg.norm(centres, axis=-1) < RADIUS, dtype=bool)


def iou3(a: NDArray[np.bool_], b: NDArray[np.bool_]) -> float:
    return float((a & b).sum() / (a | b).sum())


def sphere_workspace(root: Path, images: list[NDArray[np.uint8]], views: list[CarveView], gains: bool = False) -> None:
    """A workspace with ``frames/`` from the real ingest stage over the images and ``calibration/``
    holding the exact cameras; with ``gains``, ``exposure/gains.json`` of the views' gains."""
    ws = Workspace(root)
    import_source(write_images(root.parent / f"{root.name}-images", images, [v.name for v in views]), ws.input_dir)
    run_stage(root, "ingest")
    cam = CameraModel(1, views[0].width, views[0].height, views[0].params)
    poses = {i + 1: ImagePose(i + 1, v.name, 1, v.R, v.t) for i, v in enumerate(views)}
    write_text(Model(cameras={1: cam}, images=poses), root / "calibration")
    if gains:
        frames = [{"index": v.index, "name": v.name, "gain": v.gain.tolist()} for v in views]
        (root / "exposure").mkdir()
        (root / "exposure" / "gains.json").write_text(json.dumps({"reference": 0, "frames": frames}))


def gained(views: list[CarveView], gain: NDArray[np.float64]) -> list[CarveView]:
    """The views with ``gain`` as the known exposure gain of every other pair of frames (i mod 4 < 2)."""
    return [
        CarveView(v.index, v.name, v.R, v.t, v.params, v.width, v.height, gain if i % 4 < 2 else v.gain)
        for i, v in enumerate(views)
    ]


def sphere_config(**overrides: Any) -> CarveConfig:
    """The stage's options for the sphere scenes: the box, 32³, 12 views, no pre-carve, and the
    free fraction for few views; ``overrides`` on top."""
    return CarveConfig.model_validate(
        {
            "box_min": BOX[0],
            "box_max": BOX[1],
            "resolution": 32,
            "views": 12,
            "silhouette": "off",
            "free_fraction": FEW_VIEWS_FRACTION,
            **overrides,
        }
    )


def run_carve(root: Path, cfg: CarveConfig) -> tuple[dict[str, Any], dict[str, NDArray[Any]]]:
    report = carve.run(root, root / ".staging", cfg, lambda f, m: None)
    with np.load(root / ".staging" / "carve" / "volume.npz") as z:
        return report, {k: z[k] for k in z.files}


@pytest.fixture(scope="module")
def scene() -> tuple[list[NDArray[np.uint8]], list[CarveView], list[NDArray[np.bool_]]]:
    return sphere_scene(12)


# --------------------------------------------------------------------------------------------
# GL kernels = NumPy reference


@pytest.mark.parametrize(("saturation", "knee"), [(256, 0.0), (200, 0.0), (200, 255.0)])
def test_gl_kernels_match_the_numpy_reference(saturation: int, knee: float) -> None:
    """Without and with clipped channels (the sphere's paint: 200 clips about a third of them),
    with a fixed mean-colour threshold and with one that follows the brightness (``knee``)."""
    images, views, _ = sphere_scene(6, size=(100, 75), focal=130.0)  # small: the reference is slow
    grid = grid_for_box((-0.8, -0.7, -0.6), (0.8, 0.7, 0.6), 14)  # not cubic: axes kept apart
    params = KernelParams(  # the mean-colour test takes part
        colour_threshold=60.0, colour_knee=knee, colour_floor=4.0, saturation_level=saturation
    )
    gl = GLCarver(grid, views, images, params)
    ref = NumpyCarver(grid, views, images, params)
    try:
        # projection of every voxel centre in every view
        ijk = np.argwhere(np.ones(grid.dims, dtype=bool)).astype(np.int64)
        X = voxel_centres(grid, ijk)
        got = gl.project_grid()
        for v, cam in enumerate(camera_table(views)):
            u, w, z, ok = project(cam, X, params.float32(grid)["near"])
            np.testing.assert_array_equal(got[:, v, 3] > 0, ok)
            np.testing.assert_array_equal(got[ok, v, :3], np.stack([u, w, z], 1)[ok])
        # depth (shadow) maps of the full box
        gl.render_start_depth()
        ref.render_start_depth()
        assert np.isfinite(ref.d_start).any()
        np.testing.assert_array_equal(gl.depth_maps("start"), ref.d_start)
        # footprint histograms of one slice, each view against its sweep depth map
        axis, k = 2, 0
        gl.set_depth_maps(ref.d_start, ref.d_inc)  # D_inc: nothing swept yet (+inf)
        hist = gl.slice_histograms(axis, k, 1)
        nh = 3 * params.bins
        sl = np.argwhere(np.ones(grid.dims, dtype=bool))
        sl = sl[sl[:, axis] == k].astype(np.int64)
        live = ref.surface_voxels(sl)
        assert len(live) == len(sl)  # a face of the box: all on the surface
        plane, seen, clipped = slice_plane(grid, axis, k), 0, 0
        for v in range(len(views)):
            depth = ref.d_inc[v] if ref.swept_side(v, axis, 1, plane) else ref.d_start[v]
            h, mean, cnt, clip = ref.view_histograms(v, voxel_centres(grid, sl), neighbour_bits(ref.occ, sl), depth)
            seen += int((cnt > 0).sum())
            clipped += int((clip > 0).sum())
            np.testing.assert_array_equal(hist[:, v, -1], cnt.astype(np.float32))
            np.testing.assert_allclose(hist[:, v, :nh], h, atol=2e-6)
            np.testing.assert_array_equal(hist[:, v, nh : nh + 3], mean)
            np.testing.assert_array_equal(hist[:, v, nh + 3], clip.astype(np.float32))
        assert seen > 0.2 * len(sl)
        assert (clipped > 0.2 * seen) if saturation <= 255 else clipped == 0
        # whole sweeps to convergence along x: the same voxels carved in every slice of every sweep
        log_gl, log_ref = run_sweeps(gl, 0, 30, True), run_sweeps(ref, 0, 30, True)
        assert log_gl.converged and log_ref.converged
        assert log_gl.report()["carved_per_sweep"] == log_ref.report()["carved_per_sweep"]
        assert log_gl.report()["tested_per_sweep"] == log_ref.report()["tested_per_sweep"]
        assert sum(log_ref.report()["carved_per_sweep"]) > 0.3 * grid.count
        np.testing.assert_array_equal(gl.occupancy(), ref.occupancy())
    finally:
        gl.release()
    if knee > 0:  # the brightness-scaled threshold took part: a fixed one carves otherwise
        fixed = GLCarver(grid, views, images, replace(params, colour_knee=0.0))
        try:
            run_sweeps(fixed, 0, 30, True)
            assert (fixed.occupancy() != ref.occupancy()).sum() > 0.01 * grid.count
        finally:
            fixed.release()


def test_silhouette_precarve_matches_the_reference(scene: tuple[list, list, list]) -> None:
    images, views, masks = scene
    grid = grid_for_box(*BOX, 29)  # not a multiple of the 8-voxel blocks
    gl = GLCarver(grid, views, images, KernelParams())
    ref = NumpyCarver(grid, views, images, KernelParams())
    try:
        m = np.stack([cv2.dilate(mk.astype(np.uint8), np.ones((3, 3), np.uint8)) for mk in masks]).astype(np.uint8)
        carved = gl.silhouette_carve(views, m)
        assert carved == ref.silhouette_carve(views, m)
        np.testing.assert_array_equal(gl.occupancy(), ref.occupancy())
        # the visual hull of exact masks holds the sphere and is close to it
        occ, truth = gl.occupancy().astype(bool), true_sphere(grid)
        assert not (truth & ~occ).any()
        assert iou3(occ, truth) > 0.8
    finally:
        gl.release()


def test_splats_with_and_without_the_read_before_the_atomic(scene: tuple[list, list, list]) -> None:
    """The two splat variants (bare ``atomicMin``, as on llvmpipe; read first and skip the atomic
    when it would not lower the pixel, as on a GPU) give the reference's depth maps."""
    images, views, _ = scene
    grid = grid_for_box(*BOX, 21)
    occ = true_sphere(grid).astype(np.uint8)
    ref = NumpyCarver(grid, views, images, KernelParams(), occupancy=occ)
    ref.render_start_depth()
    assert np.isfinite(ref.d_start).mean() > 0.05
    for atomic_only in (True, False):
        gl = GLCarver(grid, views, images, KernelParams(), occupancy=occ, atomic_only=atomic_only)
        try:
            assert gl.atomic_only is atomic_only
            gl.render_start_depth()
            np.testing.assert_array_equal(gl.depth_maps("start"), ref.d_start)
        finally:
            gl.release()


def test_dispatch_beyond_the_work_group_limit(scene: tuple[list, list, list]) -> None:
    """A grid of more than 65,535 × 64 voxels: the splat kernel, dispatched in chunks, reaches
    the last voxels (a single oversize dispatch writes nothing on llvmpipe)."""
    images, views, _ = scene
    grid = grid_for_box(*BOX, 170)
    assert grid.count > MAX_GROUPS * shaders.LOCAL_SIZE
    occ = np.zeros(grid.dims, dtype=np.uint8)
    occ[-3:, -4:, -5:] = 1  # only the last voxels in memory order are solid
    corner = grid.centres([[grid.dims[0] - 2, grid.dims[1] - 3, grid.dims[2] - 3]])
    seeing = [
        v for v in views if 0 <= v.project(corner)[0][0, 0] < v.width and 0 <= v.project(corner)[0][0, 1] < v.height
    ]
    assert len(seeing) >= 2
    gl = GLCarver(grid, seeing, images[: len(seeing)], KernelParams(), occupancy=occ)
    ref = NumpyCarver(grid, seeing, images[: len(seeing)], KernelParams(), occupancy=occ)
    try:
        gl.render_start_depth()
        ref.render_start_depth()
        depth = gl.depth_maps("start")
        assert np.isfinite(depth).all(axis=(1, 2)).sum() == 0
        assert np.isfinite(depth).any(axis=(1, 2)).all()  # every view sees the last block
        np.testing.assert_array_equal(depth, ref.d_start)
    finally:
        gl.release()


def test_compact_by_runs_along_z_lists_the_slice_surface(scene: tuple[list, list, list]) -> None:
    """The run-wise compact (slices across x and y: runs of 32 voxels along z, which straddle
    occupancy words when Z is no multiple of 32) and the voxel-wise one (across z) list exactly
    the solid surface voxels of each slice of a random volume, each marked in the listed bits."""
    images, views, _ = scene
    grid = Grid(np.zeros(3), 0.1, (7, 6, 75))  # Z: two full runs and a short one per row
    occ = (np.random.default_rng(3).random(grid.dims) < 0.8).astype(np.uint8)
    occ[2:5, 2:4, 10:60] = 1  # an interior
    gl = GLCarver(grid, views[:2], images[:2], KernelParams(), occupancy=occ)
    ref = NumpyCarver(grid, views[:2], images[:2], KernelParams(), occupancy=occ)
    try:
        for axis in range(3):
            for k in range(grid.dims[axis]):
                gl.listed.clear()
                gl._reset_work()
                gl._bind()
                gl._compact(axis, k)
                work = np.frombuffer(gl.work.read(), dtype=np.uint32)
                listed = np.flatnonzero(gl.unpack_listed())
                got = np.sort(work[12 : 12 + work[LENGTH_A // 4]])
                want = np.sort(np.ravel_multi_index(ref.surface_voxels(slice_voxels(ref.occ, axis, k)).T, grid.dims))
                np.testing.assert_array_equal(got, want)
                np.testing.assert_array_equal(listed, want)
                assert work[CMD_A // 4] == -(-len(want) // shaders.LOCAL_SIZE)  # the dispatch command
        assert 0 < int(ref.surface_voxels(np.argwhere(ref.occ)).shape[0]) < occ.sum()
    finally:
        gl.release()


@pytest.mark.parametrize(("axis", "passes"), [(0, 1), (2, 1), (0, 50)])
def test_skipping_unchanged_voxels_carves_the_same_volume(axis: int, passes: int) -> None:
    """Sweeps to convergence with the colour test run only where a voxel's visibility signature
    changed: the GPU and the reference store the same signatures and carve, slice by slice, what
    testing every surface voxel carves; every sweep after the first passes some over, the last
    (which carves nothing) most. With several passes over a slice, the same again, and the
    voxels exposed in a slice are tested in the same sweep: fewer sweeps, as close to the sphere."""
    images, views, _ = sphere_scene(6, size=(100, 75), focal=130.0)
    grid = grid_for_box((-0.8, -0.7, -0.6), (0.8, 0.7, 0.6), 14)
    params = KernelParams(colour_threshold=60.0, slice_passes=passes)
    every = GLCarver(grid, views, images, replace(params, skip_unchanged=False))
    gl = GLCarver(grid, views, images, params)
    ref = NumpyCarver(grid, views, images, params)
    try:
        logs = [run_sweeps(b, axis, 30, True).report() for b in (every, gl, ref)]
        assert all(log["converged"] for log in logs)
        assert logs[0]["carved_per_sweep"] == logs[1]["carved_per_sweep"] == logs[2]["carved_per_sweep"]
        assert logs[0]["evaluated_per_sweep"] == logs[0]["tested_per_sweep"]
        assert logs[1]["evaluated_per_sweep"] == logs[2]["evaluated_per_sweep"]
        assert logs[1]["most_slice_passes_per_sweep"] == logs[2]["most_slice_passes_per_sweep"]
        np.testing.assert_array_equal(every.occupancy(), gl.occupancy())
        np.testing.assert_array_equal(gl.occupancy(), ref.occupancy())
        sig, tested = gl.signatures()
        np.testing.assert_array_equal(sig, ref.sig)
        np.testing.assert_array_equal(tested.astype(bool), ref.tested)
        assert ref.tested.sum() >= sum(logs[1]["carved_per_sweep"][1:])  # more than the first sweep's
        assert not every.signatures()[1].any()  # nothing stored without the skip
        tested, evaluated = logs[1]["tested_per_sweep"], logs[1]["evaluated_per_sweep"]
        assert evaluated[0] == tested[0]  # nothing known yet
        assert all(e < t for e, t in zip(evaluated[1:], tested[1:], strict=True)), (tested, evaluated)
        assert evaluated[-1] < 0.5 * tested[-1], (tested, evaluated)  # the sweep that carves nothing
        assert len(tested) >= 3 and sum(logs[1]["carved_per_sweep"]) > 0.3 * grid.count
        if passes > 1:
            assert max(logs[1]["most_slice_passes_per_sweep"]) > 2
            one = GLCarver(grid, views, images, replace(params, slice_passes=1))
            try:
                log1 = run_sweeps(one, axis, 30, True).report()
                assert log1["most_slice_passes_per_sweep"] == [1] * log1["sweeps"]
                assert logs[1]["sweeps"] < log1["sweeps"], (logs[1]["sweeps"], log1["sweeps"])
                truth = true_sphere(grid)  # as close to it (14 voxels across: 0.648 and 0.655 along x)
                assert iou3(gl.occupancy().astype(bool), truth) > iou3(one.occupancy().astype(bool), truth) - 0.02
            finally:
                one.release()
    finally:
        every.release()
        gl.release()


class ScriptedSweeps:
    """A backend whose sweeps carve given numbers of voxels (``run_sweeps``' stopping rule)."""

    def __init__(self, carved: list[int], solid: int) -> None:
        self.carved, self.solid, self.directions = list(carved), solid, []

    def render_start_depth(self) -> None:
        pass

    def sweep(self, axis: int, direction: int) -> SliceCounts:
        self.directions.append(direction)
        n = self.carved.pop(0)
        self.solid -= n
        one = np.ones(1, dtype=np.int64)
        return SliceCounts(tested=one * (n + 10), evaluated=one * n, carved=one * n, passes=one)

    def silhouette_carve(self, views: Any, masks: Any) -> int:
        return 0

    def occupancy(self) -> NDArray[np.uint8]:
        return np.zeros((1, 1, 1), dtype=np.uint8)

    def solid_count(self) -> int:
        return self.solid


def test_sweeps_stop_after_a_round_under_the_fraction() -> None:
    """With alternating directions a sweep under ``min_carved_fraction`` stops the carve only
    when the sweep before it, the other way, was under it too; without, at once; a sweep that
    carves nothing always stops it."""
    script = [5000, 50, 3000, 40, 60, 500, 500]  # 100 000 solid: the fraction 0.001 is ~100
    backend = ScriptedSweeps(script, 100_000)
    log = run_sweeps(backend, 0, 30, True, min_carved_fraction=0.001)
    assert [s["carved"] for s in log.sweeps] == [5000, 50, 3000, 40, 60]
    assert log.converged and log.stopped_early
    assert backend.directions == [1, -1, 1, -1, 1]
    log = run_sweeps(ScriptedSweeps(script, 100_000), 0, 30, False, min_carved_fraction=0.001)
    assert [s["carved"] for s in log.sweeps] == [5000, 50] and log.stopped_early
    log = run_sweeps(ScriptedSweeps([5000, 0, 7], 100_000), 0, 30, True, min_carved_fraction=0.001)
    assert len(log.sweeps) == 2 and log.converged and not log.stopped_early
    log = run_sweeps(ScriptedSweeps(script, 100_000), 0, 4, True, min_carved_fraction=0.001)
    assert len(log.sweeps) == 4 and not log.converged


# --------------------------------------------------------------------------------------------
# the stage


def test_carves_the_sphere(tmp_path: Path, scene: tuple[list, list, list]) -> None:
    images, views, _ = scene
    root = tmp_path / "job"
    sphere_workspace(root, images, views)
    cfg = sphere_config()
    report, vol = run_carve(root, cfg)
    grid = grid_for_box(*BOX, 32)
    occ = vol["occupancy"].astype(bool)
    assert vol["occupancy"].dtype == np.uint8 and occ.shape == grid.dims
    np.testing.assert_allclose(vol["world_from_voxel"], grid.world_from_voxel())
    truth = true_sphere(grid)
    assert iou3(np.ones_like(truth), truth) < 0.15
    score = iou3(occ, truth)
    assert score > 0.7, score
    # the report: plane sweeps until a sweep carves under 0.1 % of the solid voxels, per-sweep figures
    assert report["converged"] is True
    carved = report["carved_per_sweep"]
    assert isinstance(carved, list) and sum(carved) > 0
    solid = report["solid_voxels"]
    # stopped by a sweep that carved nothing, or a round (both directions) under 0.1 % each
    assert carved[-1] == 0 or (
        report["stopped_early"]
        and carved[-1] < 0.001 * (solid + carved[-1])
        and carved[-2] < 0.001 * (solid + carved[-1] + carved[-2])
    )
    assert len(report["time_per_sweep_s"]) == report["sweeps"] == len(carved)
    # the paper's rule (min_carved_fraction 0): sweeps until one carves nothing
    report0, vol0 = run_carve(tmp_path / "job", cfg.model_copy(update={"min_carved_fraction": 0.0}))
    assert report0["carved_per_sweep"][-1] == 0 and report0["stopped_early"] is False
    assert report0["sweeps"] >= report["sweeps"]
    assert iou3(vol0["occupancy"].astype(bool), truth) > 0.7
    assert report["solid_voxels"] == int(occ.sum())
    assert report["silhouette"]["used"] is False
    # the automatic mean-colour threshold follows the painted cells' strong edges (12 carves it all)
    assert report["colour_threshold"] > 40.0


def test_mean_colour_test_carves_a_low_contrast_scene(tmp_path: Path) -> None:
    """Sphere and backdrop painted in colours within 40 levels (a natural texture: the coarse
    footprint histograms of any two views correlate): the histogram test alone leaves most of the
    box, the mean-colour threshold carves it to the sphere."""
    images, views, _ = sphere_scene(12, levels=(100, 140))
    root = tmp_path / "job"
    sphere_workspace(root, images, views)
    truth = true_sphere(grid_for_box(*BOX, 32))
    scores = {}
    for threshold in (255.0, 6.0):
        cfg = sphere_config(colour_threshold=threshold)
        _report, vol = run_carve(root, cfg)
        scores[threshold] = iou3(vol["occupancy"].astype(bool), truth)
    assert scores[255.0] < 0.5, scores
    assert scores[6.0] > 0.7, scores


def test_threshold_follows_the_brightness_of_a_shadowed_scene(tmp_path: Path) -> None:
    """The painted sphere and backdrop (80–200 levels) in the light of a cast shadow (0.3 ×, plus
    sensor noise σ = 2 levels): the colours now differ by 36 levels at most, so an absolute
    mean-colour threshold of 12 levels cannot tell the views of an air voxel apart and the air
    stays; scaled with the footprints' brightness (``colour_threshold_knee``) it carves it."""
    images, views, _ = sphere_scene(12, levels=(80, 200))
    rng = np.random.default_rng(1)
    shadow = [np.clip(np.round(0.3 * im + rng.normal(0.0, 2.0, im.shape)), 0, 255).astype(np.uint8) for im in images]
    root = tmp_path / "job"
    sphere_workspace(root, shadow, views)
    truth = true_sphere(grid_for_box(*BOX, 32))
    knee = 150.0  # above the shadowed paint's brightest cells (0.3 × 200 levels)
    scores = {}
    for k in (0.0, knee):
        report, vol = run_carve(root, sphere_config(colour_threshold=12.0, colour_threshold_knee=k))
        assert report["colour_threshold_knee"] == k
        occ = vol["occupancy"].astype(bool)
        scores[k] = (iou3(occ, truth), int((truth & ~occ).sum()))
    # measured: IoU 0.20 with no sphere voxel lost (off); 0.84, 119 of 4,224 lost (knee 150, floor 6)
    assert scores[0.0][0] < 0.4, scores
    assert scores[knee][0] > 0.7 and scores[knee][1] < 0.1 * int(truth.sum()), scores


def test_exposure_gains_undo_a_known_drift(tmp_path: Path, scene: tuple[list, list, list]) -> None:
    """Every other frame darkened per channel: carving without the gains eats into the sphere,
    with the known gains (exposure/gains.json) it carves as on the clean frames."""
    images, views, _ = scene
    drift = np.array([0.55, 0.7, 0.85])  # BGR
    dark = [np.round(im * drift).astype(np.uint8) if i % 4 < 2 else im for i, im in enumerate(images)]
    cfg = sphere_config()
    truth = true_sphere(grid_for_box(*BOX, 32))
    scores = {}
    for gains in (False, True):
        fixed = gained(views, 1 / drift)
        root = tmp_path / f"job-{gains}"
        sphere_workspace(root, dark, fixed, gains=gains)
        report, vol = run_carve(root, cfg)
        assert report["exposure_gains"] is gains
        scores[gains] = (iou3(vol["occupancy"].astype(bool), truth), int((truth & (vol["occupancy"] == 0)).sum()))
    assert scores[True][0] > 0.7, scores
    assert scores[False][1] > 2 * scores[True][1], scores


def test_clipped_channels_bound_the_mean_colour(tmp_path: Path) -> None:
    """A bright sphere (170–215 levels) before a darker backdrop, every other pair of frames
    1.35 × brighter as a camera clips it (at 255) and its known gain 1 / 1.35: a clipped channel's
    corrected mean falls below the others' and, taken at its value, the mean-colour test eats half
    the sphere; taken as a lower bound (``saturation_level``) it keeps it."""
    images, views, _ = sphere_scene(12, levels=(170, 215), backdrop=(60, 110))
    fac = 1.35
    bright = [np.minimum(np.round(im * fac), 255).astype(np.uint8) if i % 4 < 2 else im for i, im in enumerate(images)]
    fixed = gained(views, np.full(3, 1 / fac))
    truth = true_sphere(grid_for_box(*BOX, 32))
    default = CarveConfig().saturation_level
    scores = {}
    for level in (256, default):
        root = tmp_path / f"job-{level}"
        sphere_workspace(root, bright, fixed, gains=True)
        cfg = sphere_config(colour_threshold=10.0, saturation_level=level)
        _report, vol = run_carve(root, cfg)
        occ = vol["occupancy"].astype(bool)
        scores[level] = (iou3(occ, truth), int((truth & ~occ).sum()))
    # measured: IoU 0.50 with 2,045 of the 4,224 sphere voxels lost (off); 0.80 with 42 lost (254)
    assert scores[256][1] > 0.3 * int(truth.sum()), scores
    assert scores[default][0] > 0.7 and scores[default][1] < 0.1 * scores[256][1], scores


def test_silhouette_precarve_on_a_dark_background(tmp_path: Path, scene: tuple[list, list, list]) -> None:
    images, views, masks = scene
    black = [np.where(m[..., None], im, 0).astype(np.uint8) for im, m in zip(images, masks, strict=True)]
    root = tmp_path / "job"
    sphere_workspace(root, black, views)
    # the conservative hull: every voxel whose circumscribed sphere reaches a mask is kept
    cfg = CarveConfig(box_min=BOX[0], box_max=BOX[1], resolution=32, views=12, silhouette_voxel_margin=1.0)
    truth = true_sphere(grid_for_box(*BOX, 32))
    scores = []
    for threshold in (-1.0, cfg.correlation_threshold):  # -1: every pair correlates, the hull alone
        report, vol = run_carve(root, cfg.model_copy(update={"correlation_threshold": threshold}))
        sil = report["silhouette"]
        assert sil["dark_background"] is True and sil["used"] is True
        assert report["voxels_after_silhouette"] < 0.3 * 32**3
        occ = vol["occupancy"].astype(bool)
        assert (truth & ~occ).sum() < 0.01 * truth.sum()  # the hull and the colour test keep the sphere
        scores.append(iou3(occ, truth))
    # the colour test carves the hull's excess: the black background is not the sphere's colour
    assert scores[1] > scores[0] + 0.05, scores


def test_bad_input(tmp_path: Path, scene: tuple[list, list, list]) -> None:
    images, views, _ = scene
    root = tmp_path / "job"
    with pytest.raises(StageError, match="no frames"):
        carve.run(root, root / ".staging", CarveConfig(), lambda f, m: None)
    sphere_workspace(root, images[:3], views[:3])
    (root / "calibration" / "images.txt").unlink()
    with pytest.raises(StageError, match="no calibration"):
        carve.run(root, root / ".staging", CarveConfig(), lambda f, m: None)
    (root / "calibration" / "images.txt").write_text("1 1 0 0 0 0 0 0\n")
    with pytest.raises(StageError, match="calibration"):
        carve.run(root, root / ".staging", CarveConfig(), lambda f, m: None)
    with pytest.raises(ValueError, match="box_max"):
        CarveConfig(box_min=(0, 0, 0), box_max=(1, -1, 1))


# --------------------------------------------------------------------------------------------
# real data


@pytest.mark.dataset
def test_dino_sparse_ring_silhouettes(datasets: Path, tmp_path: Path) -> None:
    """dinoSparseRing (16 views, true cameras): the carved volume's silhouette against the object
    masks (threshold 0.19, largest component, holes filled) in every view."""
    from worker.bench_carve import EVAL_THRESHOLD, grown_box, gt_workspace
    from worker.pipeline.carving.render import silhouette_scores

    folder = datasets / "dinoSparseRing"
    par = folder / "dinoSR_par.txt"
    if not par.is_file():
        pytest.skip(f"{par} not found")
    root = tmp_path / "job"
    gt_workspace(root, folder, par)
    lo, hi = grown_box(((-0.061897, -0.018874, -0.057845), (0.010897, 0.068227, 0.015495)), 0.1)  # its README
    report, vol = run_carve(root, CarveConfig(box_min=lo, box_max=hi, resolution=64, views=16))
    assert report["silhouette"]["used"] is True
    grid = Grid(vol["box_min"], float(vol["voxel_size"]), tuple(int(d) for d in vol["occupancy"].shape))  # type: ignore[arg-type]
    index = read_frames(root)
    posed = carve.posed_views(index, read_calibration(root), np.ones((len(index["frames"]), 3)))
    scores = silhouette_scores(
        vol["occupancy"].astype(np.uint8), grid, posed, carve.load_images(root, index, posed), EVAL_THRESHOLD
    )
    assert float(np.mean(scores)) > 0.92, scores


def test_box_from_the_points_the_cameras_look_at() -> None:
    """An orbit around a small object on a wide textured ground: the box keeps to the object's
    points (where the optical axes converge), not to the ground's."""
    from worker.pipeline.carving.volume import box_from_points, object_points

    rng = np.random.default_rng(5)
    obj = rng.uniform([-0.3, -0.3, 0.0], [0.3, 0.3, 1.0], (300, 3))
    ground = np.c_[rng.uniform(-6, 6, (900, 2)), np.zeros(900)]
    angles = np.linspace(0, 1.5 * np.pi, 24)
    centres = np.c_[3 * np.cos(angles), 3 * np.sin(angles), np.full(24, 1.5)]
    axes = np.array([0.0, 0.0, 0.5]) - centres
    near = object_points(np.vstack([obj, ground]), centres, axes, 0.5)
    lo, hi = box_from_points(near, 2.0, 0.15)
    assert np.all(lo[:2] > -1.6) and np.all(hi[:2] < 1.6), (lo, hi)  # ground spans ±6
    assert lo[2] <= 0.05 and hi[2] >= 0.95  # the whole object height
    everything = np.vstack([obj, ground[:5]])  # too few near points: all are kept
    assert len(object_points(everything[:10], centres, axes, 0.5)) == 10
