"""Tests of the calibration's speed-ups (issue 3): each must give the answer of the code it replaced.

* the closed-form 3 × 3 Cholesky inverse of the point blocks and the per-camera Gram products of the
  normal equations against NumPy's batched LAPACK and a plain per-observation sum;
* the step extension of the bundle adjuster (``bundle._expand``) on a Huber problem with gross
  outliers: the same optimum (or a lower cost) in fewer steps, and nothing changes where it is off;
* ``adjust(points_of=…)`` (local bundle adjustment over the points of the moving frames): the
  points seen by held frames alone stay, the moving poses come out as with every point;
* the SIFT pair matching on worker threads returns what one thread returns, the pooled detections
  with OpenCV's own threads off (and back on after; untouched in a forked child);
* the Gauss–Newton model's decrease read off the solved system equals the one through ``J δ``;
* ``sfm/parallel.py``'s forked map: the serial answer in order, a failed child's share redone here,
  and working inside a daemonic (billiard, Celery prefork) worker where ``multiprocessing`` refuses;
  the focal search and the fragments on two processes give what one gives.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from tests.fixtures import arc_scene
from tests.test_bundle import ring_scene
from tests.test_sfm_parts import aligned_errors
from worker.pipeline import threadpool
from worker.pipeline.sfm import bundle, export, matching, parallel
from worker.pipeline.sfm.adjust import adjust
from worker.pipeline.sfm.bundle import BundleLayout, BundleOptions, bundle_adjust, rotations_from_rvecs
from worker.pipeline.sfm.fragments import calibrate_fragments
from worker.pipeline.sfm.incremental import GrowOptions
from worker.pipeline.sfm.reconstruction import Reconstruction
from worker.pipeline.sfm.selfcal import search_focal
from worker.pipeline.sfm.threads import blas_threads


@pytest.fixture(autouse=True)
def _one_blas_thread() -> Iterator[None]:
    """As the stage runs (``sfm/threads.py``): OpenBLAS's threads crawl on shared cores."""
    with blas_threads(1):
        yield


def test_cholesky3_inverse_matches_lapack() -> None:
    rng = np.random.default_rng(0)
    A = rng.normal(size=(500, 3, 3))
    V = A @ A.transpose(0, 2, 1) + 1e-3 * np.eye(3)
    V[:10] *= 1e6  # scales as different as the points' are
    out = bundle._cholesky3_inverse(V)
    assert out is not None
    Linv, Vinv = out
    L = np.linalg.cholesky(V)
    np.testing.assert_allclose(Linv @ L, np.broadcast_to(np.eye(3), V.shape), atol=1e-9)
    np.testing.assert_allclose(np.triu(Linv, 1), 0.0)
    np.testing.assert_allclose(Vinv, np.linalg.inv(V), rtol=1e-8, atol=1e-12 * np.abs(np.linalg.inv(V)).max())
    bad = V.copy()
    bad[3] = np.diag([1.0, -1.0, 1.0])  # not positive definite
    assert bundle._cholesky3_inverse(bad) is None
    bad[3] = np.nan
    assert bundle._cholesky3_inverse(bad) is None


def test_normal_equation_blocks_match_per_observation_sums() -> None:
    """The per-camera Gram products (one BLAS call per camera) and the element-wise 3 × 3 point
    blocks equal the sums of the per-observation ``JᵀJ``; a camera without observations gets 0."""
    rng = np.random.default_rng(1)
    problem = ring_scene(n_cams=6, n_pts=40)
    keep = ~((problem.obs_cam == 4) | (rng.random(len(problem.obs_cam)) < 0.3))  # camera 4 unobserved
    problem = dataclasses.replace(
        problem, obs_cam=problem.obs_cam[keep], obs_pt=problem.obs_pt[keep], obs_xy=problem.obs_xy[keep]
    )
    lay = BundleLayout(problem, BundleOptions(refine=frozenset({"f", "k1"})))
    J = rng.normal(size=(lay.n_obs, 2, 8))
    expected = np.zeros((lay.n_cams, 8, 8))
    np.add.at(expected, lay.cam, J.transpose(0, 2, 1) @ J)
    np.testing.assert_allclose(lay.camera_gram(J), expected, rtol=1e-12, atol=1e-12)
    assert not lay.camera_gram(J)[4].any()
    Jp = rng.normal(size=(lay.n_obs, 2, 3))
    np.testing.assert_allclose(bundle._gram3(Jp), Jp.transpose(0, 2, 1) @ Jp, rtol=1e-12, atol=1e-14)


