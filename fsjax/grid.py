"""Occupancy grid: border points -> free / occupied / unknown cells, fused in log-odds.

A bird's-eye grid (ROS ``nav_msgs/OccupancyGrid`` layout) built from each frame's rays: the ray
from the camera to a border point crosses free cells and ends in an occupied cell; a ray with no
return (free floor as far as the camera sees, or farther than its max range) is free up to where
it ends; cells no ray crosses stay unknown. Frames are fused in log-odds, each weighted (the
paper weights points by the frame's blur factor: :func:`fsjax.pointcloud.blur_weight`).

* Pure JAX (jit/vmap-able): :func:`update_grid`, :func:`accumulate_grid`, :func:`frame_rays`.
* Host side: :func:`occupancy_values` (ROS int8 cells: 100 / 0 / -1), :func:`grid_to_image`,
  :func:`grid_to_png`, :func:`write_map` (PNG + ``.npy`` + map_server YAML).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import yaml

from fsjax import geometry
from fsjax.config import CameraConfig
from fsjax.errors import FsjaxError
from fsjax.preprocess import DEFAULT_KEEP


@dataclasses.dataclass(frozen=True)
class GridSpec:
    """A world-frame bird's-eye occupancy grid and its log-odds sensor model.

    Cell ``(row, col)`` covers world ``x in origin_x + [col, col+1) * resolution_m`` and
    ``y in origin_y + [row, row+1) * resolution_m`` (row 0 = lowest y, as ROS OccupancyGrid).
    Hashable, so it is a static argument under jit.

    Attributes:
      resolution_m: cell edge, metres.
      width_cells, height_cells: grid size along world x and y.
      origin_xy: world (x, y) of the corner of cell (0, 0), metres.
      logodds_occupied: added (times the frame weight) at a cell holding a border point.
      logodds_free: added (times the frame weight) at cells a ray crosses (negative).
      logodds_min, logodds_max: clamp, so the map can still change its mind.
    """

    resolution_m: float = 0.05
    width_cells: int = 200
    height_cells: int = 200
    origin_xy: tuple[float, float] = (-5.0, -5.0)
    logodds_occupied: float = 0.85   # p = 0.7
    logodds_free: float = -0.4       # p = 0.4
    logodds_min: float = -2.0
    logodds_max: float = 3.5

    def __post_init__(self):
        object.__setattr__(self, "origin_xy", tuple(float(v) for v in self.origin_xy))
        checks = [("resolution_m", self.resolution_m > 0, "must be positive"),
                  ("width_cells", self.width_cells >= 1, "must be at least 1"),
                  ("height_cells", self.height_cells >= 1, "must be at least 1"),
                  ("origin_xy", len(self.origin_xy) == 2, "must be two numbers (x, y)"),
                  ("logodds_occupied", self.logodds_occupied > 0, "must be positive"),
                  ("logodds_free", self.logodds_free <= 0, "must be zero or negative"),
                  ("logodds_min", self.logodds_min < 0 < self.logodds_max,
                   "and logodds_max must satisfy logodds_min < 0 < logodds_max")]
        for name, ok, problem in checks:
            if not ok:
                raise FsjaxError(f"grid spec: field '{name}' {problem}, got "
                                 f"{getattr(self, name)!r}")

    @classmethod
    def ahead_of(cls, camera: CameraConfig, resolution_m: float = 0.05) -> "GridSpec":
        """A base-frame grid covering what ``camera`` can see: x in [0, max range] ahead of the
        camera, y in [-max range, max range] (a frame's grid, without odometry)."""
        reach = camera.max_range_m
        cells = max(1, math.ceil(reach / resolution_m))
        return cls(resolution_m=resolution_m, width_cells=cells, height_cells=2 * cells,
                   origin_xy=(camera.x_m, camera.y_m - cells * resolution_m))

    @classmethod
    def around(cls, x: float, y: float, size_m: float, resolution_m: float = 0.05) -> "GridSpec":
        """A square ``size_m`` grid centred on world (x, y) (an odometry-frame map)."""
        cells = max(1, math.ceil(size_m / resolution_m))
        half = cells * resolution_m / 2
        return cls(resolution_m=resolution_m, width_cells=cells, height_cells=cells,
                   origin_xy=(x - half, y - half))

    def free_samples(self, reach_m: float) -> int:
        """Samples per ray so that consecutive samples are at most half a cell apart."""
        return max(2, math.ceil(2 * reach_m / self.resolution_m))


def empty_grid(grid_spec: GridSpec) -> jax.Array:
    """All-unknown log-odds grid, ``(height_cells, width_cells) float32`` zeros."""
    return jnp.zeros((grid_spec.height_cells, grid_spec.width_cells), jnp.float32)


def base_to_world(points: jax.Array, pose: jax.Array) -> jax.Array:
    """Planar rigid transform of base-frame points by the odometry pose.

    Args:
      points: ``(..., 2+) float32`` base frame (x, y used).
      pose: ``(3,) float32`` robot (x, y, yaw) in the world frame, metres / radians.
    Returns:
      ``(..., 2) float32`` world x, y.
    """
    pose = jnp.asarray(pose, jnp.float32)
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    x, y = points[..., 0], points[..., 1]
    return jnp.stack([pose[0] + c * x - s * y, pose[1] + s * x + c * y], axis=-1)


def _cell_mask(world_xy: jax.Array, valid: jax.Array, grid_spec: GridSpec) -> jax.Array:
    """``(H, W) bool``: cells containing at least one valid ``(M, 2)`` world point."""
    h, w = grid_spec.height_cells, grid_spec.width_cells
    origin = jnp.asarray(grid_spec.origin_xy, jnp.float32)
    cell = jnp.floor((world_xy - origin) / grid_spec.resolution_m)
    col, row = cell[:, 0], cell[:, 1]
    inside = (valid & jnp.all(jnp.isfinite(cell), axis=-1)
              & (col >= 0) & (col < w) & (row >= 0) & (row < h))
    flat = jnp.where(inside, row * w + col, h * w).astype(jnp.int32)  # h*w: dropped
    return jnp.zeros(h * w, bool).at[flat].set(True, mode="drop").reshape(h, w)


def update_grid(logodds: jax.Array, points: jax.Array, valid: jax.Array, weight: jax.Array,
                pose: jax.Array, grid_spec: GridSpec, free_samples: int = 0,
                hit: jax.Array | None = None, sensor_xy=(0.0, 0.0)) -> jax.Array:
    """Add one frame's rays to a log-odds occupancy grid.

    Each ray goes from the sensor to a valid end point. The end cell of a ray that ``hit``
    something gains ``weight * logodds_occupied``; with ``free_samples`` > 0, each cell a ray
    crosses (sampled at ``free_samples`` evenly spaced positions, up to and including the end of
    a no-return ray; use :meth:`GridSpec.free_samples`) and holding no hit gains
    ``weight * logodds_free``. A cell is updated at most once per frame; cells no ray reaches
    keep their value (unknown stays 0). The result is clamped to ``[logodds_min, logodds_max]``.
    Pure; ``grid_spec`` and ``free_samples`` are static under jit (see :data:`update_grid_jit`).

    Args:
      logodds: ``(H, W) float32`` current grid (``empty_grid`` to start).
      points: ``(N, 2) or (N, 3) float32`` ray end points, base frame, metres (z ignored).
      valid: ``(N,) bool`` rays to use.
      weight: ``() float32`` >= 0, the frame's weight (e.g. :func:`fsjax.pointcloud.blur_weight`).
      pose: ``(3,) float32`` robot (x, y, yaw) in the world frame from odometry.
      grid_spec: the grid.
      free_samples: samples per ray for free space (static); 0 = occupied only.
      hit: ``(N,) bool`` the ray ends on an obstacle; None = every valid ray does.
      sensor_xy: base-frame (x, y) where the rays start (the camera's position).
    Returns:
      ``(H, W) float32`` updated grid.
    """
    points = jnp.asarray(points, jnp.float32)
    valid = jnp.asarray(valid, bool)
    hit = valid if hit is None else valid & jnp.asarray(hit, bool)
    world = base_to_world(points, pose)
    occupied = _cell_mask(world, hit, grid_spec)
    update = jnp.where(occupied, jnp.float32(grid_spec.logodds_occupied), 0.0)
    if free_samples > 0:
        sensor = base_to_world(jnp.asarray(sensor_xy, jnp.float32), pose)
        # Hit rays: samples stop half a step short of the point; no-return rays reach their end.
        t = jnp.arange(1, free_samples + 1, dtype=jnp.float32) / free_samples
        t = jnp.where(hit[None, :], t[:, None] - 0.5 / free_samples, t[:, None])   # (S, N)
        samples = sensor + t[..., None] * (world - sensor)[None]                   # (S, N, 2)
        ray_valid = jnp.broadcast_to(valid, (free_samples,) + valid.shape)
        free = _cell_mask(samples.reshape(-1, 2), ray_valid.reshape(-1), grid_spec) & ~occupied
        update = update + jnp.where(free, jnp.float32(grid_spec.logodds_free), 0.0)
    updated = logodds + jnp.asarray(weight, jnp.float32) * update
    return jnp.clip(updated, grid_spec.logodds_min, grid_spec.logodds_max)


update_grid_jit = jax.jit(update_grid, static_argnames=("grid_spec", "free_samples"))


def accumulate_grid(points: jax.Array, valid: jax.Array, weights: jax.Array, poses: jax.Array,
                    grid_spec: GridSpec, free_samples: int = 0,
                    logodds: jax.Array | None = None, hit: jax.Array | None = None,
                    sensor_xy=(0.0, 0.0)) -> jax.Array:
    """Fold a sequence of frames into one grid with :func:`update_grid` (``lax.scan``).

    Args:
      points: ``(T, N, 2|3) float32``; valid: ``(T, N) bool``; weights: ``(T,) float32``;
      poses: ``(T, 3) float32`` (x, y, yaw) per frame; hit: ``(T, N) bool`` or None.
      grid_spec, free_samples, sensor_xy: as in :func:`update_grid` (static).
      logodds: ``(H, W) float32`` starting grid, or None (empty).
    Returns:
      ``(H, W) float32``.
    """
    start = empty_grid(grid_spec) if logodds is None else logodds
    hit = jnp.asarray(valid, bool) if hit is None else hit

    def step(grid, frame):
        p, v, w, pose, h = frame
        return update_grid(grid, p, v, w, pose, grid_spec, free_samples, h, sensor_xy), None

    grid, _ = jax.lax.scan(step, start, (points, valid, weights, poses, hit))
    return grid


class Rays(NamedTuple):
    """One frame's grid rays, base frame: ``ends (n, 3) float32``, ``valid (n,) bool``,
    ``hit (n,) bool`` (the end is an obstacle; otherwise the ray is free to its end)."""

    ends: jax.Array
    valid: jax.Array
    hit: jax.Array


def frame_rays(uv: jax.Array, hit: jax.Array, points: jax.Array, point_valid: jax.Array,
               camera: CameraConfig, size: int, keep: float = DEFAULT_KEEP) -> Rays:
    """Grid rays of one frame from the pipeline's border output (:class:`fsjax.pipeline.
    PipelineOutput` fields ``uv``, ``hit``, ``points``, ``point_valid``).

    A valid border point that hit an obstacle ends an occupied ray. Every other border pixel
    whose view ray meets the ground (a no-return, or an obstacle beyond the max range) is a
    free ray up to that ground point or the camera's max range, whichever is nearer. Pixels at
    or above the horizon give no ray (their cells stay unknown). Pure; ``camera``, ``size`` and
    ``keep`` are static.
    """
    unlimited = dataclasses.replace(camera, max_range_m=1e6)
    seen, seen_valid = geometry.model_pixels_to_ground(uv, None, unlimited, size, keep)
    sensor = geometry.camera_to_base(camera)[:2, 3]
    offset = seen[:, :2] - sensor
    distance = jnp.hypot(offset[:, 0], offset[:, 1])
    scale = jnp.minimum(1.0, camera.max_range_m / jnp.maximum(distance, 1e-6))
    clipped = jnp.concatenate([sensor + offset * scale[:, None], seen[:, 2:]], axis=1)
    occupied = point_valid & hit
    ends = jnp.where(occupied[:, None], points, clipped)
    return Rays(ends, occupied | seen_valid, occupied)


# A frame whose blur factor is at least this counts fully in a fused grid (blur_weight).
BLUR_REFERENCE = 100.0


def make_grid_step(camera: CameraConfig, size: int, grid_spec: GridSpec,
                   keep: float = DEFAULT_KEEP):
    """``(logodds, uv, hit, points, point_valid, weight, pose) -> logodds``, jitted: one
    frame's :func:`frame_rays` folded into the grid with :func:`update_grid` (free, occupied,
    unknown), rays starting at the camera's position."""
    samples = grid_spec.free_samples(camera.max_range_m)
    sensor = tuple(float(v) for v in np.asarray(geometry.camera_to_base(camera))[:2, 3])

    def step(logodds, uv, hit, points, point_valid, weight, pose):
        rays = frame_rays(uv, hit, points, point_valid, camera, size, keep)
        return update_grid(logodds, rays.ends, rays.valid, weight, pose, grid_spec, samples,
                           rays.hit, sensor)

    return jax.jit(step)


# map_server's trinary thresholds on p = (255 - pixel) / 255. One observation already moves a
# cell off 0.5 (free p = 0.4, occupied p = 0.7), and unknown is exactly p = 0.5 (pixel 128), so
# the thresholds sit close around 0.5 instead of the usual 0.25 / 0.65.
MAP_FREE_THRESH = 0.45
MAP_OCCUPIED_THRESH = 0.55


# The only OccupancyGrid cells sent: Nav2's static layer (trinary_costmap, lethal_cost_threshold
# 100, unknown_cost_value -1, track_unknown_space) reads 100 as LETHAL, -1 as NO_INFORMATION and
# 0 as FREE_SPACE; 1..99 would be free space, or 99 inscribed, never lethal.
OCCUPIED, FREE, UNKNOWN = 100, 0, -1


def occupancy_values(logodds, free_thresh: float = MAP_FREE_THRESH,
                     occupied_thresh: float = MAP_OCCUPIED_THRESH) -> np.ndarray:
    """ROS ``OccupancyGrid.data`` of a grid: ``(H, W) int8``, map_server's trinary rule on
    ``p = sigmoid(logodds)``: 100 where ``p > occupied_thresh``, 0 where ``p < free_thresh``,
    -1 elsewhere (never seen: log-odds exactly 0, so ``free_thresh < 0.5 < occupied_thresh``)."""
    if not 0.0 < free_thresh < 0.5 < occupied_thresh < 1.0:
        raise FsjaxError(f"occupancy_values: need 0 < free_thresh < 0.5 < occupied_thresh < 1 "
                         f"(unseen cells stay unknown), got {free_thresh!r}, {occupied_thresh!r}")
    p = 1.0 / (1.0 + np.exp(-np.asarray(logodds, np.float64)))
    # Cells between the thresholds (seen too little, or both ways) are unknown, never free.
    values = np.where(p > occupied_thresh, OCCUPIED,
                      np.where(p < free_thresh, FREE, UNKNOWN))
    return values.astype(np.int8)


def grid_to_image(logodds, grid_spec: GridSpec | None = None, poses=None) -> np.ndarray:
    """Picture of a grid: free white, unknown grey, occupied black, world +y up.

    Pixel = ``255 * (1 - p)`` with ``p = sigmoid(logodds)``. Poses (needs ``grid_spec``) are
    drawn in red: a dot at the position and a tick along the heading.

    Args:
      logodds: ``(H, W) float32``.
      grid_spec: the grid (only for drawing poses).
      poses: ``(T, 3) float32`` (x, y, yaw) world, or None.
    Returns:
      ``(H, W, 3) uint8`` BGR, row 0 = highest y.
    """
    logodds = np.asarray(logodds, np.float32)
    grey = np.round(255.0 / (1.0 + np.exp(logodds))).astype(np.uint8)  # 255 * (1 - p)
    image = np.repeat(grey[::-1, :, None], 3, axis=2)
    if poses is not None:
        if grid_spec is None:
            raise FsjaxError("grid_to_image: drawing poses needs the grid_spec")
        import cv2

        h = logodds.shape[0]
        ox, oy = grid_spec.origin_xy
        tick = max(3, min(logodds.shape) // 40)
        for x, y, yaw in np.asarray(poses, np.float64).reshape(-1, 3):
            # Pixel centres sit at cell index + 0.5 in grid units; rows are flipped.
            col = (x - ox) / grid_spec.resolution_m - 0.5
            row = h - 0.5 - (y - oy) / grid_spec.resolution_m
            centre = (int(round(col)), int(round(row)))
            end = (int(round(col + tick * math.cos(yaw))), int(round(row - tick * math.sin(yaw))))
            cv2.line(image, centre, end, (0, 0, 255), 1)
            cv2.circle(image, centre, 1, (0, 0, 255), -1)
    return image


def _check_png_path(path: Path) -> None:
    if path.suffix.lower() != ".png":
        raise FsjaxError(f"{path}: occupancy grid picture must be a .png file")
    if not path.parent.is_dir():
        raise FsjaxError(f"{path}: folder {path.parent} does not exist")


def grid_to_png(logodds, path, grid_spec: GridSpec | None = None, poses=None) -> None:
    """Write :func:`grid_to_image` to a PNG file."""
    import cv2

    path = Path(path)
    _check_png_path(path)
    if not cv2.imwrite(str(path), grid_to_image(logodds, grid_spec, poses)):
        raise FsjaxError(f"{path}: cannot write PNG file")


def write_map(logodds, png_path, grid_spec: GridSpec) -> dict[str, Path]:
    """Write a grid as a ROS map: ``NAME.png`` (greyscale, map_server's image), ``NAME.npy``
    (the float32 log-odds) and ``NAME.yaml`` (map_server / Nav2 map YAML, mode trinary).

    Returns:
      the written paths under keys "png", "npy", "yaml".
    """
    import cv2

    png = Path(png_path)
    _check_png_path(png)
    logodds = np.asarray(logodds, np.float32)
    if logodds.shape != (grid_spec.height_cells, grid_spec.width_cells):
        raise FsjaxError(f"{png}: grid has shape {logodds.shape}, the grid spec "
                         f"{(grid_spec.height_cells, grid_spec.width_cells)}")
    paths = {"png": png, "npy": png.with_suffix(".npy"), "yaml": png.with_suffix(".yaml")}
    if not cv2.imwrite(str(png), grid_to_image(logodds)[..., 0]):
        raise FsjaxError(f"{png}: cannot write PNG file")
    np.save(paths["npy"], logodds)
    description = {"image": png.name, "mode": "trinary",
                   "resolution": float(grid_spec.resolution_m),
                   "origin": [float(grid_spec.origin_xy[0]), float(grid_spec.origin_xy[1]), 0.0],
                   "negate": 0, "occupied_thresh": MAP_OCCUPIED_THRESH,
                   "free_thresh": MAP_FREE_THRESH}
    try:
        paths["yaml"].write_text(yaml.safe_dump(description, sort_keys=False))
    except OSError as e:
        raise FsjaxError(f"{paths['yaml']}: cannot write map YAML ({e.strerror})") from None
    return paths
