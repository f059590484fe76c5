"""The whole ``calibrate`` stage (``worker/pipeline/calibrate.py``): its ``run`` over a prepared
workspace, or ``run_stage`` after ingest and track as the CLI runs it; compared with the exact
cameras after a similarity alignment (``evaluate.compare_poses``: centres as % of the mean
distance of the true centres from their centroid).

* exact tracks of a synthetic orbit written as ``tracks/tracks.npz`` (no images needed): the
  calibrator alone. Noise-free, split into four fragments and merged: COLMAP's tolerances
  (rotation < 0.01°, centre < 1e-4 of the scene size) and the exact focal length; 0.5 px noise and
  a real k1: rotation < 0.1°, focal and k1 recovered;
* a rendered orbit video (``tests/fixtures.py``) through ingest + track + calibrate, looser;
* the import path: ``apadana run --cameras`` with a Middlebury ``*_par.txt``, and the stage with
  a COLMAP folder in ``input/cameras/``, give ``calibration/`` with every frame matched;
* real data (``../shared/datasets``, skipped without it): the templeRing video.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from tests.conftest import REPO
from tests.fixtures import SfmScene, arc_scene, make_orbit_video, render_orbit
from worker.pipeline import calibrate as calibrate_stage
from worker.pipeline.colmap_io import CameraModel, ImagePose, Model, read_text, write_text
from worker.pipeline.configs import JobOptions
from worker.pipeline.configs.calibrate import CalibrateConfig
from worker.pipeline.evaluate import Pose, compare_poses, load_middlebury_reference, poses_by_name
from worker.pipeline.inputs import import_known_cameras, import_source
from worker.pipeline.runner import StageError, run_stage
from worker.pipeline.workspace import Workspace, read_json

# --------------------------------------------------------------------------------------------
# helpers


def write_track_workspace(root: Path, scene: SfmScene, noise_px: float, life: int, seed: int = 0) -> list[str]:
    """A workspace with ``frames/`` (blank PNGs: the stage reads frames only for colours and loop
    matching) and ``tracks/tracks.npz`` holding the scene's projections, each track living
    ``life`` frames from a staggered start; returns the frame names."""
    n = scene.n_frames
    rng = np.random.default_rng(seed)
    start = rng.integers(-life + 1, n, len(scene.points))
    f = np.arange(n)[:, None]
    table = scene.tracks(noise_px, seen=scene.visibility() & (f >= start) & (f < start + life), seed=seed + 1)
    keep = np.bincount(table.track, minlength=len(scene.points))[table.track] >= 2
    _, tid = np.unique(table.track[keep], return_inverse=True)
    w, h = scene.size
    names = [f"frame_{k + 1:05d}.png" for k in range(n)]
    (root / "frames").mkdir(parents=True)
    (root / "tracks").mkdir()
    blank = np.full((h, w, 3), 90, np.uint8)
    for name in names:
        cv2.imwrite(str(root / "frames" / name), blank)
    entries = [{"index": k, "file": m, "name": m, "frame_number": k + 1, "time_s": k / 25} for k, m in enumerate(names)]
    index = {"source": "video", "width": w, "height": h, "fps": 25.0, "frames": entries}
    (root / "frames" / "index.json").write_text(json.dumps(index))
    np.savez(
        root / "tracks" / "tracks.npz",
        track_id=tid.astype(np.int32),
        frame=table.frame[keep].astype(np.int32),
        xy=table.xy[keep].astype(np.float32),
        frame_names=np.array(names),
    )
    return names


def calibrate(root: Path, **options: Any) -> dict[str, Any]:
    """Run the stage function over the workspace ``root`` into ``root/out`` (as the runner does,
    without the upstream bookkeeping) and return its report; progress stays in [0, 1]."""
    calls: list[float] = []
    report = calibrate_stage.run(root, root / "out", CalibrateConfig(**options), lambda f, _m: calls.append(f))
    assert calls and all(0.0 <= f <= 1.0 for f in calls)
    json.dumps(report)  # JSON-able
    return report


def check_model(folder: Path, report: dict[str, Any], names: list[str]) -> Model:
    """The COLMAP model in ``folder`` agrees with the report: every frame an image named by its frame."""
    model = read_text(folder)
    assert sorted(im.name for im in model.images.values()) == sorted(names)
    assert all(model.images[k + 1].name == name for k, name in enumerate(names))  # image id = index + 1
    cam = model.cameras[1]
    assert list(model.cameras) == [1] and cam.params[0] == pytest.approx(report["focal_px"])
    assert report["registered"] == len(names) and report["unregistered"] == []
    return model


# --------------------------------------------------------------------------------------------
# the calibrator on exact synthetic tracks


def orbit_scene(n: int, k1: float = 0.0) -> SfmScene:
    """``n`` frames 2° apart (a 640 × 480 camera, f = 700 px, 49° across) around 1000 points."""
    return arc_scene(
        n_frames=n, step_deg=2.0, n_points=1000, half_width=2.0, focal=700.0, size=(640, 480), k=(k1, 0.0), seed=1
    )


def reference(scene: SfmScene, names: list[str]) -> dict[str, Pose]:
    return {name: (scene.R[k], scene.t[k]) for k, name in enumerate(names)}


def test_exact_tracks_calibrate_exactly(tmp_path: Path) -> None:
    """Noise-free tracks, four fragments merged: the scene comes back to float32 precision."""
    scene = orbit_scene(30)
    names = write_track_workspace(tmp_path, scene, 0.0, life=30)
    report = calibrate(tmp_path, loop_closure=False, max_fragment_keyframes=5)
    model = check_model(tmp_path / "out" / "calibration", report, names)
    cmp = compare_poses(poses_by_name(model), reference(scene, names))
    assert cmp["rotation_deg"]["max"] < 0.01 and cmp["centre_pct"]["max"] < 0.01, cmp  # 0.01 % = 1e-4
    assert report["focal_px"] == pytest.approx(700.0, rel=1e-5)
    assert report["camera"]["cx"] == 319.5 and report["camera"]["cy"] == 239.5  # held at the centre
    assert report["reprojection"]["rmse_px"] < 1e-3 and report["failures"] == []
    # the report says how it got there
    assert report["mode"] == "self-calibrated" and report["frames"] == 30
    assert len(report["fragments"]) >= 3 and len(report["merge"]) == len(report["fragments"])
    assert all(step["residual"] < 1e-6 for step in report["merge"])
    for frag in report["fragments"]:
        assert set(frag["registered"]) == set(frag["keyframes"]) and frag["rmse_before_merge_px"] < 1e-3
    kf = [k["frame"] for k in report["keyframes"]]
    assert kf[0] == 0 and report["keyframe_count"] == len(kf) and all(k["why"] for k in report["keyframes"])
    assert sum(report["reprojection"]["histogram"]["counts"]) == report["reprojection"]["observations"]
    with np.load(tmp_path / "tracks" / "tracks.npz") as z:
        n_tracks = len(np.unique(z["track_id"]))
    assert len(model.points) == report["points"] >= 0.9 * n_tracks
    assert report["focal_search"]["best_px"] == pytest.approx(700, rel=0.15)


def test_noisy_tracks_with_radial_distortion(tmp_path: Path) -> None:
    """0.5 px noise and k1 = −0.05 (6 px at the corners): the poses within 0.1°, f within 0.5 %,
    k1 within 0.005. ``distortion="k1"``: under ``auto`` the stage drops k1 on these tracks (its
    2 % RMSE-gain rule; the gain is 0.85 % at 0.5 px noise), though k1 comes out at −0.053."""
    scene = orbit_scene(30, k1=-0.05)
    names = write_track_workspace(tmp_path, scene, 0.5, life=30, seed=4)
    report = calibrate(tmp_path, loop_closure=False, distortion="k1")
    model = check_model(tmp_path / "out" / "calibration", report, names)
    cmp = compare_poses(poses_by_name(model), reference(scene, names))
    assert cmp["rotation_deg"]["max"] < 0.1 and cmp["centre_pct"]["median"] < 0.2, cmp
    assert report["focal_px"] == pytest.approx(700.0, rel=0.005)
    assert report["camera"]["k1"] == pytest.approx(-0.05, abs=0.005) and report["camera"]["k2"] == 0.0
    # the fit reaches the noise floor: 2-D RMS of σ = 0.5 px per coordinate is 0.71 px
    assert 0.6 < report["reprojection"]["rmse_px"] < 0.72
    assert report["reprojection"]["mean_px"] < 0.65


def test_stage_errors(tmp_path: Path) -> None:
    scene = orbit_scene(6)
    names = write_track_workspace(tmp_path, scene, 0.0, life=30)
    tracks = tmp_path / "tracks" / "tracks.npz"
    tracks.unlink()
    with pytest.raises(StageError, match="no tracks to calibrate from"):
        calibrate(tmp_path)

    def write(track_id: list[int], frame: list[int]) -> None:
        xy = np.tile(np.array([10.0, 10.0], np.float32), (len(frame), 1))
        ids, frames = np.array(track_id, np.int32), np.array(frame, np.int32)
        np.savez(tracks, track_id=ids, frame=frames, xy=xy, frame_names=np.array(names))

    write([], [])
    with pytest.raises(StageError, match="found no tracks"):
        calibrate(tmp_path)
    write([0, 0], [0, 1])  # one track: no two-view geometry anywhere
    with pytest.raises(StageError, match="no fragment could be calibrated"):
        calibrate(tmp_path)
    assert not (tmp_path / "out" / "calibration").exists()


# --------------------------------------------------------------------------------------------
# a rendered orbit through ingest, track and calibrate

ORBIT_FRAMES = 30


@pytest.fixture(scope="module")
def orbit_video(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_orbit_video(tmp_path_factory.mktemp("orbit") / "orbit.mp4", frames=ORBIT_FRAMES)


@pytest.fixture(scope="module")
def orbit_truth() -> dict[str, Pose]:
    _, cams = render_orbit(ORBIT_FRAMES)
    return {f"frame_{k + 1:05d}.png": (R, t) for k, (_, R, t) in enumerate(cams)}


def ingest(video: Path, root: Path, cameras: Path | None = None) -> list[str]:
    ws = Workspace(root)
    import_source(video, ws.input_dir)
    if cameras is not None:
        import_known_cameras(cameras, ws.input_dir)
    run_stage(root, "ingest")
    return [f["name"] for f in read_json(ws.frames_dir / "index.json")["frames"]]


def test_rendered_orbit_video(orbit_video: Path, orbit_truth: dict[str, Pose], tmp_path: Path) -> None:
    """A textured cube on a textured ground, 30 frames 3° apart, MPEG-4, KLT tracks. Measured:
    30/30, rotation median 0.69° (max 0.94°), centre median 0.69 % (max 1.5 %), f −3.4 %, mean
    error 0.40 px. The floor is the tracks', not the calibrator's: triangulated with the true
    cameras they reproject at 0.58 px RMS, and a bundle adjustment started from the truth moves
    f to 407 px (−3 %) to lower that to 0.52 px."""
    names = ingest(orbit_video, tmp_path)
    run_stage(tmp_path, "track")
    report = run_stage(tmp_path, "calibrate").report
    model = check_model(tmp_path / "calibration", report, names)
    cmp = compare_poses(poses_by_name(model), orbit_truth)
    assert cmp["common"] == ORBIT_FRAMES and cmp["inliers"] == ORBIT_FRAMES
    assert cmp["rotation_deg"]["median"] < 1.5 and cmp["rotation_deg"]["max"] < 2.5, cmp["rotation_deg"]
    assert cmp["centre_pct"]["median"] < 1.5 and cmp["centre_pct"]["max"] < 3.0, cmp["centre_pct"]
    assert abs(report["focal_px"] / 420.0 - 1) < 0.06
    assert report["reprojection"]["mean_px"] < 0.6
    assert (tmp_path / "reports" / "calibrate.json").is_file()
    # the points are coloured from the frames (not the blank default)
    rgb = np.array([p.rgb for p in model.points.values()])
    assert rgb.std() > 10


# --------------------------------------------------------------------------------------------
# importing known cameras (the stage's imported mode; camera_import itself: test_model_io.py)


def write_par(path: Path, truth: dict[str, Pose], focal: float, size: tuple[int, int]) -> Path:
    """A Middlebury par file: ``name k11 … k33 r11 … r33 t1 t2 t3`` per image."""
    w, h = size
    K = np.array([[focal, 0, (w - 1) / 2], [0, focal, (h - 1) / 2], [0, 0, 1]])
    lines = [f"{len(truth)}"]
    for name, (R, t) in truth.items():
        lines.append(" ".join([name, *(f"{v:.17g}" for v in (*K.ravel(), *R.ravel(), *t))]))
    path.write_text("\n".join(lines) + "\n")
    return path


def check_imported(folder: Path, report: dict[str, Any], truth: dict[str, Pose], names: list[str]) -> None:
    """The report says imported with every frame matched; the model in ``folder`` has the poses."""
    assert report["mode"] == "imported" and report["registered"] == report["frames"] == len(names)
    assert report["import"]["matched"] == len(names) and report["import"]["unmatched_frames"] == 0
    model = read_text(folder)
    assert sorted(im.name for im in model.images.values()) == sorted(names)
    for im in model.images.values():
        R, t = truth[im.name]
        np.testing.assert_allclose(im.R, R, atol=1e-9)
        np.testing.assert_allclose(im.t, t, atol=1e-9)
    assert model.cameras[1].params[0] == pytest.approx(420.0)


def test_cli_run_with_middlebury_par(orbit_video: Path, orbit_truth: dict[str, Pose], tmp_path: Path) -> None:
    """``apadana run VIDEO --cameras orbit_par.txt --until calibrate`` as a user runs it: camera
    names ``video_frame_0001.png …`` match the decoded frames by frame number."""
    renamed = {f"video_frame_{k + 1:04d}.png": pose for k, pose in enumerate(orbit_truth.values())}
    par = write_par(tmp_path / "orbit_par.txt", renamed, 420.0, (480, 360))
    ws = Workspace(tmp_path / "job")
    args = ["run", str(orbit_video), "--out", str(ws.root), "--until", "calibrate", "--cameras", str(par)]
    out = subprocess.run(
        [sys.executable, "-m", "worker.cli", *args], cwd=REPO, capture_output=True, text=True, timeout=300, check=False
    )
    assert out.returncode == 0, out.stdout + out.stderr
    report = ws.read_report("calibrate")
    assert report is not None
    names = [f["name"] for f in read_json(ws.frames_dir / "index.json")["frames"]]
    check_imported(ws.root / "calibration", report, orbit_truth, names)
    assert report["import"]["rule"] == "frame_number" and report["import"]["source_format"] == "middlebury"


def test_import_colmap_folder(orbit_video: Path, orbit_truth: dict[str, Pose], tmp_path: Path) -> None:
    """A COLMAP text model whose images carry the frame names; an extra camera for a frame the
    video does not have is reported unused."""
    cam = CameraModel(1, 480, 360, np.array([420.0, 239.5, 179.5, 0.0, 0.0]))
    extra = dict(orbit_truth) | {"frame_00099.png": next(iter(orbit_truth.values()))}
    images = {
        k + 1: ImagePose(k + 1, name, 1, R, t, np.zeros((0, 2)), np.zeros(0, np.int64))
        for k, (name, (R, t)) in enumerate(extra.items())
    }
    write_text(Model({1: cam}, images, {}), tmp_path / "model")
    root = tmp_path / "job"
    names = ingest(orbit_video, root, tmp_path / "model")
    report = calibrate(root)  # the stage alone: no tracks are needed to import
    check_imported(root / "out" / "calibration", report, orbit_truth, names)
    assert not (root / "tracks").exists()
    assert report["import"]["rule"] == "name" and report["import"]["source_format"] == "colmap"
    assert report["import"]["unused_cameras"] == 1
    assert "RADIAL 480 360 420.0 240.0 180.0 0.0 0.0" in (tmp_path / "model" / "cameras.txt").read_text()  # COLMAP's
    np.testing.assert_allclose(read_text(root / "out" / "calibration").cameras[1].params, cam.params)


# --------------------------------------------------------------------------------------------
# real data


@pytest.mark.dataset
def test_temple_ring_video(datasets: Path, tmp_path: Path) -> None:
    """The Middlebury templeRing video (46 frames 640 × 480, 16 of them rotated 180°, so a single
    camera has a ~0.7° rotation floor); the last adjustment over all frames is left out to save
    time. Measured here: 46/46, rotation median 0.97°, centre median 0.34 %, f 1536 px against
    1520–1526, mean error 0.32 px. The issue's bar (centre ≤ 0.25 %, f within 1 %) is the
    benchmark's, not this test's."""
    video = datasets / "templeRing" / "temple_ring.mp4"
    names = ingest(video, tmp_path)
    run_stage(tmp_path, "track")
    report = run_stage(tmp_path, "calibrate", JobOptions(calibrate=CalibrateConfig(bundle_all_frames=False))).report
    model = check_model(tmp_path / "calibration", report, names)
    par = load_middlebury_reference(datasets / "templeRing" / "temple_ring_video_par.txt")
    frames = read_json(tmp_path / "frames" / "index.json")["frames"]
    truth = {f["name"]: par[f"video_frame_{f['frame_number']:04d}.png"] for f in frames}
    cmp = compare_poses(poses_by_name(model), truth)
    assert cmp["common"] == 46 and cmp["inliers"] >= 44
    assert cmp["rotation_deg"]["median"] < 1.5 and cmp["centre_pct"]["median"] < 1.0, cmp
    assert abs(report["focal_px"] / 1523.0 - 1) < 0.03
    assert report["reprojection"]["mean_px"] < 0.6


# --------------------------------------------------------------------------------------------
# the focal length of near-orthographic views from the long matched tracks


def _orthographic_ring(focal: float, short_focal: float) -> tuple[Any, Any]:
    """A ring of 12 cameras 10 units from points in a ±0.8 cube (640 × 480): 200 tracks seen in
    5 consecutive cameras projected with ``focal``, 300 tracks seen in 2 projected with
    ``short_focal`` (a bias the long tracks do not share); the table and a reconstruction at the
    true poses and points, its focal halfway."""
    from tests.fixtures import look_at
    from worker.pipeline.sfm.bundle import project
    from worker.pipeline.sfm.reconstruction import Reconstruction, rotation_vector
    from worker.pipeline.sfm.tracks import TrackTable

    rng = np.random.default_rng(3)
    angles = np.radians(np.arange(12) * 8.0)
    centres = 10.0 * np.stack([np.cos(angles), np.sin(angles), np.zeros(12)], axis=1)
    R = look_at(centres, np.zeros(3))
    t = -np.einsum("nij,nj->ni", R, centres)
    n_long, n_short = 200, 300
    points = rng.uniform(-0.8, 0.8, (n_long + n_short, 3))
    track, frame = [], []
    for p in range(n_long + n_short):
        first = int(rng.integers(0, 12 - (5 if p < n_long else 2) + 1))
        views = np.arange(first, first + (5 if p < n_long else 2))
        track += [p] * len(views)
        frame += views.tolist()
    track_a, frame_a = np.array(track, np.int64), np.array(frame, np.int64)
    f_obs = np.where(track_a < n_long, focal, short_focal)
    xy = np.zeros((len(track_a), 2))
    for fo in (focal, short_focal):
        sel = f_obs == fo
        params = np.array([fo, 319.5, 239.5, 0.0, 0.0])
        xy[sel] = project(
            params, np.array([rotation_vector(r) for r in R[frame_a[sel]]]), t[frame_a[sel]], points[track_a[sel]]
        )
    table = TrackTable(track=track_a, frame=frame_a, xy=xy, n_frames=12)
    recon = Reconstruction.empty(table, np.array([0.5 * (focal + short_focal), 319.5, 239.5, 0.0, 0.0]))
    for k in range(12):
        recon.set_pose(k, R[k], t[k])
    recon.points[:] = points
    recon.has_point[:] = True
    return table, recon


def test_long_track_focal_on_near_orthographic_views() -> None:
    """On near-orthographic views (half-diagonal / f = 0.13) the focal length is re-estimated on
    the tracks seen in at least four key-frames alone: the two-view tracks projected with another
    focal do not pull it (the exact 3000 px back from 2750 px), and the report says so."""
    table, recon = _orthographic_ring(3000.0, 2500.0)
    cfg = CalibrateConfig()
    info = calibrate_stage.long_track_focal(table, recon, 0, 0, cfg, 640, 480)
    assert info is not None and info["min_views"] == 4 and info["keyframes_held"] == []
    assert info["adopted"] and info["observations"] == 200 * 5
    assert abs(info["long_tracks_focal_px"] - 3000.0) < 3.0
    assert abs(recon.params[0] - 3000.0) < 3.0
    # all tracks together settle between the two focal lengths
    mixed = _orthographic_ring(3000.0, 2500.0)[1]
    from worker.pipeline.sfm.adjust import adjust

    adjust(table, mixed, None, refine=frozenset({"f"}), fixed_frames=[0], max_nfev=100)
    assert mixed.params[0] < 2990.0


def test_long_track_focal_leaves_wide_views_alone() -> None:
    """Views wider than the near-orthographic limit (half-diagonal / f = 0.4) keep their focal."""
    table, recon = _orthographic_ring(1000.0, 900.0)
    before = recon.params.copy()
    assert calibrate_stage.long_track_focal(table, recon, 0, 0, CalibrateConfig(), 640, 480) is None
    np.testing.assert_array_equal(recon.params, before)


def test_long_track_focal_needs_long_tracks_in_most_key_frames_and_a_sharp_estimate(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """No verdict when the long tracks miss most key-frames; a focal whose standard deviation
    exceeds the limit is reported but not adopted."""
    table, recon = _orthographic_ring(3000.0, 2500.0)
    before = recon.params.copy()
    strict = CalibrateConfig(orthographic_focal_min_views=6)  # no track is seen in 6 key-frames
    assert calibrate_stage.long_track_focal(table, recon, 0, 0, strict, 640, 480) is None
    monkeypatch.setattr(calibrate_stage, "MAX_LONG_TRACK_FOCAL_SD", -1.0)  # none is sharp enough (sd 0 here)
    info = calibrate_stage.long_track_focal(table, recon, 0, 0, CalibrateConfig(), 640, 480)
    assert info is not None and not info["adopted"]
    assert abs(info["long_tracks_focal_px"] - 3000.0) < 3.0  # what it found
    np.testing.assert_array_equal(recon.params, before)  # but the reconstruction keeps its own
