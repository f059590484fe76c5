"""Grow a reconstruction across weak links: the last resort for the images no fragment reached.

Incremental structure from motion (Schönberger & Frahm, CVPR 2016, §4.2) registers a new image by
PnP on the 2D–3D correspondences it has with the model. Where the match graph is thin (a sparse
ring of a low-texture object: dinoSparseRing's edge-on views share 15–30 matches with their
neighbours and almost no track spans three views) a new image has too few such correspondences:
its tracks are seen by one registered image only, so they have no 3D point yet, and the two-view
relative pose of such a pair is ill-posed on near-orthographic views (f ≈ 3300 px for 640 px: the
bas-relief ambiguity trades the rotation angle against the depth of the points, Szeliski & Kang,
"Shape ambiguities in structure from motion", PAMI 1997).

The bridge here resolves that ambiguity with the depths the model already has: a track seen in a
registered image ``r`` but without a point is given a provisional point on ``r``'s viewing ray,
at the median depth of the ``k`` model points that ``r`` sees nearest to it in the image (the
surface is locally smooth, so neighbouring image points have similar depths: a nearest-neighbour
depth interpolation, robust by the median). The new image is resected by PnP (SQPnP in RANSAC, then Levenberg–Marquardt
on the inliers) on its real and provisional correspondences with a loose threshold; the
provisional points are then dropped and the image's tracks triangulated from their real
observations, and the image is kept only if enough of them reproject within the outlier
threshold. Frames with enough real correspondences are resected the usual way; every addition is
followed by a bundle adjustment of the model. (The provisional points are not adjusted with the
new image alone: with two-view tracks only, that problem is flat along the bas-relief family, and
on dinoSparseRing such an adjustment took a frame placed 0.8° from the truth to 16°.)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from worker.pipeline.evaluate import Similarity
from worker.pipeline.sfm.adjust import adjust, reject_outliers
from worker.pipeline.sfm.camera import normalise
from worker.pipeline.sfm.merge import MergeStep, absorb, apply_similarity, merge_fragments, scene_depth
from worker.pipeline.sfm.reconstruction import Reconstruction
from worker.pipeline.sfm.resection import correspondences, resect
from worker.pipeline.sfm.tracks import TrackTable
from worker.pipeline.sfm.triangulate import triangulate_tracks

DEPTH_NEIGHBOURS = 8
"""Model points (nearest in the reference image) whose median depth a provisional point takes."""


@dataclass(frozen=True)
class BridgeOptions:
    """Thresholds of :func:`bridge_frames`."""

    ransac_px: float = 2.0
    """PnP inlier threshold on real correspondences (px)."""
    min_inliers: int = 12
    """Fewest PnP inliers of an ordinary resection."""
    provisional_ransac_px: float = 12.0
    """PnP inlier threshold when provisional points take part (px): their depth is only the
    neighbours' (a 1 % depth error moves a point ~10 px in a view 20° away at f ≈ 3300 px)."""
    min_provisional_inliers: int = 8
    """Fewest PnP inliers (real and provisional) of a bridged frame."""
    min_reference_points: int = 20
    """Fewest model points a registered frame must see to lend its depths to provisional points
    (dinoSparseRing, before the global adjustment: a frame bridged from one seeing 12 points
    landed 50° off; with this minimum every bridged frame was within 5° of the truth)."""
    min_observations: int = 8
    """Fewest observations of a bridged frame within ``max_error_px`` once its tracks are
    triangulated."""
    min_fraction: float = 0.5
    """Least fraction of a bridged frame's candidate correspondences (real and provisional) that
    must end up within ``max_error_px`` once its tracks are triangulated."""
    max_error_px: float = 3.0
    """Outlier threshold after an adjustment (px)."""
    min_angle_deg: float = 1.0
    """Smallest triangulation angle of a new point (degrees)."""
    nfev: int = 20
    """Most tried steps of each adjustment."""


@dataclass
class BridgeResult:
    """What :func:`bridge_frames` did."""

    resected: list[int] = field(default_factory=list)
    """Frames registered by ordinary PnP, in order."""
    bridged: list[int] = field(default_factory=list)
    """Frames registered through provisional points, in order."""
    failed: list[int] = field(default_factory=list)


