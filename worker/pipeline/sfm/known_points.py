"""Sparse points for known cameras: the track stage's tracks triangulated with imported poses.

A job that imports its cameras (``--cameras``, a COLMAP model or a Middlebury ``*_par.txt``)
skips self-calibration, but the later stages still want the sparse points: the carving box, the
ground under the object (:mod:`worker.pipeline.carving.ground`) and the viewer's point cloud. Each
track is triangulated by the linear (DLT) method (Hartley & Zisserman, *Multiple View Geometry*,
2nd ed., §12.2) from its observations in the posed frames, with every frame's own intrinsics
(Middlebury sets carry one K per image), then kept under the same rules as the calibration's
points (:func:`worker.pipeline.sfm.triangulate.triangulate_tracks`: in front of every camera,
a least triangulation angle, reprojection error bounded; observations over it are rejected).
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
from numpy.typing import NDArray

from worker.pipeline.colmap_io import CameraModel, ImagePose, Model
from worker.pipeline.sfm.export import active_observations, track_points
from worker.pipeline.sfm.reconstruction import Reconstruction
from worker.pipeline.sfm.tracks import TrackTable
from worker.pipeline.sfm.triangulate import triangulate_tracks


def normalised(xy: NDArray[np.float64], camera: CameraModel) -> NDArray[np.float64]:
    """(N, 2) float64 normalised image coordinates ``(x, y)`` of the pixels ``xy`` (N, 2) under the
    RADIAL ``camera`` (distortion removed by OpenCV's iterative undistortion)."""
    f, cx, cy, k1, k2 = (float(v) for v in camera.params)
    K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    dist = np.array([k1, k2, 0.0, 0.0])
    if len(xy) == 0:
        return np.zeros((0, 2))
    out = cv2.undistortPoints(np.ascontiguousarray(xy, dtype=np.float64).reshape(-1, 1, 2), K, dist)
    return np.asarray(out.reshape(-1, 2), dtype=np.float64)


def triangulate_known(
    table: TrackTable,
    model: Model,
    frame_names: Sequence[str],
    min_angle_deg: float = 1.0,
    max_error_px: float = 2.0,
) -> tuple[Model, dict[str, int]]:
    """``model`` (its images named by the frames' ``frame_names``) with points: every track of
    ``table`` (pixel observations) seen in at least two posed frames and passing the rules of the
    module docstring; each image gets every observation of its frame as a keypoint. Returns the
    new model and counts (``tracks``, ``points``, ``observations``)."""
    index = {name: i for i, name in enumerate(frame_names)}
    frame_of: dict[int, int] = {}
    for image in model.images.values():
        if image.name in index:
            frame_of[image.image_id] = index[image.name]
    posed = np.zeros(table.n_frames, bool)
    posed[list(frame_of.values())] = True
    use = posed[table.frame]
    # Normalised observations (per-image intrinsics), so that one identity camera serves all.
    uv = np.zeros_like(table.xy)
    scale = np.ones(table.n_obs)
    recon = Reconstruction.empty(table, np.array([1.0, 0.0, 0.0, 0.0, 0.0]))
    for image_id, f in frame_of.items():
        image = model.images[image_id]
        camera = model.cameras[image.camera_id]
        obs = table.frame_obs(f)
        uv[obs] = normalised(table.xy[obs], camera)
        scale[obs] = camera.f
        recon.set_pose(f, image.R, image.t)
    recon.obs_ok &= use
    norm_table = TrackTable(track=table.track, frame=table.frame, xy=uv, n_frames=table.n_frames)
    f_med = float(np.median(scale[use])) if use.any() else 1.0
    made = triangulate_tracks(norm_table, recon, None, min_angle_deg, max_error_px / f_med)
    return with_points(model, table, recon, frame_of), {
        "tracks": table.n_tracks,
        "points": made,
        "observations": len(recon.active_obs(norm_table)),
    }


def with_points(model: Model, table: TrackTable, recon: Reconstruction, frame_of: dict[int, int]) -> Model:
    """``model`` with the points of ``recon`` (tracks of ``table``) and its images' keypoints set
    to every observation of their frame (``frame_of``: image id → frame index); a point's error is
    the mean reprojection error (px) of its kept observations under the images' own cameras."""
    active = active_observations(table, recon)
    kp_index = np.full(table.n_obs, -1, np.int64)
    image_of_frame = np.full(table.n_frames, -1, np.int64)
    image_of_frame[list(frame_of.values())] = list(frame_of.keys())
    err = np.zeros(table.n_obs)
    images: dict[int, ImagePose] = {}
    for image_id, image in model.images.items():
        f = frame_of.get(image_id)
        if f is None:
            images[image_id] = image
            continue
        obs = table.frame_obs(f)
        kp_index[obs] = np.arange(len(obs))
        cam = model.cameras[image.camera_id]
        sel = obs[active[obs]]
        if len(sel):
            X = recon.points[table.track[sel]] @ image.R.T + image.t
            err[sel] = np.linalg.norm(cam.project(X) - table.xy[sel], axis=1)
        pid = np.where(active[obs], table.track[obs] + 1, -1)
        images[image_id] = ImagePose(
            image_id=image_id,
            name=image.name,
            camera_id=image.camera_id,
            R=image.R,
            t=image.t,
            xy=table.xy[obs],
            point3d_ids=pid.astype(np.int64),
        )
    points = track_points(table, recon, active, kp_index, image_of_frame, err)
    return Model(cameras=model.cameras, images=images, points=points, notes=model.notes)