def _outlier_problem() -> bundle.BundleProblem:
    """24 frames 2° apart, tracks three frames long (as a video's key-frames have many), 0.3 px
    noise and 20 % of the observations 6 px off; poses (but frame 0), points and f perturbed."""
    scene = arc_scene(n_frames=24, step_deg=2.0, n_points=1500, half_width=2.0, focal=700.0, size=(640, 480))
    rng = np.random.default_rng(3)
    first = rng.integers(-2, 24, len(scene.points))
    f = np.arange(24)[:, None]
    cam, pt = np.nonzero(scene.visibility() & (f >= first) & (f < first + 3))
    rvecs = bundle.rvecs_from_rotations(scene.R)
    xy = bundle.project(scene.params, rvecs[cam], scene.t[cam], scene.points[pt])
    bad = rng.random(len(cam)) < 0.2
    angle = rng.uniform(0, 2 * np.pi, bad.sum())
    xy += rng.normal(0, 0.3, xy.shape)
    xy[bad] += 6.0 * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    dR = rotations_from_rvecs(rng.normal(0, np.radians(0.3), (24, 3)))
    dR[0] = np.eye(3)
    R = dR @ scene.R
    C = -np.einsum("fji,fj->fi", scene.R, scene.t) + np.r_[[np.zeros(3)], rng.normal(0, 0.02, (23, 3))]
    return bundle.BundleProblem(
        params=scene.params * np.array([1.02, 1, 1, 1, 1]),
        rvecs=bundle.rvecs_from_rotations(R),
        tvecs=-np.einsum("fij,fj->fi", R, C),
        points=scene.points + rng.normal(0, 0.02, scene.points.shape),
        obs_cam=cam.astype(np.int64),
        obs_pt=pt.astype(np.int64),
        obs_xy=xy,
    )


def _cost(result: bundle.BundleResult, scale_px: float) -> float:
    return bundle._robust("huber", result.residuals, scale_px**2).cost


def test_step_extension_reaches_the_optimum_in_fewer_steps(monkeypatch: pytest.MonkeyPatch) -> None:
    """Huber with a 3 px scale over 6 px outliers on short tracks: the IRLS tail, where plain steps
    gain about twice what the model predicts, each a tiny fraction of the cost. With the extension
    the solver stops on the same test at a cost no higher, in far fewer steps (28 against 50)."""
    start = _outlier_problem()
    opts = BundleOptions(refine=frozenset({"f"}), loss="huber", loss_scale_px=3.0, max_nfev=200, ftol=1e-9)
    extended = bundle_adjust(start, opts)
    monkeypatch.setattr(bundle, "_EXPAND_RATIO", np.inf)
    plain = bundle_adjust(start, opts)
    assert extended.success and plain.success, (extended.message, plain.message)
    assert extended.nfev < 0.75 * plain.nfev, (extended.nfev, plain.nfev)
    assert _cost(extended, 3.0) <= _cost(plain, 3.0) * (1 + 1e-9), (_cost(extended, 3.0), _cost(plain, 3.0))


def test_short_runs_are_never_extended(monkeypatch: pytest.MonkeyPatch) -> None:
    """The local adjustments (≤ 8 steps from λ = 1e-3) take exactly the steps they took before
    the extension: λ falls at most 3× per accepted step, so it cannot reach the extension's
    damping bound within them."""
    assert bundle._LAMBDA0 / 3.0**8 > bundle._EXPAND_LAMBDA
    start = _outlier_problem()
    short = BundleOptions(refine=frozenset({"f"}), loss="huber", loss_scale_px=3.0, max_nfev=8, ftol=1e-9)
    gated = bundle_adjust(start, short)
    monkeypatch.setattr(bundle, "_EXPAND_RATIO", np.inf)
    np.testing.assert_array_equal(gated.residuals, bundle_adjust(start, short).residuals)


