"""Tests of our bundle adjuster (``worker/pipeline/sfm/bundle.py``) on synthetic scenes.

* the analytic sparse Jacobian (every block: rotation, centre, the scale-holding sphere
  coordinates, points, f, cx, cy, k1, k2) against central finite differences;
* a noise-free ring of 20 cameras around 500 points, started perturbed, converges to zero error
  and recovers poses (after a similarity alignment: the gauge) and the intrinsics;
* with 0.5 px noise the error is the noise floor and poses and focal length stay accurate;
* 5 % gross outliers (20 px) pull plain least squares, not the robust loss;
* |k1|, |k2| ≤ k_bounds holds where the data wants more; a scipy cross-check of optimality;
* ``sfm/adjust.py`` over a video-like (banded) visibility: only the named frames move, the held
  ones and the points outside stay, and the shared focal length is recovered;
* the chunked Schur-complement accumulation against the dense product (banded and scattered rows).
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest
import scipy.optimize
from numpy.typing import NDArray

from tests.fixtures import arc_scene
from worker.pipeline.sfm.adjust import adjust
from worker.pipeline.sfm.bundle import (
    BundleLayout,
    BundleOptions,
    BundleProblem,
    BundleResult,
    _SchurChunks,
    bundle_adjust,
    camera_centres,
    project,
    reprojection_errors,
    rotations_from_rvecs,
    rvecs_from_rotations,
)
from worker.pipeline.sfm.reconstruction import Reconstruction

TRUE_PARAMS = np.array([800.0, 640.0, 480.0, -0.12, 0.04])  # a 1280 × 960 image, 77° across
ALL = frozenset({"f", "pp", "k1", "k2"})
NO_PP = frozenset({"f", "k1", "k2"})

# --------------------------------------------------------------------------------------------
# helpers


def look_at(centres: NDArray[np.float64], target: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, 3, 3) cam_from_world rotations of cameras at ``centres`` looking at ``target`` (z up)."""
    z = target - centres
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    x = np.cross(np.array([0.0, 0.0, -1.0]), z)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def ring_scene(
    n_cams: int = 20, n_pts: int = 500, seed: int = 0, params: NDArray[np.float64] = TRUE_PARAMS
) -> BundleProblem:
    """Cameras on a (wavy) ring of radius 5 looking at points in [-1.5, 1.5]³ (scene size 3); every
    camera sees every point; exact observations."""
    rng = np.random.default_rng(seed)
    a = np.linspace(0, 2 * np.pi, n_cams, endpoint=False)
    centres = np.stack([5 * np.cos(a), 5 * np.sin(a), 1.0 + 0.3 * np.sin(3 * a)], axis=1)
    R = look_at(centres, np.zeros(3))
    points = rng.uniform(-1.5, 1.5, (n_pts, 3))
    cam, pt = (g.reshape(-1) for g in np.meshgrid(np.arange(n_cams), np.arange(n_pts), indexing="ij"))
    rvecs = rvecs_from_rotations(R)
    tvecs = -np.einsum("nij,nj->ni", R, centres)
    xy = project(params, rvecs[cam], tvecs[cam], points[pt])
    return BundleProblem(params.copy(), rvecs, tvecs, points, cam.astype(np.int64), pt.astype(np.int64), xy)


