"""fsjax.grid: log-odds occupancy grid, free / occupied / unknown rays, ROS map files."""

import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from fsjax import grid as g
from fsjax import pipeline
from fsjax.config import CameraConfig
from fsjax.errors import FsjaxError
from fsjax.pointcloud import blur_weight

RNG = np.random.default_rng(0)

# ----------------------------------------------------------------------------- occupancy grid

SPEC = g.GridSpec(resolution_m=0.5, width_cells=20, height_cells=16, origin_xy=(-5.0, -4.0))


def cell_of(x, y, spec=SPEC):
    """(row, col) of world point (x, y)."""
    return (int(math.floor((y - spec.origin_xy[1]) / spec.resolution_m)),
            int(math.floor((x - spec.origin_xy[0]) / spec.resolution_m)))


def one_point(x, y):
    return np.array([[x, y, 0.0], [0.0, 0.0, 0.0]], np.float32), np.array([True, False])


def test_grid_point_seen_repeatedly_raises_its_cell():
    points, valid = one_point(2.1, 1.3)
    grid = g.empty_grid(SPEC)
    pose = np.zeros(3, np.float32)
    values = []
    for _ in range(3):
        grid = g.update_grid(grid, points, valid, 1.0, pose, SPEC)
        values.append(float(grid[cell_of(2.1, 1.3)]))
    assert values[0] > 0 and values[0] < values[1] < values[2]
    others = np.asarray(grid).copy()
    others[cell_of(2.1, 1.3)] = 0
    assert not others.any()
    for _ in range(20):  # clamped
        grid = g.update_grid(grid, points, valid, 1.0, pose, SPEC)
    assert float(grid.max()) == pytest.approx(SPEC.logodds_max)


def test_grid_odometry_moves_point_to_world_cell():
    points, valid = one_point(1.2, 0.3)             # base frame
    pose = np.array([-2.0, 1.0, math.pi / 2], np.float32)
    # world = (-2, 1) + R(90 deg) (1.2, 0.3) = (-2.3, 2.2)
    grid = g.update_grid(g.empty_grid(SPEC), points, valid, 1.0, pose, SPEC)
    rows, cols = np.nonzero(np.asarray(grid))
    assert list(zip(rows, cols)) == [cell_of(-2.3, 2.2)]
    still = g.update_grid(g.empty_grid(SPEC), points, valid, 1.0, np.zeros(3), SPEC)
    assert list(zip(*np.nonzero(np.asarray(still)))) == [cell_of(1.2, 0.3)]


def test_grid_weight_scales_contribution():
    points, valid = one_point(0.7, -1.6)
    cell = cell_of(0.7, -1.6)
    low = g.update_grid(g.empty_grid(SPEC), points, valid, 0.3, np.zeros(3), SPEC)
    high = g.update_grid(g.empty_grid(SPEC), points, valid, 0.9, np.zeros(3), SPEC)
    assert 0 < float(low[cell]) < float(high[cell])
    zero = g.update_grid(g.empty_grid(SPEC), points, valid, 0.0, np.zeros(3), SPEC)
    assert not np.asarray(zero).any()


def test_grid_free_space_along_ray():
    points, valid = one_point(3.2, 0.2)
    grid = g.update_grid(g.empty_grid(SPEC), points, valid, 1.0, np.zeros(3), SPEC,
                          free_samples=32)
    grid = np.asarray(grid)
    assert grid[cell_of(3.2, 0.2)] > 0
    for x in (0.2, 1.2, 2.2):  # cells between robot and point
        assert grid[cell_of(x, 0.1)] < 0
    assert grid[cell_of(-1.0, 0.2)] == 0 and grid[cell_of(3.2, 2.0)] == 0


