"""The bridge across weak links (``worker/pipeline/sfm/bridge.py``) on synthetic cameras: a frame
whose tracks are almost all seen by one registered frame only (no 3D point yet), so that ordinary
resection has too few 2D–3D correspondences, is registered through provisional points at the
depths of their image neighbours."""

from __future__ import annotations

import numpy as np

from tests.fixtures import SfmScene, arc_scene
from worker.pipeline.evaluate import rotation_angle_deg
from worker.pipeline.sfm.bridge import (
    BridgeOptions,
    bridge_fragments,
    bridge_frame,
    bridge_frames,
    camera_similarity,
    depth_ratio,
    merge_by_cameras,
    provisional_points,
)
from worker.pipeline.sfm.merge import merge_fragments
from worker.pipeline.sfm.reconstruction import Reconstruction, rotation_matrix, rotation_vector
from worker.pipeline.sfm.resection import resect
from worker.pipeline.sfm.tracks import TrackTable


def weak_link_scene(seed: int = 0) -> tuple[SfmScene, np.ndarray]:
    """Three views 10° apart of a smooth surface (a gently curved sheet facing the cameras):
    frames 0 and 1 share 62 % of the points, frames 1 and 2 another 37 %, and only 1 % are seen
    by all three. Returns the scene and its (3, P) visibility."""
    scene = arc_scene(n_frames=3, step_deg=10.0, n_points=500, seed=seed)
    rng = np.random.default_rng(seed)
    n = len(scene.points)
    # a sheet through the origin, normal towards the middle camera, with a gentle bulge
    normal = scene.centres()[1] / np.linalg.norm(scene.centres()[1])
    u = np.cross(normal, [0.0, 0.0, 1.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    a, b = rng.uniform(-1.5, 1.5, (2, n))
    h = 0.3 * np.cos(a) * np.cos(b)
    scene.points = a[:, None] * u + b[:, None] * v + h[:, None] * normal
    group = rng.choice(3, n, p=[0.62, 0.37, 0.01])
    seen = np.zeros((3, n), bool)
    seen[0] = group != 1
    seen[1] = True
    seen[2] = group != 0
    return scene, seen & scene.visibility()


def two_frame_model(scene: SfmScene, table: TrackTable) -> Reconstruction:
    """Frames 0 and 1 at their true poses with the points they both see."""
    recon = Reconstruction.empty(table, scene.params)
    for f in (0, 1):
        recon.set_pose(f, scene.R[f], scene.t[f])
    both = np.zeros(table.n_tracks, bool)
    for t in range(table.n_tracks):
        frames = table.frame[table.track_start[t] : table.track_start[t + 1]]
        both[t] = 0 in frames and 1 in frames
    recon.points[both] = scene.points[both]
    recon.has_point[both] = True
    return recon


def test_provisional_points_lie_near_the_surface() -> None:
    scene, seen = weak_link_scene()
    table = scene.tracks(0.0, seen=seen)
    recon = two_frame_model(scene, table)
    tracks, X = provisional_points(table, recon, 2)
    assert len(tracks) > 100
    assert not recon.has_point[tracks].any()
    err = np.linalg.norm(X - scene.points[tracks], axis=1) / 6.0  # fraction of the camera distance
    assert np.median(err) < 0.01


def test_bridge_registers_a_frame_that_resection_cannot() -> None:
    scene, seen = weak_link_scene()
    table = scene.tracks(0.3, seen=seen, seed=1)
    recon = two_frame_model(scene, table)
    assert resect(table, recon, 2, threshold_px=2.0) is None  # ~5 real correspondences out of ~180 tracks
    trial = bridge_frame(table, recon, 2, BridgeOptions())
    assert trial is not None and trial.registered[2]
    assert not recon.registered[2]  # the input is left alone
    assert rotation_angle_deg(trial.rotation(2), scene.R[2]) < 0.3
    assert np.linalg.norm(trial.centres()[2] - scene.centres()[2]) / 6.0 < 0.01
    obs = trial.active_obs(table, np.asarray([2]))
    assert len(obs) > 100 and float(np.sqrt(np.mean(trial.errors(table, obs) ** 2))) < 1.0


def test_bridge_frames_reports_what_it_could_not_reach() -> None:
    scene, seen = weak_link_scene()
    seen[2] = False  # frame 2 sees nothing
    table = scene.tracks(0.0, seen=seen)
    recon = two_frame_model(scene, table)
    res = bridge_frames(table, recon, [0, 1, 2])
    assert res.failed == [2] and not res.bridged and not res.resected
    assert not recon.registered[2]


def test_bridge_refuses_a_frame_whose_matches_are_wrong() -> None:
    """Frame 2's observations replaced by random pixels: no pose makes them fit."""
    scene, seen = weak_link_scene()
    table = scene.tracks(0.0, seen=seen)
    in_2 = table.frame == 2
    table.xy[in_2] = np.random.default_rng(3).uniform((0.0, 0.0), scene.size, (int(in_2.sum()), 2))
    recon = two_frame_model(scene, table)
    assert len(provisional_points(table, recon, 2)[0]) > 100
    assert bridge_frame(table, recon, 2, BridgeOptions()) is None


def test_fragments_meeting_at_one_camera_are_merged_through_it() -> None:
    """Fragment A (frames 0–4) in the true world, fragment B (frames 4–7) in a world scaled by
    0.4, rotated 30° and shifted, with no point in common (each has its own half of the tracks):
    the similarity merge has too few correspondences, the shared camera 4 gives the rotation
    exactly and the scale from the depths of the points it sees."""
    scene = arc_scene(n_frames=8, step_deg=8.0, n_points=600, seed=4)
    table = scene.tracks()
    truth = Reconstruction.empty(table, scene.params)
    for f in range(8):
        truth.set_pose(f, scene.R[f], scene.t[f])
    truth.points[:] = scene.points
    half = np.random.default_rng(4).random(table.n_tracks) < 0.5
    a, b = truth.copy(), truth.copy()
    a.registered[5:] = False
    b.registered[:4] = False
    a.has_point, b.has_point = half.copy(), ~half
    s, Q, d = 0.4, rotation_matrix(np.radians([0.0, 30.0, 10.0])), np.array([2.0, -1.0, 0.5])
    for f in range(4, 8):  # B in the world X' = s Q X + d
        R = b.rotation(f) @ Q.T
        b.rvecs[f], b.tvecs[f] = rotation_vector(R), s * b.tvecs[f] - R @ d
    b.points = s * b.points @ Q.T + d
    assert merge_fragments(table, [a, b])[2] == [1]
    found = camera_similarity(table, a, b)
    assert found is not None and found[1] == 4
    assert abs(found[0].scale * s - 1.0) < 0.05  # two halves of the points: medians ~3 % apart
    with_shared = b.copy()
    with_shared.has_point[:] = True  # points in common: their depth ratio is exact
    ratio = depth_ratio(table, a, with_shared, 4)
    assert ratio is not None and abs(ratio * s - 1.0) < 1e-9
    merged, _, left = merge_by_cameras(table, [a, b])
    assert merged is not None and not left and merged.registered.all()
    for f in range(8):
        assert rotation_angle_deg(merged.rotation(f), scene.R[f]) < 1e-6
    err = np.linalg.norm(merged.centres() - scene.centres(), axis=1) / 6.0
    assert err[:5].max() < 1e-9 and err.max() < 0.03


def test_bridge_fragments_grows_both_sides_and_merges_them() -> None:
    """Fragment A (frames 0–3, true world) and B (frames 5–8, a scaled and rotated world) with
    their own points, frame 4 in neither: both are grown into frame 4, then merged into one."""
    scene = arc_scene(n_frames=9, step_deg=6.0, n_points=500, seed=6)
    table = scene.tracks(0.3, seed=6)
    truth = Reconstruction.empty(table, scene.params)
    for f in range(9):
        truth.set_pose(f, scene.R[f], scene.t[f])
    truth.points[:] = scene.points

    def part(frames: list[int]) -> Reconstruction:
        out = truth.copy()
        out.registered[:] = False
        out.registered[frames] = True
        seen = np.bincount(table.track[np.isin(table.frame, frames)], minlength=table.n_tracks)
        out.has_point = seen >= 2
        return out

    a, b = part([0, 1, 2, 3]), part([5, 6, 7, 8])
    s, Q, d = 2.0, rotation_matrix(np.radians([20.0, 0.0, -15.0])), np.array([0.5, 1.0, -2.0])
    for f in range(5, 9):
        R = b.rotation(f) @ Q.T
        b.rvecs[f], b.tvecs[f] = rotation_vector(R), s * b.tvecs[f] - R @ d
    b.points = s * b.points @ Q.T + d
    merged, results, steps = bridge_fragments(table, a, [b], list(range(9)))
    assert results[0].resected == [4] and results[1].resected == [4]  # each side reached frame 4
    assert [st.fragment for st in steps] == [0, 1]
    assert merged.registered.all()
    for f in range(9):
        assert rotation_angle_deg(merged.rotation(f), scene.R[f]) < 0.1
    err = np.linalg.norm(merged.centres() - scene.centres(), axis=1) / 6.0
    assert err.max() < 5e-3  # B placed through frame 4 and the shared points, 0.3 px noise