def point_depths(
    table: TrackTable, recon: Reconstruction, frame: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(K, 2) float64 pixel positions in ``frame`` of its active observations and (K,) float64
    the depths of their points in that camera."""
    obs = recon.active_obs(table, np.asarray([frame]))
    return table.xy[obs], recon.depths(table, obs)


def provisional_points(
    table: TrackTable, recon: Reconstruction, frame: int, k: int = DEPTH_NEIGHBOURS, min_points: int = 20
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Provisional world points for the tracks of ``frame`` that have no point but a trusted
    observation in a registered frame: back-projected from that frame (the one with the most
    model points among them, at least ``min_points``: a sparse depth sample misplaces them) at
    the median depth of its ``k`` image-nearest model points. Returns (K,) int64 track ids and
    (K, 3) float64 world points."""
    obs = table.frame_obs(frame)
    tracks = table.track[obs[~recon.has_point[table.track[obs]] & recon.obs_ok[obs]]]
    if len(tracks) == 0:
        return np.zeros(0, np.int64), np.zeros((0, 3))
    cache: dict[int, tuple[NDArray[np.float64], NDArray[np.float64]]] = {}
    out_t: list[int] = []
    out_x: list[NDArray[np.float64]] = []
    for t in tracks.tolist():
        lo, hi = int(table.track_start[t]), int(table.track_start[t + 1])
        cand = [o for o in range(lo, hi) if recon.registered[table.frame[o]] and recon.obs_ok[o]]
        if not cand:
            continue
        for o in cand:
            f = int(table.frame[o])
            if f not in cache:
                cache[f] = point_depths(table, recon, f)
        o = max(cand, key=lambda o: len(cache[int(table.frame[o])][1]))
        r = int(table.frame[o])
        xy, depth = cache[r]
        if len(depth) < max(min_points, 3):
            continue
        near = np.argsort(np.linalg.norm(xy - table.xy[o], axis=1))[:k]
        z = float(np.median(depth[near]))
        ray = np.append(normalise(recon.params, table.xy[o : o + 1])[0], 1.0)
        out_t.append(t)
        out_x.append(recon.rotation(r).T @ (z * ray - recon.tvecs[r]))
    if not out_t:
        return np.zeros(0, np.int64), np.zeros((0, 3))
    return np.asarray(out_t, np.int64), np.asarray(out_x, np.float64)


def bridge_frame(table: TrackTable, recon: Reconstruction, frame: int, opts: BridgeOptions) -> Reconstruction | None:
    """A copy of ``recon`` with ``frame`` registered through provisional points and its tracks
    triangulated from their real observations, or ``None`` when too few of them then fit."""
    tracks, X = provisional_points(table, recon, frame, min_points=opts.min_reference_points)
    candidates = len(tracks) + len(correspondences(table, recon, frame))
    if candidates < opts.min_provisional_inliers:
        return None
    trial = recon.copy()
    trial.points[tracks], trial.has_point[tracks] = X, True
    res = resect(table, trial, frame, opts.provisional_ransac_px, min_inliers=opts.min_provisional_inliers)
    if res is None:
        return None
    trial = recon.copy()  # the provisional points only placed the frame: its tracks are triangulated anew
    trial.rvecs[frame], trial.tvecs[frame], trial.registered[frame] = res.rvec, res.tvec, True
    triangulate_tracks(table, trial, table.frame_tracks(frame), opts.min_angle_deg, opts.max_error_px)
    obs = trial.active_obs(table, np.asarray([frame]))
    fitting = int(np.sum(trial.errors(table, obs) <= opts.max_error_px)) if len(obs) else 0
    if fitting < max(opts.min_observations, opts.min_fraction * candidates):
        return None  # counted: the frame's observations with a point (old and new) within max_error_px
    return trial


def add_frame(table: TrackTable, recon: Reconstruction, frame: int, opts: BridgeOptions) -> str | None:
    """Register ``frame`` in place by ordinary resection or else through provisional points;
    returns ``"resected"``, ``"bridged"`` or ``None``."""
    res = resect(table, recon, frame, opts.ransac_px, min_inliers=opts.min_inliers)
    how: str | None = None
    if res is not None:
        recon.rvecs[frame], recon.tvecs[frame], recon.registered[frame] = res.rvec, res.tvec, True
        how = "resected"
    else:
        trial = bridge_frame(table, recon, frame, opts)
        if trial is None:
            return None
        for name in ("rvecs", "tvecs", "registered", "points", "has_point", "obs_ok"):
            setattr(recon, name, getattr(trial, name))
        how = "bridged"
    triangulate_tracks(table, recon, table.frame_tracks(frame), opts.min_angle_deg, opts.max_error_px)
    return how


def bridge_frames(
    table: TrackTable, recon: Reconstruction, frames: Sequence[int], opts: BridgeOptions = BridgeOptions()
) -> BridgeResult:
    """Register the unregistered ``frames`` into ``recon`` in place, one at a time, the frame with
    the most real (then provisional) correspondences first, each followed by a bundle adjustment of
    every registered frame (the first one held) and outlier rejection."""
    out = BridgeResult()
    pending = [int(f) for f in frames if not recon.registered[f]]
    if not recon.registered.any():
        out.failed = pending
        return out
    gauge = int(np.flatnonzero(recon.registered)[0])
    while pending:
        ranked = sorted(pending, key=lambda f: -_link_score(table, recon, f))
        added = None
        for f in ranked:
            how = add_frame(table, recon, f, opts)
            if how is not None:
                added = f
                (out.resected if how == "resected" else out.bridged).append(f)
                break
        if added is None:
            out.failed = pending
            break
        pending.remove(added)
        adjust(table, recon, None, fixed_frames=[gauge], max_nfev=opts.nfev)
        reject_outliers(table, recon, opts.max_error_px)
        triangulate_tracks(table, recon, None, opts.min_angle_deg, opts.max_error_px)
    return out


def _link_score(table: TrackTable, recon: Reconstruction, frame: int) -> int:
    """Real correspondences of ``frame`` (weighted) plus its trusted observations of tracks seen
    in a registered frame."""
    obs = table.frame_obs(frame)
    real = len(correspondences(table, recon, frame))
    seen = np.zeros(table.n_tracks, bool)
    reg = recon.registered[table.frame] & recon.obs_ok
    seen[table.track[reg]] = True
    linked = int((seen[table.track[obs]] & recon.obs_ok[obs]).sum())
    return 4 * real + linked


def depth_ratio(table: TrackTable, merged: Reconstruction, frag: Reconstruction, frame: int) -> float | None:
    """Merged units per ``frag`` unit from the depths in ``frame`` (registered in both): the median
    ratio over the points both have, with at least 3 of them; else the ratio of the median depths
    of the points each has there. ``None`` for a non-positive median."""
    obs_m = merged.active_obs(table, np.asarray([frame]))
    obs_g = frag.active_obs(table, np.asarray([frame]))
    both = np.intersect1d(obs_m, obs_g)
    if len(both) >= 3:
        ratio = merged.depths(table, both) / frag.depths(table, both)
        s = float(np.median(ratio))
    else:
        num, den = float(np.median(merged.depths(table, obs_m))), float(np.median(frag.depths(table, obs_g)))
        s = num / den if den > 0 else -1.0
    return s if s > 0 else None


def camera_similarity(
    table: TrackTable, merged: Reconstruction, frag: Reconstruction, min_points: int = 8
) -> tuple[Similarity, int] | None:
    """The similarity mapping ``frag``'s world into ``merged``'s that makes one frame both
    registered coincide (its camera frames equal up to scale), with that frame; the scale from
    the depths of the points the frame sees in each (:func:`depth_ratio`: the same surface from
    the same camera). The frame is the one with the most points in the poorer of the two; ``None``
    when no shared frame sees ``min_points`` points in both."""
    best: tuple[int, int] | None = None
    for f in np.flatnonzero(merged.registered & frag.registered).tolist():
        n = min(len(merged.active_obs(table, np.asarray([f]))), len(frag.active_obs(table, np.asarray([f]))))
        if n >= min_points and (best is None or n > best[1]):
            best = (f, n)
    if best is None:
        return None
    f = best[0]
    s = depth_ratio(table, merged, frag, f)
    if s is None:
        return None
    R_m, R_g = merged.rotation(f), frag.rotation(f)
    # R_m X_m + t_m = s (R_g X_g + t_g)  ⇒  X_m = s R_mᵀ R_g X_g + R_mᵀ (s t_g − t_m)
    return Similarity(s, R_m.T @ R_g, R_m.T @ (s * frag.tvecs[f] - merged.tvecs[f])), f


def camera_merge_step(
    table: TrackTable, merged: Reconstruction, frag: Reconstruction, index: int, sim: Similarity
) -> MergeStep:
    """The :class:`MergeStep` of attaching ``frag`` by ``sim``, measured as the similarity merge
    measures its own: over the points both have, the share within 5 % of the merged scene depth
    after ``sim`` (``inliers``) and their median distance as a fraction of it (``residual``; 0
    with no point in common)."""
    both = np.flatnonzero(merged.has_point & frag.has_point)
    depth = scene_depth(merged, table)
    d = np.linalg.norm(merged.points[both] - sim.apply(frag.points[both]), axis=1) / depth
    return MergeStep(
        fragment=index,
        shared_frames=int((merged.registered & frag.registered).sum()),
        shared_points=len(both),
        inliers=int(np.sum(d <= 0.05)),
        scale=sim.scale,
        residual=float(np.median(d)) if len(d) else 0.0,
    )


def merge_by_cameras(
    table: TrackTable, grown: Sequence[Reconstruction]
) -> tuple[Reconstruction | None, list[MergeStep], list[int]]:
    """Merge the reconstructions by similarity over shared frames and points
    (:func:`~worker.pipeline.sfm.merge.merge_fragments`), then attach each one left out through a
    frame it shares with the merged set (:func:`camera_similarity`), as long as any attaches.
    Returns the merged reconstruction, the steps, and the indices never attached."""
    merged, steps, left = merge_fragments(table, grown)
    if merged is None:
        return None, steps, left
    attached = True
    while left and attached:
        attached = False
        for i in list(left):
            found = camera_similarity(table, merged, grown[i])
            if found is None:
                continue
            sim, _ = found
            steps.append(camera_merge_step(table, merged, grown[i], i, sim))
            absorb(merged, apply_similarity(grown[i], sim))
            left.remove(i)
            attached = True
    return merged, steps, left


def bridge_fragments(
    table: TrackTable,
    merged: Reconstruction,
    others: Sequence[Reconstruction],
    frames: Sequence[int],
    opts: BridgeOptions = BridgeOptions(),
) -> tuple[Reconstruction, list[BridgeResult], list[MergeStep]]:
    """Register the ``frames`` that the merged fragments (``merged``) lack, with ``others`` the
    fragments that could not be merged. Each reconstruction is first grown (:func:`bridge_frames`)
    over the frames that no other one has — a frame is best bridged from the side whose points
    are dense around it — then they are merged (:func:`merge_by_cameras`: where the fragments
    meet only at the bridged frames, through a shared camera; step ``fragment`` 0 is ``merged``,
    ``k`` is ``others[k - 1]``), and the merged set is grown over whatever is still missing.
    Returns the merged reconstruction, what the bridge did on each input and then on the merged
    set, and the merge steps (empty without ``others``)."""
    recons = [merged, *others]
    grown: list[Reconstruction] = []
    results: list[BridgeResult] = []
    for k, recon in enumerate(recons):
        claimed = np.zeros(table.n_frames, bool)
        for j, other in enumerate(recons):
            if j != k:
                claimed |= other.registered
        g = recon.copy()
        results.append(bridge_frames(table, g, [f for f in frames if not claimed[f]], opts))
        grown.append(g)
    steps: list[MergeStep] = []
    out = grown[0]
    if others:
        again, steps, _ = merge_by_cameras(table, grown)
        out = again if again is not None else out
    results.append(bridge_frames(table, out, frames, opts))
    return out, results, steps
