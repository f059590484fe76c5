"""The ``calibrate`` stage: divide-and-conquer self-calibration from the tracks (Sainz et al.,
"Persepolis: Recovering history with a handheld camera", EG 2003, §2.1).

1. **Key-frames** from the tracks alone (GRIC of F against H, shared tracks; ``sfm/keyframes.py``).
2. **Extra matches**: loop closure between the first and the last key-frames (``sfm/loop.py``);
   for an image set, SIFT matching of every pair (``sfm/matching.py``).
3. **Fragments**: overlapping runs of key-frames (``sfm/fragments.py``), each calibrated up to
   scale by incremental reconstruction (``sfm/incremental.py``: essential matrix on the best pair,
   triangulation, PnP resection, local bundle adjustment).
4. **Self-calibration**: the focal length searched by the reconstruction cost on the first
   fragment, then refined by every fragment's adjustment; radial distortion only where the data
   determines it, the principal point freed from the image centre only where the adjustment
   determines it and rejects the centre (``sfm/selfcal.py``).
5. **Merge** by robust similarities over shared key-frames and points (``sfm/merge.py``). For an
   image set, the key-frames still missing are then registered across the weak links of its match
   graph (``sfm/bridge.py``: PnP, or PnP through provisional points at the depths of their image
   neighbours; fragments left out of the merge grown the same way and merged through a shared
   camera).
6. **Global bundle adjustment** of all key-frames and points, shared intrinsics, Huber loss,
   outlier rejection between rounds (``sfm/adjust.py`` over ``sfm/bundle.py``); on near-orthographic
   views the focal length then re-estimated on the matched tracks seen in many key-frames
   (:func:`long_track_focal`).
7. **All frames**: each non-key frame resected against the final points and refined
   (``sfm/register.py``), then one more adjustment over every frame (``bundle_all_frames``).

Output: ``calibration/{cameras,images,points3D}.txt`` (COLMAP text, one RADIAL camera; image id =
frame index + 1, named by the frame's ``name``). With known cameras in ``input/cameras/`` the stage
imports them instead (``camera_import.py``) and reports ``"mode": "imported"``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any, TypeVar

import cv2
import numpy as np
from numpy.typing import NDArray

from worker.pipeline.colmap_io import write_text
from worker.pipeline.configs.calibrate import CalibrateConfig
from worker.pipeline.runner import StageError
from worker.pipeline.sfm.adjust import adjust, intrinsics_uncertainty, reject_outliers
from worker.pipeline.sfm.bridge import BridgeOptions, bridge_fragments
from worker.pipeline.sfm.camera import default_params
from worker.pipeline.sfm.export import observation_colours, to_model
from worker.pipeline.sfm.fragments import Fragment, calibrate_fragments, split_fragments
from worker.pipeline.sfm.incremental import GrowOptions
from worker.pipeline.sfm.keyframes import Keyframe, KeyframeOptions, select_keyframes
from worker.pipeline.sfm.loop import ImageFn, LoopOptions, close_loop, frame_reader
from worker.pipeline.sfm.matching import SiftCache, sift_tracks
from worker.pipeline.sfm.merge import merge_fragments
from worker.pipeline.sfm.parallel import children_cpu_s
from worker.pipeline.sfm.reconstruction import Reconstruction
from worker.pipeline.sfm.register import Registration, register_frames
from worker.pipeline.sfm.selfcal import choose_distortion, choose_principal_point, image_radius, search_focal
from worker.pipeline.sfm.threads import blas_threads
from worker.pipeline.sfm.tracks import TrackTable, load_track_table
from worker.pipeline.sfm.triangulate import triangulate_tracks
from worker.pipeline.track import load_frames

Progress = Callable[[float, str], None]

_R = TypeVar("_R")

SEARCH_KEYFRAMES = 6
"""Key-frames of the first fragment reconstructed for each focal length of the search."""

IMAGE_SET_ONE_FRAGMENT = 60
"""Image sets up to this size are reconstructed as one fragment (images in any order), the start
pair searched among all pairs; larger sets are split like a video's key-frames."""

LOOP_MAX_ANGLE_DEG = 45.0
"""Loop-closure observations between frames whose merged optical axes differ by more are dropped."""

MIN_LONG_TRACK_OBSERVATIONS = 6
"""Fewest observations of long matched tracks in every key-frame for :func:`long_track_focal`."""