def perturbed(truth: BundleProblem, seed: int = 1, pp_error_px: float = 3.0) -> BundleProblem:
    """A start: ~1° rotation, 1.3 % (of the scene) centre and point errors, f +5 %, pp off by
    ``pp_error_px``, k = 0; camera 0 exact."""
    rng = np.random.default_rng(seed)
    n = len(truth.rvecs)
    R = rotations_from_rvecs(truth.rvecs)
    dR = rotations_from_rvecs(rng.normal(0, np.radians(1.0), (n, 3)))
    centres = camera_centres(truth.rvecs, truth.tvecs) + rng.normal(0, 0.04, (n, 3))
    R = dR @ R
    R[0], centres[0] = rotations_from_rvecs(truth.rvecs[0])[0], camera_centres(truth.rvecs[:1], truth.tvecs[:1])[0]
    params = truth.params * np.array([1.05, 1, 1, 0, 0]) + np.array([0, pp_error_px, -pp_error_px, 0, 0])
    return dataclasses.replace(
        truth,
        params=params,
        rvecs=rvecs_from_rotations(R),
        tvecs=-np.einsum("nij,nj->ni", R, centres),
        points=truth.points + rng.normal(0, 0.04, truth.points.shape),
    )


def with_noise(problem: BundleProblem, sigma: float, seed: int = 2) -> BundleProblem:
    rng = np.random.default_rng(seed)
    return dataclasses.replace(problem, obs_xy=problem.obs_xy + rng.normal(0, sigma, problem.obs_xy.shape))


