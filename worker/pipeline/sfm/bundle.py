"""Bundle adjustment: our own sparse Levenberg–Marquardt over shared RADIAL intrinsics, camera poses
and points (the non-linear refinement of Sainz et al. 2003 §2.1).

Minimises the robust reprojection cost ``F = ½ σ² Σ_i ρ(|π(θ, R_c, C_c, X_p) − x_i|² / σ²)`` over
the observations ``i = (c, p)``, where ``π`` is the RADIAL camera of this project (params
``f, cx, cy, k1, k2``; docs in :func:`project`) and ``ρ`` one of scipy.optimize.least_squares' losses,
applied to each observation's 2-D error (not per coordinate).

Method (Triggs, McLauchlan, Hartley & Fitzgibbon, "Bundle adjustment — a modern synthesis", 2000;
Hartley & Zisserman, *Multiple View Geometry*, 2nd ed., appendix A6):

* **Parametrisation.** A camera is its Rodrigues rotation ``r`` (``R = exp([r]_x)``, cam_from_world)
  and its centre ``C`` (``x_cam = R (X − C)``, so ``t = −R C``); points are Euclidean. The rotation
  Jacobian is exact, not a per-iteration re-parametrisation: ``∂(R v)/∂r = −[R v]_x J_l(r)`` with the
  left Jacobian of SO(3) ``J_l(r) = I + (1 − cos θ)/θ² [r]_x + (θ − sin θ)/θ³ [r]_x²`` (θ = |r|;
  Taylor series below θ = 1e-4). Every other derivative (centre, point, f, cx, cy, k1, k2) is
  analytic too; :meth:`BundleLayout.jacobian` assembles them as a scipy.sparse matrix.
* **Gauge** (Triggs et al. §9). The poses of ``fixed_cameras`` are held (default camera 0). With
  one held camera and ``fix_scale`` the scale is held too: the next free camera's centre moves on
  the sphere about the held camera's centre (two tangent coordinates ``a``,
  ``C = C_ref + d₀ n(u₀ + B a)``), so its distance to it stays exactly ``d₀``.
* **Solver.** Levenberg–Marquardt with Marquardt's diagonal damping and Nielsen's damping update
  (H&Z A6.2); each step solves the normal equations through the Schur complement on the points,
  i.e. the dense reduced camera system (Triggs et al. §6.1, H&Z A6.3 "sparse LM"), by a Jacobi-scaled
  Cholesky. Robust losses enter as iteratively reweighted least squares (weights ``ρ'``, Triggs
  et al. §3), which keeps the gradient exact. k1, k2 are box-constrained to ``|k| ≤ k_bounds`` by
  projection with an active set (a bound parameter whose descent direction points outward is held
  for that step). Trial points are evaluated without the Jacobian (it is formed once a step is
  accepted). Where the damping is already small and an accepted step gained much more than the
  model predicted (the IRLS model overstates Huber's curvature along the residuals of outliers),
  the step is extended by doubling while the cost keeps falling (:func:`_expand`: templeRing's
  first global round 83 → 36 steps, to a lower cost).
* **Speed.** No Python loop runs over observations or points: every per-observation quantity is a
  NumPy array and every sum over points a sparse product. The camera blocks of ``JᵀJ`` are one
  BLAS product per camera over its (camera-sorted) Jacobian rows, the 3 × 3 point blocks and their
  Cholesky inverses closed-form element-wise expressions (batched ``matmul``/LAPACK spend most of
  their time per tiny block); the Schur complement is accumulated by :class:`_SchurChunks`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import scipy.linalg
import scipy.linalg.blas
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

INTRINSICS = ("f", "cx", "cy", "k1", "k2")
"""Order of the shared RADIAL intrinsics in ``params``."""

REFINE_GROUPS: dict[str, tuple[int, ...]] = {"f": (0,), "pp": (1, 2), "k1": (3,), "k2": (4,)}
"""Names accepted in :attr:`BundleOptions.refine` and the ``params`` entries each one frees."""

LOSSES = ("linear", "soft_l1", "huber", "cauchy", "arctan")
"""Robust losses ρ(z), with scipy.optimize.least_squares' names and formulas."""

_SMALL_ANGLE = 1e-4
_XTOL = 1e-10
_LAMBDA0, _LAMBDA_MIN, _LAMBDA_MAX = 1e-3, 1e-12, 1e16
_ZERO_RMSE_PX = 1e-10
_CHUNK_OBS = 1024
_BAND_SLACK = 1.5
"""A Schur chunk whose camera rows span at most this many times their count is updated as one
contiguous block (zero rows included) instead of by scattered indexing."""
_TRACE = False
_EXPAND_RATIO = 1.5
"""An accepted step whose cost decrease exceeds this multiple of the model's prediction is
extended along its direction (:func:`_expand`)."""
_EXPAND_MAX = 8.0
"""Longest extension tried, as a multiple of the step."""
_EXPAND_LAMBDA = 1e-8
"""... and only once the damping λ has fallen to this (the Gauss–Newton regime of a long run:
from λ = 1e-3, at most 3× smaller a step, the ≤ 8-step local adjustments never get there and
take the steps they took before)."""


# --------------------------------------------------------------------------------------------
# camera model and rotations


def rotations_from_rvecs(rvecs: ArrayLike) -> NDArray[np.float64]:
    """(N, 3, 3) float64 rotation matrices of (N, 3) Rodrigues vectors (axis × angle in radians)."""
    return np.asarray(Rotation.from_rotvec(np.asarray(rvecs, dtype=np.float64).reshape(-1, 3)).as_matrix())


def rvecs_from_rotations(R: ArrayLike) -> NDArray[np.float64]:
    """(N, 3) float64 Rodrigues vectors (angle ≤ π) of (N, 3, 3) rotation matrices.

    With :func:`rotations_from_rvecs` this converts between ``(R, t)`` poses and the ``(rvec, tvec)``
    of :class:`BundleProblem` (``tvec`` is ``t`` itself), like ``cv2.Rodrigues`` but batched."""
    return np.asarray(Rotation.from_matrix(np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)).as_rotvec())


def camera_centres(rvecs: ArrayLike, tvecs: ArrayLike) -> NDArray[np.float64]:
    """(N, 3) float64 centres ``C = −Rᵀ t`` of (N, 3) cam_from_world poses."""
    R = rotations_from_rvecs(rvecs)
    return -np.einsum("nji,nj->ni", R, np.asarray(tvecs, dtype=np.float64).reshape(-1, 3))


def _skews(v: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, 3, 3) cross-product matrices ``[v]_x`` of (N, 3) vectors."""
    out = np.zeros((len(v), 3, 3))
    out[:, 0, 1], out[:, 0, 2], out[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    out[:, 1, 0], out[:, 2, 0], out[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return out


def left_jacobians(rvecs: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, 3, 3) left Jacobians of SO(3) ``J_l(r)`` of (N, 3) Rodrigues vectors, so that
    ``exp([r + δ]_x) ≈ exp([J_l(r) δ]_x) exp([r]_x)`` and ``∂(R(r) v)/∂r = −[R v]_x J_l(r)``."""
    th2 = np.sum(rvecs * rvecs, axis=1)
    th = np.sqrt(th2)
    small = th < _SMALL_ANGLE
    ths = np.where(small, 1.0, th)
    a = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    b = np.where(small, 1.0 / 6.0 - th2 / 120.0, (ths - np.sin(ths)) / ths**3)
    K = _skews(rvecs)
    return np.eye(3) + a[:, None, None] * K + b[:, None, None] * (K @ K)