MAX_LONG_TRACK_FOCAL_SD = 0.05
"""The long tracks' focal is adopted only when its standard deviation is at most this fraction of
it (dinoRing: 63 px of 3293, 1.9 %)."""

HISTOGRAM_EDGES_PX = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 5.0)
"""Bins of the reported reprojection-error histogram (px); the last bin is open."""


def cpu_s() -> float:
    """CPU seconds of this process (all its threads) and of its waited-for children (the forked
    processes of ``sfm/parallel.py``)."""
    return time.process_time() + children_cpu_s()


class Timer:
    """Wall time and CPU time (:func:`cpu_s`: this process, its threads and children) of each named step."""

    def __init__(self) -> None:
        self.times: dict[str, float] = {}
        self.cpu: dict[str, float] = {}

    @contextmanager
    def step(self, name: str) -> Iterator[None]:
        t0, c0 = time.perf_counter(), cpu_s()
        try:
            yield
        finally:
            self.times[name] = round(self.times.get(name, 0.0) + time.perf_counter() - t0, 3)
            self.cpu[name] = round(self.cpu.get(name, 0.0) + cpu_s() - c0, 3)


@contextmanager
def in_background(fn: Callable[..., _R], *args: Any) -> Iterator[Future[_R]]:
    """``fn(*args)`` on a thread while the block runs; leaving the block waits for it, also when
    the block raises (a failed or cancelled job must not leave the thread reading frames while
    the worker process forks for its next job)."""
    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="background")
    try:
        yield pool.submit(fn, *args)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def error_stats(errors: NDArray[np.float64]) -> dict[str, Any]:
    """Mean, median, std, max and histogram of reprojection errors (px)."""
    if len(errors) == 0:
        return {"observations": 0}
    edges = [*HISTOGRAM_EDGES_PX, float("inf")]
    counts, _ = np.histogram(errors, bins=edges)
    return {
        "observations": len(errors),
        "mean_px": float(errors.mean()),
        "median_px": float(np.median(errors)),
        "std_px": float(errors.std()),
        "rmse_px": float(np.sqrt(np.mean(errors**2))),
        "max_px": float(errors.max()),
        "histogram": {"edges_px": list(HISTOGRAM_EDGES_PX), "counts": counts.astype(int).tolist()},
    }


def frame_errors(
    table: TrackTable, recon: Reconstruction, frames: NDArray[np.int64] | None = None
) -> NDArray[np.float64]:
    """(K,) reprojection errors (px) of the active observations (in ``frames``)."""
    return recon.errors(table, recon.active_obs(table, frames))


def known_cameras(root: Path) -> Path | None:
    """The known-camera source under ``input/cameras/``: a ``*_par.txt`` file or the folder (COLMAP)."""
    folder = root / "input" / "cameras"
    if not folder.is_dir() or not any(folder.iterdir()):
        return None
    par = sorted(folder.glob("*_par.txt"))
    return par[0] if par else folder


def import_known(
    source: Path, index: dict[str, Any], out: Path, tracks: Path | None = None, cfg: CalibrateConfig | None = None
) -> dict[str, Any]:
    """Import known cameras and write them, with the ``tracks`` (``tracks/tracks.npz``, when there)
    triangulated by them as the model's points (:mod:`worker.pipeline.sfm.known_points`: the later
    stages' box, ground and point cloud); the report of the imported mode."""
    from worker.pipeline.camera_import import match_cameras
    from worker.pipeline.sfm.known_points import triangulate_known

    t0 = time.perf_counter()
    try:
        imported = match_cameras(
            source, index["frames"], int(index["width"]), int(index["height"]), video=index.get("source") == "video"
        )
    except ValueError as exc:
        raise StageError(f"cannot import the known cameras: {exc}") from exc
    model, points = imported.model, None
    if tracks is not None and tracks.is_file():
        c = cfg or CalibrateConfig()
        names = [f["name"] for f in index["frames"]]
        table = load_track_table(tracks, len(names))
        model, points = triangulate_known(
            table, model, names, c.min_triangulation_angle_deg, c.final_max_reprojection_error_px
        )
    write_text(model, out / "calibration")
    cams = list(imported.model.cameras.values())
    return {
        "mode": "imported",
        "source": source.name,
        "frames": len(index["frames"]),
        "registered": len(imported.model.images),
        "focal_px": float(cams[0].params[0]) if cams else None,
        "import": imported.report(),
        "points_from_tracks": points,
        "timings_s": {"import": round(time.perf_counter() - t0, 3)},
    }


