"""Tests of the shared camera model: COLMAP text/binary I/O (checked against pycolmap, the reader
users open our models with), the evaluation helpers, and importing known cameras.

Ground-truth imports (``../shared/datasets``, skipped without it): the Middlebury templeRing video
(46 frames, two principal points), dinoRing video (48 frames), templeSparseRing (an image set,
matched by name) and the synthetic_stele COLMAP model and par file.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from worker.pipeline.camera_import import import_cameras, match_cameras
from worker.pipeline.colmap_io import (
    CameraModel,
    ImagePose,
    Model,
    Point3D,
    from_pycolmap,
    nearest_rotation,
    quaternion_from_rotation,
    read_model,
    read_text,
    rotation_from_quaternion,
    write_text,
)
from worker.pipeline.evaluate import (
    Similarity,
    compare_poses,
    focal_error,
    load_middlebury_reference,
    poses_by_name,
    rotation_angle_deg,
    similarity_ransac,
    similarity_umeyama,
)
from worker.pipeline.middlebury import read_par

# --------------------------------------------------------------------------------------------
# helpers


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    return rotation_from_quaternion(rng.normal(size=4))


def rot_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def make_model(seed: int = 0, images: int = 5, points: int = 30) -> Model:
    """Two RADIAL cameras, ``images`` cameras looking at ``points`` points near the origin; each
    image observes every point (its exact projection) plus one keypoint without a 3D point."""
    rng = np.random.default_rng(seed)
    cams = {
        1: CameraModel(1, 640, 480, [520.0, 319.2, 241.7, -0.12, 0.03]),
        3: CameraModel(3, 640, 480, [700.5, 301.0, 250.25, 0.0, 0.0]),
    }
    X = rng.uniform(-1, 1, size=(points, 3))
    ims: dict[int, ImagePose] = {}
    tracks: dict[int, list[tuple[int, int]]] = {p: [] for p in range(points)}
    for i in range(images):
        iid = 10 + i
        R = random_rotation(rng) @ np.diag([1.0, 1.0, 1.0])
        t = np.array([0.0, 0.0, 6.0]) + rng.normal(scale=0.2, size=3)
        cam = cams[1 if i % 2 else 3]
        order = rng.permutation(points)  # keypoint k observes point order[k]
        xy = np.vstack([cam.project(X[order] @ R.T + t), [[12.25, 7.5]]])
        ids = np.r_[order + 100, -1]
        for k, p in enumerate(order):
            tracks[int(p)].append((iid, k))
        ims[iid] = ImagePose(iid, f"img_{i:03d}.png", cam.camera_id, R, t, xy, ids)
    pts = {
        p + 100: Point3D(p + 100, X[p], (p % 256, 2 * p % 256, 255 - p), 0.25 + p / 100, np.array(tracks[p]))
        for p in range(points)
    }
    return Model(cams, ims, pts)


def assert_same_model(a: Model, b: Model, tol: float = 1e-9) -> None:
    assert a.cameras.keys() == b.cameras.keys() and a.images.keys() == b.images.keys()
    assert a.points.keys() == b.points.keys()
    for cid, ca in a.cameras.items():
        cb = b.cameras[cid]
        assert (ca.width, ca.height) == (cb.width, cb.height)
        np.testing.assert_allclose(ca.params, cb.params, rtol=0, atol=tol)
    for iid, ia in a.images.items():
        ib = b.images[iid]
        assert (ia.name, ia.camera_id) == (ib.name, ib.camera_id)
        np.testing.assert_allclose(ia.R, ib.R, rtol=0, atol=tol)
        np.testing.assert_allclose(ia.t, ib.t, rtol=0, atol=tol)
        np.testing.assert_allclose(ia.xy, ib.xy, rtol=0, atol=tol)
        np.testing.assert_array_equal(ia.point3d_ids, ib.point3d_ids)
    for pid, pa in a.points.items():
        pb = b.points[pid]
        np.testing.assert_allclose(pa.xyz, pb.xyz, rtol=0, atol=tol)
        assert pa.rgb == pb.rgb and abs(pa.error - pb.error) < tol
        np.testing.assert_array_equal(pa.track, pb.track)


def video_frames(n: int, first: int = 1, step: int = 1) -> list[dict[str, Any]]:
    """frames/index.json entries of a video: decoded frames ``first, first + step, …``."""
    numbers = range(first, first + n * step, step)
    return [
        {"index": k, "file": f"frame_{m:05d}.png", "name": f"frame_{m:05d}.png", "frame_number": m}
        for k, m in enumerate(numbers)
    ]


def image_frames(names: list[str]) -> list[dict[str, Any]]:
    return [
        {"index": k, "file": f"frame_{k + 1:05d}.png", "name": n, "frame_number": k + 1} for k, n in enumerate(names)
    ]


# --------------------------------------------------------------------------------------------
# rotations


def test_quaternion_conversions() -> None:
    q = np.array([np.cos(np.pi / 8), 0.0, 0.0, np.sin(np.pi / 8)])  # 45° about z
    np.testing.assert_allclose(rotation_from_quaternion(q), rot_z(45), atol=1e-15)
    np.testing.assert_allclose(rotation_from_quaternion(2 * q), rot_z(45), atol=1e-15)  # normalised
    np.testing.assert_allclose(quaternion_from_rotation(rot_z(45)), q, atol=1e-15)
    np.testing.assert_allclose(quaternion_from_rotation(rot_z(180)), [0, 0, 0, 1], atol=1e-15)
    rng = np.random.default_rng(3)
    for _ in range(200):
        q = rng.normal(size=4)
        q = q / np.linalg.norm(q) * np.sign(q[0])
        R = rotation_from_quaternion(q)
        assert abs(np.linalg.det(R) - 1) < 1e-12 and np.allclose(R @ R.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(quaternion_from_rotation(R), q, atol=1e-12)
    # a slightly non-orthonormal matrix (like the Middlebury files') gives its nearest rotation's quaternion
    noisy = R + rng.normal(scale=1e-6, size=(3, 3))
    np.testing.assert_allclose(
        rotation_from_quaternion(quaternion_from_rotation(noisy)), nearest_rotation(noisy), atol=1e-11
    )
    assert abs(rotation_angle_deg(rot_z(30), rot_z(-12.5)) - 42.5) < 1e-12
    assert abs(rotation_angle_deg(rot_z(179.9), np.eye(3)) - 179.9) < 1e-10
    assert abs(rotation_angle_deg(rot_z(1e-7), np.eye(3)) - 1e-7) < 1e-15  # no arccos precision loss


# --------------------------------------------------------------------------------------------
# COLMAP text and binary I/O


def test_text_round_trip(tmp_path: Path) -> None:
    model = make_model()
    write_text(model, tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cameras.txt", "images.txt", "points3D.txt"]
    assert_same_model(model, read_text(tmp_path), tol=1e-12)  # full float64 precision (R goes through a quaternion)
    assert_same_model(model, read_model(tmp_path), tol=1e-12)
    assert read_text(tmp_path).image_by_name("img_002.png") is not None
    assert read_text(tmp_path).image_by_name("nope.png") is None
    # an image without keypoints writes an empty second line, which must read back as empty
    bare = Model({1: model.cameras[1]}, {1: ImagePose(1, "a.png", 1, np.eye(3), [0, 0, 1])})
    write_text(bare, tmp_path / "bare")
    back = read_text(tmp_path / "bare")
    assert back.images[1].xy.shape == (0, 2) and back.points == {}


def test_colmap_pixel_shift_in_files(tmp_path: Path) -> None:
    """Files hold COLMAP's corner-origin pixels: cx, cy and every keypoint + 0.5."""
    cam = CameraModel(1, 640, 480, [500.0, 320.0, 240.0, 0.0, 0.0])
    im = ImagePose(7, "a.png", 1, np.eye(3), [0.0, 0.0, 2.0], [[0.0, 0.0], [10.25, 20.5]], [-1, -1])
    write_text(Model({1: cam}, {7: im}), tmp_path)
    cams = [ln for ln in (tmp_path / "cameras.txt").read_text().splitlines() if not ln.startswith("#")]
    assert cams == ["1 RADIAL 640 480 500.0 320.5 240.5 0.0 0.0"]
    images = [ln for ln in (tmp_path / "images.txt").read_text().splitlines() if not ln.startswith("#")]
    assert images == ["7 1.0 0.0 0.0 0.0 0.0 0.0 2.0 1 a.png", "0.5 0.5 -1 10.75 21.0 -1"]
    back = read_text(tmp_path)
    np.testing.assert_array_equal(back.cameras[1].params, cam.params)
    np.testing.assert_array_equal(back.images[7].xy, im.xy)