class _Radial(NamedTuple):
    uv: NDArray[np.float64]  # (N, 2) pixels
    d_xc: NDArray[np.float64]  # (N, 2, 3) ∂uv/∂x_cam
    d_params: NDArray[np.float64]  # (N, 2, 5) ∂uv/∂(f, cx, cy, k1, k2)


def _radial(params: NDArray[np.float64], xc: NDArray[np.float64], jac: bool) -> _Radial:
    """RADIAL projection of (N, 3) camera-frame points, with its derivatives when ``jac``."""
    f, cx, cy, k1, k2 = (float(p) for p in params)
    with np.errstate(divide="ignore", invalid="ignore"):
        iz = 1.0 / xc[:, 2]
    x, y = xc[:, 0] * iz, xc[:, 1] * iz
    r2 = x * x + y * y
    d = 1.0 + r2 * (k1 + k2 * r2)
    uv = np.stack([f * d * x + cx, f * d * y + cy], axis=1)
    if not jac:
        return _Radial(uv, np.empty((0, 2, 3)), np.empty((0, 2, 5)))
    dd = 2.0 * f * (k1 + 2.0 * k2 * r2)  # 2 f ∂d/∂r²
    j00, j11, j01 = f * d + dd * x * x, f * d + dd * y * y, dd * x * y  # ∂uv/∂(x, y), symmetric
    d_xc = np.empty((len(xc), 2, 3))
    d_xc[:, 0, 0], d_xc[:, 0, 1], d_xc[:, 0, 2] = j00 * iz, j01 * iz, -(j00 * x + j01 * y) * iz
    d_xc[:, 1, 0], d_xc[:, 1, 1], d_xc[:, 1, 2] = j01 * iz, j11 * iz, -(j01 * x + j11 * y) * iz
    d_params = np.zeros((len(xc), 2, 5))
    d_params[:, 0, 0], d_params[:, 1, 0] = d * x, d * y
    d_params[:, 0, 1] = d_params[:, 1, 2] = 1.0
    d_params[:, 0, 3], d_params[:, 1, 3] = f * r2 * x, f * r2 * y
    d_params[:, 0, 4], d_params[:, 1, 4] = f * r2 * r2 * x, f * r2 * r2 * y
    return _Radial(uv, d_xc, d_params)


def project(params: ArrayLike, rvec: ArrayLike, tvec: ArrayLike, X: ArrayLike) -> NDArray[np.float64]:
    """(N, 2) float64 OpenCV pixels of (N, 3) world points ``X`` seen by the (N, 3) cam_from_world
    poses ``rvec`` (Rodrigues), ``tvec``: one pose per point (a single (3,) pose broadcasts).

    The RADIAL model (COLMAP's): ``x_cam = R X + t``; ``(x, y) = (X_c/Z_c, Y_c/Z_c)``,
    ``r² = x² + y²``, ``d = 1 + k1 r² + k2 r⁴``, ``u = f d x + cx``, ``v = f d y + cy`` with
    ``params = (f, cx, cy, k1, k2)``. Points behind the camera project through the same formula."""
    r, t, p = (np.atleast_2d(np.asarray(a, dtype=np.float64)) for a in (rvec, tvec, X))
    r, t, p = (np.array(a) for a in np.broadcast_arrays(r, t, p))  # copies: scipy may write into them
    xc = np.einsum("nij,nj->ni", rotations_from_rvecs(r), p) + t
    return _radial(np.asarray(params, dtype=np.float64).reshape(5), xc, jac=False).uv


# --------------------------------------------------------------------------------------------
# problem, options, result


@dataclass
class BundleProblem:
    """Shared intrinsics, one cam_from_world pose per camera, the points and who sees what."""

    params: NDArray[np.float64]
    """(5,) float64 shared RADIAL intrinsics f, cx, cy, k1, k2 (OpenCV pixel convention)."""
    rvecs: NDArray[np.float64]
    """(C, 3) float64 Rodrigues rotation of each camera (cam_from_world)."""
    tvecs: NDArray[np.float64]
    """(C, 3) float64 translation of each camera (cam_from_world: ``x_cam = R X + t``)."""
    points: NDArray[np.float64]
    """(P, 3) float64 world points."""
    obs_cam: NDArray[np.int64]
    """(M,) int camera index of each observation."""
    obs_pt: NDArray[np.int64]
    """(M,) int point index of each observation."""
    obs_xy: NDArray[np.float64]
    """(M, 2) float64 observed pixel (OpenCV convention)."""


@dataclass(frozen=True)
class BundleOptions:
    """What varies and how the cost is robustified."""

    refine: frozenset[str] = frozenset({"f"})
    """Intrinsics to refine, any of ``"f"``, ``"pp"`` (cx, cy), ``"k1"``, ``"k2"``; the rest are held."""
    fixed_cameras: tuple[int, ...] = ()
    """Cameras whose pose is held (the gauge). Empty: camera 0 is held when ``fix_scale``, nothing
    at all otherwise (a free gauge, left to the damping)."""
    fix_scale: bool = True
    """When exactly one camera is held (camera 0 by default), also hold the scale: the lowest-index
    free camera keeps its distance to the held one (its centre moves on a sphere)."""
    loss: str = "huber"
    """Robust loss on each observation's squared error, one of :data:`LOSSES`."""
    loss_scale_px: float = 1.0
    """Soft inlier threshold σ of the loss (px)."""
    k_bounds: float = 0.5
    """Bound on |k1| and |k2| (a start outside the bounds is clipped onto them)."""
    max_nfev: int = 50
    """Most cost evaluations (tried steps, accepted or not; the extensions of an accepted step,
    residual evaluations of their own, are not counted)."""
    ftol: float = 1e-8
    """Stop when an accepted step lowers the cost by less than ``ftol`` × cost."""


@dataclass
class BundleResult:
    """The refined problem and how the solve went."""

    problem: BundleProblem
    """Refined copy of the input problem."""
    rmse_before: float
    """Root-mean-square reprojection error (px, of the 2-D error norm) at the start."""
    rmse_after: float
    """Root-mean-square reprojection error (px) at the end."""
    residuals: NDArray[np.float64] = field(repr=False)
    """(M, 2) float64 final ``projected − observed`` (px), in observation order."""
    nfev: int
    time_s: float
    success: bool
    """True when a convergence test stopped the solver (not ``max_nfev`` or a failed solve)."""
    message: str


def reprojection_errors(problem: BundleProblem) -> NDArray[np.float64]:
    """(M,) float64 reprojection error (px): norm of ``projected − observed`` for each observation."""
    c, p = np.asarray(problem.obs_cam), np.asarray(problem.obs_pt)
    uv = project(problem.params, problem.rvecs[c], problem.tvecs[c], problem.points[p])
    return np.asarray(np.linalg.norm(uv - problem.obs_xy, axis=1))


