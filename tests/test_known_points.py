"""Sparse points for imported cameras (sfm/known_points.py): exact synthetic tracks triangulated
with the true poses, each image with its own intrinsics (as a Middlebury import has)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tests.fixtures import SfmScene, arc_scene
from worker.pipeline.colmap_io import CameraModel, ImagePose, Model, read_text, write_text
from worker.pipeline.sfm.known_points import triangulate_known


def scene_model(per_image_cameras: bool) -> tuple[Model, list[str], SfmScene]:
    scene = arc_scene(n_frames=10, n_points=200, seed=3)
    w, h = scene.size
    names = [f"frame_{i + 1:05d}.png" for i in range(scene.n_frames)]
    cameras, images = {}, {}
    for i in range(scene.n_frames):
        cid = i + 1 if per_image_cameras else 1
        cameras[cid] = CameraModel(camera_id=cid, width=w, height=h, params=scene.params.copy())
        images[100 + i] = ImagePose(image_id=100 + i, name=names[i], camera_id=cid, R=scene.R[i], t=scene.t[i])
    return Model(cameras=cameras, images=images), names, scene


def test_exact_tracks_give_the_true_points(tmp_path: Path) -> None:
    model, names, scene = scene_model(per_image_cameras=True)
    table = scene.tracks()
    out, counts = triangulate_known(table, model, names, min_angle_deg=1.0, max_error_px=1.0)
    assert counts["points"] == len(out.points) > 150
    for p in out.points.values():
        assert np.linalg.norm(p.xyz - scene.points[p.point3d_id - 1]) < 1e-6
        assert p.error < 1e-6 and len(p.track) >= 2
    # the model round-trips through COLMAP text with consistent keypoint links
    write_text(out, tmp_path / "m")
    back = read_text(tmp_path / "m")
    assert len(back.points) == len(out.points)
    some = next(iter(back.points.values()))
    image_id, kp = (int(v) for v in some.track[0])
    assert back.images[image_id].point3d_ids[kp] == some.point3d_id


def test_gross_observations_are_rejected_and_unposed_frames_ignored() -> None:
    model, names, scene = scene_model(per_image_cameras=False)
    table = scene.tracks()
    xy = table.xy.copy()
    bad = np.flatnonzero(table.frame == 4)[:20]
    xy[bad] += 40.0  # 20 observations in frame 4 are off by 57 px
    table = type(table)(track=table.track, frame=table.frame, xy=xy, n_frames=table.n_frames)
    del model.images[109]  # frame 9 has no camera
    out, _ = triangulate_known(table, model, names, min_angle_deg=1.0, max_error_px=2.0)
    for p in out.points.values():
        assert np.linalg.norm(p.xyz - scene.points[p.point3d_id - 1]) < 0.05
        assert 109 not in p.track[:, 0]
    bad_tracks = set(table.track[bad].tolist())
    assert len(out.points) > 150 - len(bad_tracks)
    for t in bad_tracks:  # (a track with a gross observation is dropped whole: tests/test_sfm_parts.py)
        if t + 1 in out.points:
            assert 104 not in out.points[t + 1].track[:, 0]