def test_expand_never_raises_the_cost() -> None:
    start = _outlier_problem()
    lay = BundleLayout(start, BundleOptions(refine=frozenset({"f"})))
    x = lay.x0
    rng = np.random.default_rng(3)
    for scale in (1e-4, 1e-2, 1.0):
        step = scale * rng.normal(size=x.shape) * np.abs(x).clip(1e-3)
        lin = lay.linearise(x + step, jac=False)
        rob = bundle._robust("huber", lin.e, 9.0)
        best_x, best_lin, best_rob = bundle._expand(lay, x, step, (lin, rob), "huber", 9.0, np.zeros(0, np.intp))
        assert best_rob.cost <= rob.cost and best_lin.behind <= lin.behind
        np.testing.assert_allclose(best_lin.e, lay.linearise(best_x, jac=False).e)


def test_adjust_points_of_moving_frames() -> None:
    """Frames 0–19 of a banded video, 0–14 held, 15–19 moving: with ``points_of`` the points that
    only held frames see stay where they were, the others and the moving poses come out as with
    every point in the problem (they are coupled to nothing that moves)."""
    scene = arc_scene(n_frames=20, step_deg=1.5, n_points=800, half_width=2.0, focal=700.0, size=(640, 480))
    rng = np.random.default_rng(5)
    start = rng.integers(-7, 20, len(scene.points))
    f = np.arange(20)[:, None]
    table = scene.tracks(seen=scene.visibility() & (f >= start) & (f < start + 8))
    recon = Reconstruction.empty(table, scene.params)
    for k in range(20):
        dR = rotations_from_rvecs(rng.normal(0, np.radians(0.2), 3))[0] if k >= 15 else np.eye(3)
        recon.set_pose(k, dR @ scene.R[k], scene.t[k] + (rng.normal(0, 0.01, 3) if k >= 15 else 0.0))
    recon.points[:] = scene.points + rng.normal(0, 0.01, scene.points.shape)
    recon.has_point[:] = True
    held, moving = list(range(15)), list(range(15, 20))
    full, local = recon.copy(), recon.copy()
    adjust(table, full, held + moving, fixed_frames=held, max_nfev=30, ftol=1e-12)
    summary = adjust(table, local, held + moving, fixed_frames=held, max_nfev=30, ftol=1e-12, points_of=moving)
    seen_moving = np.zeros(len(scene.points), bool)
    seen_moving[table.track[np.isin(table.frame, moving)]] = True
    assert 0 < summary.points == int(np.sum(seen_moving & (np.bincount(table.track, minlength=800) >= 2)))
    np.testing.assert_array_equal(local.points[~seen_moving], recon.points[~seen_moving])
    np.testing.assert_allclose(local.points[seen_moving], full.points[seen_moving], atol=1e-7)
    np.testing.assert_allclose(local.rvecs[moving], full.rvecs[moving], atol=1e-9)
    np.testing.assert_allclose(local.tvecs[moving], full.tvecs[moving], atol=1e-8)
    np.testing.assert_allclose(local.rvecs[moving], bundle.rvecs_from_rotations(scene.R)[moving], atol=1e-7)


def test_threaded_sift_tracks_equal_one_thread(monkeypatch: pytest.MonkeyPatch) -> None:
    """Detections and pairs on worker threads: the same tracks, positions and pair counts."""
    rng = np.random.default_rng(4)
    base = cv2.GaussianBlur(rng.integers(0, 255, (260, 340)).astype(np.uint8), (0, 0), 1.6)
    images: dict[int, NDArray[np.uint8]] = {
        f: np.ascontiguousarray(base[10:250, 4 * f : 4 * f + 300], dtype=np.uint8) for f in range(5)
    }
    pairs = [(a, b) for a in range(5) for b in range(a + 1, 5)]

    def run(threads: int) -> matching.NewTracks:
        monkeypatch.setattr(threadpool, "THREADS", threads)
        return matching.sift_tracks(matching.SiftCache(images.__getitem__), list(range(5)), pairs, max_features=400)

    one, two = run(1), run(2)
    assert len(one.track) > 200 and one.pairs == two.pairs
    for a, b in ((one.track, two.track), (one.frame, two.frame), (one.xy, two.xy)):
        np.testing.assert_array_equal(a, b)