def test_pycolmap_reads_what_we_write(tmp_path: Path) -> None:
    pycolmap = pytest.importorskip("pycolmap")
    model = make_model(seed=1)
    write_text(model, tmp_path)
    rec = pycolmap.Reconstruction(str(tmp_path))
    assert (rec.num_cameras(), rec.num_images(), rec.num_points3D()) == (2, 5, 30)
    for cid, cam in model.cameras.items():
        c = rec.cameras[cid]
        assert c.model_name == "RADIAL" and (c.width, c.height) == (cam.width, cam.height)
        np.testing.assert_allclose(c.params, cam.params + np.array([0, 0.5, 0.5, 0, 0]), rtol=0, atol=1e-9)
        # the same projection function, up to the pixel convention
        X = np.array([[0.3, -0.2, 1.0], [-0.5, 0.4, 2.0]])
        np.testing.assert_allclose(c.img_from_cam(X), cam.project(X) + 0.5, rtol=0, atol=1e-9)
    for iid, im in model.images.items():
        r = rec.images[iid]
        assert r.name == im.name and r.camera_id == im.camera_id
        pose = r.cam_from_world()
        np.testing.assert_allclose(pose.rotation.matrix(), im.R, rtol=0, atol=1e-9)
        np.testing.assert_allclose(pose.translation, im.t, rtol=0, atol=1e-9)
        np.testing.assert_allclose(r.projection_center(), im.center, rtol=0, atol=1e-9)
        np.testing.assert_allclose([p.xy for p in r.points2D], im.xy + 0.5, rtol=0, atol=1e-9)
        assert [p.has_point3D() for p in r.points2D] == (im.point3d_ids >= 0).tolist()
    for pid, p in model.points.items():
        q = rec.points3D[pid]
        np.testing.assert_allclose(q.xyz, p.xyz, rtol=0, atol=1e-9)
        assert tuple(q.color) == p.rgb and abs(q.error - p.error) < 1e-9
        assert sorted((e.image_id, e.point2D_idx) for e in q.track.elements) == sorted(map(tuple, p.track.tolist()))
    # keypoints are exact projections: pycolmap's own reprojection finds them, in its convention
    rec.update_point_3d_errors()
    assert rec.compute_mean_reprojection_error() < 1e-9


