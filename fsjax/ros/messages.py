"""ROS 2 messages as plain data, built one way for bags (``rosbags``) and live topics (``rclpy``).

Every output fsjax sends to ROS is first a :class:`RosMessage` (type name + fields, numpy
arrays for sequences): :func:`cloud_message` (``sensor_msgs/PointCloud2``), :func:`scan_message`
(``sensor_msgs/LaserScan``), :func:`image_message` (``sensor_msgs/Image``) and
:func:`grid_message` (``nav_msgs/OccupancyGrid``). :func:`build_message` instantiates it with a
message library's classes: :class:`BagWriter` with the ``rosbags`` typestore (no ROS install),
the live node (:mod:`fsjax.ros.node`) with rclpy's (:func:`rclpy_type`, :func:`rclpy_array`), so
the bag and the topics carry identical content. :func:`scan_ranges` is the pure-JAX LaserScan of
a camera: border points binned into rays (:func:`points_to_scan`) over the span the camera sees
(:func:`scan_view`), ``+inf`` only where it saw the floor free out to the max range.
"""

from __future__ import annotations

import array
import dataclasses
import importlib
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from fsjax import geometry
from fsjax.config import CameraConfig
from fsjax.errors import FsjaxError
from fsjax.grid import GridSpec, occupancy_values
from fsjax.pointcloud import FIELDS, valid_rows, xyzi_records
from fsjax.preprocess import DEFAULT_KEEP

# ----------------------------------------------------------------------------- laser scan


def scan_increment(angle_min: float, angle_max: float, n: int) -> float:
    """Angle between rays of an ``n``-ray scan whose first ray is at ``angle_min`` and last at
    ``angle_max`` (as in ``sensor_msgs/LaserScan``)."""
    if n < 2:
        raise FsjaxError(f"scan: number of rays must be at least 2, got {n}")
    return (angle_max - angle_min) / (n - 1)


def points_to_scan(points: jax.Array, valid: jax.Array, angle_min: float, angle_max: float,
                   n: int) -> jax.Array:
    """Planar points to LaserScan ranges: bin by angle, keep the nearest point in each bin.

    Ray ``i`` points at ``angle_min + i * scan_increment(angle_min, angle_max, n)``; a point
    belongs to the nearest ray (points outside the half-increment margins are dropped).
    Bins with no point are NaN (REP 117: no measurement); only :func:`scan_ranges`, which knows
    what the camera saw, may turn one into ``+inf``. Pure; ``n`` is static under jit.

    Args:
      points: ``(N, 2) or (N, 3) float32`` base frame (only x, y are used).
      valid: ``(N,) bool``.
      angle_min, angle_max: radians, base frame (counter-clockwise from x forward).
      n: number of rays (static).
    Returns:
      ranges ``(n,) float32`` metres.
    """
    points = jnp.asarray(points, jnp.float32)
    increment = scan_increment(angle_min, angle_max, n)
    x, y = points[:, 0], points[:, 1]
    ranges = jnp.hypot(x, y)
    index = jnp.round((jnp.arctan2(y, x) - angle_min) / increment).astype(jnp.int32)
    keep = valid & (index >= 0) & (index < n) & jnp.isfinite(ranges)
    index = jnp.where(keep, index, n)  # n is out of bounds: dropped below
    nearest = jnp.full((n,), jnp.inf, jnp.float32).at[index].min(ranges, mode="drop")
    return jnp.where(jnp.isinf(nearest), jnp.nan, nearest)


class ScanView(NamedTuple):
    """A camera's LaserScan span in the base frame, seen from the base origin (host-side).

    Attributes:
      angle_min, angle_max: radians, the azimuths of the ground under the model frame's bottom
        row (the near edge of the view): every ray between them enters the seen ground there.
      nearest_m: the nearest ground point of that row.
      near_m: the farthest: each ray of the span sees the ground from at most this distance
        on, so a costmap that clears from here out (Nav2 ``raytrace_min_range``) clears only
        ground the camera saw.
    """

    angle_min: float
    angle_max: float
    nearest_m: float
    near_m: float


class RaySamples(NamedTuple):
    """Each LaserScan ray's ground samples in the model frame, from the base origin out to
    the max range (host-side, per camera; :func:`ray_samples`).

    Attributes:
      rows, cols: ``(n, M) int32`` the freespace map pixel under each sample (0 where unseen).
      seen: ``(n, M) bool`` the sample lies on the model frame.
      near: ``(n, M) bool`` the sample is nearer than ``ScanView.near_m``.
    """

    rows: np.ndarray
    cols: np.ndarray
    seen: np.ndarray
    near: np.ndarray