def extra_matches(
    table: TrackTable,
    paths: list[Path],
    keyframes: list[int],
    is_video: bool,
    cfg: CalibrateConfig,
    loop: bool = True,
    cache: SiftCache | None = None,
) -> tuple[TrackTable, dict[str, Any]]:
    """Key-frame SIFT tracks and (with ``loop``) loop-closure observations for a video, all-pairs
    SIFT tracks for an image set. ``cache``: the SIFT features of the frames at ``paths``, shared
    with later matching (default: a fresh one)."""
    features = cache if cache is not None else SiftCache(frame_reader(paths))
    image = features.image
    if not is_video and cfg.rematch_image_sets:
        pairs = [(a, b) for i, a in enumerate(keyframes) for b in keyframes[i + 1 :]]
        new = sift_tracks(features, keyframes, pairs)
        before = table.n_obs
        table = table.extended(new.frame, new.xy, new.track)
        linked = sorted((a, b) for (a, b) in new.pairs)
        return table, {
            "kind": "all image pairs",
            "pairs_matched": len(linked),
            "observations_added": table.n_obs - before,
        }
    info: dict[str, Any] = {"kind": "none"}
    if is_video and cfg.keyframe_sift_window > 0:
        w = cfg.keyframe_sift_window
        pairs = [(a, b) for i, a in enumerate(keyframes) for b in keyframes[i + 1 : i + 1 + w]]
        new = sift_tracks(features, keyframes, pairs, max_features=cfg.keyframe_sift_features, stop_at_failure=True)
        before = table.n_obs
        table = table.extended(new.frame, new.xy, new.track)
        info = {
            "kind": f"key-frame SIFT (each with the next {w}, up to its first unverified pair)",
            "pairs_matched": len(new.pairs),
            "observations_added": table.n_obs - before,
        }
    if is_video and cfg.loop_closure and loop:
        table, info["loop_closure"] = loop_matches(table, image, keyframes, features, loop_budget(cfg))
    return table, info


def loop_budget(cfg: CalibrateConfig) -> int | None:
    """The SIFT keypoint budget of the loop closure's end key-frames: the key-frame matching's
    (their features then come from the same detection) when ``cfg.loop_shares_keyframe_features``
    and that matching is on, else the loop closure's own."""
    if cfg.loop_shares_keyframe_features and cfg.keyframe_sift_window > 0:
        return cfg.keyframe_sift_features
    return None


def loop_matches(
    table: TrackTable,
    image: ImageFn,
    keyframes: list[int],
    cache: SiftCache | None = None,
    max_features: int | None = None,
) -> tuple[TrackTable, dict[str, Any]]:
    """The table with the loop-closure observations (``sfm/loop.py``) and their report;
    ``cache``: SIFT features to reuse (of the frames ``image`` reads); ``max_features``: the SIFT
    keypoint budget of the end key-frames (default ``LoopOptions.max_features``)."""
    opts = LoopOptions() if max_features is None else LoopOptions(max_features=max_features)
    loop = close_loop(table, image, keyframes, opts, cache)
    return loop.table, {
        "closed": bool(loop.links),
        "links": [{"first": a, "last": b, "matches": abs(k)} for a, b, k in loop.links],
        "observations_added": loop.added,
    }


def new_observations(before: TrackTable, after: TrackTable) -> NDArray[np.bool_]:
    """(M_after,) bool: the observations of ``after`` (a table grown from ``before``) that
    ``before`` lacks (appended tracks, or new frames of existing tracks)."""
    n = max(before.n_frames, after.n_frames)
    key_before = before.track * n + before.frame
    key_after = after.track * n + after.frame
    return ~np.isin(key_after, key_before)