def test_grid_jit_and_scan_match_plain():
    points = RNG.uniform(-3, 3, (4, 30, 3)).astype(np.float32)
    valid = RNG.uniform(size=(4, 30)) > 0.2
    weights = blur_weight(jnp.array([50.0, 200.0, 120.0, 10.0]), reference=150.0)
    poses = np.array([[0, 0, 0], [0.4, 0.1, 0.2], [0.8, 0.3, 0.5], [1.1, 0.6, 0.9]], np.float32)
    plain = g.empty_grid(SPEC)
    jitted = g.empty_grid(SPEC)
    for t in range(4):
        plain = g.update_grid(plain, points[t], valid[t], weights[t], poses[t], SPEC, 16)
        jitted = g.update_grid_jit(jitted, points[t], valid[t], weights[t], poses[t],
                                    grid_spec=SPEC, free_samples=16)
    np.testing.assert_allclose(np.asarray(jitted), np.asarray(plain), atol=1e-6)
    scanned = jax.jit(g.accumulate_grid, static_argnames=("grid_spec", "free_samples"))(
        points, valid, weights, poses, grid_spec=SPEC, free_samples=16)
    np.testing.assert_allclose(np.asarray(scanned), np.asarray(plain), atol=1e-6)
    assert np.asarray(plain).any()


def test_grid_png(tmp_path):
    points, valid = one_point(1.2, 0.3)
    grid = g.update_grid(g.empty_grid(SPEC), points, valid, 1.0, np.zeros(3), SPEC,
                          free_samples=16)
    path = tmp_path / "grid.png"
    g.grid_to_png(grid, path)
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert image.shape == (SPEC.height_cells, SPEC.width_cells, 3) and image.dtype == np.uint8
    row, col = cell_of(1.2, 0.3)
    flipped = SPEC.height_cells - 1 - row           # world +y is up in the picture
    assert image[flipped, col, 0] < 128             # occupied: darker than unknown
    assert image[flipped, col - 2, 0] > 128         # free: lighter than unknown
    assert image[0, 0, 0] == 128                    # unknown: grey
    probability = 1 / (1 + np.exp(-np.asarray(grid, np.float64)))
    np.testing.assert_array_equal(image[::-1, :, 1], np.round(255 * (1 - probability)))
    assert (image[..., 0] == image[..., 2]).all()   # grey levels only without poses

    with_poses = tmp_path / "poses.png"
    g.grid_to_png(grid, with_poses, SPEC, poses=np.array([[0.2, 0.3, 0.0]]))
    drawn = cv2.imread(str(with_poses))
    r, c = cell_of(0.2, 0.3)
    assert tuple(drawn[SPEC.height_cells - 1 - r, c]) == (0, 0, 255)  # red (BGR)

    with pytest.raises(FsjaxError, match="png"):
        g.grid_to_png(grid, tmp_path / "grid.jpg")
    with pytest.raises(FsjaxError, match="does not exist"):
        g.grid_to_png(grid, tmp_path / "nope" / "grid.png")


def test_grid_spec_validation():
    with pytest.raises(FsjaxError, match="resolution_m"):
        g.GridSpec(resolution_m=0.0)
    with pytest.raises(FsjaxError, match="logodds_free"):
        g.GridSpec(logodds_free=0.5)
    spec = g.GridSpec(origin_xy=[1, 2])
    assert spec.origin_xy == (1.0, 2.0) and hash(spec) == hash(g.GridSpec(origin_xy=(1, 2)))


def test_no_return_rays_are_free_to_their_end_and_hits_occupied():
    # Two rays from a sensor at (-1, 0): a hit at (2.2, 0.2), a no-return ending at (2.2, -2.2).
    points = np.array([[2.2, 0.2, 0.0], [2.2, -2.2, 0.0]], np.float32)
    grid = np.asarray(g.update_grid(g.empty_grid(SPEC), points, np.array([True, True]), 1.0,
                                    np.zeros(3), SPEC, free_samples=64,
                                    hit=np.array([True, False]), sensor_xy=(-1.0, 0.0)))
    assert grid[cell_of(2.2, 0.2)] > 0                      # occupied
    assert grid[cell_of(2.2, -2.2)] < 0                     # the no-return's end: free
    assert grid[cell_of(0.6, -1.1)] < 0 and grid[cell_of(0.6, 0.1)] < 0  # along both rays
    assert grid[cell_of(-2.0, 0.0)] == 0                    # behind the sensor: unknown
    assert grid[cell_of(3.5, 3.5)] == 0                     # nothing looked there: unknown
    values = g.occupancy_values(grid)
    assert values.dtype == np.int8
    assert values[cell_of(2.2, 0.2)] == 100 and values[cell_of(2.2, -2.2)] == 0
    assert values[cell_of(3.5, 3.5)] == -1