def test_pooled_detections_turn_opencv_threads_off_and_back_on(monkeypatch: pytest.MonkeyPatch) -> None:
    """Detections on two worker threads run with OpenCV's own threads off and find what one
    thread with them on finds; the count is restored after, and a forked child's is left alone."""
    rng = np.random.default_rng(5)
    images = {f: cv2.GaussianBlur(rng.integers(0, 255, (240, 320)).astype(np.uint8), (0, 0), 1.5) for f in range(4)}
    seen: list[int] = []
    detect = matching.SiftCache._detect

    def spy(self: matching.SiftCache, gray: NDArray[np.uint8], n: int) -> matching.Features:
        seen.append(cv2.getNumThreads())
        return detect(self, gray, n)

    monkeypatch.setattr(matching.SiftCache, "_detect", spy)
    before = cv2.getNumThreads()
    assert before > 1, "OpenCV runs single-threaded here: nothing to test"
    pooled, alone = matching.SiftCache(images.__getitem__), matching.SiftCache(images.__getitem__)
    pooled.prefetch(range(4), 300, threads=2)
    assert seen == [1, 1, 1, 1] and cv2.getNumThreads() == before
    seen.clear()
    alone.prefetch(range(4), 300, threads=1)
    assert seen == [before] * 4
    for f in range(4):
        np.testing.assert_array_equal(pooled.features(f, 300).xy, alone.features(f, 300).xy)
        np.testing.assert_array_equal(pooled.features(f, 300).desc, alone.features(f, 300).desc)
    seen.clear()
    monkeypatch.setattr(parallel, "_forked_child", True)
    matching.SiftCache(images.__getitem__).prefetch(range(4), 300, threads=2)
    assert seen == [before] * 4


def test_solved_model_decrease_equals_the_jacobian_one() -> None:
    """``½ (λ δᵀDδ − gᵀδ)`` of the solved step is ``−(gᵀδ + ½ δᵀHδ)`` through ``J δ`` (ring scene
    perturbed, f and k1 free, several dampings, k1 held by the active set in one)."""
    problem = ring_scene(n_cams=8, n_pts=200, seed=7)
    lay = BundleLayout(problem, BundleOptions(refine=frozenset({"f", "k1"})))
    lin = lay.linearise(lay.x0 + 1e-3 * np.random.default_rng(7).standard_normal(lay.n_params))
    normal = bundle._NormalEquations(lay, lin, bundle._robust("huber", lin.e, 1.0))
    for lam, held in ((1e-3, False), (1e-8, False), (10.0, True)):
        active = np.ones(lay.n_camera_side, bool)
        active[1] = not held
        step = normal.solve(lam, active)
        assert step is not None and (step[1] == 0.0) == held
        through_j = normal.model_decrease(step)
        assert through_j > 0
        assert normal.solved_decrease == pytest.approx(through_j, rel=1e-8)


def _square(x: int) -> tuple[int, int]:
    return x * x, os.getpid()