def test_binary_model_round_trip(tmp_path: Path) -> None:
    pycolmap = pytest.importorskip("pycolmap")
    model = make_model(seed=2)
    write_text(model, tmp_path / "text")
    (tmp_path / "bin").mkdir()
    pycolmap.Reconstruction(str(tmp_path / "text")).write_binary(str(tmp_path / "bin"))
    assert_same_model(model, read_model(tmp_path / "bin"))
    # an image without a pose (deregistered in pycolmap) is left out, with a note
    rec = pycolmap.Reconstruction(str(tmp_path / "bin"))
    rec.deregister_frame(rec.images[11].frame_id)
    partial = from_pycolmap(rec)
    assert 11 not in partial.images and len(partial.images) == 4 and "no pose" in partial.notes[0]
    # a later write_text into a folder with binary (or COLMAP 4 rig/frame) files removes them
    pycolmap.Reconstruction(str(tmp_path / "text")).write_text(str(tmp_path / "bin"))
    write_text(make_model(seed=5), tmp_path / "bin")
    assert sorted(p.name for p in (tmp_path / "bin").iterdir()) == ["cameras.txt", "images.txt", "points3D.txt"]
    assert_same_model(make_model(seed=5), read_model(tmp_path / "bin"))


def test_read_text_converts_camera_models(tmp_path: Path) -> None:
    (tmp_path / "cameras.txt").write_text(
        "# comment\n"
        "1 SIMPLE_PINHOLE 640 480 500 320.5 240.5\n"
        "2 PINHOLE 640 480 1520.4 1525.9 302.82 247.37\n"
        "3 SIMPLE_RADIAL 640 480 500 320.5 240.5 -0.1\n"
        "4 OPENCV 640 480 600 600 300 200 0.1 0.01 0 0\n"
    )
    (tmp_path / "images.txt").write_text("")
    model = read_text(tmp_path)
    expected = {
        1: [500, 320, 240, 0, 0],
        2: [1523.15, 302.32, 246.87, 0, 0],
        3: [500, 320, 240, -0.1, 0],
        4: [600, 299.5, 199.5, 0.1, 0.01],
    }
    for cid, params in expected.items():
        np.testing.assert_allclose(model.cameras[cid].params, params, rtol=0, atol=1e-9)
    assert len(model.notes) == 1 and "0.361 %" in model.notes[0]
    for bad, message in [
        ("1 PINHOLE 640 480 500 550 320 240", "non-square pixels"),
        ("1 OPENCV 640 480 600 600 300 200 0.1 0.01 0.001 0", "tangential"),
        ("1 OPENCV_FISHEYE 640 480 600 600 300 200 0.1 0.01 0 0", "cannot be converted"),
        ("1 RADIAL 640 480 500 320", "needs 5 parameters"),
        ("1 RADIAL 640 480 500 320 240 0 zero", "cameras.txt:1"),
    ]:
        (tmp_path / "cameras.txt").write_text(bad + "\n")
        with pytest.raises(ValueError, match=message):
            read_text(tmp_path)


