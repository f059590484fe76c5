"""The ground plane under the object and the box that stands on it (carving/ground.py), and the
carve stage's box frame (carve.BoxFrame, carve.carving_grid): synthetic sparse points with a
known, tilted ground."""

from __future__ import annotations

import numpy as np
import pytest

from worker.pipeline.carve import BoxFrame, carving_grid
from worker.pipeline.carving.ground import box_from_ground, find_ground, path_up
from worker.pipeline.carving.views import CarveView
from worker.pipeline.carving.volume import grid_for_box
from worker.pipeline.colmap_io import Model, Point3D
from worker.pipeline.configs.carve import CarveConfig


def tilted_frame(degrees: float) -> np.ndarray:
    """(3, 3) rotation world_from_level: a level scene (z up) tilted by ``degrees`` about x then y."""
    a = np.radians(degrees)
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    return ry @ rx


def look_at_rotations(centres: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(M, 3, 3) cam_from_world rotations (OpenCV: x right, y down, z forward) of cameras at
    ``centres`` looking at ``target`` with ``up`` (3,) as the world's up."""
    out = []
    for c in centres:
        z = (target - c) / np.linalg.norm(target - c)
        x = np.cross(z, up)
        x /= np.linalg.norm(x)
        out.append(np.stack([x, np.cross(z, x), z]))
    return np.array(out)


def scene(
    tilt_deg: float, ground: bool = True, look_z: float = 0.9, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sparse points (N, 3), camera centres (M, 3), cam_from_world rotations (M, 3, 3) and the
    point looked at (3,) of a level scene — a 1 × 0.5 × 1.5 box standing on the plane z = 0.2 (the
    ground, 0.5 cm noise), cameras on a 243° arc at height 1.3 and radius 3 looking at (0, 0,
    ``look_z``) — rotated by :func:`tilted_frame`."""
    rng = np.random.default_rng(seed)
    obj = rng.uniform([-0.5, -0.25, 0.2], [0.5, 0.25, 1.7], (600, 3))
    parts = [obj]
    if ground:
        g = rng.uniform([-3, -3, 0.2], [3, 3, 0.2], (1500, 3))
        g[:, 2] += rng.normal(0, 0.005, len(g))
        parts.append(g)
    az = np.radians(np.linspace(-100, 143, 40))
    centres = np.stack([3 * np.cos(az), 3 * np.sin(az), 1.3 + 0.1 * np.sin(3 * az)], axis=1)
    target = np.array([0.0, 0.0, look_z])
    R = look_at_rotations(centres, target, np.array([0.0, 0.0, 1.0]))
    w = tilted_frame(tilt_deg)
    return np.vstack(parts) @ w.T, centres @ w.T, R @ w.T, w @ target


def ups(R: np.ndarray) -> np.ndarray:
    return -R[:, 1]


@pytest.mark.parametrize(("tilt", "look_z"), [(0.0, 0.9), (25.0, 0.9), (10.0, 1.6)])
def test_ground_found_under_a_tilted_scene(tilt: float, look_z: float) -> None:
    """Also with the cameras looking up at the object's middle (look_z 1.6 above them at 1.3)."""
    points, centres, R, target = scene(tilt, look_z=look_z)
    g = find_ground(points, centres, ups(R), target, tolerance=0.015)
    assert g is not None
    true_up = tilted_frame(tilt) @ np.array([0.0, 0.0, 1.0])
    assert np.degrees(np.arccos(np.clip(g.normal @ true_up, -1, 1))) < 0.5
    assert g.offset == pytest.approx(0.2, abs=0.003)
    assert 1400 <= g.inliers <= 1560  # the ground's points, not the object's
    assert np.all(g.height(centres) > 1.0)


def test_no_ground_without_one() -> None:
    points, centres, R, target = scene(10.0, ground=False)
    assert find_ground(points, centres, ups(R), target, tolerance=0.015) is None


def test_a_plane_above_the_point_looked_at_is_no_ground() -> None:
    """A flat top (a plinth at z 1.0 holding most points) over the point the cameras look at
    (z 0.6) is not the ground."""
    rng = np.random.default_rng(4)
    top = np.c_[rng.uniform(-1, 1, (900, 2)), np.full(900, 1.0) + rng.normal(0, 0.003, 900)]
    other = rng.uniform([-0.5, -0.5, 0.0], [0.5, 0.5, 1.0], (300, 3))
    az = np.radians(np.linspace(0, 300, 30))
    centres = np.stack([3 * np.cos(az), 3 * np.sin(az), np.full(30, 1.6)], axis=1)
    target = np.array([0.0, 0.0, 0.6])
    R = look_at_rotations(centres, target, np.array([0.0, 0.0, 1.0]))
    assert find_ground(np.vstack([top, other]), centres, ups(R), target, tolerance=0.015) is None


def test_no_up_from_a_straight_path() -> None:
    centres = np.stack([np.linspace(0, 5, 20), np.zeros(20), np.ones(20)], axis=1)
    assert path_up(centres, np.tile([0.0, 0.0, 1.0], (20, 1))) is None


def test_box_axes_follow_ground_and_object() -> None:
    points, centres, R, target = scene(25.0)
    g = find_ground(points, centres, ups(R), target, tolerance=0.015)
    assert g is not None
    obj = points[g.height(points) > 0.05]
    rot = box_from_ground(g, obj)
    assert np.allclose(rot @ rot.T, np.eye(3), atol=1e-9) and np.linalg.det(rot) == pytest.approx(1.0)
    assert np.allclose(rot[2], g.normal)
    # the object's long horizontal side (level x) is the box's x axis
    long_side = tilted_frame(25.0) @ np.array([1.0, 0.0, 0.0])
    assert abs(rot[0] @ long_side) > 0.99


def views_of(centres: np.ndarray, R: np.ndarray) -> list[CarveView]:
    params = np.array([800.0, 320, 240, 0, 0])
    return [CarveView(i, f"f{i}", R[i], -R[i] @ c, params, 640, 480, np.ones(3)) for i, c in enumerate(centres)]


def test_carving_grid_stands_on_the_ground_with_its_floor_clear() -> None:
    points, centres, R, _target = scene(25.0)
    model = Model({}, {}, {k + 1: Point3D(k + 1, p) for k, p in enumerate(points)})
    cfg = CarveConfig(resolution=64)
    frame = carving_grid(cfg, model, views_of(centres, R))
    assert frame.source == "points on the ground" and frame.ground is not None
    clearance = (frame.grid.box_min[2] - frame.ground.offset) / frame.grid.voxel_size
    assert clearance == pytest.approx(cfg.ground_clearance, rel=0.05)  # (the voxel size: the box with the floor up)
    corners = frame.grid.corners() @ frame.box_from_world  # world
    level = corners @ tilted_frame(25.0)  # back in the level scene
    assert level[:, 2].max() > 1.7  # the object's top is inside
    assert level[:, 0].min() < -0.5 and level[:, 0].max() > 0.5 and level[:, 1].max() > 0.25
    # off: a world-axis box over the points
    plain = carving_grid(cfg.model_copy(update={"ground": "off"}), model, views_of(centres, R))
    assert plain.source == "points" and np.allclose(plain.box_from_world, np.eye(3))


def test_box_frame_maps_voxels_and_views_consistently() -> None:
    """A voxel centre seen through the rotated views projects where the world point does."""
    rot = tilted_frame(30.0).T  # box_from_world
    grid = grid_for_box([-1, -1, 0], [1, 1, 2], 16)
    frame = BoxFrame(grid, rot, "test")
    R = tilted_frame(-12.0)
    view = CarveView(0, "f", R, np.array([0.1, -0.2, 4.0]), np.array([500.0, 320, 240, 0, 0]), 640, 480, np.ones(3))
    (boxed,) = frame.views([view])
    ijk = np.array([[3, 5, 7], [15, 0, 9]])
    in_box = grid.centres(ijk)
    in_world = (np.hstack([ijk, np.ones((2, 1))]) @ frame.world_from_voxel().T)[:, :3]
    assert np.allclose(in_world, in_box @ rot, atol=1e-12)
    assert np.allclose(boxed.project(in_box)[0], view.project(in_world)[0], atol=1e-9)