def pose_errors(est: BundleProblem, truth: BundleProblem) -> tuple[float, float]:
    """Largest rotation error (degrees) and centre error (fraction of the scene size, 3) after the
    similarity (Umeyama / H&Z) that best maps the estimated centres onto the true ones: the gauge."""
    ce, ct = camera_centres(est.rvecs, est.tvecs), camera_centres(truth.rvecs, truth.tvecs)
    me, mt = ce.mean(axis=0), ct.mean(axis=0)
    u, s, vt = np.linalg.svd((ct - mt).T @ (ce - me))
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    Q = u @ d @ vt  # true_from_est rotation
    scale = float(np.trace(np.diag(s) @ d) / np.sum((ce - me) ** 2))
    aligned = scale * (ce - me) @ Q.T + mt
    centre_err = float(np.linalg.norm(aligned - ct, axis=1).max()) / 3.0
    Rd = rotations_from_rvecs(est.rvecs) @ Q.T @ rotations_from_rvecs(truth.rvecs).transpose(0, 2, 1)
    angle = np.degrees(np.arccos(np.clip((np.trace(Rd, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    return float(angle.max()), centre_err


def expected_rmse(result: BundleResult, n_free: int, sigma: float) -> float:
    """RMS 2-D error of the least-squares fit for per-coordinate noise σ: σ √(2 (1 − n/2M))."""
    m = len(result.residuals)
    return sigma * np.sqrt(2 * (1 - n_free / (2 * m)))


# --------------------------------------------------------------------------------------------
# tests


@pytest.mark.parametrize(
    "options",
    [
        BundleOptions(refine=ALL),  # camera 0 held, the farthest camera on a sphere (scale held)
        BundleOptions(refine=ALL, fixed_cameras=(2, 4)),
        BundleOptions(refine=frozenset({"pp", "k2"}), fix_scale=False),  # free gauge
    ],
)
def test_jacobian_matches_central_differences(options: BundleOptions) -> None:
    truth = ring_scene(n_cams=5, n_pts=12, seed=3)
    rng = np.random.default_rng(4)
    problem = with_noise(perturbed(truth, seed=5), 2.0)
    problem.params[3:] = [0.2, -0.1]
    problem.rvecs[3] = [1e-6, -2e-6, 5e-7]  # exercise the small-angle series
    keep = rng.random(len(problem.obs_cam)) < 0.7  # not every camera sees every point
    problem = dataclasses.replace(
        problem, obs_cam=problem.obs_cam[keep], obs_pt=problem.obs_pt[keep], obs_xy=problem.obs_xy[keep]
    )
    layout = BundleLayout(problem, options)
    x = layout.x0
    J = layout.jacobian(x).toarray()
    assert J.shape == (2 * len(problem.obs_cam), layout.n_params)
    h = 1e-6 * np.maximum(1.0, np.abs(x))
    fd = np.empty_like(J)
    for j in range(len(x)):
        xp, xm = x.copy(), x.copy()
        xp[j] += h[j]
        xm[j] -= h[j]
        fd[:, j] = (layout.residuals(xp) - layout.residuals(xm)) / (2 * h[j])
    col = np.linalg.norm(J, axis=0)
    observed = col > 0
    rel = np.linalg.norm(J - fd, axis=0)[observed] / col[observed]
    assert rel.max() < 1e-5, f"worst column {np.argmax(rel)}: {rel.max():.2e}"
    assert np.all(fd[:, ~observed] == 0)  # points nobody sees in this subset
    # the residuals are the RADIAL projection minus the observation, in observation order
    expected = project(
        problem.params, problem.rvecs[problem.obs_cam], problem.tvecs[problem.obs_cam], problem.points[problem.obs_pt]
    )
    np.testing.assert_allclose(layout.residuals(x).reshape(-1, 2), expected - problem.obs_xy, atol=1e-9)


def test_noise_free_ring_converges_exactly() -> None:
    truth = ring_scene()
    start = perturbed(truth)
    result = bundle_adjust(start, BundleOptions(refine=ALL, loss="linear"))
    assert result.success, result.message
    assert result.rmse_before > 20 and result.rmse_after < 1e-6, (result.rmse_before, result.rmse_after)
    est = result.problem
    rot, centre = pose_errors(est, truth)
    assert rot < 0.01 and centre < 1e-4, (rot, centre)
    np.testing.assert_allclose(est.params[0], truth.params[0], rtol=1e-6)
    np.testing.assert_allclose(est.params[1:3], truth.params[1:3], atol=1e-4)
    np.testing.assert_allclose(est.params[3:], truth.params[3:], atol=1e-6)
    # the default gauge: camera 0 held, the camera farthest from it keeps its distance
    np.testing.assert_array_equal(est.rvecs[0], start.rvecs[0])
    np.testing.assert_allclose(est.tvecs[0], start.tvecs[0], atol=1e-12)
    c_start, c_est = camera_centres(start.rvecs, start.tvecs), camera_centres(est.rvecs, est.tvecs)
    d_start, d_est = (np.linalg.norm(c - c[0], axis=1) for c in (c_start, c_est))
    far = int(np.argmax(d_start))
    assert d_est[far] == pytest.approx(d_start[far], rel=1e-12)
    np.testing.assert_allclose(reprojection_errors(est), np.linalg.norm(result.residuals, axis=1), atol=1e-9)
    assert result.nfev < 50 and result.time_s > 0


def test_noisy_ring_reaches_the_noise_floor() -> None:
    """0.5 px noise; the principal point starts (and stays) exact, since on a ring a shift of cy
    is nearly the same as tilting every camera (a weak mode: 1.7 px ≈ 0.12° here when refined)."""
    truth = ring_scene()
    start = with_noise(perturbed(truth, pp_error_px=0.0), 0.5)
    result = bundle_adjust(start, BundleOptions(refine=NO_PP))
    assert result.success, result.message
    n_free = 3 + 6 * 20 - 7 + 3 * 500
    assert result.rmse_after == pytest.approx(expected_rmse(result, n_free, 0.5), rel=0.03)
    rot, centre = pose_errors(result.problem, truth)
    assert rot < 0.1 and centre < 1e-3, (rot, centre)
    assert abs(result.problem.params[0] / truth.params[0] - 1) < 0.005


def test_robust_loss_ignores_gross_outliers() -> None:
    truth = ring_scene()
    start = with_noise(perturbed(truth, pp_error_px=0.0), 0.5)
    rng = np.random.default_rng(7)
    bad = rng.random(len(start.obs_xy)) < 0.05
    angle = rng.uniform(0, 2 * np.pi, bad.sum())
    start.obs_xy[bad] += 20.0 * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    robust = bundle_adjust(start, BundleOptions(refine=NO_PP, loss="huber", loss_scale_px=1.0))
    plain = bundle_adjust(start, BundleOptions(refine=NO_PP, loss="linear"))
    (rot_r, centre_r), (rot_p, centre_p) = (pose_errors(r.problem, truth) for r in (robust, plain))
    f_r, f_p = (abs(r.problem.params[0] / truth.params[0] - 1) for r in (robust, plain))
    assert rot_r < 0.1 and f_r < 0.005, (rot_r, f_r)
    assert rot_r < 0.5 * rot_p and centre_r < 0.5 * centre_p and f_r < 0.5 * f_p, (rot_r, rot_p, f_r, f_p)
    inlier_rmse = np.sqrt(np.mean(np.sum(robust.residuals[~bad] ** 2, axis=1)))
    assert inlier_rmse < 0.5 * np.sqrt(2) * 1.05, inlier_rmse


def test_distortion_bounds_hold() -> None:
    truth = ring_scene(n_pts=200, params=np.array([800.0, 320.0, 240.0, 0.3, -0.25]))
    start = perturbed(truth)
    start.params[3:] = [0.9, 0.9]  # outside the bounds: clipped onto them
    result = bundle_adjust(start, BundleOptions(refine=ALL, k_bounds=0.1, loss="linear"))
    k1, k2 = result.problem.params[3:]
    assert abs(k1) <= 0.1 and abs(k2) <= 0.1
    assert k1 == pytest.approx(0.1)  # the data pushes k1 onto its bound
    assert result.rmse_after < result.rmse_before
    # only the named intrinsics vary
    held = bundle_adjust(perturbed(truth), BundleOptions(refine=frozenset({"k1"}), max_nfev=5))
    np.testing.assert_array_equal(held.problem.params[:3], perturbed(truth).params[:3])
    assert held.problem.params[4] == 0.0


def test_solution_is_a_least_squares_optimum() -> None:
    """scipy's trust-region solver, fed our sparse Jacobian, finds nothing lower from our solution."""
    truth = ring_scene(n_cams=8, n_pts=60, seed=9)
    start = with_noise(perturbed(truth, seed=10), 1.0)
    options = BundleOptions(refine=ALL, loss="linear")
    ours = bundle_adjust(start, options)
    layout = BundleLayout(ours.problem, options)
    cost = 0.5 * np.sum(ours.residuals**2)
    check = scipy.optimize.least_squares(
        layout.residuals, layout.x0, jac=layout.jacobian, method="trf", x_scale="jac", tr_solver="lsmr", max_nfev=20
    )
    assert check.cost > cost * (1 - 1e-6)


def test_adjust_banded_video_subset() -> None:
    """40 frames 1.5° apart, tracks living 12 frames (a banded camera graph, as from video). Adjust
    frames 10–29 with 10–12 held, from perturbed poses, points and f: the moving frames come back
    (noise-free: exactly), frames outside keep their (perturbed) poses, and points seen fewer
    than twice among the frames are left alone."""
    scene = arc_scene(n_frames=40, step_deg=1.5, n_points=1500, half_width=2.0, focal=700.0, size=(640, 480))
    rng = np.random.default_rng(21)
    start = rng.integers(-11, 40, len(scene.points))
    f = np.arange(40)[:, None]
    table = scene.tracks(seen=scene.visibility() & (f >= start) & (f < start + 12))
    recon = Reconstruction.empty(table, scene.params * np.array([1.03, 1, 1, 1, 1]))
    R_true, t_true = scene.R.copy(), scene.t.copy()
    for k in range(40):
        dR = rotations_from_rvecs(rng.normal(0, np.radians(0.3), 3))[0]
        C = scene.centres()[k] + rng.normal(0, 0.02, 3)
        R = R_true[k] if k in (10, 11, 12) else dR @ R_true[k]
        recon.set_pose(k, R, scene.t[k] if k in (10, 11, 12) else -R @ C)
    recon.points[:] = scene.points + rng.normal(0, 0.02, scene.points.shape)
    recon.has_point[:] = True
    before = recon.copy()
    frames = np.arange(10, 30)
    summary = adjust(table, recon, frames, refine=frozenset({"f"}), fixed_frames=[10, 11, 12], max_nfev=100)
    assert summary.cameras == 20 and summary.rmse_before > 5 and summary.rmse_after < 1e-6, summary
    assert recon.params[0] == pytest.approx(700.0, rel=1e-7)
    for k in range(40):
        if k in frames:  # three held frames fix the gauge completely: the poses are the true ones
            Rk = rotations_from_rvecs(recon.rvecs[k])[0]
            assert np.degrees(np.arccos(np.clip((np.trace(Rk @ R_true[k].T) - 1) / 2, -1, 1))) < 1e-5
            np.testing.assert_allclose(recon.tvecs[k], t_true[k], atol=1e-6)
        else:
            np.testing.assert_array_equal(recon.rvecs[k], before.rvecs[k])
            np.testing.assert_array_equal(recon.tvecs[k], before.tvecs[k])
    inside = np.isin(table.frame, frames)
    counts = np.bincount(table.track[inside], minlength=len(scene.points))
    np.testing.assert_array_equal(recon.points[counts < 2], before.points[counts < 2])
    np.testing.assert_allclose(recon.points[counts >= 2], scene.points[counts >= 2], atol=1e-6)


def test_project_broadcasts_a_single_pose_cleanly() -> None:
    rng = np.random.default_rng(3)
    X = rng.uniform(-1, 1, (10, 3)) + np.array([0.0, 0.0, 5.0])
    rvec, tvec = np.array([0.1, -0.2, 0.05]), np.array([0.3, 0.0, 0.1])
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        one = project(TRUE_PARAMS, rvec, tvec, X)
    np.testing.assert_array_equal(one, project(TRUE_PARAMS, np.tile(rvec, (10, 1)), np.tile(tvec, (10, 1)), X))


@pytest.mark.parametrize("shuffle", [False, True])
def test_schur_chunks_match_the_dense_product(shuffle: bool) -> None:
    """``_SchurChunks.accumulate`` equals ``Σ_p Y_p Y_pᵀ`` formed densely, for video-like tracks
    (short ones and a few spanning most cameras: banded chunks, updated as slices) and for the
    same observations with the cameras shuffled (scattered rows, updated by index)."""
    rng = np.random.default_rng(5)
    n_cams, cam_list, pt_list = 40, [], []
    for p in range(400):
        length = int(rng.integers(30, 40)) if p % 50 == 0 else int(rng.integers(1, 6))
        start = int(rng.integers(0, n_cams - length + 1))
        cam_list += list(range(start, start + length))
        pt_list += [p] * length
    cam = np.asarray(cam_list, dtype=np.intp)
    if shuffle:
        cam = rng.permutation(n_cams)[cam].astype(np.intp)
    pt = np.asarray(pt_list, dtype=np.intp)
    ncol = np.full(n_cams, 6)
    ncol[0], ncol[7] = 0, 5  # a held camera and the scale-holding one
    row0 = np.concatenate([[0], np.cumsum(ncol)[:-1]]).astype(np.intp)
    schur = _SchurChunks(cam, pt, ncol, row0)
    if not shuffle:
        assert any(isinstance(rows, slice) for rows, *_ in schur.chunks)
    Y = rng.normal(size=(len(cam), 6, 3))
    dense = np.zeros((int(ncol.sum()), 3 * (int(pt.max()) + 1)))
    for m in range(len(cam)):
        c = cam[m]
        dense[row0[c] : row0[c] + ncol[c], 3 * pt[m] : 3 * pt[m] + 3] += Y[m, : ncol[c]]
    np.testing.assert_allclose(schur.accumulate(Y), dense @ dense.T, rtol=1e-12, atol=1e-9)