def test_model_io_errors(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="not a COLMAP model"):
        read_model(tmp_path)
    with pytest.raises(ValueError, match=r"no cameras\.txt"):
        read_text(tmp_path)
    model = make_model(images=2, points=3)
    write_text(model, tmp_path)
    text = (tmp_path / "images.txt").read_text().replace(" 1 img_001.png", " 9 img_001.png")
    (tmp_path / "images.txt").write_text(text)
    with pytest.raises(ValueError, match="camera 9"):
        read_text(tmp_path)
    (tmp_path / "images.txt").write_text("1 1 0 0 0 0 0 1 1 a b.png\n\n")
    with pytest.raises(ValueError, match=r"images.txt:1: expected 10 fields"):
        read_text(tmp_path)
    (tmp_path / "images.txt").write_text("1 1 0 0 0 0 0 1 1 a.png\n1.0 2.0\n")
    with pytest.raises(ValueError, match="multiple of 3"):
        read_text(tmp_path)
    cam = model.cameras[1]
    with pytest.raises(ValueError, match="whitespace"):
        write_text(Model({1: cam}, {1: ImagePose(1, "a b.png", 1, np.eye(3), np.zeros(3))}), tmp_path / "x")
    with pytest.raises(ValueError, match="camera 2"):
        write_text(Model({1: cam}, {1: ImagePose(1, "a.png", 2, np.eye(3), np.zeros(3))}), tmp_path / "x")
    with pytest.raises(ValueError, match="not in the model"):
        write_text(
            Model({1: cam}, {1: ImagePose(1, "a.png", 1, np.eye(3), np.zeros(3), [[1, 2]], [5])}), tmp_path / "x"
        )
    seen = ImagePose(1, "a.png", 1, np.eye(3), np.zeros(3), [[1, 2], [3, 4]], [7, -1])
    for track, element in (([[1, 0], [2, 0]], "(2, 0)"), ([[1, 0], [1, 2]], "(1, 2)"), ([[1, -1]], "(1, -1)")):
        with pytest.raises(ValueError, match=re.escape(f"point 7: track element {element} refers to no keypoint")):
            write_text(Model({1: cam}, {1: seen}, {7: Point3D(7, np.zeros(3), track=track)}), tmp_path / "x")
    with pytest.raises(ValueError, match=re.escape("point 7: track element (1, 0) refers to no keypoint")):
        write_text(Model({1: cam}, {}, {7: Point3D(7, np.zeros(3), track=[[1, 0]])}), tmp_path / "x")
    write_text(Model({1: cam}, {1: seen}, {7: Point3D(7, np.zeros(3), track=[[1, 0]])}), tmp_path / "x")
    with pytest.raises(ValueError, match="shape"):
        CameraModel(1, 640, 480, [500.0, 320.0, 240.0])
    (tmp_path / "bin").mkdir()
    for name in ("cameras.bin", "images.bin"):
        (tmp_path / "bin" / name).write_bytes(b"\x07garbage")
    with pytest.raises(ValueError, match="cannot read the binary COLMAP model"):
        read_model(tmp_path / "bin")