def test_frame_rays_from_the_pipeline_output():
    """A wall across a flat floor: hit rays end on it (occupied); with a short max range the
    rays that meet it beyond the range become free rays clipped to the range."""
    camera = CameraConfig.default_for(64, 48)
    size = 32
    uv = np.array([[16.0, 10.0], [16.0, 30.0], [16.0, 0.0]], np.float32)
    hit = np.array([True, True, False])
    points, valid = jax.device_get(pipeline.geometry.model_pixels_to_ground(uv, hit, camera,
                                                                             size))
    rays = jax.device_get(g.frame_rays(uv, hit, points, valid, camera, size))
    assert rays.hit.tolist() == [True, True, False] and rays.valid.all()
    np.testing.assert_allclose(rays.ends[:2], points[:2])
    assert rays.ends[2, 0] > points[0, 0] > 0  # no-return: the top of the crop, farther
    short = CameraConfig.default_for(64, 48, max_range_m=1.0)
    points, valid = jax.device_get(pipeline.geometry.model_pixels_to_ground(uv, hit, short,
                                                                             size))
    rays = jax.device_get(g.frame_rays(uv, hit, points, valid, short, size))
    far = ~valid
    assert far.any() and not rays.hit[far].any() and rays.valid[far].all()
    np.testing.assert_allclose(np.hypot(*rays.ends[far, :2].T), 1.0, rtol=1e-5)


def test_write_map_is_a_map_server_map(tmp_path):
    points, valid = one_point(1.2, 0.3)
    grid = g.update_grid(g.empty_grid(SPEC), points, valid, 1.0, np.zeros(3), SPEC,
                         free_samples=16)
    paths = g.write_map(grid, tmp_path / "map.png", SPEC)
    meta = yaml.safe_load(paths["yaml"].read_text())
    assert meta["image"] == "map.png" and meta["mode"] == "trinary"
    assert meta["resolution"] == SPEC.resolution_m and meta["origin"] == [-5.0, -4.0, 0.0]
    np.testing.assert_array_equal(np.load(paths["npy"]), np.asarray(grid))
    image = cv2.imread(str(paths["png"]), cv2.IMREAD_UNCHANGED)
    assert image.shape == (SPEC.height_cells, SPEC.width_cells) and image.dtype == np.uint8
    # map_server: p = (255 - pixel) / 255; occupied > occupied_thresh, free < free_thresh,
    # in between unknown; image row 0 is the top (highest y).
    p = (255.0 - image[::-1].astype(np.float64)) / 255.0
    occupied, free = p > meta["occupied_thresh"], p < meta["free_thresh"]
    np.testing.assert_array_equal(occupied, np.asarray(grid) > 0)
    np.testing.assert_array_equal(free, np.asarray(grid) < 0)
    with pytest.raises(FsjaxError, match="shape"):
        g.write_map(np.zeros((3, 3)), tmp_path / "bad.png", SPEC)


def test_grid_spec_constructors():
    camera = CameraConfig.default_for(64, 48, max_range_m=4.0, x_m=0.2)
    ahead = g.GridSpec.ahead_of(camera, 0.1)
    assert (ahead.width_cells, ahead.height_cells) == (40, 80)
    assert ahead.origin_xy == pytest.approx((0.2, -4.0))
    around = g.GridSpec.around(1.0, 2.0, 10.0, 0.5)
    assert (around.width_cells, around.height_cells) == (20, 20)
    assert around.origin_xy == (-4.0, -3.0)