def drop_crossed_loops(
    table: TrackTable,
    recon: Reconstruction,
    loop_obs: NDArray[np.bool_],
    ends: tuple[Sequence[int], Sequence[int]],
    max_angle_deg: float,
) -> int:
    """Reject the loop-closure observations whose frame (at one end of the sequence, ``ends`` =
    (first key-frames, last key-frames)) looks in a direction more than ``max_angle_deg`` away
    from every frame of the other end that sees the same track, in the merged reconstruction: the
    ends of a sequence that does not come back to its start (an open arc) can still match on
    repeated texture, and such links would bend the whole reconstruction. Returns how many were
    rejected."""
    obs = np.flatnonzero(loop_obs & recon.obs_ok & recon.registered[table.frame])
    if len(obs) == 0:
        return 0
    axes = np.zeros((table.n_frames, 3))
    for f in np.flatnonzero(recon.registered).tolist():
        axes[f] = recon.rotation(f)[2]
    side = np.zeros(table.n_frames, np.int64)  # 1: first end, 2: last end
    side[np.asarray(ends[0], dtype=np.int64)] = 1
    side[np.asarray(ends[1], dtype=np.int64)] = 2
    seen = recon.registered[table.frame]
    bad = np.zeros(len(obs), bool)
    cos_max = np.cos(np.radians(max_angle_deg))
    for k, o in enumerate(obs.tolist()):
        t, f = int(table.track[o]), int(table.frame[o])
        if side[f] == 0:
            continue
        lo, hi = int(table.track_start[t]), int(table.track_start[t + 1])
        frames = table.frame[lo:hi]
        other = frames[seen[lo:hi] & (side[frames] == 3 - side[f])]
        bad[k] = len(other) > 0 and bool(np.all(axes[other] @ axes[f] < cos_max))
    recon.obs_ok[obs[bad]] = False
    return int(bad.sum())


def enough_matched(table: TrackTable, recon: Reconstruction, first_matched: int, cfg: CalibrateConfig) -> bool:
    """Whether every registered key-frame has at least ``cfg.keyframe_sift_min_observations``
    active observations of the matched (SIFT) tracks, whose ids start at ``first_matched``."""
    obs = recon.active_obs(table)
    obs = obs[table.track[obs] >= first_matched]
    counts = np.bincount(table.frame[obs], minlength=table.n_frames)
    return bool(np.all(counts[recon.registered] >= cfg.keyframe_sift_min_observations))


def long_track_focal(
    table: TrackTable,
    recon: Reconstruction,
    first_matched: int,
    gauge: int,
    cfg: CalibrateConfig,
    width: int,
    height: int,
) -> dict[str, Any] | None:
    """On near-orthographic views (half image diagonal / f below ``cfg.orthographic_radius``) the
    focal length is set by the small perspective differences between near and far points, and the
    key-frame adjustment's focal leans on the many matched (SIFT) tracks seen in two or three
    key-frames only (dinoRing from the true cameras: tracks in ≥ 2 key-frames −5.4 %, ≥ 3 −3.6 %,
    ≥ 4 −0.6 %). There the focal length is re-estimated by an adjustment (a copy, every registered
    key-frame, the matched tracks seen in at least ``cfg.orthographic_focal_min_views`` of them,
    focal free; the key-frames with fewer than :data:`MIN_LONG_TRACK_OBSERVATIONS` of them held)
    and, when its standard deviation is at most :data:`MAX_LONG_TRACK_FOCAL_SD` of it (``adopted``
    in the report), ``recon`` takes it and is adjusted on all its active observations with it held,
    in place; the caller then keeps the focal out of the later adjustments. Returns the report,
    None where the views are not near-orthographic or the long tracks miss most key-frames."""
    f0 = float(recon.params[0])
    r_max = image_radius(width, height, f0)
    if r_max >= cfg.orthographic_radius:
        return None
    ok = recon.obs_ok & recon.registered[table.frame] & recon.has_point[table.track] & (table.track >= first_matched)
    views = np.bincount(table.track[ok], minlength=table.n_tracks)
    long = ok & (views[table.track] >= cfg.orthographic_focal_min_views)
    per_frame = np.bincount(table.frame[long], minlength=table.n_frames)
    weak = [f for f in np.flatnonzero(recon.registered).tolist() if per_frame[f] < MIN_LONG_TRACK_OBSERVATIONS]
    if len(weak) > recon.registered.sum() // 2:
        return None
    trial = recon.copy()
    trial.obs_ok = long
    trial.drop_weak_points(table)
    held = [gauge, *weak]
    before = intrinsics_uncertainty(table, recon, frozenset({"f"}), [gauge])
    adjust(table, trial, None, refine=frozenset({"f"}), fixed_frames=held, max_nfev=100, ftol=cfg.global_ftol)
    after = intrinsics_uncertainty(table, trial, frozenset({"f"}), held)
    f1 = float(trial.params[0])
    adopted = after is not None and after.sd("f") <= MAX_LONG_TRACK_FOCAL_SD * f1
    if adopted:
        recon.params[0] = f1
        adjust(table, recon, None, refine=frozenset(), fixed_frames=[gauge], max_nfev=100, ftol=cfg.global_ftol)
    return {
        "adopted": adopted,
        "half_diagonal_over_f": round(r_max, 4),
        "min_views": cfg.orthographic_focal_min_views,
        "observations": int(long.sum()),
        "keyframes_held": weak,
        "all_tracks_focal_px": round(f0, 2),
        "all_tracks_sd_px": round(before.sd("f"), 2) if before is not None else None,
        "long_tracks_focal_px": round(float(trial.params[0]), 2),
        "long_tracks_sd_px": round(after.sd("f"), 2) if after is not None else None,
    }