# --------------------------------------------------------------------------------------------
# evaluation


def test_umeyama_exact() -> None:
    rng = np.random.default_rng(4)
    src = rng.normal(size=(20, 3))
    truth = Similarity(2.75, random_rotation(rng), np.array([1.0, -2.0, 0.5]))
    sim = similarity_umeyama(src, truth.apply(src))
    assert abs(sim.scale - truth.scale) < 1e-12
    np.testing.assert_allclose(sim.R, truth.R, atol=1e-12)
    np.testing.assert_allclose(sim.t, truth.t, atol=1e-12)
    # a mirrored point set still gets a proper rotation (Umeyama's S correction)
    mirrored = similarity_umeyama(src, src * [1, 1, -1])
    assert abs(np.linalg.det(mirrored.R) - 1) < 1e-12
    # the pose transform moves a camera centre like a point
    R, t = random_rotation(rng), rng.normal(size=3)
    r2, t2 = truth.transform_pose(R, t)
    np.testing.assert_allclose(-r2.T @ t2, truth.apply(-R.T @ t)[0], atol=1e-12)
    with pytest.raises(ValueError, match="degenerate"):
        similarity_umeyama(np.outer(np.arange(5.0), [1, 2, 3]), rng.normal(size=(5, 3)))
    with pytest.raises(ValueError, match="at least 3"):
        similarity_umeyama(src[:2], src[:2])


def test_ransac_similarity_with_outliers() -> None:
    rng = np.random.default_rng(5)
    src = rng.uniform(-1, 1, size=(60, 3))
    truth = Similarity(0.4, random_rotation(rng), np.array([3.0, 0.0, -1.0]))
    dst = truth.apply(src) + rng.normal(scale=1e-4, size=src.shape)
    outliers = rng.choice(60, size=18, replace=False)  # 30 %
    dst[outliers] += rng.uniform(0.2, 1.0, size=(18, 3)) * rng.choice([-1, 1], size=(18, 3))
    with pytest.raises(AssertionError):  # plain least squares is pulled away
        np.testing.assert_allclose(similarity_umeyama(src, dst).scale, truth.scale, rtol=1e-3)
    sim, inliers = similarity_ransac(src, dst, threshold=0.01)
    assert set(np.flatnonzero(~inliers)) == set(outliers)
    assert abs(sim.scale / truth.scale - 1) < 1e-3
    assert rotation_angle_deg(sim.R, truth.R) < 0.05
    np.testing.assert_allclose(sim.t, truth.t, atol=1e-3)


