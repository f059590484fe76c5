"""Each part of the calibrator (``worker/pipeline/sfm/``) alone, on synthetic cameras and points
with known cam_from_world poses and intrinsics (``tests/fixtures.py``: :func:`arc_scene`).

Tolerances are COLMAP's for its own synthetic tests: noise-free, rotation < 0.01° and centre <
1e-4 of the scene size; 0.5 px noise, rotation < 0.1°. Poses estimated up to a similarity (the
gauge of a reconstruction from images) are compared after the least-squares similarity that maps
the estimated centres onto the true ones (Umeyama).

* two-view start: relative pose from the essential matrix (with outliers), first points;
* triangulation (DLT) and its checks (angle, depth, reprojection);
* resection (PnP + RANSAC) with 30 % outliers, with radial distortion;
* merge of two fragments related by a known similarity, with corrupted shared points;
* key-frame choice (GRIC, continuity, chain breaks) and the split into fragments;
* one fragment grown incrementally from the tracks alone;
* camera helpers (the inverse of the radial distortion);
* the key-frame matcher (BLAS nearest neighbours against cv2.BFMatcher) and the SIFT cache.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from numpy.typing import NDArray

from tests.fixtures import SfmScene, arc_scene, look_at
from worker.pipeline.evaluate import rotation_angle_deg, similarity_umeyama
from worker.pipeline.sfm.adjust import adjust, reject_outliers
from worker.pipeline.sfm.bundle import project
from worker.pipeline.sfm.camera import normalise
from worker.pipeline.sfm.fragments import split_fragments
from worker.pipeline.sfm.incremental import GrowOptions, grow
from worker.pipeline.sfm.keyframes import KeyframeOptions, select_keyframes
from worker.pipeline.sfm.merge import merge_fragments
from worker.pipeline.sfm.reconstruction import Reconstruction, rotation_matrix, rotation_vector
from worker.pipeline.sfm.resection import resect
from worker.pipeline.sfm.tracks import TrackTable
from worker.pipeline.sfm.triangulate import dlt_points, ray_spread_deg, triangulate_tracks
from worker.pipeline.sfm.twoview import relative_pose, start_from_pair

# --------------------------------------------------------------------------------------------
# helpers


def corrupt(table: TrackTable, frame: int, fraction: float, size: tuple[int, int], seed: int) -> NDArray[np.bool_]:
    """Replace ``fraction`` of the observations in ``frame`` by uniform random pixels (in place);
    returns the (M,) mask of the corrupted observations."""
    rng = np.random.default_rng(seed)
    bad = (table.frame == frame) & (rng.random(table.n_obs) < fraction)
    table.xy[bad] = rng.uniform((0.0, 0.0), (size[0] - 1.0, size[1] - 1.0), (int(bad.sum()), 2))
    return bad


def truth_recon(scene: SfmScene, table: TrackTable, frames: NDArray[np.int64] | None = None) -> Reconstruction:
    """The exact reconstruction of ``frames`` (default all) and every point."""
    recon = Reconstruction.empty(table, scene.params)
    for f in range(scene.n_frames) if frames is None else frames:
        recon.set_pose(int(f), scene.R[f], scene.t[f])
    recon.points[:] = scene.points
    recon.has_point[:] = True
    return recon


def unit(v: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.asarray(v / np.linalg.norm(v), dtype=np.float64)


def angle_deg(a: NDArray[np.float64], b: NDArray[np.float64]) -> float:
    return float(np.degrees(np.arccos(np.clip(unit(a) @ unit(b), -1.0, 1.0))))


def aligned_errors(
    recon: Reconstruction, scene: SfmScene, frames: NDArray[np.int64], size: float
) -> tuple[float, float]:
    """Largest rotation error (°) and centre error (fraction of ``size``) of ``frames`` after the
    similarity mapping the estimated centres onto the true ones."""
    sim = similarity_umeyama(recon.centres()[frames], scene.centres()[frames])
    rot: list[float] = []
    centre: list[float] = []
    for f in frames:
        R, t = sim.transform_pose(recon.rotation(int(f)), recon.tvecs[f])
        rot.append(rotation_angle_deg(R, scene.R[f]))
        centre.append(float(np.linalg.norm(-R.T @ t - scene.centres()[f])) / size)
    return max(rot), max(centre)


# --------------------------------------------------------------------------------------------
# two-view start


def wide_pair(seed: int) -> SfmScene:
    """Two views 20° apart around a deep point cloud: the relative pose is well determined."""
    return arc_scene(n_frames=2, step_deg=20.0, n_points=500, half_width=2.5, seed=seed)


def true_relative(scene: SfmScene) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """b_from_a rotation (3, 3) and unit translation (3,) of frames 0 → 1."""
    R = scene.R[1] @ scene.R[0].T
    return R, unit(scene.t[1] - R @ scene.t[0])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_relative_pose_noise_free_with_outliers(seed: int) -> None:
    scene = wide_pair(seed)
    table = scene.tracks()
    bad = corrupt(table, 1, 0.25, scene.size, seed)
    rel = relative_pose(table, scene.params, 0, 1, threshold_px=2.0)
    assert rel is not None
    R, t = true_relative(scene)
    assert rotation_angle_deg(rel.R, R) < 0.01 and angle_deg(rel.t, t) < 0.01
    assert np.linalg.norm(rel.t) == pytest.approx(1.0)
    clean = np.setdiff1d(np.intersect1d(table.frame_tracks(0), table.frame_tracks(1)), table.track[bad])
    inl = set(rel.inliers.tolist())
    assert set(clean.tolist()) <= inl  # every exact correspondence is kept …
    assert len(inl & set(table.track[bad].tolist())) <= 0.03 * bad.sum()  # … few random ones pass
    assert rel.shared == table.n_shared(0, 1) and rel.median_angle_deg == pytest.approx(19.3, abs=2)


def test_relative_pose_with_noise() -> None:
    for seed in range(3):
        scene = wide_pair(seed)
        table = scene.tracks(0.5, seed=seed)
        rel = relative_pose(table, scene.params, 0, 1, threshold_px=2.0)
        assert rel is not None
        R, t = true_relative(scene)
        assert rotation_angle_deg(rel.R, R) < 0.1 and angle_deg(rel.t, t) < 0.2, seed
        assert len(rel.inliers) >= 0.97 * rel.shared


@pytest.mark.xfail(
    strict=True,
    reason="twoview.relative_pose keeps MAGSAC++'s model: with 25 % outliers and 0.5 px noise it is "
    "0.17–0.47° off over six seeds (≤ 0.05° without outliers); cv2.USAC_ACCURATE (local "
    "optimisation and a final fit on the inliers) gives 0.02–0.07° on the same data, but 0.02° "
    "in translation without noise (bar 0.01°) and a pose from pure noise (20 of 468 random matches)",
)
def test_relative_pose_with_noise_and_outliers() -> None:
    errors = []
    for seed in range(6):
        scene = wide_pair(seed)
        table = scene.tracks(0.5, seed=seed)
        corrupt(table, 1, 0.25, scene.size, seed + 10)
        rel = relative_pose(table, scene.params, 0, 1, threshold_px=2.0)
        assert rel is not None
        errors.append(rotation_angle_deg(rel.R, true_relative(scene)[0]))
    assert max(errors) < 0.1, errors


def test_two_view_start_with_noise_and_outliers() -> None:
    """The start of a fragment as ``incremental.grow`` makes it: relative pose, triangulation of its
    inliers, two-view adjustment with outlier rejection. The essential matrix alone is off by up
    to ~0.5° here (0.17–0.47° over six seeds with 25 % outliers, against ≤ 0.05° without them);
    the adjustment brings it under 0.1°."""
    scene = wide_pair(4)
    table = scene.tracks(0.5, seed=4)
    bad = corrupt(table, 1, 0.25, scene.size, 4)
    rel = relative_pose(table, scene.params, 0, 1, threshold_px=2.0)
    assert rel is not None
    recon = Reconstruction.empty(table, scene.params)
    n = start_from_pair(table, recon, rel, min_angle_deg=1.0, max_error_px=4.0)
    assert n == recon.has_point.sum() and n >= 0.95 * len(rel.inliers)
    for _ in range(2):
        adjust(table, recon, [0, 1], fixed_frames=[0])
        reject_outliers(table, recon, 2.0)
    R, t = true_relative(scene)
    assert rotation_angle_deg(recon.rotation(1), R) < 0.1 and angle_deg(recon.tvecs[1], t) < 0.2
    # a random pixel that falls near its epipolar line cannot be told from a match in two views
    assert recon.has_point[table.track[bad & recon.obs_ok]].sum() <= 0.02 * bad.sum()
    # the points are the scene's up to the scale of the unit baseline
    pts = np.flatnonzero(recon.has_point)
    scale = np.linalg.norm(scene.centres()[1] - scene.centres()[0])
    world = (scene.R[0].T @ (scale * recon.points[pts]).T).T + scene.centres()[0]
    assert np.median(np.linalg.norm(world - scene.points[pts], axis=1)) < 0.01 * 5.0


def test_start_from_pair_noise_free_points_exact() -> None:
    scene = wide_pair(7)
    table = scene.tracks()
    rel = relative_pose(table, scene.params, 0, 1, threshold_px=2.0)
    assert rel is not None
    recon = Reconstruction.empty(table, scene.params)
    start_from_pair(table, recon, rel, min_angle_deg=1.0, max_error_px=1.0)
    np.testing.assert_array_equal(recon.registered, [True, True])
    np.testing.assert_allclose(recon.rvecs[0], 0.0) and np.testing.assert_allclose(recon.tvecs[0], 0.0)
    pts = np.flatnonzero(recon.has_point)
    assert len(pts) == len(rel.inliers)
    scale = np.linalg.norm(scene.centres()[1] - scene.centres()[0])
    world = (scene.R[0].T @ (scale * recon.points[pts]).T).T + scene.centres()[0]
    assert np.abs(world - scene.points[pts]).max() < 1e-4 * 5.0


def test_no_relative_pose_without_parallax_or_overlap() -> None:
    scene = arc_scene(n_frames=2, n_points=10, seed=1)
    assert relative_pose(scene.tracks(), scene.params, 0, 1, 2.0) is None  # 10 shared < 15
    scene = wide_pair(1)
    table = scene.tracks()
    table.xy[table.frame == 1] = np.random.default_rng(0).uniform(0, 700, (int((table.frame == 1).sum()), 2))
    assert relative_pose(table, scene.params, 0, 1, 2.0) is None  # pure noise: no consensus


# --------------------------------------------------------------------------------------------
# triangulation


@pytest.mark.parametrize("seed", [0, 1])
def test_best_pair_bound_finds_the_exhaustive_best(seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """``twoview.best_pair``'s branch and bound (pairs by decreasing shared tracks, stop below the
    best score) picks the pair that scoring every candidate picks, with fewer relative poses: views
    1.5°–3° apart (scores discounted by parallax) with random gaps in the visibility and noise."""
    import worker.pipeline.sfm.twoview as twoview

    scene = arc_scene(n_frames=8, step_deg=1.5, n_points=600, seed=seed)
    rng = np.random.default_rng(seed)
    seen = scene.visibility() & (rng.random((8, 600)) < rng.uniform(0.5, 1.0, (8, 1)))
    table = scene.tracks(noise_px=0.5, seen=seen, seed=seed)
    frames = list(range(8))
    every = [
        rel
        for i, a in enumerate(frames)
        for b in frames[i + 1 : i + 5]
        if table.n_shared(a, b) >= 20 and (rel := relative_pose(table, scene.params, a, b, 2.0)) is not None
    ]
    expected = max(every, key=lambda r: r.score)  # the first of the highest, in the candidates' order
    calls: list[tuple[int, int]] = []

    def counted(t: TrackTable, params: NDArray[np.float64], a: int, b: int, px: float) -> twoview.RelativePose | None:
        calls.append((a, b))
        return relative_pose(t, params, a, b, px)

    monkeypatch.setattr(twoview, "relative_pose", counted)
    got = twoview.best_pair(table, scene.params, frames, 2.0)
    assert got is not None and (got.a, got.b) == (expected.a, expected.b)
    assert got.score == pytest.approx(expected.score)
    assert len({r.score for r in every}) > 3 and min(r.median_angle_deg for r in every) < 4.0  # discounted ones
    assert len(calls) < len(every)


def test_dlt_points_exact_and_ray_spread() -> None:
    scene = arc_scene(n_frames=4, step_deg=8.0, n_points=50, seed=2)
    table = scene.tracks()
    obs = np.flatnonzero(np.isin(table.track, np.unique(table.track)))
    f, p = table.frame[obs], table.track[obs]
    ids, group = np.unique(p, return_inverse=True)
    X = dlt_points(scene.R[f], scene.t[f], normalise(scene.params, table.xy[obs]), group, len(ids))
    np.testing.assert_allclose(X, scene.points[ids], atol=1e-9)
    # two views: the spread is the angle between the two viewing rays of each point
    two = np.flatnonzero(np.isin(table.frame, [0, 3]))
    ids2, g2 = np.unique(table.track[two], return_inverse=True)
    spread = ray_spread_deg(scene.R[table.frame[two]], normalise(scene.params, table.xy[two]), g2, len(ids2))
    c = scene.centres()
    expected = [angle_deg(scene.points[i] - c[0], scene.points[i] - c[3]) for i in ids2]
    np.testing.assert_allclose(spread, expected, atol=1e-6)


def test_triangulate_tracks_checks() -> None:
    """A 7 px outlier among four views is marked rejected and its point kept; a track seen from two
    views 0.5° apart is refused at 1°; points behind a camera are refused."""
    scene = arc_scene(n_frames=4, step_deg=8.0, n_points=60, seed=3)
    seen = scene.visibility()
    seen[:2, 50:] = False  # points 50–59: views 2 and 3 only
    table = scene.tracks(seen=seen)
    bad = np.flatnonzero((table.track == 5) & (table.frame == 2))
    table.xy[bad] += (5.0, -5.0)
    recon = truth_recon(scene, table)
    recon.has_point[:] = False
    made = triangulate_tracks(table, recon, None, min_angle_deg=1.0, max_error_px=2.0)
    assert made == 60 and recon.has_point.all()
    assert not recon.obs_ok[bad].any() and recon.obs_ok.sum() == table.n_obs - 1
    good = np.setdiff1d(np.arange(60), [5])
    np.testing.assert_allclose(recon.points[good], scene.points[good], atol=1e-9)
    assert np.linalg.norm(recon.points[5] - scene.points[5]) < 0.05
    # the narrow pair: two views 0.5° apart (at the same height)
    near = arc_scene(n_frames=2, step_deg=0.5, n_points=60, seed=3)
    c = near.centres()
    c[1, 2] = c[0, 2]
    near.R = look_at(c, np.zeros(3))
    near.t = -np.einsum("fij,fj->fi", near.R, c)
    t2 = near.tracks()
    r2 = truth_recon(near, t2)
    r2.has_point[:] = False
    assert triangulate_tracks(t2, r2, None, min_angle_deg=1.0, max_error_px=2.0) == 0
    assert triangulate_tracks(t2, r2, None, min_angle_deg=0.01, max_error_px=2.0) == len(np.unique(t2.track))
    # behind a camera: camera 3 turned half a turn about its y axis, its observations kept
    r3 = truth_recon(scene, table)
    r3.has_point[:] = False
    flip = np.diag([-1.0, 1.0, -1.0])
    r3.set_pose(3, flip @ scene.R[3], flip @ scene.t[3])
    triangulate_tracks(table, r3, None, min_angle_deg=1.0, max_error_px=1e9)
    assert not r3.has_point[table.frame_tracks(3)].any()
    assert r3.has_point[np.setdiff1d(np.arange(60), table.frame_tracks(3))].all()


@pytest.mark.xfail(
    strict=True,
    reason="triangulate_tracks solves one DLT over all views: a single gross observation (14 px) "
    "drags every reprojection over the threshold, the track gets no point, and the bad "
    "observation is not marked, so every later call fails the same way (a retry from the best of "
    "three two-view points fixes this case but cost the stele calibration 0.052 → 0.083° median "
    "rotation: it revives sliding KLT tracks)",
)
def test_triangulate_tracks_survives_one_gross_observation() -> None:
    scene = arc_scene(n_frames=4, step_deg=8.0, n_points=60, seed=3)
    table = scene.tracks()
    bad = np.flatnonzero((table.track == 5) & (table.frame == 2))
    table.xy[bad] += (10.0, -10.0)
    recon = truth_recon(scene, table)
    recon.has_point[:] = False
    triangulate_tracks(table, recon, None, min_angle_deg=1.0, max_error_px=2.0)
    assert recon.has_point[5] and not recon.obs_ok[bad].any()


# --------------------------------------------------------------------------------------------
# resection


@pytest.mark.parametrize(("noise", "rot_tol", "centre_tol"), [(0.0, 0.01, 1e-4), (0.5, 0.1, 2e-3)])
@pytest.mark.parametrize("k", [(0.0, 0.0), (-0.15, 0.05)])
def test_resection_with_outliers(noise: float, rot_tol: float, centre_tol: float, k: tuple[float, float]) -> None:
    """PnP + RANSAC against exact points, 30 % of the 2-D observations replaced by random pixels."""
    scene = arc_scene(n_frames=3, step_deg=10.0, n_points=300, k=k, seed=5)
    table = scene.tracks(noise, seed=5)
    bad = corrupt(table, 2, 0.3, scene.size, seed=6)
    recon = truth_recon(scene, table, np.array([0, 1]))
    res = resect(table, recon, 2, threshold_px=2.0)
    assert res is not None
    R = rotation_matrix(res.rvec)
    C = -R.T @ res.tvec
    assert rotation_angle_deg(R, scene.R[2]) < rot_tol
    assert np.linalg.norm(C - scene.centres()[2]) / 3.0 < centre_tol
    in_frame = np.flatnonzero(table.frame == 2)
    assert res.candidates == len(in_frame)
    assert not np.isin(res.inliers, np.flatnonzero(bad)).any()
    assert len(res.inliers) >= (0.98 if noise else 1.0) * (~bad[in_frame]).sum()
    assert res.rmse_px < (1e-6 if noise == 0 else 0.9)


def test_resection_refuses_weak_support() -> None:
    scene = arc_scene(n_frames=3, step_deg=10.0, n_points=300, seed=8)
    table = scene.tracks()
    corrupt(table, 2, 0.85, scene.size, seed=9)  # 15 % inliers < the 25 % minimum ratio
    recon = truth_recon(scene, table, np.array([0, 1]))
    assert resect(table, recon, 2, threshold_px=2.0) is None
    few = arc_scene(n_frames=3, step_deg=10.0, n_points=8, seed=8)
    t2 = few.tracks()
    assert resect(t2, truth_recon(few, t2, np.array([0, 1])), 2, threshold_px=2.0) is None


# --------------------------------------------------------------------------------------------
# merge


def map_recon(recon: Reconstruction, s: float, Q: NDArray[np.float64], d: NDArray[np.float64]) -> Reconstruction:
    """``recon`` in the world ``X' = s Q X + d`` (written here, independently of sfm/merge.py)."""
    out = recon.copy()
    for f in np.flatnonzero(recon.registered):
        R = recon.rotation(int(f)) @ Q.T
        out.rvecs[f] = rotation_vector(R)
        out.tvecs[f] = s * recon.tvecs[f] - R @ d
    out.points = s * recon.points @ Q.T + d
    return out


