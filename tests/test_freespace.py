"""Free-space carving from plane-sweep depth maps (worker.pipeline.freespace): a textured sphere
in a volume carved four voxels too fat comes back to its radius where the ring of frames sees it,
without losing its own voxels; a textureless one keeps its stone; lost stone is filled back; the parts (partner frames,
the partner pixel maps against the camera model) on exact inputs; the mesh stage's switch."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from tests.scenes import Spheres, TexturedSpheres, ring_cameras
from worker.pipeline import freespace, mesh, threadpool
from worker.pipeline.colour import View
from worker.pipeline.configs.mesh import FreeSpaceConfig, MeshConfig
from worker.pipeline.runner import StageError

RADIUS = 0.8
VOXEL = 0.04
N = 56
LO = np.full(3, -(N - 1) / 2 * VOXEL)
WORLD = np.diag([VOXEL] * 3 + [1.0])
WORLD[:3, 3] = LO
FRAMES = 45
"""Ring frames 8° apart: partner angles 8° and 16° take the frames 1 and 2 away, the default 12° either."""


def _scene_frames(scene: Spheres) -> tuple[list[View], freespace.GreyCache]:
    camera, poses = ring_cameras(FRAMES)
    frames = [View(k, Path(p.name), camera, p, np.ones(3)) for k, p in enumerate(poses)]
    return frames, freespace.GreyCache(frames, [scene.render(camera, p) for p in poses])


def _fat_volume(extra_voxels: float) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    occ = Spheres(np.zeros((1, 3)), np.array([RADIUS + extra_voxels * VOXEL])).occupancy(LO, VOXEL, (N, N, N))
    net = mesh.surface_net(occ.astype(bool))
    return occ.astype(bool), (net.vertices * VOXEL + LO, net.faces)


def _radii() -> np.ndarray:
    idx = np.indices((N, N, N)).reshape(3, -1).T
    return np.linalg.norm(idx * VOXEL + LO, axis=1).reshape(N, N, N)


def _band() -> np.ndarray:
    """Voxels the ring cameras (1.5 above a circle of radius 4, looking at the centre) face well."""
    z = (np.indices((N, N, N))[2] * VOXEL + LO[2]).astype(np.float64)
    return np.abs(z) < 0.35


@pytest.fixture(scope="module")
def fat() -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    return _fat_volume(4.0)


def test_textured_sphere_loses_its_air_and_keeps_its_stone(fat: tuple[np.ndarray, tuple]) -> None:
    occ, surface = fat
    frames, grey = _scene_frames(TexturedSpheres(np.zeros((1, 3)), np.array([RADIUS])))
    told: list[float] = []
    out, report = freespace.carve_free_space(
        occ, WORLD, surface, frames, FreeSpaceConfig(views=24), grey, lambda f, m: told.append(f)
    )
    assert len(told) == 24 and told == sorted(told) and told[0] >= 0 and told[-1] < 1  # one step per reference
    r, band = _radii(), _band()
    air = occ & (r > RADIUS + 1.5 * VOXEL) & band  # the shell the fat volume adds, clear of the surface
    stone = occ & (r < RADIUS - 1.5 * VOXEL)
    assert air.sum() > 1000
    removed = 1 - (out & air).sum() / air.sum()
    assert removed > 0.8, removed
    assert (stone & ~out).sum() / stone.sum() < 0.005
    assert (out & ~occ).sum() < 0.01 * air.sum()  # nothing to fill around a fat volume
    assert report["references"] == 24 and report["voxels_carved"] == int((occ & ~out).sum())
    assert report["voxels_filled"] == int((out & ~occ).sum())
    assert report["confident_share_median"] > 0.3


def test_textureless_sphere_keeps_its_stone(fat: tuple[np.ndarray, tuple]) -> None:
    class Plain(Spheres):
        def albedo(self, points: np.ndarray) -> np.ndarray:
            return np.full((len(points), 3), 140.0)

    occ, surface = fat
    frames, grey = _scene_frames(Plain(np.zeros((1, 3)), np.array([RADIUS])))
    out, report = freespace.carve_free_space(occ, WORLD, surface, frames, FreeSpaceConfig(views=8), grey)
    carved = occ & ~out
    # only the outline against the background correlates: what goes is air, the stone stays
    assert (carved & (_radii() < RADIUS - 0.5 * VOXEL)).sum() < 0.001 * occ.sum()
    assert report["confident_share_median"] < 0.2


def test_filling_brings_back_carved_stone() -> None:
    thin, surface = _fat_volume(-3.0)  # stone carved 3 voxels deep all round
    frames, grey = _scene_frames(TexturedSpheres(np.zeros((1, 3)), np.array([RADIUS])))
    cfg = FreeSpaceConfig(views=24, nearer=6, fill=5, deeper=4)
    out, report = freespace.carve_free_space(thin, WORLD, surface, frames, cfg, grey)
    lost = (_radii() < RADIUS - 0.5 * VOXEL) & ~thin & _band()
    assert lost.sum() > 1000
    back = (out & lost).sum() / lost.sum()
    assert back > 0.6, back
    air = out & ~thin & (_radii() > RADIUS + 1.5 * VOXEL)
    assert air.sum() < 0.05 * report["voxels_filled"]
    off = freespace.carve_free_space(thin, WORLD, surface, frames, FreeSpaceConfig(views=4, fill=0), grey)
    assert off[1]["voxels_filled"] == 0 and not (off[0] & ~thin).any()


def test_partners_are_on_both_sides_at_the_asked_angles() -> None:
    camera, poses = ring_cameras(FRAMES)
    frames = [View(k, Path(p.name), camera, p, np.ones(3)) for k, p in enumerate(poses)]
    assert sorted(freespace.partner_indices(10, frames, np.zeros(3), (8.0, 16.0))) == [8, 9, 11, 12]
    assert sorted(freespace.partner_indices(0, frames, np.zeros(3), (8.0,))) == [1, 44]
    assert freespace.partner_indices(0, frames, np.zeros(3), (1.0,)) == []  # nothing within ½–2×
    assert freespace.reference_indices(3, 10) == [0, 4, 9] and freespace.reference_indices(20, 4) == [0, 1, 2, 3]


def test_partner_pixel_maps_match_the_camera_model() -> None:
    camera, poses = ring_cameras(FRAMES)  # RADIAL with k1 = -0.04
    ref, other = poses[3], poses[5]
    rays = freespace.pixel_rays(camera, 20, 10, 300, 230)
    depth = np.random.default_rng(0).uniform(3.0, 4.5, rays.shape[:2]).astype(np.float32)
    a = other.R @ ref.R.T
    mx, my = freespace.pixel_maps(camera, (rays @ a.T).astype(np.float32), other.t - a @ ref.t, depth)
    cam_points = rays * depth[..., None]
    world = (cam_points.reshape(-1, 3) - ref.t) @ ref.R
    # the rays go back to their pixels in the reference, and the maps are the partner's projection
    back = camera.project(cam_points.reshape(-1, 3)).reshape((*rays.shape[:2], 2))
    np.testing.assert_allclose(back[0, 0], [20, 10], atol=1e-3)
    np.testing.assert_allclose(back[-1, -1], [299, 229], atol=1e-3)
    want = camera.project(world @ other.R.T + other.t).reshape((*rays.shape[:2], 2))
    np.testing.assert_allclose(np.stack([mx, my], axis=-1), want, atol=2e-3)
    behind = freespace.pixel_maps(
        camera, np.array([[[0.0, 0.0, -1.0]]], np.float32), np.zeros(3), np.ones((1, 1), np.float32)
    )
    assert behind[0][0, 0] < -1e5


def test_mesh_stage_carves_free_space_unless_off_or_a_visual_hull(tmp_path: Path) -> None:
    from tests.test_colour_export import _workspace

    root = _workspace(tmp_path, None)  # frames and cameras of two spheres, their exact volume
    with np.load(root / "carve" / "volume.npz") as z:
        arrays = {k: z[k] for k in z.files}
    # a sealed cavity deep inside a sphere (no camera sees it): solid once free space is carved
    occ = arrays["occupancy"].astype(bool)
    depth = ndimage.distance_transform_edt(occ)
    centre = np.unravel_index(np.argmax(depth), occ.shape)
    assert depth[centre] > 6
    cavity = np.linalg.norm(np.indices(occ.shape).T - np.array(centre), axis=-1).T <= 3
    np.savez(root / "carve" / "volume.npz", **(arrays | {"occupancy": (occ & ~cavity).astype(np.uint8)}))
    off = mesh.run(root, root, MeshConfig(refine={"enabled": "off"}, freespace={"enabled": "off"}), lambda f, m: None)
    assert off["freespace"] == {"skipped": "off"}
    wide = MeshConfig(refine={"enabled": "off"}, freespace={"partner_angles": [30.0]})  # its 12 views are 30° apart
    none = mesh.run(root, root, MeshConfig(refine={"enabled": "off"}), lambda f, m: None)
    assert none["freespace"]["references"] == 0 and none["freespace"]["voxels_filled"] == 0  # nothing seen
    on = mesh.run(root, root, wide, lambda f, m: None)
    free = on["freespace"]
    assert free["references"] >= 2 and free["voxels_carved"] < 0.01 * free["solid_before"]  # exact: little to carve
    assert free["pocket_voxels_closed"]["hollow"] >= cavity.sum()
    # the cavity's inner surface (a sphere: Euler characteristic 2) is in the mesh unless free space was carved
    assert off["topology"]["euler"] == none["topology"]["euler"] == on["topology"]["euler"] + 2
    np.savez(root / "carve" / "volume.npz", **arrays, silhouette_carved=np.bool_(True))
    hull = mesh.run(root, root, wide, lambda f, m: None)["freespace"]
    assert "silhouette" in hull["skipped"]


def test_grey_frames_are_read_once_and_few_are_kept(tmp_path: Path) -> None:
    import cv2

    camera, poses = ring_cameras(5)
    frames = []
    for k, p in enumerate(poses):
        cv2.imwrite(str(tmp_path / p.name), np.full((camera.height, camera.width, 3), 10 * k, np.uint8))
        frames.append(View(k, tmp_path / p.name, camera, p, np.ones(3)))
    cache = freespace.GreyCache(frames, capacity=2)
    assert cache[3][0, 0] == 30 and cache[1][0, 0] == 10 and cache[3] is cache[3]
    first = cache[3]
    cache[0]  # evicts frame 1, the least recently used
    assert cache[3] is first
    (tmp_path / poses[1].name).unlink()
    with pytest.raises(StageError, match="cannot read frame"):
        cache[1]
    cv2.imwrite(str(tmp_path / poses[2].name), np.zeros((camera.height // 2, camera.width // 2, 3), np.uint8))
    with pytest.raises(StageError, match=f"is {camera.width // 2}×{camera.height // 2} but its camera"):
        cache[2]  # frames that are not the camera's size: the stage skips the step and says why


def test_a_volume_no_reference_sees_is_left_as_it_is(fat: tuple[np.ndarray, tuple]) -> None:
    occ, surface = fat
    frames, grey = _scene_frames(TexturedSpheres(np.zeros((1, 3)), np.array([RADIUS])))
    hollow = occ.copy()
    hollow[N // 2 - 2 : N // 2 + 2, N // 2 - 2 : N // 2 + 2, N // 2 - 2 : N // 2 + 2] = False  # a sealed cavity
    out, report = freespace.carve_free_space(hollow, WORLD, surface, frames[:1], FreeSpaceConfig(), grey)
    assert report["references"] == 0 and (out == hollow).all()
    assert report["pocket_voxels_closed"] == {"carved_here": 0, "hollow": 0}


def test_a_mirrored_grid_carves_the_same_voxels(fat: tuple[np.ndarray, tuple]) -> None:
    occ, surface = fat
    frames, grey = _scene_frames(TexturedSpheres(np.zeros((1, 3)), np.array([RADIUS])))
    cfg = FreeSpaceConfig(views=6)
    out, _ = freespace.carve_free_space(occ, WORLD, surface, frames, cfg, grey)
    swap = WORLD[:, [1, 0, 2, 3]]  # voxel (i, j, k) → the world point of (j, i, k): det < 0
    mirrored = occ.transpose(1, 0, 2)
    out_m, _ = freespace.carve_free_space(mirrored, swap, surface, frames, cfg, grey)
    assert (out_m.transpose(1, 0, 2) == out).all() and (occ & ~out).sum() > 100


def test_pockets_are_the_empty_voxels_closed_off_from_the_outside() -> None:
    block = np.zeros((12, 12, 12), bool)
    block[2:10, 2:10, 2:10] = True
    sealed = block.copy()
    sealed[4:7, 4:7, 4:7] = False  # a cavity no camera sees
    assert (mesh.pockets(sealed) == (block & ~sealed)).all()
    open_ = sealed.copy()
    open_[5, 5, 7:10] = False  # a channel from the cavity to the air around the block
    assert not mesh.pockets(open_).any()
    corner = sealed.copy()
    corner[7, 7, 7] = corner[8, 8, 8] = corner[9, 9, 9] = False  # each touches the next by a corner only
    assert mesh.pockets(corner).sum() == 27 + 2  # faces connect empty voxels, as for the net
    border = np.ones((8, 8, 8), bool)
    border[0, :3, :3] = False  # empty against the box's border: the outside
    assert not mesh.pockets(border).any()


def _frames_on_disk(scene: Spheres, folder: Path) -> list[View]:
    """The ring frames of :func:`_scene_frames`, written as PNG files (read back by the cache)."""
    import cv2

    camera, poses = ring_cameras(FRAMES)
    frames = []
    for k, p in enumerate(poses):
        cv2.imwrite(str(folder / p.name), scene.render(camera, p))
        frames.append(View(k, folder / p.name, camera, p, np.ones(3)))
    return frames


def test_references_on_worker_threads_carve_as_one_thread(
    fat: tuple[np.ndarray, tuple], monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """The plane sweeps on three worker threads while the next priors render, their frames read
    from files through a cache smaller than the frames in flight: the same volume, report and
    progress messages as one thread from frames in memory."""
    occ, surface = fat
    scene = TexturedSpheres(np.zeros((1, 3)), np.array([RADIUS]))
    cfg = FreeSpaceConfig(views=6)

    def run(threads: int, grey: freespace.GreyCache) -> tuple[np.ndarray, dict, list[str]]:
        monkeypatch.setattr(threadpool, "THREADS", threads)
        told: list[str] = []
        out, report = freespace.carve_free_space(occ, WORLD, surface, frames, cfg, grey, lambda f, m: told.append(m))
        return out, {k: v for k, v in report.items() if k != "time_s"}, told

    frames, in_memory = _scene_frames(scene)
    one, report_one, told_one = run(1, in_memory)
    many, report_many, told_many = run(3, freespace.GreyCache(_frames_on_disk(scene, tmp_path), capacity=3))
    assert report_one["voxels_carved"] > 100 and report_one["references"] == 6  # the sweeps did carve
    np.testing.assert_array_equal(one, many)
    assert report_one == report_many
    assert (
        told_one
        == told_many
        == [f"stereo depth map {k + 1} of 6 (frame {r + 1})" for k, r in enumerate([0, 9, 18, 26, 35, 44])]
    )


def test_an_unreadable_frame_on_a_worker_thread_stops_the_carving(
    fat: tuple[np.ndarray, tuple], monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """A frame that cannot be read in a worker thread's sweep raises the StageError that the mesh
    stage turns into a skipped step, and no worker thread is left running."""
    import threading

    occ, surface = fat
    frames = _frames_on_disk(TexturedSpheres(np.zeros((1, 3)), np.array([RADIUS])), tmp_path)
    frames[9].file.unlink()  # the second reference, read by its sweep on a worker thread
    monkeypatch.setattr(threadpool, "THREADS", 3)
    before = threading.active_count()
    with pytest.raises(StageError, match="cannot read frame"):
        freespace.carve_free_space(occ, WORLD, surface, frames, FreeSpaceConfig(views=6), freespace.GreyCache(frames))
    assert threading.active_count() == before