def ring_poses(n: int, radius: float = 2.0) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``n`` cameras on a circle (with some height variation) looking at the origin."""
    poses = {}
    for k in range(n):
        a = 2 * np.pi * k / n
        C = np.array([radius * np.cos(a), radius * np.sin(a), 0.3 * np.sin(3 * a)])
        z = -C / np.linalg.norm(C)
        x = np.cross([0.0, 0.0, 1.0], z)
        x /= np.linalg.norm(x)
        R = np.vstack([x, np.cross(z, x), z])
        poses[f"f{k:02d}.png"] = (R, -R @ C)
    return poses


def test_compare_poses_constructed_case() -> None:
    ref = ring_poses(12)
    centres = np.array([-R.T @ t for R, t in ref.values()])
    size = float(np.mean(np.linalg.norm(centres - centres.mean(axis=0), axis=1)))
    # the estimate: the reference in another frame (scale 0.5), one camera turned by 2° about its
    # optical axis, another moved by 10 % of the scene size
    to_est = Similarity(0.5, rot_z(40) @ rotation_from_quaternion([0.9, 0.1, -0.2, 0.3]), np.array([5.0, 1.0, 2.0]))
    est = {}
    for name, (R, t) in ref.items():
        if name == "f03.png":
            R, t = rot_z(2.0) @ R, rot_z(2.0) @ t  # same centre, rotated
        if name == "f07.png":
            C = -R.T @ t + np.array([0.0, 0.0, 0.1 * size])
            t = -R @ C
        est[name] = to_est.transform_pose(R, t)
    est["extra.png"] = (np.eye(3), np.zeros(3))  # not in the reference: ignored
    result = compare_poses(est, ref)
    assert result["common"] == 12 and result["inliers"] == 11
    assert abs(result["scale"] - 2.0) < 1e-9
    per = {p["name"]: p for p in result["per_image"]}
    assert abs(per["f03.png"]["rotation_deg"] - 2.0) < 1e-9 and per["f03.png"]["centre_pct"] < 1e-9
    assert abs(per["f07.png"]["centre_pct"] - 10.0) < 1e-9 and not per["f07.png"]["inlier"]
    assert abs(result["rotation_deg"]["max"] - 2.0) < 1e-9 and result["rotation_deg"]["median"] < 1e-9
    assert abs(result["rotation_deg"]["mean"] - 2.0 / 12) < 1e-9
    assert abs(result["centre_pct"]["max"] - 10.0) < 1e-9 and result["centre_pct"]["median"] < 1e-9
    # without the robust fit the moved camera pulls the alignment: everyone gets an error
    plain = compare_poses(est, ref, robust=False)
    assert plain["inliers"] == 12 and plain["centre_pct"]["median"] > 1e-3
    with pytest.raises(ValueError, match="at least 3"):
        compare_poses({"a": ref["f00.png"]}, ref)
    assert focal_error(1010.0, 1000.0) == pytest.approx(0.01)
    assert focal_error(990.0, 1000.0) == pytest.approx(-0.01)


# --------------------------------------------------------------------------------------------
# importing known cameras


def assert_poses_match_par(model: Model, par: Path, pairs: dict[str, str], atol: float = 2e-6) -> None:
    """Every imported image has the par file's R (to its orthonormality) and t."""
    cams = read_par(par)
    for frame_name, cam_name in pairs.items():
        im = model.image_by_name(frame_name)
        assert im is not None
        _K, R, t = cams[cam_name]
        np.testing.assert_allclose(im.R, R, atol=atol)
        np.testing.assert_array_equal(im.t, t)
        assert abs(np.linalg.det(im.R) - 1) < 1e-12