def leftover_fragments(
    table: TrackTable,
    keyframes: list[int],
    calibrated: list[Fragment],
    params: NDArray[np.float64],
    opts: GrowOptions,
    rounds: int = 3,
    anchors: int = 4,
) -> list[Fragment]:
    """More fragments for the images of a set that no fragment registered: each is those images
    plus the ``anchors`` registered images sharing the most tracks with them (so that the merge
    has frames and points in common), reconstructed from its own best pair. An image set's match
    graph often has parts joined by few matches: resection cannot reach across them (the tracks
    there have no 3D points yet), a fresh two-view start inside the part can."""
    out: list[Fragment] = []
    focals = [f.focal_px for f in calibrated if f.result is not None and len(f.registered) >= 3]
    start = params.copy()
    if focals:
        start[0] = float(np.median(focals))
    for _ in range(rounds):
        done = {f for frag in [*calibrated, *out] for f in frag.registered}
        left = [f for f in keyframes if f not in done]
        if len(left) < 1 or not done:
            break
        shared = {d: sum(table.n_shared(d, f) for f in left) for d in done}
        near = [d for d in sorted(shared, key=lambda d: -shared[d])[:anchors] if shared[d] > 0]
        frames = sorted(left + near)
        frag = calibrate_fragments(table, [frames], start, opts)[0]
        frag.index = len(calibrated) + len(out)
        if frag.result is None or not set(frag.registered) - done:
            break
        out.append(frag)
    return out


def bridge_remaining(
    table: TrackTable,
    merged: Reconstruction,
    recons: Sequence[Reconstruction | None],
    others: list[int],
    keyframes: list[int],
    cfg: CalibrateConfig,
) -> tuple[Reconstruction, dict[str, Any]]:
    """The merged reconstruction with the key-frames of an image set that it lacks registered
    (``sfm/bridge.py``: PnP, or PnP through provisional points where the match graph is too thin
    for ordinary resection; ``others``: the indices in ``recons`` of the fragments the merge left
    out, grown and merged again), and the report of what was done."""
    opts = BridgeOptions(
        ransac_px=cfg.ransac_threshold_px,
        max_error_px=cfg.max_reprojection_error_px,
        min_angle_deg=cfg.min_triangulation_angle_deg,
    )
    before = int(merged.registered.sum())
    left = [(i, r) for i in others if (r := recons[i]) is not None]
    out, results, steps = bridge_fragments(table, merged, [r for _, r in left], keyframes, opts)
    names = ["merged", *[f"fragment {i}" for i, _ in left]]
    return out, {
        "registered_before": before,
        "grown": [
            {"from": name, "resected": r.resected, "bridged": r.bridged, "failed": r.failed}
            for name, r in zip([*names, "after the merge"], results, strict=True)
        ],
        "merge_after_growing": [vars(s) | {"fragment": names[s.fragment]} for s in steps],
        "registered": [int(f) for f in np.flatnonzero(out.registered)],
    }


def describe_keyframes(keyframes: list[Keyframe], names: list[str]) -> list[dict[str, Any]]:
    return [{"frame": k.frame, "name": names[k.frame], "why": k.describe()} for k in keyframes]


def global_adjust(
    table: TrackTable,
    recon: Reconstruction,
    refine: frozenset[str],
    gauge: int,
    cfg: CalibrateConfig,
    rounds: int = 2,
    fixed: Sequence[int] = (),
    first_ftol: float = 1e-6,
) -> float:
    """Rounds of bundle adjustment over every registered frame with outlier rejection and
    triangulation of the tracks still without points in between; returns the final RMSE (px).

    The first round's Huber scale is the outlier threshold itself (nearly least squares): merged
    fragments can start several pixels off, and with a 1 px scale most residuals would sit in the
    loss's linear part, where the iterations crawl and the rejection that follows would cut good
    observations out of a still-bent reconstruction. ``fixed``: frames held besides ``gauge``.
    The first round stops at a relative cost decrease below ``first_ftol``, the others below
    ``cfg.global_ftol``."""
    rmse = 0.0
    thresholds = [cfg.max_reprojection_error_px] + [cfg.final_max_reprojection_error_px] * rounds
    for k, threshold in enumerate(thresholds):
        summary = adjust(
            table,
            recon,
            None,
            refine=refine,
            fixed_frames=[gauge, *fixed],
            loss_scale_px=threshold if k == 0 else 1.0,
            max_nfev=100 if k == 0 else 40,
            ftol=first_ftol if k == 0 else cfg.global_ftol,
        )
        rmse = summary.rmse_after
        if k < len(thresholds) - 1:
            reject_outliers(table, recon, threshold)
            triangulate_tracks(table, recon, None, cfg.min_triangulation_angle_deg, threshold)
    return rmse