def _loss(name: str, z: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """ρ(z) and ρ'(z) of scipy's loss ``name`` (z = squared error / σ²)."""
    if name == "linear":
        return z, np.ones_like(z)
    if name == "soft_l1":
        s = np.sqrt(1.0 + z)
        return 2.0 * (s - 1.0), 1.0 / s
    if name == "huber":
        inlier = z <= 1.0
        s = np.sqrt(np.where(inlier, 1.0, z))
        return np.where(inlier, z, 2.0 * s - 1.0), np.where(inlier, 1.0, 1.0 / s)
    if name == "cauchy":
        return np.log1p(z), 1.0 / (1.0 + z)
    if name == "arctan":
        return np.arctan(z), 1.0 / (1.0 + z * z)
    raise ValueError(f"unknown loss {name!r}; expected one of {LOSSES}")


class _Robust(NamedTuple):
    cost: float  # ½ σ² Σ ρ(|e|² / σ²)
    weight: NDArray[np.float64]  # (M,) ρ'(|e|² / σ²)


def _robust(loss: str, e: NDArray[np.float64], sigma2: float) -> _Robust:
    """Robust cost of the (M, 2) residuals and the IRLS weights ``ρ'`` of each observation.

    The gradient ``Σ ρ' Jᵀ e`` is exact; the Gauss–Newton matrix ``Σ ρ' Jᵀ J`` drops the ``ρ''``
    term (Triggs et al. §3–4). Dropping it makes the model majorise Huber's and Cauchy's costs,
    which keeps the steps safe far from the solution, where most errors sit in the tails (keeping
    it, with its negative curvature clamped at zero, took three times more steps from a 28 px start)."""
    rho, weight = _loss(loss, np.sum(e * e, axis=1) / sigma2)
    return _Robust(0.5 * sigma2 * float(np.sum(rho)), weight)


def _chunk_ids(counts: NDArray[np.int_], octave: NDArray[np.int64], median_cam: NDArray[np.intp]) -> NDArray[np.intp]:
    """(P,) chunk index of each point, the points sorted by (octave, median camera): a new chunk
    starts when the chunk would exceed :data:`_CHUNK_OBS` observations, at a new octave of track
    length, or when the median camera has moved more than ``2^(octave + 1)`` cameras from the
    chunk's first point (which keeps the chunk's camera rows near its points' own)."""
    out = np.empty(len(counts), np.intp)
    chunk, n_obs, oct0, cam0 = -1, _CHUNK_OBS, -1, 0
    for p, (n, b, c) in enumerate(zip(counts.tolist(), octave.tolist(), median_cam.tolist(), strict=True)):
        if n_obs + n > _CHUNK_OBS or b != oct0 or c - cam0 > 2 << b:
            chunk, n_obs, oct0, cam0 = chunk + 1, 0, b, c
        n_obs += n
        out[p] = chunk
    return out


class _SchurChunks:
    """Accumulates ``Σ_p Y_p Y_pᵀ`` over points, the camera × camera part of ``W V⁻¹ Wᵀ`` with
    ``Y = W L⁻ᵀ`` (``V = L Lᵀ``), as dense BLAS rank updates on chunks of points that share cameras.

    Points are sorted by track length (octaves) and median camera and cut into chunks of about
    :data:`_CHUNK_OBS` observations over nearby cameras (:func:`_chunk_ids`); a chunk's update
    touches only the camera rows its points see (one contiguous slice where they form a band), so a banded camera
    graph (video tracks) costs about ``band² × 3 P`` flops and a dense one ``(6 C)² × 3 P`` — both at
    BLAS speed, unlike a general sparse product."""

    def __init__(self, cam: NDArray[np.intp], pt: NDArray[np.intp], ncol: NDArray[np.int_], row0: NDArray[np.intp]):
        self.n = int(ncol.sum())
        self.chunks: list[tuple[slice | NDArray[np.intp], NDArray[np.intp], NDArray[np.intp], int]] = []
        obs = np.flatnonzero(ncol[cam] > 0)
        if len(obs) == 0:
            return
        obs = obs[np.lexsort((cam[obs], pt[obs]))]
        first = np.flatnonzero(np.r_[True, pt[obs][1:] != pt[obs][:-1]])
        counts = np.diff(np.r_[first, len(obs)])
        points = pt[obs[first]]
        # by track length (octaves), then by median camera: a chunk's update is dense over the
        # union of its points' cameras, so one long track among short ones would widen it all
        octave = np.floor(np.log2(counts)).astype(np.int64)
        median_cam = cam[obs[first + counts // 2]]
        order = np.lexsort((median_cam, octave))
        rank = np.full(int(pt.max()) + 1, -1)
        rank[points[order]] = np.arange(len(points))
        chunk_of_rank = _chunk_ids(counts[order], octave[order], median_cam[order])
        start_rank = np.searchsorted(chunk_of_rank, chunk_of_rank)  # first rank of each rank's chunk
        # the observations of free cameras, by chunk; each expands to its ncol × 3 entries (i, j)
        r = rank[pt[obs]]
        by_chunk = np.argsort(chunk_of_rank[r], kind="stable")
        obs, r = obs[by_chunk], r[by_chunk]
        c_obs = cam[obs]
        col_base = 3 * (r - start_rank[r])
        obs_edges = np.searchsorted(chunk_of_rank[r], np.arange(chunk_of_rank.max() + 2))
        i18, j18 = np.repeat(np.arange(6), 3), np.tile(np.arange(3), 6)
        live = i18[None, :] < ncol[c_obs][:, None]  # (n, 18)
        ent = np.broadcast_to(np.arange(len(obs))[:, None], live.shape)[live]  # entry -> row of obs
        ent_i, ent_j = np.broadcast_to(i18, live.shape)[live], np.broadcast_to(j18, live.shape)[live]
        sel_all = obs[ent] * 18 + ent_i * 3 + ent_j
        col_all = col_base[ent] + ent_j
        ent_edges = np.r_[0, np.cumsum(live.sum(axis=1))][obs_edges]
        slot = np.zeros(len(ncol), np.intp)  # first local row of each camera in the chunk at hand
        for c in range(len(obs_edges) - 1):
            o_lo, o_hi, e_lo, e_hi = int(obs_edges[c]), int(obs_edges[c + 1]), int(ent_edges[c]), int(ent_edges[c + 1])
            cams = np.unique(c_obs[o_lo:o_hi])
            widths = ncol[cams]
            n_rows = int(widths.sum())
            width = int(col_base[o_lo:o_hi].max()) + 3
            lo, hi = int(row0[cams[0]]), int(row0[cams[-1]] + widths[-1])
            e_cam, e_i = c_obs[ent[e_lo:e_hi]], ent_i[e_lo:e_hi]
            sel, cols = sel_all[e_lo:e_hi], col_all[e_lo:e_hi]
            if hi - lo <= _BAND_SLACK * n_rows:  # a band: one slice update, no scattered writes
                self.chunks.append((slice(lo, hi), sel, (row0[e_cam] + e_i - lo) * width + cols, width))
            else:
                slot[cams] = np.r_[0, np.cumsum(widths)[:-1]]
                rows = (row0[cams, None] + np.arange(6)[None, :])[np.arange(6)[None, :] < widths[:, None]]
                self.chunks.append((rows.astype(np.intp), sel, (slot[e_cam] + e_i) * width + cols, width))

    def accumulate(self, Y: NDArray[np.float64]) -> NDArray[np.float64]:
        """(n, n) ``Σ_p Y_p Y_pᵀ`` of per-observation (M, 6, 3) blocks ``Y``, both triangles."""
        out = np.zeros((self.n, self.n))
        flat = Y.reshape(-1)
        for rows, sel, pos, width in self.chunks:
            n_rows = rows.stop - rows.start if isinstance(rows, slice) else len(rows)
            dense = np.bincount(pos, weights=flat[sel], minlength=n_rows * width).reshape(n_rows, width)
            update = scipy.linalg.blas.dsyrk(1.0, dense)  # upper triangle
            if isinstance(rows, slice):
                out[rows, rows] += update
            else:
                out[np.ix_(rows, rows)] += update
        diag = np.diag(out).copy()
        out += out.T
        out[np.diag_indices(self.n)] = diag
        return out


# --------------------------------------------------------------------------------------------
# the parameter vector


class _Linearisation(NamedTuple):
    e: NDArray[np.float64]  # (M, 2) residual projected − observed
    behind: int  # observations with Z_cam ≤ 0
    Jk: NDArray[np.float64]  # (M, 2, k) ∂e/∂(free intrinsics)
    Jc: NDArray[np.float64]  # (M, 2, 6) ∂e/∂(r, centre params) of the camera (zero where held)
    Jp: NDArray[np.float64]  # (M, 2, 3) ∂e/∂X
    xc: NDArray[np.float64]  # (M, 3) camera-frame points
    Rm: NDArray[np.float64]  # (M, 3, 3) rotation of each observation's camera


class BundleLayout:
    """The parameter vector ``x`` of one problem under one set of options, with the residuals and
    their analytic Jacobian.

    ``x = [free intrinsics (k) | per free camera: r (3), centre (3, or 2 sphere coordinates for the
    scale-holding camera) | points (3 P)]``; the first :attr:`n_camera_side` entries are the
    "camera side" of the reduced system. Cameras without observations are held; points without
    observations keep zero Jacobian columns.
    """

    def __init__(self, problem: BundleProblem, options: BundleOptions) -> None:
        params = np.asarray(problem.params, dtype=np.float64).reshape(5)
        rvecs = np.asarray(problem.rvecs, dtype=np.float64).reshape(-1, 3)
        tvecs = np.asarray(problem.tvecs, dtype=np.float64).reshape(-1, 3)
        points = np.asarray(problem.points, dtype=np.float64).reshape(-1, 3)
        cam = np.asarray(problem.obs_cam).astype(np.intp).reshape(-1)
        pt = np.asarray(problem.obs_pt).astype(np.intp).reshape(-1)
        xy = np.asarray(problem.obs_xy, dtype=np.float64).reshape(-1, 2)
        n_cams, n_pts, n_obs = len(rvecs), len(points), len(cam)
        if len(tvecs) != n_cams or len(pt) != n_obs or len(xy) != n_obs:
            raise ValueError("inconsistent problem shapes")
        if n_obs == 0:
            raise ValueError("bundle problem without observations")
        if cam.min() < 0 or cam.max() >= n_cams or pt.min() < 0 or pt.max() >= n_pts:
            raise ValueError("observation index out of range")
        unknown = set(options.refine) - set(REFINE_GROUPS)
        if unknown:
            raise ValueError(f"unknown intrinsics {sorted(unknown)}; expected some of {sorted(REFINE_GROUPS)}")
        if options.loss not in LOSSES:
            raise ValueError(f"unknown loss {options.loss!r}; expected one of {LOSSES}")
        if not options.k_bounds > 0 or not options.loss_scale_px > 0:
            raise ValueError("k_bounds and loss_scale_px must be positive")
        held = {int(c) for c in options.fixed_cameras}
        if any(c < 0 or c >= n_cams for c in held):
            raise ValueError(f"fixed camera out of range 0…{n_cams - 1}")
        if not held and options.fix_scale:
            held = {0}

        self.cam, self.pt, self.xy = cam, pt, xy
        self.n_cams, self.n_points, self.n_obs = n_cams, n_pts, n_obs
        self.free_intrinsics = np.array(sorted(i for n in options.refine for i in REFINE_GROUPS[n]), dtype=np.intp)
        k = self.k = len(self.free_intrinsics)
        self.k_bounds = float(options.k_bounds)
        self.params0 = params.copy()
        self.params0[3:] = np.clip(params[3:], -self.k_bounds, self.k_bounds)
        self.rvecs0 = rvecs.copy()
        self.centres0 = camera_centres(rvecs, tvecs)
        self.note = ""

        # the gauge: held cameras (and unobserved ones), and the camera that holds the scale
        pose_held = np.bincount(cam, minlength=n_cams) == 0
        pose_held[list(held)] = True
        self.scale_cam = -1
        free = np.flatnonzero(~pose_held)
        if len(held) == 1 and options.fix_scale and len(free):
            ref = next(iter(held))
            dist = np.linalg.norm(self.centres0[free] - self.centres0[ref], axis=1)
            s = int(free[np.argmax(dist)])  # the longest baseline conditions the scale best
            self.d0 = float(dist.max())
            if self.d0 > 1e-12 * max(float(np.abs(self.centres0).max()), 1e-300):
                self.scale_cam, self.c_ref = s, self.centres0[ref].copy()
                self.u0 = (self.centres0[s] - self.c_ref) / self.d0
                self.basis = np.linalg.svd(self.u0[None, :])[2][1:].T  # (3, 2) orthonormal ⟂ u0
            else:
                self.note = f"scale not held: every free camera sits at camera {ref}'s centre"
        ncol = np.where(pose_held, 0, 6)
        if self.scale_cam >= 0:
            ncol[self.scale_cam] = 5
        self._scale_obs = np.flatnonzero(cam == self.scale_cam)
        """(K,) the observations of the scale-holding camera (none without one)."""
        self._held_obs = np.flatnonzero(ncol[cam] == 0)
        """(K,) the observations of held cameras (zero camera Jacobian)."""
        self.col0 = (k + np.concatenate([[0], np.cumsum(ncol)[:-1]])).astype(np.intp)
        self.ncol = ncol
        self.n_camera_side = int(k + ncol.sum())
        self.n_params = self.n_camera_side + 3 * n_pts
        free_cams = np.flatnonzero(ncol > 0)
        self._r_idx, self._r_cams = self.col0[free_cams, None] + np.arange(3), free_cams
        full = np.flatnonzero(ncol == 6)
        self._c_idx, self._c_cams = self.col0[full, None] + np.arange(3, 6), full
        self.valid_pad = (np.arange(6) < ncol[:, None]).reshape(-1)
        """(6 C,) which of the six (r, centre) slots of each camera are parameters, in ``x`` order."""

        # sums over the observations of each camera and of each point ...
        self.cam_sum = sp.csr_matrix((np.ones(n_obs), (cam, np.arange(n_obs))), shape=(n_cams, n_obs))
        self.pt_sum = sp.csr_matrix((np.ones(n_obs), (pt, np.arange(n_obs))), shape=(n_pts, n_obs))
        self.point_observed = np.bincount(pt, minlength=n_pts) > 0
        self._by_cam = np.argsort(cam, kind="stable")
        """(M,) the observations sorted by camera."""
        edges = 2 * np.searchsorted(cam[self._by_cam], np.arange(n_cams + 1))
        self._cam_spans = [(c, int(edges[c]), int(edges[c + 1])) for c in np.flatnonzero(np.diff(edges) > 0).tolist()]
        """(camera, first row, end row) of each observed camera in the camera-sorted (2 M) Jacobian rows."""
        self.schur = _SchurChunks(cam, pt, ncol, self.col0 - k)
        # the per-camera 6 × 6 diagonal blocks of U inside the reduced system
        blk = (np.arange(6)[:, None] < ncol[:, None, None]) & (np.arange(6) < ncol[:, None, None])
        c_, i_, j_ = np.nonzero(blk)
        self._u_sel = np.flatnonzero(blk.reshape(-1))
        self._u_flat = (self.col0[c_] + i_) * self.n_camera_side + self.col0[c_] + j_

        x0 = np.zeros(self.n_params)
        x0[:k] = self.params0[self.free_intrinsics]
        x0[self._r_idx] = rvecs[self._r_cams]
        x0[self._c_idx] = self.centres0[self._c_cams]
        x0[self.n_camera_side :] = points.reshape(-1)
        self.x0 = x0

    # -- unpacking -----------------------------------------------------------------------------

    def _scale_centre(self, a: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Centre of the scale-holding camera for sphere coordinates ``a`` (2,) and ∂C/∂a (3, 2)."""
        w = self.u0 + self.basis @ a
        nw = float(np.linalg.norm(w))
        n = w / nw
        return self.c_ref + self.d0 * n, self.d0 / nw * (np.eye(3) - np.outer(n, n)) @ self.basis

    def _unpack(
        self, x: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """``params`` (5,), ``rvecs`` (C, 3), ``centres`` (C, 3), ∂C/∂a (3, 2) and ``points`` (P, 3) of ``x``."""
        params = self.params0.copy()
        params[self.free_intrinsics] = x[: self.k]
        rvecs, centres = self.rvecs0.copy(), self.centres0.copy()
        rvecs[self._r_cams] = x[self._r_idx]
        centres[self._c_cams] = x[self._c_idx]
        dcda = np.zeros((3, 2))
        if self.scale_cam >= 0:
            i = self.col0[self.scale_cam] + 3
            centres[self.scale_cam], dcda = self._scale_centre(x[i : i + 2])
        return params, rvecs, centres, dcda, x[self.n_camera_side :].reshape(-1, 3)

    def unpack(self, x: NDArray[np.float64], problem: BundleProblem) -> BundleProblem:
        """A copy of ``problem`` (the one this layout was built from) with the parameters ``x``."""
        params, rvecs, centres, _, points = self._unpack(x)
        R = rotations_from_rvecs(rvecs)
        return BundleProblem(
            params=params,
            rvecs=rvecs,
            tvecs=-np.einsum("nij,nj->ni", R, centres),
            points=points.copy(),
            obs_cam=np.array(problem.obs_cam, copy=True),
            obs_pt=np.array(problem.obs_pt, copy=True),
            obs_xy=np.array(problem.obs_xy, copy=True),
        )

    # -- residuals and Jacobian ----------------------------------------------------------------

    def linearise(self, x: NDArray[np.float64], jac: bool = True, at: _Linearisation | None = None) -> _Linearisation:
        """Residuals at ``x`` and (when ``jac``) their Jacobian blocks per observation; ``at``: the
        residuals-only linearisation at this same ``x``, whose camera-frame points are reused."""
        params, rvecs, centres, dcda, points = self._unpack(x)
        R = rotations_from_rvecs(rvecs)
        if at is not None:
            e, behind, xc, Rm = at.e, at.behind, at.xc, at.Rm
            rad = _radial(params, xc, jac)
        else:
            Rm = R[self.cam]
            xc = np.einsum("mij,mj->mi", Rm, points[self.pt] - centres[self.cam])
            rad = _radial(params, xc, jac)
            e = rad.uv - self.xy
            behind = int(np.count_nonzero(~(xc[:, 2] > 0)))
        if not jac:
            return _Linearisation(e, behind, np.empty((0, 2, 0)), np.empty((0, 2, 6)), np.empty((0, 2, 3)), xc, Rm)
        # ∂e/∂r = ∂e/∂x_c · (−[x_c]_x J_l(r)): row a ↦ (x_c × a)ᵀ J_l
        Jc = np.empty((self.n_obs, 2, 6))
        Jc[:, :, :3] = self.camera_products(_cross_rows(xc, rad.d_xc), left_jacobians(rvecs))
        Jp = self.camera_products(rad.d_xc, R)  # ∂e/∂X = ∂e/∂x_c R, and ∂e/∂C = −∂e/∂X
        Jc[:, :, 3:] = -Jp
        if self.scale_cam >= 0:
            s = self._scale_obs
            Jc[s, :, 3:5] = (Jc[s, :, 3:].reshape(-1, 3) @ dcda).reshape(-1, 2, 2)
            Jc[s, :, 5] = 0.0
        Jc[self._held_obs] = 0.0
        return _Linearisation(e, behind, rad.d_params[:, :, self.free_intrinsics], Jc, Jp, xc, Rm)

    def residuals(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """(2 M,) float64 residuals ``projected − observed``: (u, v) of observation 0, then 1, …"""
        return self.linearise(x, jac=False).e.reshape(-1)

    def jacobian(self, x: NDArray[np.float64]) -> sp.csr_matrix:
        """(2 M, n_params) scipy.sparse CSR Jacobian of :meth:`residuals` at ``x`` (analytic)."""
        lin = self.linearise(x)
        Ja = np.concatenate([lin.Jk, lin.Jc], axis=2)
        k, n_obs = self.k, self.n_obs
        # the camera-side block, rows 2i, 2i+1 = observation i (built here only: the solver needs none)
        colidx = np.concatenate(
            [np.broadcast_to(np.arange(k), (n_obs, k)), self.col0[self.cam, None] + np.arange(6)], 1
        )
        valid = np.concatenate([np.ones((n_obs, k), bool), np.arange(6) < self.ncol[self.cam, None]], axis=1)
        rows = np.broadcast_to(valid[:, None, :], (n_obs, 2, k + 6))
        indices = np.repeat(colidx[:, None, :], 2, axis=1)[rows]
        indptr = np.concatenate([[0], np.cumsum(np.repeat(valid.sum(axis=1), 2))])
        cams = sp.csr_matrix((Ja[rows], indices, indptr), shape=(2 * n_obs, self.n_camera_side))
        indices = np.repeat(3 * self.pt[:, None] + np.arange(3), 2, axis=0).reshape(-1)
        indptr = np.arange(0, 6 * self.n_obs + 1, 3)
        points = sp.csr_matrix((lin.Jp.reshape(-1), indices, indptr), shape=(2 * self.n_obs, 3 * self.n_points))
        return sp.hstack([cams, points], format="csr")

    def camera_products(self, a: NDArray[np.float64], mats: NDArray[np.float64]) -> NDArray[np.float64]:
        """(M, 2, j) products ``a[m] @ mats[cam[m]]`` of per-observation (M, 2, i) blocks ``a`` and
        per-camera (C, i, j) matrices ``mats``: the rows sorted by camera, then one BLAS product
        per observed camera. (NumPy's batched matmul makes one BLAS call, packing included, per
        2 × i block: twice as slow for the same kernel, and so the same bits.)"""
        rows = a[self._by_cam].reshape(-1, a.shape[2])
        prod = np.empty((len(rows), mats.shape[2]))
        for c, lo, hi in self._cam_spans:
            np.matmul(rows[lo:hi], mats[c], out=prod[lo:hi])
        out = np.empty((self.n_obs, 2, mats.shape[2]))
        out[self._by_cam] = prod.reshape(self.n_obs, 2, -1)
        return out

    def camera_gram(self, J: NDArray[np.float64]) -> NDArray[np.float64]:
        """(C, n, n) ``Σ_m J_mᵀ J_m`` over each camera's observations of per-observation (M, 2, n)
        blocks ``J``: the rows sorted by camera once, then one BLAS product per observed camera."""
        n = J.shape[2]
        rows = J[self._by_cam].reshape(-1, n)
        out = np.zeros((self.n_cams, n, n))
        for c, lo, hi in self._cam_spans:
            seg = rows[lo:hi]
            out[c] = seg.T @ seg
        return out

    def per_camera(self, values: NDArray[np.float64]) -> NDArray[np.float64]:
        """(C, …) sums of per-observation (M, …) ``values`` over each camera's observations."""
        return np.asarray(self.cam_sum @ values.reshape(self.n_obs, -1)).reshape((self.n_cams, *values.shape[1:]))

    def per_point(self, values: NDArray[np.float64]) -> NDArray[np.float64]:
        """(P, …) sums of per-observation (M, …) ``values`` over each point's observations."""
        return np.asarray(self.pt_sum @ values.reshape(self.n_obs, -1)).reshape((self.n_points, *values.shape[1:]))


# --------------------------------------------------------------------------------------------
# the solver


class _NormalEquations:
    """Gauss–Newton normal equations ``[U W; Wᵀ V] [δa; δp] = −[g_a; g_p]`` at one linearisation,
    solved through the reduced camera system ``S = U − W V⁻¹ Wᵀ`` (Triggs et al. §6.1).

    ``a`` is the camera side (free intrinsics, then camera parameters); ``U`` is block diagonal over
    cameras plus the intrinsics border, ``V`` block diagonal over points (3 × 3)."""

    def __init__(self, lay: BundleLayout, lin: _Linearisation, robust: _Robust) -> None:
        self.lay = lay
        re = lin.e * robust.weight[:, None]  # ρ' e
        sw = np.sqrt(robust.weight)[:, None, None]
        Jk, Jc, Jp = lin.Jk * sw, lin.Jc * sw, lin.Jp * sw
        self.Jk, self.Jc, self.Jp = Jk, Jc, Jp
        g_c = lay.per_camera(np.einsum("mai,ma->mi", lin.Jc, re))
        self.g_a = np.concatenate([np.einsum("mak,ma->k", lin.Jk, re), g_c.reshape(-1)[lay.valid_pad]])
        self.g_p = lay.per_point(np.einsum("mai,ma->mi", lin.Jp, re))
        k = lay.k
        U = lay.camera_gram(np.concatenate([Jk, Jc], axis=2))  # (C, k + 6, k + 6)
        self.U_cc = np.ascontiguousarray(U[:, k:, k:])  # (C, 6, 6)
        self.U_kc = U[:, :k, k:]  # (C, k, 6)
        self.U_kk = U[:, :k, :k].sum(axis=0)
        self.V = lay.per_point(_gram3(Jp))  # (P, 3, 3)
        self.Wc = _gram(Jc, Jp)  # (M, 6, 3)
        self.Wk = lay.per_point(_gram(Jk, Jp))  # (P, k, 3)
        d_a = np.concatenate([np.diag(self.U_kk), np.einsum("cii->ci", self.U_cc).reshape(-1)[lay.valid_pad]])
        self.D_a = np.maximum(d_a, 1e-12 * max(float(d_a.max(initial=0.0)), 1e-300))
        d_p = np.einsum("pii->pi", self.V)
        d_p = np.maximum(d_p, 1e-12 * d_p.max(axis=1, keepdims=True))
        d_p[~lay.point_observed] = 1.0
        self.D_p = d_p
        self.solved_decrease = 0.0
        """The model's decrease for the last step :meth:`solve` returned."""

    def _pad(self, d_cc: NDArray[np.float64]) -> NDArray[np.float64]:
        """(C, 6) per-camera slots of compact camera parameters (zero where held)."""
        out = np.zeros(6 * self.lay.n_cams)
        out[self.lay.valid_pad] = d_cc
        return out.reshape(-1, 6)

    def reduced(self, lam: float) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """The damped reduced camera system ``S = U − W V⁻¹ Wᵀ + λ diag(U)``, (n, n) float64 over
        the camera side, and the (P, 3, 3) damped point blocks ``V⁻¹``; None when a point block is
        not numerically positive definite."""
        lay, k, n = self.lay, self.lay.k, self.lay.n_camera_side
        Vd = self.V.copy()
        Vd[~lay.point_observed] = 0.0
        Vd[:, [0, 1, 2], [0, 1, 2]] += (lam + (~lay.point_observed)[:, None]) * self.D_p
        inverse = _cholesky3_inverse(Vd)  # V = L Lᵀ, V⁻¹ = L⁻ᵀ L⁻¹
        if inverse is None:
            return None
        Linv, Vinv = inverse
        S = np.empty((n, n))
        S[k:, k:] = -lay.schur.accumulate(self.Wc @ Linv[lay.pt].transpose(0, 2, 1))
        S.flat[lay._u_flat] += self.U_cc.reshape(-1)[lay._u_sel]
        Tk = np.einsum("pij,pjk->pik", self.Wk, Vinv)  # (P, k, 3)
        if k:
            s_kc = self.U_kc - lay.per_camera(np.einsum("mij,mlj->mil", Tk[lay.pt], self.Wc))
            s_kc = s_kc.transpose(1, 0, 2).reshape(k, -1)[:, lay.valid_pad]
            S[:k, k:] = s_kc
            S[k:, :k] = s_kc.T
            S[:k, :k] = self.U_kk - np.einsum("pij,plj->il", Tk, self.Wk)
        S[np.diag_indices(n)] += lam * self.D_a
        return S, Vinv

    def solve(self, lam: float, active: NDArray[np.bool_]) -> NDArray[np.float64] | None:
        """Damped step ``(H + λ diag H) δ = −g`` with the camera-side entries outside ``active`` held
        at zero; None when the damped system is not numerically positive definite."""
        lay, k, n = self.lay, self.lay.k, self.lay.n_camera_side
        system = self.reduced(lam)
        if system is None:
            return None
        S, Vinv = system
        vg = np.einsum("pij,pj->pi", Vinv, self.g_p)  # V⁻¹ g_p
        w_vg = lay.per_camera(np.einsum("mij,mj->mi", self.Wc, vg[lay.pt])).reshape(-1)[lay.valid_pad]
        rhs = -self.g_a + np.concatenate([np.einsum("pij,pj->i", self.Wk, vg), w_vg])
        idx = np.flatnonzero(active)
        d_a = np.zeros(n)
        if len(idx):
            Sa = S[np.ix_(idx, idx)] if len(idx) < n else S
            scale = 1.0 / np.sqrt(np.maximum(np.diag(Sa), 1e-300))
            Sa *= scale[:, None]
            Sa *= scale[None, :]
            try:
                factor = scipy.linalg.cho_factor(Sa, overwrite_a=True, check_finite=False)
            except np.linalg.LinAlgError:
                return None
            d_a[idx] = scale * scipy.linalg.cho_solve(factor, scale * rhs[idx], check_finite=False)
        wt_d = lay.per_point(np.einsum("mij,mi->mj", self.Wc, self._pad(d_a[k:])[lay.cam]))
        back = self.g_p + wt_d + np.einsum("pij,i->pj", self.Wk, d_a[:k])
        d_p = -np.einsum("pij,pj->pi", Vinv, back)
        step = np.concatenate([d_a, d_p.reshape(-1)])
        if not np.all(np.isfinite(step)):
            return None
        # the model's decrease from the system itself: H δ = −g − λ D δ on the solved rows (δ = 0
        # on the others), so −(gᵀδ + ½ δᵀ H δ) = ½ (λ δᵀ D δ − gᵀδ), without a product with J
        g_d = float(self.g_a @ d_a) + float(self.g_p.reshape(-1) @ d_p.reshape(-1))
        damp = float(self.D_a @ (d_a * d_a)) + float(np.sum(self.D_p * d_p * d_p))
        self.solved_decrease = 0.5 * (lam * damp - g_d)
        return step

    def model_decrease(self, step: NDArray[np.float64]) -> float:
        """Decrease ``−(gᵀδ + ½ δᵀ H δ)`` of the Gauss–Newton model for any ``step`` (through ``J δ``;
        for the step :meth:`solve` returned, :attr:`solved_decrease` is the same to round-off)."""
        lay, k, n = self.lay, self.lay.k, self.lay.n_camera_side
        d_p = step[n:].reshape(-1, 3)
        Jd = (
            np.einsum("mak,k->ma", self.Jk, step[:k])
            + np.einsum("mai,mi->ma", self.Jc, self._pad(step[k:n])[lay.cam])
            + np.einsum("mai,mi->ma", self.Jp, d_p[lay.pt])
        )
        g = float(self.g_a @ step[:n] + self.g_p.reshape(-1) @ step[n:])
        return -g - 0.5 * float(np.sum(Jd * Jd))


def _cholesky3_inverse(V: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """``L⁻¹`` (lower triangular) and ``V⁻¹ = L⁻ᵀ L⁻¹`` of (P, 3, 3) symmetric positive definite
    blocks ``V = L Lᵀ`` (Cholesky), both (P, 3, 3) float64, in closed form (element-wise over the
    blocks: several times faster than batched LAPACK for 3 × 3); None when a pivot is not positive."""
    a00, a01, a02 = V[:, 0, 0], V[:, 0, 1], V[:, 0, 2]
    a11, a12, a22 = V[:, 1, 1], V[:, 1, 2], V[:, 2, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        if not np.all(a00 > 0):
            return None
        m00 = 1.0 / np.sqrt(a00)
        l10, l20 = a01 * m00, a02 * m00
        d1 = a11 - l10 * l10
        if not np.all(d1 > 0):
            return None
        m11 = 1.0 / np.sqrt(d1)
        l21 = (a12 - l20 * l10) * m11
        d2 = a22 - l20 * l20 - l21 * l21
        if not np.all(d2 > 0):
            return None
    m22 = 1.0 / np.sqrt(d2)
    m10 = -l10 * m00 * m11
    m21 = -l21 * m11 * m22
    m20 = -(l20 * m00 + l21 * m10) * m22
    Linv = np.zeros_like(V)
    Linv[:, 0, 0], Linv[:, 1, 0], Linv[:, 1, 1] = m00, m10, m11
    Linv[:, 2, 0], Linv[:, 2, 1], Linv[:, 2, 2] = m20, m21, m22
    Vinv = np.empty_like(V)
    Vinv[:, 0, 0] = m00 * m00 + m10 * m10 + m20 * m20
    Vinv[:, 0, 1] = Vinv[:, 1, 0] = m10 * m11 + m20 * m21
    Vinv[:, 0, 2] = Vinv[:, 2, 0] = m20 * m22
    Vinv[:, 1, 1] = m11 * m11 + m21 * m21
    Vinv[:, 1, 2] = Vinv[:, 2, 1] = m21 * m22
    Vinv[:, 2, 2] = m22 * m22
    return Linv, Vinv


def _cross_rows(v: NDArray[np.float64], a: NDArray[np.float64]) -> NDArray[np.float64]:
    """(M, 2, 3) cross products ``v_m × a_mr`` of (M, 3) vectors with the two rows of (M, 2, 3)
    blocks, element-wise (``np.cross`` with broadcasting spends most of its time arranging axes)."""
    v0, v1, v2 = v[:, 0, None], v[:, 1, None], v[:, 2, None]
    a0, a1, a2 = a[:, :, 0], a[:, :, 1], a[:, :, 2]
    out = np.empty_like(a)
    out[:, :, 0] = v1 * a2 - v2 * a1
    out[:, :, 1] = v2 * a0 - v0 * a2
    out[:, :, 2] = v0 * a1 - v1 * a0
    return out


def _gram3(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, 3, 3) products ``aᵀ a`` of (N, 2, 3) blocks, element by element (the six distinct
    entries; a batched matmul spends most of its time per 3 × 3 block)."""
    r0, r1 = a[:, 0, :], a[:, 1, :]
    out = np.empty((len(a), 3, 3))
    for i in range(3):
        for j in range(i, 3):
            out[:, i, j] = r0[:, i] * r0[:, j] + r1[:, i] * r1[:, j]
            if j != i:
                out[:, j, i] = out[:, i, j]
    return out


def _gram(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, i, j) stacked products ``aᵀ b`` of (N, r, i) and (N, r, j) blocks (``einsum("nri,nrj->nij")``
    as a batched matmul, several times faster for these small blocks)."""
    return np.matmul(a.transpose(0, 2, 1), b)


def _expand(
    lay: BundleLayout,
    x: NDArray[np.float64],
    step: NDArray[np.float64],
    at_step: tuple[_Linearisation, _Robust],
    loss: str,
    sigma2: float,
    bounded: NDArray[np.intp],
) -> tuple[NDArray[np.float64], _Linearisation, _Robust]:
    """The best of ``x + m · step`` for m = 1, 2, 4, … :data:`_EXPAND_MAX` (stopping at the first
    that does not lower the cost or puts more observations behind their camera), with its residuals
    (no Jacobian) and robust cost; ``at_step``: those of m = 1.

    The expansion phase of a line search (Nocedal & Wright, *Numerical Optimization*, 2nd ed.,
    §3.5) along an accepted step that gained much more than the Gauss–Newton model predicted: the
    IRLS model ``Σ ρ' JᵀJ`` overstates the curvature of Huber's cost along the residuals in its
    linear part, so near the optimum of a start with outliers the steps come out too short by a
    near-constant factor (templeRing's merged key-frames, 3 px Huber: 70 steps in a row gained
    twice the predicted decrease, 1e-5 of the cost each). The trials cost one residual
    evaluation each, not a linearisation."""
    best_x, (best_lin, best_rob) = x + step, at_step
    mult = 2.0
    while mult <= _EXPAND_MAX:
        trial = x + mult * step
        trial[bounded] = np.clip(trial[bounded], -lay.k_bounds, lay.k_bounds)
        lin = lay.linearise(trial, jac=False)
        rob = _robust(loss, lin.e, sigma2)
        if lin.behind > best_lin.behind or not rob.cost < best_rob.cost:
            break
        best_x, best_lin, best_rob = trial, lin, rob
        mult *= 2.0
    return best_x, best_lin, best_rob


def _rmse(e: NDArray[np.float64]) -> float:
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1))))


def bundle_adjust(problem: BundleProblem, options: BundleOptions = BundleOptions()) -> BundleResult:
    """Refine ``problem`` (intrinsics named in ``options.refine``, free poses, all observed points)
    by robust sparse Levenberg–Marquardt; the input is left untouched.

    Steps that would put more observations behind their camera are rejected. Raises ValueError on
    an inconsistent problem or unknown option values."""
    t0 = time.perf_counter()
    opts = options
    lay = BundleLayout(problem, opts)
    sigma2 = float(opts.loss_scale_px) ** 2
    bounded = np.flatnonzero(lay.free_intrinsics >= 3)  # k1, k2 among x[:k]

    x = lay.x0.copy()
    lin = lay.linearise(x)
    rob = _robust(opts.loss, lin.e, sigma2)
    rmse_before = _rmse(lin.e)
    nfev, lam, nu = 1, _LAMBDA0, 2.0
    success, message = False, f"max_nfev ({opts.max_nfev}) reached"
    while nfev < opts.max_nfev:
        if not np.isfinite(rob.cost):
            message = "the start has non-finite residuals"
            break
        if _rmse(lin.e) < _ZERO_RMSE_PX:
            success, message = True, "zero residual"
            break
        if len(lin.Jc) != lay.n_obs:  # trial points are evaluated without the Jacobian
            lin = lay.linearise(x, at=lin)
        normal = _NormalEquations(lay, lin, rob)
        active = np.ones(lay.n_camera_side, dtype=bool)
        g = normal.g_a
        at_bound = np.abs(x[bounded]) >= lay.k_bounds * (1.0 - 1e-12)
        active[bounded[at_bound & (g[bounded] * x[bounded] < 0.0)]] = False
        accepted = stop = False
        while not accepted and nfev < opts.max_nfev:
            step = normal.solve(lam, active)
            if step is None:
                lam, nu = lam * nu, nu * 2.0
                if lam > _LAMBDA_MAX:
                    message, stop = "the damped normal equations stay singular", True
                    break
                continue
            x_new = x + step
            clipped = np.clip(x_new[bounded], -lay.k_bounds, lay.k_bounds)
            exact = bool(np.array_equal(clipped, x_new[bounded]))  # the step solves the damped system
            x_new[bounded] = clipped
            step = x_new - x
            small = float(np.linalg.norm(step)) <= _XTOL * (_XTOL + float(np.linalg.norm(x)))
            lin_new = lay.linearise(x_new, jac=False)
            nfev += 1
            rob_new = _robust(opts.loss, lin_new.e, sigma2)
            cost_new = rob_new.cost
            if lin_new.behind > lin.behind or not np.isfinite(cost_new):
                cost_new = np.inf
            predicted = normal.solved_decrease if exact else normal.model_decrease(step)
            ratio = (rob.cost - cost_new) / predicted if predicted > 0 else -1.0
            if _TRACE:
                print(f"nfev={nfev} cost={rob.cost:.6g} new={cost_new:.6g} ratio={ratio:.3f} lam={lam:.2e}")
            if ratio > _EXPAND_RATIO and lam <= _EXPAND_LAMBDA:
                x_new, lin_new, rob_new = _expand(lay, x, step, (lin_new, rob_new), opts.loss, sigma2, bounded)
                cost_new = rob_new.cost
            if ratio > 0:
                accepted = True
                reduction = rob.cost - cost_new
                x, lin, rob = x_new, lin_new, rob_new
                lam = max(lam * max(1.0 / 3.0, 1.0 - (2.0 * ratio - 1.0) ** 3), _LAMBDA_MIN)
                nu = 2.0
                if reduction < opts.ftol * (cost_new + reduction) and ratio > 0.25:
                    success, message, stop = True, f"ftol: cost reduction below {opts.ftol:g} of the cost", True
            else:
                lam, nu = lam * nu, nu * 2.0
            if small:
                success, message, stop = True, f"xtol: step below {_XTOL:g} of |x|", True
            if stop or lam > _LAMBDA_MAX:
                break
        if stop:
            break
        if lam > _LAMBDA_MAX:
            success, message = True, "no further decrease possible"
            break
    if _rmse(lin.e) < _ZERO_RMSE_PX and not success:
        success, message = True, "zero residual"
    if lay.note:
        message = f"{message}; {lay.note}"
    return BundleResult(
        problem=lay.unpack(x, problem),
        rmse_before=rmse_before,
        rmse_after=_rmse(lin.e),
        residuals=lin.e.copy(),
        nfev=nfev,
        time_s=time.perf_counter() - t0,
        success=success,
        message=message,
    )


@dataclass(frozen=True)
class IntrinsicsCovariance:
    """Marginal uncertainty of the free intrinsics at a bundle-adjusted solution."""

    names: tuple[str, ...]
    """Name of each free intrinsic (of :data:`INTRINSICS`), in ``covariance`` order."""
    covariance: NDArray[np.float64]
    """(k, k) float64 marginal covariance (px², and px² per unit for k1, k2) of those intrinsics,
    the poses and points eliminated."""
    sigma_px: float
    """Estimated standard deviation of one image coordinate (px) that scales it."""

    def sd(self, name: str) -> float:
        """Standard deviation of the intrinsic ``name`` (``f``, ``cx``, ``cy``, ``k1``, ``k2``)."""
        i = self.names.index(name)
        return float(np.sqrt(max(float(self.covariance[i, i]), 0.0)))


_COVARIANCE_DAMPING = 1e-9
"""Relative diagonal loading of the normal equations when they are inverted for a covariance
(keeps a point seen from two nearly coincident views invertible; far below any real information)."""


def intrinsics_covariance(problem: BundleProblem, options: BundleOptions = BundleOptions()) -> IntrinsicsCovariance:
    """Marginal covariance of the intrinsics freed by ``options.refine`` at ``problem``'s current
    (adjusted) state, with the gauge of ``options`` (held cameras and scale).

    The Gauss–Newton approximation ``σ² (JᵀWJ)⁻¹`` of the covariance at a least-squares optimum
    (Hartley & Zisserman, *Multiple View Geometry*, 2nd ed., §5.2.3 and A6.4; Triggs et al. 2000
    §10), with the robust loss's IRLS weights ``W = ρ'`` and ``σ² = Σ ρ' |e|² / (2M − n)``. The
    points are eliminated through the reduced camera system ``S`` (Schur complement, as in each
    solver step); the intrinsics block of ``S⁻¹`` is their marginal covariance, poses and points
    free. Raises ValueError when nothing is free or the system is singular."""
    lay = BundleLayout(problem, options)
    if lay.k == 0:
        raise ValueError("no free intrinsics: options.refine is empty")
    lin = lay.linearise(lay.x0)
    rob = _robust(options.loss, lin.e, float(options.loss_scale_px) ** 2)
    normal = _NormalEquations(lay, lin, rob)
    system = normal.reduced(_COVARIANCE_DAMPING)
    if system is None:
        raise ValueError("the normal equations are singular at this solution")
    S = system[0]
    scale = 1.0 / np.sqrt(np.maximum(np.diag(S), 1e-300))
    try:
        factor = scipy.linalg.cho_factor(S * scale[:, None] * scale[None, :], check_finite=False)
    except np.linalg.LinAlgError as exc:
        raise ValueError("the reduced camera system is not positive definite") from exc
    unit = np.zeros((lay.n_camera_side, lay.k))
    unit[np.arange(lay.k), np.arange(lay.k)] = scale[: lay.k]
    block = scale[: lay.k, None] * scipy.linalg.cho_solve(factor, unit, check_finite=False)[: lay.k]
    dof = max(2 * lay.n_obs - lay.n_params, 1)
    sigma2 = float(np.sum(rob.weight * np.sum(lin.e * lin.e, axis=1))) / dof
    names = tuple(INTRINSICS[i] for i in lay.free_intrinsics)
    return IntrinsicsCovariance(names, sigma2 * 0.5 * (block + block.T), float(np.sqrt(sigma2)))


def predicted_decrease(problem: BundleProblem, options: BundleOptions = BundleOptions()) -> tuple[float, float]:
    """The robust cost at ``problem``'s current state and the decrease of it that one Gauss–Newton
    step over the parameters of ``options`` predicts (the step of the model ``Σ ρ' JᵀJ``, nearly
    undamped: :data:`_COVARIANCE_DAMPING`). At the optimum of a problem with fewer parameters it is
    the score (Lagrange multiplier) test of the extra ones (Rao 1948; Buse, *The American
    Statistician* 1982): how much freeing them could lower the cost, to second order, without the
    adjustment itself. Raises ValueError when the normal equations are singular."""
    lay = BundleLayout(problem, options)
    lin = lay.linearise(lay.x0)
    rob = _robust(options.loss, lin.e, float(options.loss_scale_px) ** 2)
    normal = _NormalEquations(lay, lin, rob)
    if normal.solve(_COVARIANCE_DAMPING, np.ones(lay.n_camera_side, dtype=bool)) is None:
        raise ValueError("the normal equations are singular at this state")
    return float(rob.cost), float(normal.solved_decrease)