def test_import_temple_ring_video(datasets: Path, tmp_path: Path) -> None:
    par = datasets / "templeRing" / "temple_ring_video_par.txt"
    result = match_cameras(par, video_frames(46), 640, 480, video=True)
    assert result.rule == "frame_number" and len(result.matched) == 46
    assert not result.unmatched_frames and not result.unused_cameras
    assert result.matched["frame_00001.png"] == "video_frame_0001.png"
    model = result.model
    assert [im.image_id for im in model.images.values()] == list(range(1, 47))
    assert len(model.cameras) == 2  # the rotated +82° frames have the mirrored principal point
    pps = sorted(tuple(c.params[1:3]) for c in model.cameras.values())
    np.testing.assert_allclose(pps, [(302.32, 246.87), (336.68, 232.13)], atol=1e-9)  # 336.68 = 639 − 302.32
    for cam in model.cameras.values():
        np.testing.assert_allclose(cam.params[[0, 3, 4]], [(1520.4 + 1525.9) / 2, 0, 0])
    assert abs(result.fx_fy_difference - 5.5 / 1523.15) < 1e-12
    report = result.report()
    assert (
        report["matched"] == 46
        and report["unmatched_frames"] == 0
        and abs(report["fx_fy_difference_pct"] - 0.3611) < 1e-3
    )
    assert sorted(c["images"] for c in report["cameras"]) == [16, 30]
    assert_poses_match_par(model, par, result.matched)
    # the same frames as an image set have no names in common: no silent number matching
    with pytest.raises(ValueError, match="frame numbers are used for videos only"):
        import_cameras(par, video_frames(46), 640, 480)
    # written as COLMAP text, read back as the same model; imported again from that model
    write_text(model, tmp_path)
    assert_same_model(model, read_model(tmp_path))
    again = match_cameras(tmp_path, video_frames(46), 640, 480, video=True)
    assert again.rule == "name" and len(again.matched) == 46
    assert_same_model(model, again.model, tol=1e-12)


def test_import_dino_ring_video_with_stride(datasets: Path) -> None:
    par = datasets / "dinoRing" / "dinoR_par.txt"
    result = match_cameras(par, video_frames(48), 640, 480, video=True)
    assert len(result.matched) == 48 and len(result.model.cameras) == 1
    np.testing.assert_allclose(result.model.cameras[1].params, [3317.95, 316.73, 200.55, 0, 0])
    assert_poses_match_par(result.model, par, result.matched)
    assert any("snapped" in n for n in result.notes)  # dinoR rotations are orthonormal to ~1e-6
    # every 2nd frame from frame 3 on (stride): matched by frame number, the rest reported unused
    strided = match_cameras(par, video_frames(30, first=3, step=2), 640, 480, video=True)
    assert len(strided.matched) == 23 and len(strided.unmatched_frames) == 7
    assert strided.matched["frame_00047.png"] == "dinoR0047.png"
    assert strided.unmatched_frames[0] == "frame_00049.png" and len(strided.unused_cameras) == 25


def test_import_temple_sparse_ring_image_set(datasets: Path) -> None:
    par = datasets / "templeSparseRing" / "templeSR_par.txt"
    names = list(read_par(par))
    frames = image_frames(["TEMPLESR0001.PNG", *names[1:], "holiday.jpg"])  # case/extension-insensitive
    result = match_cameras(par, frames, 640, 480)
    assert result.rule == "name" and len(result.matched) == 16
    assert result.matched["TEMPLESR0001.PNG"] == "templeSR0001.png"
    assert result.unmatched_frames == ("holiday.jpg",)
    assert_poses_match_par(result.model, par, result.matched)
    # the reference poses of the evaluation helper are the same
    ref = load_middlebury_reference(par, names[:5])
    assert list(ref) == names[:5]
    est = {cam: (im.R, im.t) for im in result.model.images.values() if (cam := result.matched[im.name]) in ref}
    assert compare_poses(est, ref)["rotation_deg"]["max"] < 1e-3