def run(root: Path, out: Path, cfg: CalibrateConfig, progress: Progress) -> dict[str, Any]:
    """Calibrate the workspace's frames from its tracks (see the module docstring), with
    single-threaded BLAS (``sfm/threads.py``: the many small factorisations lose to thread
    contention on shared cores)."""
    with blas_threads(1):
        return calibrate(root, out, cfg, progress)


def calibrate(root: Path, out: Path, cfg: CalibrateConfig, progress: Progress) -> dict[str, Any]:
    """The body of :func:`run`."""
    timer = Timer()
    t_start, c_start = time.perf_counter(), cpu_s()
    frames = load_frames(root)
    index = json.loads((root / "frames" / "index.json").read_text())
    width, height = int(index["width"]), int(index["height"])
    source = known_cameras(root)
    if source is not None:
        progress(0.1, "importing known cameras")
        return import_known(source, index, out, root / "tracks" / "tracks.npz", cfg)
    tracks_path = root / "tracks" / "tracks.npz"
    if not tracks_path.is_file():
        raise StageError(f"no tracks to calibrate from: {tracks_path} is missing (run the track stage first)")
    n_frames = len(frames.paths)
    table = load_track_table(tracks_path, n_frames)
    if table.n_obs == 0:
        raise StageError("the track stage found no tracks: nothing to calibrate from")
    is_video = frames.source == "video"
    diagonal = float(np.hypot(width, height))
    failures: list[str] = []

    with timer.step("keyframes"):
        progress(0.02, "choosing key-frames")
        kopts = KeyframeOptions(
            min_shared_ratio=cfg.keyframe_min_shared_ratio,
            min_disparity=cfg.keyframe_min_disparity,
            max_gap=cfg.keyframe_max_gap,
        )
        keyframes = select_keyframes(table, is_video, diagonal, kopts)
        kf = [k.frame for k in keyframes]
    if len(kf) < 2:
        raise StageError(f"only {len(kf)} key-frame(s) found: the tracks do not connect two frames")

    with timer.step("matching"):
        progress(0.06, "matching the ends of the sequence" if is_video else "matching all image pairs")
        n_tracked = table.n_tracks
        sift = SiftCache(frame_reader(frames.paths))  # the frames read and equalised once
        table, matching = extra_matches(table, frames.paths, kf, is_video, cfg, loop=False, cache=sift)
        loop_obs = np.zeros(table.n_obs, bool)
        if is_video and cfg.loop_closure:
            before = table
            table, matching["loop_closure"] = loop_matches(table, sift.image, kf, sift, loop_budget(cfg))
            loop_obs = new_observations(before, table)

    gopts = GrowOptions(
        ransac_px=cfg.ransac_threshold_px,
        max_error_px=cfg.max_reprojection_error_px,
        min_angle_deg=cfg.min_triangulation_angle_deg,
    )
    with timer.step("fragments_split"):
        if is_video or len(kf) > IMAGE_SET_ONE_FRAGMENT:
            fragments = split_fragments(table, kf, cfg.max_fragment_keyframes, cfg.fragment_overlap)
        else:  # photos have no sequence order to split along: one fragment, any start pair
            fragments = [kf]
            gopts = replace(gopts, pair_max_gap=len(kf))
    with timer.step("focal_search"):
        search_info: dict[str, Any]
        if cfg.focal_px is not None:
            focal0, search_info = float(cfg.focal_px), {"given_px": float(cfg.focal_px)}
        else:
            progress(0.1, "searching the focal length")
            first = max(fragments, key=len)
            search = search_focal(table, first[:SEARCH_KEYFRAMES], width, height, gopts, processes=cfg.processes)
            focal0 = search.focal_px
            search_info = {
                "keyframes": list(search.frames),
                "tried": [{"focal_px": round(f, 1), "cost_px2": round(c, 4)} for f, c in search.tried],
                "best_px": round(search.focal_px, 2),
            }
    params0 = default_params(width, height, focal0)

    with timer.step("fragments"):

        def frag_progress(fraction: float, message: str) -> None:
            progress(0.2 + 0.4 * fraction, message)

        calibrated = calibrate_fragments(
            table,
            fragments,
            params0,
            gopts,
            frag_progress,
            usable=~loop_obs,
            processes=cfg.processes,
            parallel=cfg.parallel_fragments,
        )
        if not is_video:
            calibrated += leftover_fragments(table, kf, calibrated, params0, gopts)
    for frag in calibrated:
        failures += [f"fragment {frag.index}: {n}" for n in frag.notes]

    with timer.step("merge"):
        progress(0.62, "merging fragments")
        recons = [f.result.recon if f.result is not None else None for f in calibrated]
        merged, steps, unattached = merge_fragments(table, recons)
    if merged is None:
        raise StageError("no fragment could be calibrated: the tracks give no usable two-view geometry")
    bridge_info: dict[str, Any] | None = None
    if not is_video and not merged.registered[kf].all():
        with timer.step("bridge"):
            progress(0.63, "registering the remaining images across weak links")
            merged, bridge_info = bridge_remaining(table, merged, recons, unattached, kf, cfg)
    for i in unattached:
        if bridge_info is None or any(f not in bridge_info["registered"] for f in calibrated[i].registered):
            failures.append(f"fragment {i} shares too few key-frames and points with the others and was left out")
    focals = [f.focal_px for f in calibrated if f.result is not None and len(f.registered) >= 3]
    if focals:
        merged.params[0] = float(np.median(focals))
    merged.obs_ok[:] = True
    if loop_obs.any():
        n_end = min(LoopOptions().ends, len(kf) // 3)
        matching["loop_closure"]["observations_rejected_by_view_angle"] = drop_crossed_loops(
            table, merged, loop_obs, (kf[:n_end], kf[-n_end:]), LOOP_MAX_ANGLE_DEG
        )
    gauge = int(np.flatnonzero(merged.registered)[0])
    matched_only = is_video and cfg.keyframe_sift_only and enough_matched(table, merged, n_tracked, cfg)
    if matched_only:  # the track stage's tracks wait for the non-key frames
        merged.obs_ok &= table.track >= n_tracked
        merged.drop_weak_points(table)

    # the points' colours: the key-frames read on a background thread while the adjustments run
    with in_background(observation_colours, table, kf, _colour_reader(frames.paths)) as colours:
        refine = frozenset({"f"})
        with timer.step("global_ba"):
            progress(0.65, "global bundle adjustment")
            triangulate_tracks(table, merged, None, cfg.min_triangulation_angle_deg, cfg.max_reprojection_error_px)
            global_adjust(table, merged, refine, gauge, cfg, rounds=1, first_ftol=cfg.merged_ftol)
            long_focal = long_track_focal(table, merged, n_tracked, gauge, cfg, width, height) if matched_only else None
            if long_focal is not None and long_focal["adopted"]:  # held from here on (principal point, distortion)
                refine = refine - {"f"}
        with timer.step("principal_point"):
            progress(0.72, "principal point")
            pp = choose_principal_point(table, merged, cfg.refine_principal_point, width, height, refine, gauge)
            merged, refine = pp.recon, pp.refine
        with timer.step("distortion"):
            progress(0.75, "radial distortion")
            choice = choose_distortion(
                table,
                merged,
                cfg.distortion,
                width,
                height,
                refine,
                gauge,
                min_radius_k1=cfg.orthographic_radius,
                ftol=cfg.global_ftol,
            )
            merged = choice.recon
            refine = choice.refine
        key_rmse = float(np.sqrt(np.mean(frame_errors(table, merged) ** 2)))

        registrations: list[Registration] = []
        with timer.step("register"):
            if matched_only:
                merged.obs_ok |= table.track < n_tracked
                triangulate_tracks(table, merged, None, cfg.min_triangulation_angle_deg, cfg.max_reprojection_error_px)
            if cfg.register_all_frames:
                progress(0.8, "registering all frames")
                others = [f for f in range(n_frames) if not merged.registered[f]]
                registrations = register_frames(table, merged, others, cfg.ransac_threshold_px)
        with timer.step("final_ba"):
            if cfg.register_all_frames and cfg.bundle_all_frames and registrations:
                progress(0.9, "bundle adjustment over all frames")
                triangulate_tracks(
                    table, merged, None, cfg.min_triangulation_angle_deg, cfg.final_max_reprojection_error_px
                )
                # the frames start from their resection, close to the optimum: every round stops at global_ftol
                if matched_only:  # key-frames and intrinsics stay as the matched tracks put them
                    global_adjust(
                        table, merged, frozenset(), gauge, cfg, rounds=1, fixed=kf, first_ftol=cfg.global_ftol
                    )
                else:
                    global_adjust(table, merged, refine, gauge, cfg, rounds=1, first_ftol=cfg.global_ftol)
                # frames that failed may now succeed against the denser points
                retry = [r.frame for r in registrations if not r.ok]
                if retry:
                    again = {r.frame: r for r in register_frames(table, merged, retry, cfg.ransac_threshold_px)}
                    registrations = [again.get(r.frame, r) for r in registrations]
            else:
                reject_outliers(table, merged, cfg.final_max_reprojection_error_px)
        failed = [r for r in registrations if not r.ok]
        for r in failed:
            failures.append(f"frame {r.frame} ({frames.names[r.frame]}) not registered: {r.reason}")
        registered = int(merged.registered.sum())
        if registered < cfg.min_registered_fraction * n_frames:
            raise StageError(
                f"only {registered} of {n_frames} frames could be calibrated "
                f"(at least {cfg.min_registered_fraction:.0%} needed); failures: {'; '.join(failures[:5]) or 'none'}"
            )

        with timer.step("write"):
            progress(0.97, "writing the model")
            model = to_model(table, merged, frames.names, width, height, kf, obs_rgb=colours.result())
            write_text(model, out / "calibration")

    errors = frame_errors(table, merged)
    frag_report = []
    for frag in calibrated:
        entry: dict[str, Any] = {"index": frag.index, "keyframes": frag.keyframes, "registered": frag.registered}
        if frag.result is not None:
            after = frame_errors(table, merged, np.asarray(frag.registered))
            entry |= {
                "start_pair": list(frag.result.start_pair),
                "focal_px": round(frag.focal_px, 2),
                "rmse_before_merge_px": round(frag.result.rmse_px, 4),
                "rmse_after_merge_px": round(float(np.sqrt(np.mean(after**2))), 4) if len(after) else None,
            }
        entry["notes"] = frag.notes
        frag_report.append(entry)
    f, cx, cy, k1, k2 = (float(v) for v in merged.params)
    return {
        "mode": "self-calibrated",
        "frames": n_frames,
        "registered": registered,
        "unregistered": [{"frame": r.frame, "name": frames.names[r.frame], "why": r.reason} for r in failed],
        "keyframes": describe_keyframes(keyframes, frames.names),
        "keyframe_count": len(kf),
        "matching": matching,
        "fragments": frag_report,
        "merge": [vars(s) for s in steps],
        "bridge": bridge_info,
        "focal_search": search_info,
        "camera": {"model": "RADIAL", "f": f, "cx": cx, "cy": cy, "k1": k1, "k2": k2, "width": width, "height": height},
        "focal_px": f,
        "distortion": {"k1": k1, "k2": k2, "refined": sorted(refine), "note": choice.note},
        "principal_point": {
            "refined": "pp" in refine,
            "cx": cx,
            "cy": cy,
            "sd_px": list(pp.sd_px) if pp.sd_px is not None else None,
            "note": pp.note,
        },
        "orthographic_focal": long_focal,
        "keyframe_adjustment": "matched (SIFT) tracks only; non-key frames then adjusted with the key-frames held"
        if matched_only
        else "all tracks",
        "points": len(model.points),
        "reprojection": error_stats(errors),
        "keyframe_rmse_px": key_rmse,
        "failures": failures,
        "timings_s": timer.times | {"total": round(time.perf_counter() - t_start, 3)},
        "timings_cpu_s": timer.cpu | {"total": round(cpu_s() - c_start, 3)},
    }


def _colour_reader(paths: list[Path]) -> Callable[[int], NDArray[np.uint8]]:
    def read(f: int) -> NDArray[np.uint8]:
        img = cv2.imread(str(paths[f]), cv2.IMREAD_COLOR)
        if img is None:
            raise StageError(f"cannot read frame {paths[f].name}")
        return np.ascontiguousarray(img[:, :, ::-1])

    return read