def _pinhole(camera: CameraConfig) -> CameraConfig:
    """The camera of the network's input: frames reach it undistorted with the same K."""
    return dataclasses.replace(camera, distortion_model="none", distortion=(),
                               max_range_m=1e6)


def scan_view(camera: CameraConfig, size: int, keep: float = DEFAULT_KEEP) -> ScanView:
    """The LaserScan span of ``camera`` (see :class:`ScanView`): the intrinsics and mounting
    give the ground under the model frame's bottom row. Assumes the base origin is on the
    near side of that ground segment (a camera looking away from the robot)."""
    columns = np.linspace(0.0, size - 1.0, 2 * size - 1)
    uv = np.stack([columns, np.full_like(columns, size - 1.0)], axis=-1)
    ground, ok = jax.device_get(geometry.model_pixels_to_ground(uv, None, _pinhole(camera),
                                                                size, keep))
    if not ok.any():
        raise FsjaxError("scan: the bottom row of the image does not see the ground; check "
                         "field(s) pitch_deg, roll_deg (or camera_to_base)")
    xy = ground[ok, :2].astype(np.float64)
    azimuth = np.arctan2(xy[:, 1], xy[:, 0])
    centre = azimuth[len(azimuth) // 2]
    offset = (azimuth - centre + np.pi) % (2 * np.pi) - np.pi
    distance = np.hypot(xy[:, 0], xy[:, 1])
    if offset.max() - offset.min() < 1e-6:
        raise FsjaxError("scan: the image's bottom row spans no angle seen from the base "
                         "origin; check field(s) x_m, y_m, yaw_deg (or camera_to_base)")
    return ScanView(float(centre + offset.min()), float(centre + offset.max()),
                    float(distance.min()), float(distance.max()))


def ray_samples(camera: CameraConfig, view: ScanView, n: int, size: int,
                keep: float = DEFAULT_KEEP, count: int | None = None) -> RaySamples:
    """Sample each of the ``n`` rays of ``view`` on the ground, ``count`` times (default
    ``4 * size``, under half a model pixel apart) from half ``view.nearest_m`` to
    ``camera.max_range_m`` evenly in inverse distance (as image rows run), and find the
    freespace map pixel each sample falls on. Host-side; static per camera."""
    count = 4 * size if count is None else count
    angles = view.angle_min + np.arange(n) * scan_increment(view.angle_min, view.angle_max, n)
    distance = 1.0 / np.linspace(2.0 / view.nearest_m, 1.0 / camera.max_range_m, count)
    direction = np.stack([np.cos(angles), np.sin(angles), np.zeros(n)], axis=-1)
    ground = (distance[None, :, None] * direction[:, None, :]).astype(np.float32)
    uv, ok = jax.device_get(geometry.ground_to_pixels(ground, _pinhole(camera)))
    model = np.asarray(geometry.image_to_model(uv, size, (camera.height, camera.width), keep))
    pixel = np.floor(model + 0.5)  # the nearest pixel, as the border methods sample
    seen = ok & np.all((pixel >= 0) & (pixel <= size - 1), axis=-1)
    pixel = np.where(seen[..., None], pixel, 0).astype(np.int32)
    near = np.broadcast_to(distance < view.near_m, seen.shape)
    return RaySamples(pixel[..., 1], pixel[..., 0], seen, near.copy())


def scan_ranges(points: jax.Array, valid: jax.Array, free: jax.Array, samples: RaySamples,
                angle_min: float, angle_max: float, n: int) -> jax.Array:
    """A camera's LaserScan ranges, REP 117: the nearest valid point of each ray (an
    obstacle); else ``+inf`` (nothing within range) where the camera saw the ray's ground
    free from ``ScanView.near_m`` (and wherever it saw it nearer) all the way out to the max
    range; else NaN (no measurement: unseen, or seen free only part of the way).

    Pure; ``angle_min``, ``angle_max`` and ``n`` are static under jit.

    Args:
      points, valid: obstacle points ``(N, 2|3) float32`` base frame and ``(N,) bool``.
      free: ``(S, S) bool`` the freespace map the points came from.
      samples: :func:`ray_samples` for these angles and ``n``.
    Returns:
      ranges ``(n,) float32`` metres.
    """
    nearest = points_to_scan(points, valid, angle_min, angle_max, n)
    free = jnp.asarray(free, bool)
    seen_free = free[samples.rows, samples.cols] & samples.seen
    clear = jnp.all(seen_free | (samples.near & ~samples.seen), axis=1)
    return jnp.where(jnp.isnan(nearest), jnp.where(clear, jnp.inf, jnp.nan), nearest)


def make_camera_scan(camera: CameraConfig, size: int, n: int, keep: float = DEFAULT_KEEP):
    """``(view, scan)``: ``camera``'s :class:`ScanView` and ``scan(points, valid, free) ->
    ranges``, :func:`scan_ranges` over ``n`` rays of that view (pure, not jitted)."""
    view = scan_view(camera, size, keep)
    samples = ray_samples(camera, view, n, size, keep)

    def scan(points, valid, free):
        return scan_ranges(points, valid, free, samples, view.angle_min, view.angle_max, n)

    return view, scan


# ----------------------------------------------------------------------------- ROS messages


class RosMessage(NamedTuple):
    """A ROS message as plain data: its type name and its fields.

    Field values are Python scalars/strings, numpy arrays, nested :class:`RosMessage`s or lists
    of them; :func:`build_message` turns it into a ``rosbags`` or an ``rclpy`` message.
    """

    msgtype: str
    fields: dict[str, Any]


_POINT_FIELD_FLOAT32 = 7  # sensor_msgs/msg/PointField.FLOAT32
_POINT_STEP = 16


def _header(stamp_ns: int, frame_id: str) -> RosMessage:
    """``std_msgs/msg/Header`` with the stamp split into seconds and nanoseconds."""
    if isinstance(stamp_ns, (bool, float)) or not isinstance(stamp_ns, (int, np.integer)) \
            or stamp_ns < 0:
        raise FsjaxError(f"ROS message: 'stamp_ns' must be a non-negative integer of nanoseconds, "
                         f"got {stamp_ns!r}")
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    stamp = RosMessage("builtin_interfaces/msg/Time", {"sec": sec, "nanosec": nanosec})
    return RosMessage("std_msgs/msg/Header", {"stamp": stamp, "frame_id": str(frame_id)})


def cloud_message(points, intensity, valid, stamp_ns: int, frame_id: str) -> RosMessage:
    """``sensor_msgs/msg/PointCloud2`` of the valid points: fields x y z intensity, FLOAT32.

    Args:
      points: ``(N, 3) float32`` base frame, metres.
      intensity: ``() or (N,) float32``.
      valid: ``(N,) bool`` or None; only valid points are included (so ``is_dense`` is true).
      stamp_ns: capture time, integer nanoseconds.
      frame_id: TF frame of the points (e.g. ``base_link``).
    Returns:
      the message description, height 1, width M (valid count), point_step 16.
    """
    points, intensity = valid_rows(points, intensity, valid, "PointCloud2")
    records = xyzi_records(points, intensity)
    fields = [RosMessage("sensor_msgs/msg/PointField",
                         {"name": name, "offset": 4 * i, "datatype": _POINT_FIELD_FLOAT32,
                          "count": 1})
              for i, name in enumerate(FIELDS)]
    return RosMessage("sensor_msgs/msg/PointCloud2", {
        "header": _header(stamp_ns, frame_id),
        "height": 1,
        "width": len(records),
        "fields": fields,
        "is_bigendian": False,
        "point_step": _POINT_STEP,
        "row_step": _POINT_STEP * len(records),
        "data": np.frombuffer(records.tobytes(), np.uint8),
        "is_dense": True,
    })


def scan_message(ranges, angle_min: float, angle_max: float, angle_increment: float,
                 stamp_ns: int, range_min: float, range_max: float, intensities=None,
                 frame_id: str = "base_link", scan_time: float = 0.0,
                 time_increment: float = 0.0) -> RosMessage:
    """``sensor_msgs/msg/LaserScan`` from per-ray ranges (REP 117: +inf nothing within range,
    NaN no measurement).

    Args:
      ranges: ``(n,) float32`` metres (e.g. from :func:`scan_ranges`).
      angle_min, angle_max, angle_increment: radians (see :func:`scan_increment`).
      stamp_ns: integer nanoseconds.
      range_min, range_max: valid range interval of the "sensor", metres.
      intensities: None (empty), a scalar (broadcast, e.g. the blur factor) or ``(n,) float32``.
      frame_id: TF frame of the scan.
      scan_time, time_increment: seconds; 0 for a camera (all rays at once).
    """
    ranges = np.asarray(ranges, np.float32).reshape(-1)
    if intensities is None:
        intensities = np.zeros(0, np.float32)
    else:
        intensities = np.asarray(intensities, np.float32)
        if intensities.ndim == 0:
            intensities = np.full(ranges.shape, intensities, np.float32)
        if intensities.shape != ranges.shape:
            raise FsjaxError(f"LaserScan: intensities must be a scalar or have shape "
                             f"{ranges.shape}, got {intensities.shape}")
    return RosMessage("sensor_msgs/msg/LaserScan", {
        "header": _header(stamp_ns, frame_id),
        "angle_min": float(angle_min),
        "angle_max": float(angle_max),
        "angle_increment": float(angle_increment),
        "time_increment": float(time_increment),
        "scan_time": float(scan_time),
        "range_min": float(range_min),
        "range_max": float(range_max),
        "ranges": ranges,
        "intensities": intensities,
    })


def image_message(image, stamp_ns: int, frame_id: str) -> RosMessage:
    """``sensor_msgs/msg/Image`` of an ``(H, W) uint8`` (mono8) or ``(H, W, 3) uint8`` (rgb8)
    array, rows packed (step = W * channels)."""
    image = np.ascontiguousarray(image, np.uint8)
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
        raise FsjaxError(f"Image: expected an (H, W) or (H, W, 3) array, got {image.shape}")
    channels = 1 if image.ndim == 2 else 3
    return RosMessage("sensor_msgs/msg/Image", {
        "header": _header(stamp_ns, frame_id),
        "height": int(image.shape[0]),
        "width": int(image.shape[1]),
        "encoding": "mono8" if channels == 1 else "rgb8",
        "is_bigendian": 0,
        "step": int(image.shape[1] * channels),
        "data": image.reshape(-1),
    })


def _pose(x: float, y: float) -> RosMessage:
    point = RosMessage("geometry_msgs/msg/Point", {"x": float(x), "y": float(y), "z": 0.0})
    quaternion = RosMessage("geometry_msgs/msg/Quaternion",
                            {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0})
    return RosMessage("geometry_msgs/msg/Pose", {"position": point, "orientation": quaternion})


def grid_message(logodds, grid_spec: GridSpec, stamp_ns: int, frame_id: str,
                 thresholds: tuple[float, float] | None = None) -> RosMessage:
    """``nav_msgs/msg/OccupancyGrid`` of a log-odds grid (:mod:`fsjax.grid`): cells 100
    occupied, 0 free, -1 unknown (:func:`fsjax.grid.occupancy_values`, at ``thresholds`` =
    (free, occupied) when given), row-major from the cell at ``grid_spec.origin_xy``."""
    values = occupancy_values(logodds, *(thresholds or ()))
    if values.shape != (grid_spec.height_cells, grid_spec.width_cells):
        raise FsjaxError(f"OccupancyGrid: grid has shape {values.shape}, the grid spec "
                         f"{(grid_spec.height_cells, grid_spec.width_cells)}")
    header = _header(stamp_ns, frame_id)
    info = RosMessage("nav_msgs/msg/MapMetaData", {
        "map_load_time": header.fields["stamp"],
        "resolution": float(grid_spec.resolution_m),
        "width": int(grid_spec.width_cells),
        "height": int(grid_spec.height_cells),
        "origin": _pose(*grid_spec.origin_xy),
    })
    return RosMessage("nav_msgs/msg/OccupancyGrid",
                      {"header": header, "info": info, "data": values.reshape(-1)})


def build_message(message: RosMessage, resolve_type: Callable[[str], type],
                  convert_array: Callable[[np.ndarray], Any] = lambda a: a) -> Any:
    """Instantiate a :class:`RosMessage` with a message library's classes.

    Args:
      message: the description.
      resolve_type: message type name (``"sensor_msgs/msg/LaserScan"``) -> class taking the
        fields as keyword arguments (rosbags' typestore classes and rclpy's both do).
      convert_array: numpy array -> what the library stores for an array field (rosbags: the
        numpy array itself; rclpy: ``array.array``).
    """
    def convert(value):
        if isinstance(value, RosMessage):
            return build_message(value, resolve_type, convert_array)
        if isinstance(value, list):
            return [convert(v) for v in value]
        if isinstance(value, np.ndarray):
            return convert_array(value)
        return value

    cls = resolve_type(message.msgtype)
    return cls(**{name: convert(value) for name, value in message.fields.items()})


def rclpy_array(values: np.ndarray) -> array.array:
    """numpy -> ``array.array``, the storage rclpy messages require for numeric sequences."""
    typecode = {np.dtype(np.uint8): "B", np.dtype(np.int8): "b",
                np.dtype(np.float32): "f"}[values.dtype]
    return array.array(typecode, values.tobytes())


def rclpy_type(msgtype: str) -> type:
    """``"sensor_msgs/msg/LaserScan"`` -> the ``sensor_msgs.msg.LaserScan`` class."""
    package, kind, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


# ----------------------------------------------------------------------------- rosbag2

_BAG_STORAGES = ("sqlite3", "mcap")


class BagWriter:
    """Write PointCloud2, LaserScan and OccupancyGrid messages to a new rosbag2 (no ROS needed).

    Use as a context manager::

        with BagWriter("out_bag") as bag:
            bag.write_cloud(points, blur, valid, stamp_ns)
            bag.write_scan(ranges, a0, a1, da, stamp_ns, 0.1, 10.0, blur)

    The bag is version 8 (read by ``ros2 bag`` from Humble on), with ROS 2 Humble message
    definitions; ``ros2 bag play`` feeds it to a Nav2 costmap. Each message's bag timestamp is
    its header stamp.

    Args:
      path: the bag directory to create; must not exist.
      frame_id: TF frame written in every header.
      cloud_topic, scan_topic, grid_topic: topic names.
      storage: ``"sqlite3"`` (default; Humble's default) or ``"mcap"`` (Iron and later);
        both written by rosbags without extra dependencies.
    """

    def __init__(self, path, frame_id: str = "base_link", cloud_topic: str = "/fsjax/points",
                 scan_topic: str = "/fsjax/scan", storage: str = "sqlite3",
                 grid_topic: str = "/fsjax/grid"):
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore

        self.path = Path(path)
        if self.path.exists():
            raise FsjaxError(f"{self.path}: bag path already exists; rosbag2 bags are never "
                             f"overwritten, choose a new path")
        if storage not in _BAG_STORAGES:
            raise FsjaxError(f"bag: storage must be one of {', '.join(_BAG_STORAGES)}, "
                             f"got {storage!r}")
        self.frame_id = frame_id
        self.topics = {"sensor_msgs/msg/PointCloud2": cloud_topic,
                       "sensor_msgs/msg/LaserScan": scan_topic,
                       "nav_msgs/msg/OccupancyGrid": grid_topic}
        self._typestore = get_typestore(Stores.ROS2_HUMBLE)
        plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
        self._writer = Writer(self.path, version=8, storage_plugin=plugin)
        self._connections: dict[str, Any] = {}
        self._open = False

    def __enter__(self) -> BagWriter:
        from rosbags.rosbag2 import WriterError

        try:
            self._writer.open()
        except (WriterError, OSError) as e:
            raise FsjaxError(f"{self.path}: cannot create bag ({e})") from None
        self._open = True
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        self._open = False
        return self._writer.__exit__(exc_type, exc, tb)

    def write(self, message: RosMessage) -> None:
        """Serialise one message (CDR) onto its topic, bag timestamp = header stamp."""
        if not self._open:
            raise FsjaxError(f"{self.path}: bag is not open; use BagWriter as a context manager")
        connection = self._connections.get(message.msgtype)
        if connection is None:
            connection = self._writer.add_connection(self.topics[message.msgtype],
                                                     message.msgtype, typestore=self._typestore)
            self._connections[message.msgtype] = connection
        ros_msg = build_message(message, self._typestore.types.__getitem__)
        stamp = message.fields["header"].fields["stamp"].fields
        timestamp = stamp["sec"] * 1_000_000_000 + stamp["nanosec"]
        self._writer.write(connection, timestamp,
                           self._typestore.serialize_cdr(ros_msg, message.msgtype))

    def write_cloud(self, points, intensity, valid, stamp_ns: int) -> None:
        """Write a PointCloud2 of the valid points (see :func:`cloud_message`)."""
        self.write(cloud_message(points, intensity, valid, stamp_ns, self.frame_id))

    def write_scan(self, ranges, angle_min: float, angle_max: float, angle_increment: float,
                   stamp_ns: int, range_min: float, range_max: float, intensities=None) -> None:
        """Write a LaserScan (see :func:`scan_message`)."""
        self.write(scan_message(ranges, angle_min, angle_max, angle_increment, stamp_ns,
                                range_min, range_max, intensities, frame_id=self.frame_id))

    def write_grid(self, logodds, grid_spec: GridSpec, stamp_ns: int,
                   frame_id: str | None = None) -> None:
        """Write an OccupancyGrid (see :func:`grid_message`); frame defaults to ``frame_id``."""
        self.write(grid_message(logodds, grid_spec, stamp_ns, frame_id or self.frame_id))