def test_import_synthetic_stele(datasets: Path, tmp_path: Path) -> None:
    gt = datasets / "synthetic_stele" / "gt"
    frames = video_frames(240)
    from_colmap = match_cameras(gt, frames, 720, 480, video=True)
    from_par = match_cameras(gt / "par.txt", frames, 720, 480, video=True)
    assert from_colmap.rule == from_par.rule == "name" and len(from_colmap.matched) == 240
    # COLMAP's (360, 240) image centre is (359.5, 239.5) in OpenCV's convention, in both formats
    for result in (from_colmap, from_par):
        assert len(result.model.cameras) == 1
        np.testing.assert_allclose(result.model.cameras[1].params, [772.0224913834, 359.5, 239.5, 0, 0], atol=1e-9)
    cmp = compare_poses(poses_by_name(from_colmap.model), poses_by_name(from_par.model))
    assert cmp["rotation_deg"]["max"] < 1e-8 and cmp["centre_pct"]["max"] < 1e-8
    # a path to a file of the model names its folder; half-size frames get rescaled cameras
    half = match_cameras(gt / "images.txt", frames, 360, 240, video=True)
    np.testing.assert_allclose(half.model.cameras[1].params[:3], [386.0112456917, 179.5, 119.5], atol=1e-9)
    assert any("rescaled" in n for n in half.notes)
    with pytest.raises(ValueError, match="other aspect ratio"):
        import_cameras(gt, frames, 720, 720, video=True)


def test_import_binary_colmap_model(datasets: Path, tmp_path: Path) -> None:
    pycolmap = pytest.importorskip("pycolmap")
    par = datasets / "templeRing" / "temple_ring_video_par.txt"
    model = import_cameras(par, video_frames(46), 640, 480, video=True)
    write_text(model, tmp_path / "text")
    (tmp_path / "bin").mkdir()
    pycolmap.Reconstruction(str(tmp_path / "text")).write_binary(str(tmp_path / "bin"))
    again = match_cameras(tmp_path / "bin", video_frames(46), 640, 480, video=True)
    assert again.source_format == "colmap" and len(again.matched) == 46
    assert_same_model(model, again.model)


def test_import_errors(datasets: Path, tmp_path: Path) -> None:
    par = datasets / "dinoRing" / "dinoR_par.txt"
    with pytest.raises(ValueError, match="no frame matches"):
        import_cameras(par, video_frames(2, first=100), 640, 480, video=True)
    with pytest.raises(ValueError, match="no frame matches"):
        import_cameras(par, image_frames(["a.png", "b.png"]), 640, 480)
    with pytest.raises(ValueError, match="does not exist"):
        import_cameras(tmp_path / "missing_par.txt", video_frames(3), 640, 480)
    (tmp_path / "junk.txt").write_text("three\nnot a calibration\n")
    with pytest.raises(ValueError, match=r"junk\.txt"):
        import_cameras(tmp_path / "junk.txt", video_frames(3), 640, 480)
    (tmp_path / "binary.txt").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ValueError, match=r"binary\.txt"):
        import_cameras(tmp_path / "binary.txt", video_frames(3), 640, 480)
    with pytest.raises(ValueError, match="not a COLMAP model"):
        import_cameras(tmp_path, video_frames(3), 640, 480)
    with pytest.raises(ValueError, match="another image size"):  # cy = 200.55 > 120
        import_cameras(par, video_frames(48), 160, 120, video=True)
    (tmp_path / "twice.txt").write_text(
        "2\n" + "".join(f"{n} 1 0 0 0 1 0 0 0 1 1 0 0 0 1 0 0 0 1 0 0 1\n" for n in ("a7.png", "b7.png"))
    )
    with pytest.raises(ValueError, match="both carry frame number 7"):
        import_cameras(tmp_path / "twice.txt", video_frames(8), 640, 480, video=True)
