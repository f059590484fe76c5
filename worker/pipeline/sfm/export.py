"""The reconstruction as a :class:`worker.pipeline.colmap_io.Model`: one RADIAL camera, one image
per registered frame (``image_id`` = frame index + 1, named by the frame's ``name``) with every
observation of the frame as a keypoint, and one point per reconstructed track (``point3D_id`` =
track id + 1) with its colour from a key-frame and its mean reprojection error."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from worker.pipeline.colmap_io import CameraModel, ImagePose, Model, Point3D
from worker.pipeline.sfm.reconstruction import Reconstruction
from worker.pipeline.sfm.tracks import TrackTable

ColourFn = Callable[[int], NDArray[np.uint8]]
"""(H, W, 3) uint8 RGB image of a frame index."""


def active_observations(table: TrackTable, recon: Reconstruction) -> NDArray[np.bool_]:
    """(M,) the observations a model keeps: active in ``recon`` (registered frame, a point, not
    rejected) and of a track with two or more such."""
    active = np.zeros(table.n_obs, bool)
    active[recon.active_obs(table)] = True
    counts = np.bincount(table.track[active], minlength=table.n_tracks)
    return np.asarray(active & (counts[table.track] >= 2), dtype=bool)


def track_points(
    table: TrackTable,
    recon: Reconstruction,
    active: NDArray[np.bool_],
    kp_index: NDArray[np.int64],
    image_id: NDArray[np.int64],
    err: NDArray[np.float64],
    rgb: NDArray[np.int64] | None = None,
) -> dict[int, Point3D]:
    """One point per track with ``active`` (M,) observations (``point3D_id`` = track id + 1): its
    track rows are ``(image_id[frame], kp_index[obs])`` ((n_frames,) and (M,) int64), its error
    the mean of ``err`` (M,) over them, its colour ``rgb[track]`` ((n_tracks, 3); black without)."""
    obs = np.flatnonzero(active)
    obs = obs[np.argsort(table.track[obs], kind="stable")]
    tracks = table.track[obs]
    points: dict[int, Point3D] = {}
    if len(obs) == 0:
        return points
    # every per-point quantity at once; the loop below only slices them
    starts = np.flatnonzero(np.r_[True, tracks[1:] != tracks[:-1]])
    ends = np.r_[starts[1:], len(tracks)]
    rows = np.stack([image_id[table.frame[obs]], kp_index[obs]], axis=1).astype(np.int64)
    errors = (np.add.reduceat(err[obs], starts) / (ends - starts)).tolist()
    ids = tracks[starts]
    xyz = recon.points[ids]
    colours = np.zeros((len(ids), 3), np.int64) if rgb is None else np.asarray(rgb)[ids].astype(np.int64)
    for k, (t, s, e, c, error) in enumerate(
        zip(ids.tolist(), starts.tolist(), ends.tolist(), colours.tolist(), errors, strict=True)
    ):
        points[t + 1] = Point3D(point3d_id=t + 1, xyz=xyz[k], rgb=(c[0], c[1], c[2]), error=error, track=rows[s:e])
    return points


def observation_colours(table: TrackTable, frames: Sequence[int], colour: ColourFn) -> NDArray[np.uint8]:
    """(M, 3) uint8 RGB of every observation in ``frames`` at its nearest pixel of ``colour(f)``
    (zero elsewhere): what :func:`to_model` samples, computed from the table alone, so that the stage
    can read the images on a background thread while it still adjusts."""
    out = np.zeros((table.n_obs, 3), np.uint8)
    for f in frames:
        obs = table.frame_obs(int(f))
        if len(obs) == 0:
            continue
        img = colour(int(f))
        x = np.clip(np.rint(table.xy[obs, 0]).astype(int), 0, img.shape[1] - 1)
        y = np.clip(np.rint(table.xy[obs, 1]).astype(int), 0, img.shape[0] - 1)
        out[obs] = img[y, x]
    return out


def to_model(
    table: TrackTable,
    recon: Reconstruction,
    names: Sequence[str],
    width: int,
    height: int,
    colour_frames: Sequence[int] = (),
    obs_rgb: NDArray[np.uint8] | None = None,
) -> Model:
    """The model of ``recon`` (see the module docstring). A point's colour is that of its
    observation in the first of ``colour_frames`` that observes it, from ``obs_rgb``, (M, 3) uint8
    :func:`observation_colours` of those frames (black without it)."""
    camera = CameraModel(camera_id=1, width=width, height=height, params=recon.params.copy())
    active = active_observations(table, recon)
    kp_index = np.full(table.n_obs, -1, np.int64)
    images: dict[int, ImagePose] = {}
    for f in np.flatnonzero(recon.registered).tolist():
        obs = table.frame_obs(int(f))
        kp_index[obs] = np.arange(len(obs))
        pid = np.where(active[obs], table.track[obs] + 1, -1)
        images[int(f) + 1] = ImagePose(
            image_id=int(f) + 1,
            name=names[int(f)],
            camera_id=1,
            R=recon.rotation(int(f)),
            t=recon.tvecs[f].copy(),
            xy=table.xy[obs],
            point3d_ids=pid.astype(np.int64),
        )
    obs = np.flatnonzero(active)
    err = np.zeros(table.n_obs)
    err[obs] = recon.errors(table, obs)
    tracks = table.track[obs]
    rgb = np.zeros((table.n_tracks, 3), np.int64)
    if obs_rgb is not None:
        done = np.zeros(table.n_tracks, bool)
        for f in colour_frames:
            sel = obs[(table.frame[obs] == f) & ~done[tracks]]
            rgb[table.track[sel]] = obs_rgb[sel]
            done[table.track[sel]] = True
    points = track_points(table, recon, active, kp_index, np.arange(table.n_frames, dtype=np.int64) + 1, err, rgb)
    return Model(cameras={1: camera}, images=images, points=points)