@pytest.mark.parametrize(("n", "processes"), [(0, 2), (1, 2), (5, 1), (5, 2), (6, 3), (3, 8)])
def test_fork_map_is_the_serial_map(n: int, processes: int, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(parallel, "cores", lambda: 8)
    out = parallel.fork_map(_square, list(range(n)), processes)
    assert [v for v, _ in out] == [x * x for x in range(n)]
    pids = {pid for _, pid in out}
    assert (len(pids) > 1) == (n > 1 and processes > 1)  # the work was shared between processes
    assert parallel.shares(6, 2) == [[0, 2, 4], [1, 3, 5]] and parallel.shares(2, 5) == [[0], [1]]


def test_fork_map_redoes_a_failed_childs_share(monkeypatch: pytest.MonkeyPatch) -> None:
    """A child that raises (or dies) does not lose its items: this process computes them."""
    monkeypatch.setattr(parallel, "cores", lambda: 8)
    me = os.getpid()

    def only_here(x: int) -> int:
        if os.getpid() != me:
            if x == 1:
                raise RuntimeError("child failure")
            os._exit(3)  # a child that dies without reporting
        return 10 * x

    assert parallel.fork_map(only_here, [0, 1, 2, 3], 3) == [0, 10, 20, 30]
    monkeypatch.setattr(parallel, "cores", lambda: 1)  # one core: no fork at all
    assert {pid for _, pid in parallel.fork_map(_square, [1, 2, 3], 2)} == {me}
    assert parallel.fork_map(lambda x: x + 1, [1, 2], 2) == [2, 3]  # a lambda: nothing is pickled but results


def _fork_files() -> set[str]:
    return {p.name for p in Path(tempfile.gettempdir()).glob("apadana-fork-*.pkl")}


def test_fork_map_kills_and_reaps_its_children_when_this_share_raises(monkeypatch: pytest.MonkeyPatch) -> None:
    """A cancellation or time limit raised in this process (here: its own share fails) does not
    wait for the children's shares: they are killed and reaped, and their files removed."""
    monkeypatch.setattr(parallel, "cores", lambda: 8)
    me = os.getpid()
    before = _fork_files()
    forked: list[int] = []
    fork = os.fork

    def recording_fork() -> int:
        pid = fork()
        if pid:
            forked.append(pid)
        return pid

    monkeypatch.setattr(parallel.os, "fork", recording_fork)

    def slow_elsewhere(x: int) -> int:
        if os.getpid() != me:
            time.sleep(60)  # a child still at work
        elif x == 0:
            raise KeyboardInterrupt("cancelled")
        return x

    t0 = time.perf_counter()
    with pytest.raises(KeyboardInterrupt):
        parallel.fork_map(slow_elsewhere, [0, 1, 2], 3)
    assert time.perf_counter() - t0 < 10  # the children's 60 s were not awaited
    assert len(forked) == 2
    for pid in forked:  # reaped: no zombie left behind
        with pytest.raises(ChildProcessError):
            os.waitpid(pid, os.WNOHANG)
    assert _fork_files() <= before


def _in_daemonic_worker(n: int) -> tuple[str, list[int], int, int]:
    """Runs in a billiard pool worker (as a Celery prefork child): multiprocessing's refusal, then fork_map."""
    import multiprocessing

    try:
        child = multiprocessing.Process(target=os.getpid)
        child.start()
        child.join()
        refused = "started"
    except AssertionError as exc:
        refused = str(exc)
    out = parallel.fork_map(_square, list(range(n)), 2)
    return refused, [v for v, _ in out], len({pid for _, pid in out}), os.getpid()


def test_fork_map_inside_a_celery_prefork_child() -> None:
    """Celery's prefork pool runs tasks in daemonic billiard processes, where ``multiprocessing``
    (billiard sets its current process) refuses to start children; the forked map still shares
    the work and returns the serial answer there."""
    billiard = pytest.importorskip("billiard")
    with billiard.Pool(1) as pool:
        refused, values, n_pids, worker = pool.apply(_in_daemonic_worker, (6,))
    assert "daemonic processes are not allowed to have children" in refused
    assert values == [x * x for x in range(6)] and n_pids == min(2, parallel.cores()) and worker != os.getpid()


def _delivered(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Force two usable cores and record how many results each forked child delivered (the map
    would otherwise hide a child that never delivers by computing its share here)."""
    monkeypatch.setattr(parallel, "cores", lambda: 8)
    counts: list[int] = []
    collect = parallel._collect

    def spy(child: parallel._Child) -> list[object] | None:
        got = collect(child)
        counts.append(-1 if got is None else len(got))
        return got

    monkeypatch.setattr(parallel, "_collect", spy)
    return counts


def test_focal_search_on_two_processes_equals_one(monkeypatch: pytest.MonkeyPatch) -> None:
    scene = arc_scene(n_frames=6, step_deg=5.0, n_points=300, seed=5)
    table = scene.tracks(0.5, seed=5)
    w, h = scene.size
    one = search_focal(table, list(range(6)), w, h, GrowOptions(), processes=1)
    delivered = _delivered(monkeypatch)
    two = search_focal(table, list(range(6)), w, h, GrowOptions(), processes=2)
    assert delivered == [2]  # the child computed half of the four inner trials; the outer one ran here
    assert one == two
    assert abs(one.focal_px / scene.params[0] - 1) < 0.25  # the grid (0.6 … 8.5 widths) brackets 800 px
    # 800 px lies below the inner values (1 … 5 widths of 1000 px): the search went out to 0.6, not to 8.5
    assert [round(f) for f, _ in one.tried] == [600, 1000, 1700, 2900, 5000]


def test_focal_search_goes_out_while_the_best_is_at_its_edge() -> None:
    """A near-orthographic camera (6000 px for 1000 px, past the inner grid values): the search
    adds the outer values one at a time on the side of the lowest cost, and stops there with
    the minimum bracketed by higher costs."""
    scene = arc_scene(n_frames=6, step_deg=5.0, n_points=300, seed=5, focal=6000.0)
    w, h = scene.size
    found = search_focal(scene.tracks(0.5, seed=5), list(range(6)), w, h, GrowOptions())
    assert [round(f) for f, _ in found.tried] == [1000, 1700, 2900, 5000, 8500]
    costs = [c for _, c in found.tried]
    best = costs.index(min(costs))
    assert 0 < best < len(costs) - 1  # bracketed
    assert abs(found.focal_px / 6000.0 - 1) < 0.3


def test_parallel_fragments_start_from_the_first_and_do_not_depend_on_processes(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Three overlapping fragments of an arc: after the first, the others from its focal length;
    one or two processes give the same fragments, each accurate (true focal 800 px, started at 860)."""
    scene = arc_scene(n_frames=16, step_deg=4.0, n_points=500, half_width=2.0, seed=9)
    table = scene.tracks(0.3, seed=9)
    frags = [list(range(0, 7)), list(range(4, 11)), list(range(8, 16))]
    start = scene.params.copy()
    start[0] = 860.0
    one = calibrate_fragments(table, frags, start, GrowOptions(), processes=1, parallel=True)
    delivered = _delivered(monkeypatch)
    two = calibrate_fragments(table, frags, start, GrowOptions(), processes=2, parallel=True)
    assert delivered == [1]  # the third fragment came from the child
    for a, b, frames in zip(one, two, frags, strict=True):
        assert a.result is not None and b.result is not None and a.index == b.index
        assert a.registered == b.registered and sorted(a.registered) == frames
        np.testing.assert_array_equal(a.result.recon.rvecs, b.result.recon.rvecs)
        np.testing.assert_array_equal(a.result.recon.points, b.result.recon.points)
        assert abs(a.focal_px / 800.0 - 1) < 0.02, a.focal_px
        size = scene.centres().std(axis=0).sum()
        rot, centre = aligned_errors(a.result.recon, scene, np.asarray(frames), size=size)
        assert rot < 0.2 and centre < 5e-3, (rot, centre)


def test_point_colours_come_from_the_first_listed_keyframe() -> None:
    """``observation_colours`` (the stage samples them on a background thread) gives each
    observation its nearest pixel, and ``to_model`` colours a point from the first listed
    key-frame that sees it: every point's colour is checked against the images directly."""
    scene = arc_scene(n_frames=6, step_deg=5.0, n_points=300, seed=3)
    table = scene.tracks(0.0)
    recon = Reconstruction.empty(table, scene.params)
    for f in range(6):
        recon.set_pose(f, scene.R[f], scene.t[f])
    recon.points[:] = scene.points
    recon.has_point[:] = True
    rng = np.random.default_rng(3)
    w, h = scene.size
    images = {f: rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for f in range(6)}
    names = [f"f{i}.png" for i in range(6)]
    kf = [4, 0, 2]
    model = export.to_model(
        table, recon, names, w, h, kf, obs_rgb=export.observation_colours(table, kf, images.__getitem__)
    )
    assert len(model.points) > 250
    for pid, point in model.points.items():
        t = pid - 1
        frame = next((f for f in kf if t in set(table.frame_tracks(f).tolist())), None)
        if frame is None:  # no listed key-frame sees it
            assert point.rgb == (0, 0, 0)
            continue
        o = table.frame_obs(frame)[table.frame_tracks(frame) == t][0]
        x, y = np.clip(np.rint(table.xy[o]).astype(int), 0, [w - 1, h - 1])
        assert point.rgb == tuple(int(c) for c in images[frame][y, x]), (pid, frame)


def test_background_work_is_awaited_when_the_block_raises() -> None:
    """The calibration's colour sampling thread (``calibrate.in_background``) is finished, not
    left running, when the stage fails or is cancelled after starting it."""
    from worker.pipeline.calibrate import in_background

    done: list[int] = []

    def slow() -> int:
        time.sleep(0.3)
        done.append(1)
        return 1

    with pytest.raises(RuntimeError), in_background(slow) as future:
        raise RuntimeError("the stage failed")
    assert done == [1] and future.done()
    with in_background(slow) as future:
        assert future.result() == 1