def fragment(recon: Reconstruction, table: TrackTable, frames: NDArray[np.int64]) -> Reconstruction:
    """The part of ``recon`` seen by ``frames``: those poses and the points with two observations there."""
    out = recon.copy()
    out.registered[:] = False
    out.registered[frames] = True
    seen = np.bincount(table.track[np.isin(table.frame, frames)], minlength=len(recon.has_point))
    out.has_point = recon.has_point & (seen >= 2)
    return out


@pytest.mark.parametrize("noise", [0.0, 0.01])
def test_merge_two_fragments_related_by_a_similarity(noise: float) -> None:
    """Fragment A (frames 0–9) in the true world, fragment B (frames 7–13) in a world scaled by 0.3,
    rotated 40° and shifted; 20 % of B's shared points are moved by a metre (bad triangulations).
    ``noise``: B's points and centres are jittered (as fragments are, independently)."""
    scene = arc_scene(n_frames=14, step_deg=4.0, n_points=300, seed=10)
    seen = scene.visibility()
    seen[10:, :100] = False  # points 0–99: frames 0–9 only; 100–199 all; 200–299 frames 10–13 only
    seen[:10, 200:] = False
    table = scene.tracks(seen=seen)
    truth = truth_recon(scene, table)
    a = fragment(truth, table, np.arange(10))
    b_true = fragment(truth, table, np.arange(7, 14))
    rng = np.random.default_rng(11)
    b_true.points[b_true.has_point] += rng.normal(0, noise, (int(b_true.has_point.sum()), 3))
    shared = np.flatnonzero(a.has_point & b_true.has_point)
    moved = rng.choice(shared, size=len(shared) // 5, replace=False)
    b_true.points[moved] += unit(rng.normal(size=3))
    axis = unit(np.array([0.3, -0.5, 0.8]))
    Q = rotation_matrix(axis * np.deg2rad(40))
    b = map_recon(b_true, 0.3, Q, np.array([2.0, -1.0, 0.5]))
    merged, steps, left = merge_fragments(table, [a, b])
    assert merged is not None and left == []
    assert [s.fragment for s in steps] == [0, 1]
    step = steps[1]
    assert step.shared_frames == 3 and step.shared_points == len(shared)
    assert step.scale == pytest.approx(1 / 0.3, rel=1e-9 if noise == 0 else 1e-3)
    assert step.inliers >= 3 + len(shared) - len(moved) - (0 if noise == 0 else 0.05 * len(shared))
    assert step.inliers <= 3 + len(shared) - len(moved)
    assert merged.registered.all()
    # A is in the true world, so the merged poses are compared as they are
    rot = max(rotation_angle_deg(merged.rotation(f), scene.R[f]) for f in range(14))
    centre = float(np.linalg.norm(merged.centres() - scene.centres(), axis=1).max()) / 3.0
    tol = (0.01, 1e-4) if noise == 0 else (0.1, 2e-3)
    assert rot < tol[0] and centre < tol[1], (rot, centre)
    # frames and points of A keep A's values; B's new points are mapped into A's world
    np.testing.assert_array_equal(merged.rvecs[:10], a.rvecs[:10])
    new = np.flatnonzero(b.has_point & ~a.has_point)
    assert len(new) > 0
    if noise == 0:
        np.testing.assert_allclose(merged.points[new], scene.points[new], atol=1e-9)


def test_merge_leaves_out_a_fragment_without_overlap() -> None:
    scene = arc_scene(n_frames=12, step_deg=4.0, n_points=200, seed=12)
    seen = scene.visibility()
    seen[:6, 100:] = False
    seen[6:, :100] = False  # frames 0–5 see points 0–99, frames 6–11 points 100–199
    table = scene.tracks(seen=seen)
    truth = truth_recon(scene, table)
    a, b = fragment(truth, table, np.arange(6)), fragment(truth, table, np.arange(6, 12))
    b.registered[6] = False  # not even a shared key-frame
    merged, steps, left = merge_fragments(table, [a, None, b])
    assert merged is not None and len(steps) == 1 and left == [2]


# --------------------------------------------------------------------------------------------
# key-frames and fragments


def video_tracks(scene: SfmScene, life: int, seed: int = 0) -> TrackTable:
    """Tracks that live ``life`` frames each, starting at staggered frames (as KLT's do)."""
    rng = np.random.default_rng(seed)
    start = rng.integers(-life + 1, scene.n_frames, len(scene.points))
    f = np.arange(scene.n_frames)[:, None]
    return scene.tracks(seen=scene.visibility() & (f >= start) & (f < start + life))


def test_keyframes_on_an_orbit() -> None:
    """60 frames 0.5° apart: key-frames where there is parallax, every consecutive pair chained."""
    scene = arc_scene(n_frames=60, step_deg=0.5, n_points=600, seed=13)
    table = video_tracks(scene, life=40)
    opts = KeyframeOptions(min_disparity=0.01)
    kfs = select_keyframes(table, True, float(np.hypot(*scene.size)), opts)
    frames = [k.frame for k in kfs]
    assert frames[0] == 0 and kfs[0].reason == "start" and frames == sorted(set(frames))
    assert 4 <= len(frames) <= 30
    for prev, k in itertools.pairwise(kfs):
        need = max(opts.min_shared, int(np.ceil(opts.min_shared_ratio * table.obs_per_frame[prev.frame])))
        assert k.shared == table.n_shared(prev.frame, k.frame) >= need
        assert k.frame - prev.frame <= opts.max_gap
        if k.reason == "parallax":
            assert k.gric_h_minus_f > 0 and k.disparity_px >= opts.min_disparity * np.hypot(*scene.size)
        elif k.reason == "continuity":  # the next frame would have broken the chain
            assert table.n_shared(prev.frame, k.frame + 1) < need
        assert k.reason in k.describe()
    assert any(k.reason == "parallax" for k in kfs)


def test_keyframes_under_pure_rotation_have_no_parallax() -> None:
    """A camera panning about its centre: a homography explains every pair (GRIC prefers H), so no
    key-frame is taken for parallax; they come from track continuity or the gap limit only."""
    n = 40
    pan = np.deg2rad(0.6 * np.arange(n))
    targets = np.stack([np.cos(pan), np.sin(pan), np.zeros(n)], axis=1) * 6.0
    R = np.stack([look_at(np.zeros((1, 3)), target)[0] for target in targets])
    rng = np.random.default_rng(14)
    dirs = rng.normal(size=(800, 3)) * (1, 1, 0.3)
    pts = unit_rows(dirs) * rng.uniform(3, 12, (800, 1))
    scene = SfmScene(np.array([800.0, 499.5, 374.5, 0.0, 0.0]), R, np.zeros((n, 3)), pts, (1000, 750))
    kfs = select_keyframes(scene.tracks(), True, 1250.0, KeyframeOptions(max_gap=15))
    assert len(kfs) >= 3
    assert all(k.reason in ("start", "continuity", "max_gap", "end") for k in kfs), [k.reason for k in kfs]
    assert all(k.gric_h_minus_f < 0 for k in kfs[1:])


def unit_rows(v: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.asarray(v / np.linalg.norm(v, axis=1, keepdims=True), dtype=np.float64)


def test_keyframes_chain_break_and_image_sets() -> None:
    scene = arc_scene(n_frames=30, step_deg=1.0, n_points=600, seed=15)
    seen = scene.visibility()
    seen[:15, 300:] = False
    seen[15:, :300] = False  # frames 15… see none of the points of frames …14
    table = scene.tracks(seen=seen)
    kfs = select_keyframes(table, True, float(np.hypot(*scene.size)))
    starts = [k.frame for k in kfs if k.reason == "segment start"]
    assert starts == [15]
    assert all(k.frame < 15 for k in kfs[: [k.frame for k in kfs].index(15)])
    sets = select_keyframes(table, False, 1250.0)
    assert [k.frame for k in sets] == list(range(30)) and {k.reason for k in sets} == {"image set"}
    # fragments: the break splits the key-frames into two independent runs
    frags = split_fragments(table, [k.frame for k in kfs], max_size=50, overlap=2)
    assert len(frags) == 2 and frags[1][0] == 15 and max(frags[0]) < 15


@pytest.mark.parametrize(("n", "size", "overlap"), [(20, 8, 3), (12, 12, 3), (31, 7, 2), (5, 3, 1)])
def test_split_fragments_sizes_and_overlap(n: int, size: int, overlap: int) -> None:
    scene = arc_scene(n_frames=n, step_deg=0.5, n_points=200, seed=16)
    table = scene.tracks()
    kf = list(range(n))
    frags = split_fragments(table, kf, max_size=size, overlap=overlap)
    assert frags[0][0] == 0 and frags[-1][-1] == n - 1
    assert sorted(set().union(*map(set, frags))) == kf
    assert all(len(f) <= size for f in frags)
    assert max(map(len, frags)) - min(map(len, frags)) <= 1 + overlap  # near-equal
    for x, y in itertools.pairwise(frags):
        assert x[-overlap:] == y[:overlap]  # consecutive fragments share ``overlap`` key-frames
    if n <= size:
        assert frags == [kf]


# --------------------------------------------------------------------------------------------
# one fragment from the tracks alone


@pytest.mark.parametrize(("noise", "rot_tol", "centre_tol"), [(0.0, 0.01, 1e-4), (0.5, 0.1, 2e-3)])
def test_grow_one_fragment(noise: float, rot_tol: float, centre_tol: float) -> None:
    """Ten key-frames 4° apart, the true focal length held: every frame registered and accurate."""
    scene = arc_scene(n_frames=10, step_deg=4.0, n_points=400, half_width=2.0, seed=17)
    table = scene.tracks(noise, seed=17)
    res = grow(table, list(range(10)), scene.params, GrowOptions())
    assert res is not None
    assert sorted(res.frames) == list(range(10)) and res.failed == []
    assert res.start_pair[0] in range(10) and res.start_pair[1] in range(10)
    rot, centre = aligned_errors(res.recon, scene, np.arange(10), size=scene.centres().std(axis=0).sum())
    assert rot < rot_tol and centre < centre_tol, (rot, centre)
    assert res.rmse_px < (1e-3 if noise == 0 else 0.5 * np.sqrt(2))
    assert res.recon.has_point.sum() >= 0.9 * len(np.unique(table.track))


# --------------------------------------------------------------------------------------------
# camera helpers


def test_normalise_inverts_the_radial_projection() -> None:
    params = np.array([700.0, 320.0, 240.0, -0.2, 0.05])
    rng = np.random.default_rng(18)
    X = np.column_stack([rng.uniform(-0.5, 0.5, (200, 2)), np.ones(200)])
    uv = project(params, np.zeros((200, 3)), np.zeros((200, 3)), X)
    np.testing.assert_allclose(normalise(params, uv), X[:, :2], atol=1e-9)
    np.testing.assert_allclose(normalise(np.r_[params[:3], 0.0, 0.0], uv), (uv - params[1:3]) / 700.0)


def test_matcher_equals_opencv_brute_force() -> None:
    """``sfm/matching.py``'s BLAS nearest neighbours give the ratio test and the mutual matches of
    ``track.ratio_matches`` (cv2.BFMatcher) exactly, on SIFT-like descriptors (integers 0–255,
    true matches with noise, distractors, a duplicate making a tie), in row blocks too."""
    import worker.pipeline.sfm.matching as matching
    from worker.pipeline.track import mutual, ratio_matches

    rng = np.random.default_rng(11)
    base = rng.integers(0, 120, size=(700, 128)).astype(np.float32)
    a = np.clip(np.rint(base[:500] + rng.normal(0, 12, size=(500, 128))), 0, 255).astype(np.float32)
    b = np.clip(np.rint(base[200:] + rng.normal(0, 12, size=(500, 128))), 0, 255).astype(np.float32)
    b[7] = b[3]  # an exact tie: no ratio-test match for whatever has b[3] nearest
    for ratio in (0.6, 0.8, 0.9):
        expected = ratio_matches(a, b, ratio)
        assert np.array_equal(matching.ratio_test(a, b, ratio), expected)
        assert (expected >= 0).sum() > 100
        pairs, n_fwd = matching.mutual_matches(a, b, ratio)
        assert np.array_equal(pairs, mutual(expected, ratio_matches(b, a, ratio)))
        assert n_fwd == int((expected >= 0).sum())
    block = matching._ROW_BLOCK
    try:
        matching._ROW_BLOCK = 64  # the mutual matches in row blocks too
        assert np.array_equal(matching.ratio_test(a, b, 0.8), ratio_matches(a, b, 0.8))
        for x, y in ((a, b), (b, a), (a[:130], b)):
            pairs, _ = matching.mutual_matches(x, y, 0.8)
            assert np.array_equal(pairs, mutual(ratio_matches(x, y, 0.8), ratio_matches(y, x, 0.8)))
    finally:
        matching._ROW_BLOCK = block
    assert np.all(matching.ratio_test(a, b[:1], 0.8) == -1)
    assert len(matching.mutual_matches(a[:1], b, 0.8)[0]) == 0


def test_sift_cache_detects_once_per_frame_and_budget() -> None:
    """A :class:`SiftCache` runs SIFT once per (frame, keypoint budget), returns what SIFT itself
    returns on the equalised image, and reads each frame once."""
    import cv2

    from worker.pipeline.sfm.matching import CLAHE_CLIP, CONTRAST_THRESHOLD, SiftCache

    rng = np.random.default_rng(2)
    images = {
        f: np.asarray(cv2.GaussianBlur(rng.integers(0, 255, (120, 160)).astype(np.uint8), (0, 0), 1.5), np.uint8)
        for f in range(2)
    }
    reads: list[int] = []

    def image(f: int) -> NDArray[np.uint8]:
        reads.append(f)
        return images[f]

    cache = SiftCache(image)
    first = cache.features(0, 200)
    assert cache.features(0, 200) is first and cache.computed == 1
    cache.features(0, 100)
    cache.features(1, 200)
    assert cache.computed == 3 and reads == [0, 1]
    clahe = cv2.createCLAHE(clipLimit=CLAHE_CLIP, tileGridSize=(8, 8))
    sift = cv2.SIFT.create(nfeatures=200, contrastThreshold=CONTRAST_THRESHOLD)
    kps, desc = sift.detectAndCompute(clahe.apply(images[0]), None)
    assert len(first.xy) == len(kps) > 50
    np.testing.assert_array_equal(first.xy, np.array([k.pt for k in kps], np.float32))
    np.testing.assert_array_equal(first.desc, desc)


def test_sift_tracks_stop_at_failure_skips_a_row_after_its_first_unverified_pair() -> None:
    """With ``stop_at_failure`` the pairs sharing a first frame are tried in order and the rest of
    that row is skipped after one fails verification: frame 0 matches its shifted copies 1 and 2,
    not the unrelated frame 3, so (0, 2) listed after (0, 3) is skipped; the other rows, and a
    failure at a row's end, leave the tracks exactly as matching every pair."""
    import cv2

    import worker.pipeline.sfm.matching as matching

    rng = np.random.default_rng(5)
    texture = np.asarray(cv2.GaussianBlur(rng.integers(0, 255, (260, 320)).astype(np.uint8), (0, 0), 1.2), np.uint8)
    other = np.asarray(cv2.GaussianBlur(rng.integers(0, 255, (260, 320)).astype(np.uint8), (0, 0), 1.2), np.uint8)
    images: dict[int, NDArray[np.uint8]] = {
        0: texture[20:220, 20:300],
        1: texture[24:224, 27:307],
        2: texture[28:228, 34:314],
        3: other[20:220, 20:300],
    }
    frames = [0, 1, 2, 3]
    order = [(0, 1), (0, 3), (0, 2), (1, 2)]
    full = matching.sift_tracks(images.__getitem__, frames, order, max_features=400)
    assert {(0, 1), (0, 2), (1, 2)} <= set(full.pairs) and (0, 3) not in full.pairs
    stopped = matching.sift_tracks(images.__getitem__, frames, order, max_features=400, stop_at_failure=True)
    assert set(stopped.pairs) == {(0, 1), (1, 2)}
    last = [(0, 1), (0, 2), (0, 3), (1, 2)]
    a = matching.sift_tracks(images.__getitem__, frames, last, max_features=400)
    b = matching.sift_tracks(images.__getitem__, frames, last, max_features=400, stop_at_failure=True)
    assert a.pairs == b.pairs
    for x, y in ((a.track, b.track), (a.frame, b.frame), (a.xy, b.xy)):
        np.testing.assert_array_equal(x, y)
