"""Self-calibration of the shared camera from the footage alone (no EXIF).

* **Focal length.** The essential-matrix start needs a focal guess, and a wrong guess gives a
  projectively distorted reconstruction that bundle adjustment cannot always bring back. Following
  the "search f by the bundle-adjustment cost" strategy, a short run of key-frames is reconstructed
  for each focal length of a logarithmic grid (0.6–8.5 image widths, covering fields of view from
  90° down to the near-orthographic 7° of the Middlebury dino), with f held, and scored by the
  truncated quadratic reprojection cost over *all* its observations (an observation left out of
  the reconstruction costs the truncation, so a guess cannot win by rejecting data). The four
  inner grid values are tried first, an outer one only while the best cost lies at the edge of
  those tried. A parabola through the best grid value and its neighbours in log f refines the
  minimum; bundle adjustment with f free then takes it from there.
* **Radial distortion.** k1 (then k2) is added to the final adjustment only where the data can
  determine it: the field of view must be wide enough for the distortion to be distinguishable from
  a change of focal length (the normalised image radius ``r_max = half diagonal / f`` at least
  ``min_radius_k1`` for k1, ``min_radius_k2`` for k2) and the term must lower the reprojection
  error by a meaningful fraction. On near-orthographic views (``r_max`` ≈ 0.12 for the dino) a free
  k1 just trades against f and drifts, so it is left at zero and the report says why.
* **Principal point.** Held at the image centre unless the data both determines it and moves it:
  a trial adjustment frees (cx, cy); its marginal covariance from the normal equations
  (``sfm/bundle.py`` :func:`~worker.pipeline.sfm.bundle.intrinsics_covariance`) must give a
  standard deviation of at most ``max_sd`` of the image diagonal on both axes (the views constrain
  it), the offset from the centre must stay within the bounded prior ``max_offset`` of the diagonal,
  and the centre must be rejected by a Wald test (Mahalanobis distance² of the offset under that
  covariance above the χ²₂ quantile ``min_chi2``). Otherwise the centre is kept: on near-orthographic
  views (dinoRing: σ = (89, 39) px) a shift of the principal point is a rotation of every camera,
  and a free one drifts to (−48, 369) px for a 0.03 % lower RMSE (rotation error 0.9° → 7°); the
  temple video, whose frames mix two principal points, gives σ(cx) = 24 px and keeps the centre.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from worker.pipeline.sfm.adjust import adjust, intrinsics_uncertainty, score_gain
from worker.pipeline.sfm.camera import default_params
from worker.pipeline.sfm.incremental import GrowOptions, grow
from worker.pipeline.sfm.parallel import fork_map
from worker.pipeline.sfm.reconstruction import Reconstruction
from worker.pipeline.sfm.tracks import TrackTable

FOCAL_GRID_WIDTHS: tuple[float, ...] = (0.6, 1.0, 1.7, 2.9, 5.0, 8.5)
"""Focal lengths tried, in units of the larger image side."""


def truncated_cost(table: TrackTable, recon: Reconstruction, frames: Sequence[int], tau_px: float) -> float:
    """Mean truncated squared reprojection error ``min(e², τ²)`` (px²) over every observation in
    ``frames`` of a track seen at least twice among them; observations the reconstruction does not
    explain (unregistered frame, no point, rejected) count ``τ²``."""
    sel = np.zeros(table.n_frames, bool)
    sel[np.asarray(frames, dtype=np.int64)] = True
    obs = np.flatnonzero(sel[table.frame])
    counts = np.bincount(table.track[obs], minlength=table.n_tracks)
    obs = obs[counts[table.track[obs]] >= 2]
    if len(obs) == 0:
        return float(tau_px**2)
    active = recon.registered[table.frame[obs]] & recon.has_point[table.track[obs]] & recon.obs_ok[obs]
    e2 = np.full(len(obs), tau_px**2)
    e2[active] = np.minimum(recon.errors(table, obs[active]) ** 2, tau_px**2)
    return float(e2.mean())


@dataclass(frozen=True)
class FocalSearch:
    """Result of the focal-length search."""

    focal_px: float
    """Best focal length (px), before the free-f adjustment."""
    frames: tuple[int, ...]
    """Key-frames the search reconstructed."""
    tried: tuple[tuple[float, float], ...]
    """(focal px, truncated cost px²) of every grid value tried, in grid order."""


def search_focal(
    table: TrackTable,
    frames: Sequence[int],
    width: int,
    height: int,
    opts: GrowOptions,
    tau_px: float = 2.0,
    grid: Sequence[float] = FOCAL_GRID_WIDTHS,
    processes: int = 1,
) -> FocalSearch:
    """Best focal length for reconstructing ``frames`` (see the module docstring); the grid's
    trials are independent and run on ``processes`` processes (``sfm/parallel.py``: the same
    result as one). The inner grid values are tried first and the outer ones only while the
    lowest cost lies at the edge of those tried, so the minimum is always bracketed by higher
    costs (or at the grid's end) — the full grid's answer wherever the cost has one minimum."""
    side = float(max(width, height))
    held = replace(opts, refine=frozenset(), local_nfev=4, final_nfev=15, ftol=1e-4)

    def trial(f: float) -> float:
        res = grow(table, frames, default_params(width, height, f), held)
        return truncated_cost(table, res.recon, frames, tau_px) if res is not None else float(tau_px**2)

    focals = [ratio * side for ratio in grid]
    cost: dict[int, float] = {}

    def evaluate(indices: Sequence[int]) -> None:
        cost.update(zip(indices, fork_map(trial, [focals[k] for k in indices], processes), strict=True))

    # bracketing: the grid's inner values first, then outward one value at a time while the
    # lowest cost sits at the edge of those tried (the outer values are the unlikely extremes)
    lo, hi = (1, len(focals) - 2) if len(focals) >= 4 else (0, len(focals) - 1)
    evaluate(range(lo, hi + 1))
    while True:
        first = min(cost, key=lambda k: (cost[k], k))  # the lowest index among equal costs, as argmin
        if first == lo and lo > 0:
            lo -= 1
            evaluate([lo])
        elif first == hi and hi < len(focals) - 1:
            hi += 1
            evaluate([hi])
        else:
            break
    tried = [(focals[k], cost[k]) for k in range(lo, hi + 1)]
    costs = np.array([c for _, c in tried])
    i = first - lo  # the lowest cost, bracketed unless at the grid's end
    best = tried[i][0]
    if 0 < i < len(tried) - 1:  # parabola through three neighbours in log f
        x = np.log([tried[i - 1][0], tried[i][0], tried[i + 1][0]])
        y = costs[i - 1 : i + 2]
        den = (x[0] - x[1]) * (x[0] - x[2]) * (x[1] - x[2])
        a = (x[2] * (y[1] - y[0]) + x[1] * (y[0] - y[2]) + x[0] * (y[2] - y[1])) / den
        b = (x[2] ** 2 * (y[0] - y[1]) + x[1] ** 2 * (y[2] - y[0]) + x[0] ** 2 * (y[1] - y[2])) / den
        if a > 0:
            best = float(np.exp(np.clip(-b / (2 * a), x[0], x[2])))
    return FocalSearch(best, tuple(int(f) for f in frames), tuple(tried))


K_BOUND = 0.5
"""Bound on |k1|, |k2| in every adjustment."""

SCORE_MARGIN = 5.0
"""A radial term's trial adjustment is skipped when the score test (:func:`score_gain`) predicts
less than 1/``SCORE_MARGIN`` of the decrease of the squared errors that its RMSE-gain rule needs.
The score is the Huber cost's: with errors well inside the loss's scale it is the decrease itself
(templeRing: 0.67 % predicted, 0.64 % found by the trial, 3.96 % needed); with errors a few times
the scale it falls towards a quarter of it (the IRLS model doubles the curvature of the loss's
linear part, and there |e| falls half as fast as e²: 0.36 of it at 2 px of noise, 0.26–0.29 at 4 px),
so a fifth never skips a term the trial would keep."""


@dataclass
class DistortionChoice:
    """Which radial terms the data supports."""

    recon: Reconstruction
    """The reconstruction after the accepted adjustments."""
    refine: frozenset[str]
    """Intrinsics refined from now on (``f`` plus the accepted terms)."""
    note: str
    """Why (for the report)."""


def _rmse(table: TrackTable, recon: Reconstruction) -> float:
    e = recon.errors(table, recon.active_obs(table))
    return float(np.sqrt(np.mean(e**2))) if len(e) else 0.0


def image_radius(width: int, height: int, focal: float) -> float:
    """The normalised image radius ``r_max`` = half the image diagonal / f: how far from
    orthographic the views are (the distortion terms and the near-orthographic focal step
    of the calibrate stage decide on it)."""
    return 0.5 * float(np.hypot(width, height)) / focal


def choose_distortion(
    table: TrackTable,
    recon: Reconstruction,
    mode: str,
    width: int,
    height: int,
    refine: frozenset[str],
    gauge: int,
    min_radius_k1: float = 0.2,
    min_radius_k2: float = 0.35,
    min_gain: float = 0.02,
    max_nfev: int = 40,
    ftol: float = 1e-8,
) -> DistortionChoice:
    """Add k1, then k2, to the refined intrinsics of an adjusted reconstruction where ``mode``
    (``auto``, ``none``, ``k1``, ``k1k2``) and the data allow (see the module docstring): in
    ``auto`` a term is kept when the normalised image radius is large enough, it lowers the RMSE
    by at least ``min_gain`` (relative) and it does not sit at its bound ``K_BOUND``. Each trial
    adjustment stops after ``max_nfev`` steps or a relative cost decrease below ``ftol``; it is not
    run where the score test at the current optimum (:func:`~worker.pipeline.sfm.adjust.score_gain`,
    one linearisation) predicts less than 1/:data:`SCORE_MARGIN` of the decrease that ``min_gain``
    needs: the term is then rejected without it (on distortion-free footage the trial was a third
    of a second of adjustment for a known "no"). The score is a second-order prediction, not a
    bound: the margin covers how far it falls short under the Huber loss."""
    r_max = image_radius(width, height, float(recon.params[0]))
    fov = float(np.degrees(2 * np.arctan(r_max)))
    if mode == "none":
        return DistortionChoice(recon, refine, "not estimated (distortion = none)")
    if mode in ("k1", "k1k2"):
        terms = {"k1"} if mode == "k1" else {"k1", "k2"}
        out = recon.copy()
        adjust(
            table, out, None, refine=refine | terms, fixed_frames=[gauge], max_nfev=max_nfev, k_bound=K_BOUND, ftol=ftol
        )
        return DistortionChoice(out, refine | terms, f"{' and '.join(sorted(terms))} estimated (distortion = {mode})")
    if r_max < min_radius_k1:
        return DistortionChoice(
            recon,
            refine,
            f"near-orthographic views (diagonal field of view {fov:.1f}°, half-diagonal/f = {r_max:.3f} < "
            f"{min_radius_k1}): k1, k2 cannot be told apart from the focal length, kept at 0",
        )
    current, base = recon, _rmse(table, recon)
    accepted: set[str] = set()
    notes: list[str] = []
    for term, min_radius in (("k1", min_radius_k1), ("k2", min_radius_k2)):
        if r_max < min_radius:
            notes.append(f"{term} not tried (half-diagonal/f = {r_max:.3f} < {min_radius})")
            break
        needed = 1.0 - (1.0 - min_gain) ** 2  # the cost decrease (∝ RMSE²) of a min_gain RMSE gain
        score = score_gain(table, current, refine | accepted | {term}, [gauge], k_bound=K_BOUND)
        if score is not None and score < needed / SCORE_MARGIN:
            notes.append(
                f"{term} not tried: the score test predicts a {score:.2%} lower cost, under 1/{SCORE_MARGIN:g} of the "
                f"{needed:.2%} that a {min_gain:.0%} RMSE gain needs"
            )
            break
        trial = current.copy()
        adjust(
            table,
            trial,
            None,
            refine=refine | accepted | {term},
            fixed_frames=[gauge],
            max_nfev=max_nfev,
            k_bound=K_BOUND,
            ftol=ftol,
        )
        rmse = _rmse(table, trial)
        value = float(trial.params[3 if term == "k1" else 4])
        if abs(value) >= 0.98 * K_BOUND:
            notes.append(f"{term} rejected: it runs to its bound ({value:+.3f}), the data does not determine it")
            break
        if rmse > base * (1.0 - min_gain):
            notes.append(
                f"{term} rejected: RMSE {base:.4f} → {rmse:.4f} px is less than a {min_gain:.0%} gain ({term} = {value:+.4f})"
            )
            break
        notes.append(f"{term} = {value:+.5f} kept: RMSE {base:.4f} → {rmse:.4f} px")
        accepted.add(term)
        current, base = trial, rmse
    return DistortionChoice(current, refine | accepted, "; ".join(notes))


@dataclass
class PrincipalPointChoice:
    """Whether the principal point is refined, and why."""

    recon: Reconstruction
    """The reconstruction: the trial's when the principal point is refined, else the input."""
    refine: frozenset[str]
    """Intrinsics refined from now on (with ``pp`` when refined)."""
    note: str
    """Why (for the report)."""
    sd_px: tuple[float, float] | None = None
    """Standard deviations (px) of cx, cy at the trial, when computed."""


CHI2_2_999 = 13.8155
"""χ² quantile with 2 degrees of freedom at 0.999 (−2 ln 0.001)."""


def choose_principal_point(
    table: TrackTable,
    recon: Reconstruction,
    mode: bool | str,
    width: int,
    height: int,
    refine: frozenset[str],
    gauge: int,
    max_sd: float = 0.005,
    max_offset: float = 0.1,
    min_chi2: float = CHI2_2_999,
    max_nfev: int = 40,
    ftol: float = 1e-8,
) -> PrincipalPointChoice:
    """Free the principal point of an adjusted reconstruction where ``mode`` (``True``: always,
    ``False``: never, ``"auto"``: by the rule of the module docstring, ``max_sd`` and
    ``max_offset`` as fractions of the image diagonal) says so. The trial adjustment holds
    ``gauge`` and stops after ``max_nfev`` steps or a relative cost decrease below ``ftol``."""
    if mode is False:
        return PrincipalPointChoice(recon, refine, "fixed at the image centre (refine_principal_point = false)")
    free = refine | {"pp"}
    diagonal = float(np.hypot(width, height))
    if mode is not True:  # the views must determine it: σ at the current solution, before any trial
        cov = intrinsics_uncertainty(table, recon, free, [gauge])
        if cov is None:
            return PrincipalPointChoice(recon, refine, "kept at the image centre: the normal equations are singular")
        sd = (cov.sd("cx"), cov.sd("cy"))
        if max(sd) > max_sd * diagonal:
            return PrincipalPointChoice(
                recon,
                refine,
                f"kept at the image centre: the views do not determine it (σ = ({sd[0]:.1f}, {sd[1]:.1f}) px > "
                f"{max_sd:.1%} of the diagonal)",
                sd,
            )
    trial = recon.copy()
    adjust(table, trial, None, refine=free, fixed_frames=[gauge], max_nfev=max_nfev, ftol=ftol)
    cx, cy = (float(v) for v in trial.params[1:3])
    if mode is True:
        return PrincipalPointChoice(trial, free, f"refined to ({cx:.1f}, {cy:.1f}) (refine_principal_point = true)")
    offset = trial.params[1:3] - recon.params[1:3]
    where = f"trial ({cx:.1f}, {cy:.1f}), {float(np.hypot(*offset)):.1f} px from the centre"
    cov = intrinsics_uncertainty(table, trial, free, [gauge])
    if cov is None:
        return PrincipalPointChoice(recon, refine, f"kept at the image centre: {where}, covariance singular")
    sd = (cov.sd("cx"), cov.sd("cy"))
    sds = f"σ = ({sd[0]:.1f}, {sd[1]:.1f}) px"
    if float(np.hypot(*offset)) > max_offset * diagonal:
        return PrincipalPointChoice(
            recon,
            refine,
            f"kept at the image centre: {where}, outside the prior bound ({max_offset:.0%} of the diagonal)",
            sd,
        )
    i = [cov.names.index("cx"), cov.names.index("cy")]
    chi2 = float(offset @ np.linalg.solve(cov.covariance[np.ix_(i, i)], offset))
    if chi2 < min_chi2:
        return PrincipalPointChoice(
            recon,
            refine,
            f"kept at the image centre: {where}; the centre fits ({sds}, χ² = {chi2:.1f} < {min_chi2:.1f})",
            sd,
        )
    return PrincipalPointChoice(trial, free, f"refined: {where}, {sds}, χ² = {chi2:.1f}", sd)
