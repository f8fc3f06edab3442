"""Border points + blur factor -> navigation outputs: PCD files, ROS 2 messages, occupancy grid.

The last stage of the chain. Inputs per frame are points ``(N, 3) float32`` in the robot base
frame (REP 103: x forward, y left, z up, metres), their validity ``(N,) bool`` and one scalar
intensity, the frame's blur factor (variance of the absolute Laplacian, docs/DESIGN.md), so sharper
frames weigh more in a costmap.

* Pure JAX (jit/vmap-able): :func:`intensity_from_blur`, :func:`blur_weight`,
  :func:`points_to_scan`, :func:`update_grid`, :func:`accumulate_grid`.
* Host side (numpy, files): :func:`write_pcd` / :func:`read_pcd` (PCL PCD v0.7, read by PCL and
  Open3D); :class:`BagWriter` (rosbag2 with ``sensor_msgs/msg/PointCloud2`` and
  ``sensor_msgs/msg/LaserScan``, written by the ``rosbags`` package, no ROS install needed);
  :class:`Ros2Publisher` (live, only when ``rclpy`` is importable); :func:`grid_to_png`.

Both ROS outputs build their messages from the same :class:`RosMessage` description
(:func:`cloud_message`, :func:`scan_message`), so the bag and the live topics carry identical
content.
"""

from __future__ import annotations

import array
import dataclasses
import importlib
import math
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from fsjax.errors import FsjaxError

# ----------------------------------------------------------------------------- intensity


def intensity_from_blur(blur: jax.Array, scale: float = 1.0) -> jax.Array:
    """Point intensity from a frame's blur factor: ``blur * scale``.

    Args:
      blur: ``() or (B,) float32`` blur factor (variance of |Laplacian|, from preprocess).
      scale: configurable factor, so intensities land in the range a costmap expects.
    Returns:
      same shape, float32.
    """
    return jnp.asarray(blur, jnp.float32) * jnp.float32(scale)


def blur_weight(blur: jax.Array, reference: float) -> jax.Array:
    """Blur factor normalised to a frame weight in [0, 1]: ``clip(blur / reference, 0, 1)``.

    ``reference`` is the blur factor of a frame considered fully sharp; sharper frames count
    fully, blurrier ones proportionally less.

    Args:
      blur: ``() or (B,) float32``.
      reference: positive float.
    Returns:
      same shape, float32 in [0, 1].
    """
    if not reference > 0:
        raise FsjaxError(f"blur_weight: 'reference' must be positive, got {reference!r}")
    return jnp.clip(jnp.asarray(blur, jnp.float32) / jnp.float32(reference), 0.0, 1.0)


# ----------------------------------------------------------------------------- PCD files

_PCD_FIELDS = ("x", "y", "z", "intensity")
_PCD_TYPES = {("F", 4): "<f4", ("F", 8): "<f8",
              ("I", 1): "<i1", ("I", 2): "<i2", ("I", 4): "<i4", ("I", 8): "<i8",
              ("U", 1): "<u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8"}


def pcd_header(num_points: int, binary: bool = True) -> str:
    """The PCL v0.7 header (as ``pcl::PCDWriter`` writes it) for fields x y z intensity."""
    return ("# .PCD v0.7 - Point Cloud Data file format\n"
            "VERSION 0.7\n"
            "FIELDS x y z intensity\n"
            "SIZE 4 4 4 4\n"
            "TYPE F F F F\n"
            "COUNT 1 1 1 1\n"
            f"WIDTH {num_points}\n"
            "HEIGHT 1\n"
            "VIEWPOINT 0 0 0 1 0 0 0\n"
            f"POINTS {num_points}\n"
            f"DATA {'binary' if binary else 'ascii'}\n")


def _valid_points(points, intensity, valid, where: str) -> tuple[np.ndarray, np.ndarray]:
    """The valid rows: ``(M, 3) float32`` points and ``(M,) float32`` intensities."""
    points = np.asarray(points, np.float32)
    if points.ndim != 2 or points.shape[1] != 3:
        raise FsjaxError(f"{where}: points must have shape (N, 3), got {points.shape}")
    n = points.shape[0]
    valid = np.ones(n, bool) if valid is None else np.asarray(valid, bool)
    if valid.shape != (n,):
        raise FsjaxError(f"{where}: valid must have shape ({n},), got {valid.shape}")
    intensity = np.asarray(intensity, np.float32)
    if intensity.ndim == 0:
        intensity = np.full(n, intensity, np.float32)
    if intensity.shape != (n,):
        raise FsjaxError(f"{where}: intensity must be a scalar or have shape ({n},), "
                         f"got {intensity.shape}")
    return points[valid], intensity[valid]


def _xyzi_records(points: np.ndarray, intensity: np.ndarray) -> np.ndarray:
    """``(M,)`` little-endian records of 4 float32 (x, y, z, intensity), 16 bytes each."""
    records = np.empty(points.shape[0], np.dtype([(f, "<f4") for f in _PCD_FIELDS]))
    records["x"], records["y"], records["z"] = points.T
    records["intensity"] = intensity
    return records


def write_pcd(path, points, intensity, valid=None, binary: bool = True) -> int:
    """Write the valid points to a PCL v0.7 PCD file (fields x y z intensity, float32).

    Args:
      path: output file.
      points: ``(N, 3) float32`` metres.
      intensity: ``() or (N,) float32`` (the frame's blur factor).
      valid: ``(N,) bool`` or None (all valid); only valid points are written.
      binary: ``DATA binary`` (packed little-endian) if True, else ``DATA ascii``.
    Returns:
      the number of points written.
    """
    path = Path(path)
    points, intensity = _valid_points(points, intensity, valid, str(path))
    records = _xyzi_records(points, intensity)
    header = pcd_header(len(records), binary).encode("ascii")
    if binary:
        body = records.tobytes()
    else:
        # 9 significant digits round-trip float32 exactly.
        rows = np.stack([points[:, 0], points[:, 1], points[:, 2], intensity], axis=1)
        body = "".join(" ".join(f"{v:.9g}" for v in row) + "\n" for row in rows).encode("ascii")
    try:
        path.write_bytes(header + body)
    except OSError as e:
        raise FsjaxError(f"{path}: cannot write PCD file ({e.strerror})") from None
    return len(records)


def _parse_pcd_header(raw: bytes, path: Path) -> tuple[dict[str, list[str]], int]:
    """Header entries (keyword -> values) and the byte offset where the data starts."""
    header: dict[str, list[str]] = {}
    offset = 0
    while offset < len(raw):
        end = raw.find(b"\n", offset)
        end = len(raw) if end < 0 else end
        line = raw[offset:end].decode("ascii", "replace").strip()
        offset = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            return header, offset
    raise FsjaxError(f"{path}: not a PCD file (no DATA line in the header)")


def read_pcd(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a PCD file (``DATA ascii`` or ``binary``) with at least fields x y z.

    Args:
      path: a ``.pcd`` file.
    Returns:
      points ``(M, 3) float32`` and intensity ``(M,) float32`` (zeros if the file has no
      ``intensity`` field).
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise FsjaxError(f"{path}: cannot read PCD file ({e.strerror})") from None
    header, offset = _parse_pcd_header(raw, path)
    try:
        names = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(names))]
        num_points = int(header["POINTS"][0])
        data = header["DATA"][0].lower()
    except (KeyError, IndexError, ValueError) as e:
        raise FsjaxError(f"{path}: malformed PCD header ({e!r})") from None
    if not len(names) == len(sizes) == len(types) == len(counts):
        raise FsjaxError(f"{path}: PCD header FIELDS/SIZE/TYPE/COUNT lengths differ")
    missing = [f for f in ("x", "y", "z") if f not in names]
    if missing:
        raise FsjaxError(f"{path}: PCD file has no field(s) {', '.join(missing)}")

    if data == "ascii":
        columns = sum(counts)
        text = raw[offset:].decode("ascii", "replace").split()
        if len(text) < num_points * columns:
            raise FsjaxError(f"{path}: PCD data truncated ({len(text)} values, expected "
                             f"{num_points * columns})")
        table = np.asarray(text[:num_points * columns], np.float64).reshape(num_points, columns)
        starts = np.cumsum([0] + counts[:-1])
        column = {name: table[:, start] for name, start in zip(names, starts)}
    elif data == "binary":
        try:
            dtype = np.dtype([(name, _PCD_TYPES[(t.upper(), s)], (c,))
                              for name, t, s, c in zip(names, types, sizes, counts)])
        except KeyError:
            raise FsjaxError(f"{path}: unsupported PCD TYPE/SIZE {types}/{sizes}") from None
        if len(raw) - offset < num_points * dtype.itemsize:
            raise FsjaxError(f"{path}: PCD data truncated ({len(raw) - offset} bytes, expected "
                             f"{num_points * dtype.itemsize})")
        records = np.frombuffer(raw, dtype, count=num_points, offset=offset)
        column = {name: records[name][:, 0] for name in names}
    else:
        raise FsjaxError(f"{path}: PCD 'DATA {data}' is not supported (use ascii or binary)")

    points = np.stack([column["x"], column["y"], column["z"]], axis=1).astype(np.float32)
    intensity = column.get("intensity", np.zeros(num_points)).astype(np.float32)
    return points, intensity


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
    Bins with no point are ``+inf`` (REP 117: no return). Pure; ``n`` is static under jit.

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
    return jnp.full((n,), jnp.inf, jnp.float32).at[index].min(ranges, mode="drop")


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
    points, intensity = _valid_points(points, intensity, valid, "PointCloud2")
    records = _xyzi_records(points, intensity)
    fields = [RosMessage("sensor_msgs/msg/PointField",
                         {"name": name, "offset": 4 * i, "datatype": _POINT_FIELD_FLOAT32,
                          "count": 1})
              for i, name in enumerate(_PCD_FIELDS)]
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
    """``sensor_msgs/msg/LaserScan`` from per-ray ranges (+inf = no return, REP 117).

    Args:
      ranges: ``(n,) float32`` metres (e.g. from :func:`points_to_scan`).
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


def _rclpy_array(values: np.ndarray) -> array.array:
    """numpy -> ``array.array``, the storage rclpy messages require for numeric sequences."""
    typecode = {np.dtype(np.uint8): "B", np.dtype(np.float32): "f"}[values.dtype]
    return array.array(typecode, values.tobytes())


def _rclpy_type(msgtype: str) -> type:
    """``"sensor_msgs/msg/LaserScan"`` -> the ``sensor_msgs.msg.LaserScan`` class."""
    package, kind, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


# ----------------------------------------------------------------------------- rosbag2

_BAG_STORAGES = ("sqlite3", "mcap")


class BagWriter:
    """Write PointCloud2 and LaserScan messages to a new rosbag2 (no ROS install needed).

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
      cloud_topic, scan_topic: topic names.
      storage: ``"sqlite3"`` (default; Humble's default) or ``"mcap"`` (Iron and later);
        both written by rosbags without extra dependencies.
    """

    def __init__(self, path, frame_id: str = "base_link", cloud_topic: str = "/fsjax/points",
                 scan_topic: str = "/fsjax/scan", storage: str = "sqlite3"):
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
                       "sensor_msgs/msg/LaserScan": scan_topic}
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


# ----------------------------------------------------------------------------- live ROS 2


def _import_rclpy():
    try:
        import rclpy
    except ImportError:
        raise FsjaxError("live ROS 2 publishing needs rclpy: source a ROS 2 installation "
                         "(e.g. /opt/ros/humble/setup.bash) or write a bag with BagWriter "
                         "instead") from None
    return rclpy


class Ros2Publisher:
    """Publish PointCloud2 and LaserScan live with ``rclpy`` (same messages as the bag).

    Needs a sourced ROS 2 installation; raises :class:`FsjaxError` otherwise. Use as a context
    manager, or call :meth:`close`. Initialises (and on close shuts down) the rclpy context if
    no one else did.

    Args:
      node_name: ROS node name.
      frame_id, cloud_topic, scan_topic: as in :class:`BagWriter`.
      qos_depth: publisher queue depth (reliable; also matches best-effort subscribers such as
        Nav2's obstacle layer).
    """

    def __init__(self, node_name: str = "fsjax", frame_id: str = "base_link",
                 cloud_topic: str = "/fsjax/points", scan_topic: str = "/fsjax/scan",
                 qos_depth: int = 10):
        rclpy = _import_rclpy()
        self._rclpy = rclpy
        self._owns_context = not rclpy.ok()
        if self._owns_context:
            rclpy.init()
        self.frame_id = frame_id
        self._node = rclpy.create_node(node_name)
        self._publishers = {
            msgtype: self._node.create_publisher(_rclpy_type(msgtype), topic, qos_depth)
            for msgtype, topic in (("sensor_msgs/msg/PointCloud2", cloud_topic),
                                   ("sensor_msgs/msg/LaserScan", scan_topic))}

    def now_ns(self) -> int:
        """The node's clock (ROS time if use_sim_time), nanoseconds."""
        return self._node.get_clock().now().nanoseconds

    def publish(self, message: RosMessage) -> None:
        """Publish one message on the topic of its type."""
        self._publishers[message.msgtype].publish(
            build_message(message, _rclpy_type, _rclpy_array))

    def publish_cloud(self, points, intensity, valid, stamp_ns: int | None = None) -> None:
        """Publish a PointCloud2 of the valid points; stamp defaults to the node's clock."""
        stamp_ns = self.now_ns() if stamp_ns is None else stamp_ns
        self.publish(cloud_message(points, intensity, valid, stamp_ns, self.frame_id))

    def publish_scan(self, ranges, angle_min: float, angle_max: float, angle_increment: float,
                     stamp_ns: int | None, range_min: float, range_max: float,
                     intensities=None) -> None:
        """Publish a LaserScan; ``stamp_ns=None`` uses the node's clock."""
        stamp_ns = self.now_ns() if stamp_ns is None else stamp_ns
        self.publish(scan_message(ranges, angle_min, angle_max, angle_increment, stamp_ns,
                                  range_min, range_max, intensities, frame_id=self.frame_id))

    def close(self) -> None:
        self._node.destroy_node()
        if self._owns_context:
            self._rclpy.shutdown()

    def __enter__(self) -> Ros2Publisher:
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        self.close()
        return False


# ----------------------------------------------------------------------------- occupancy grid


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
                pose: jax.Array, grid_spec: GridSpec, free_samples: int = 0) -> jax.Array:
    """Add one frame's border points to a log-odds occupancy grid.

    Each cell holding a valid point gains ``weight * logodds_occupied``; with ``free_samples``
    > 0, each cell crossed by a ray from the robot to a point (sampled at ``free_samples``
    evenly spaced positions; use at least ``2 * max_range / resolution_m``) and holding no point
    gains ``weight * logodds_free``. A cell is updated at most once per frame. The result is
    clamped to ``[logodds_min, logodds_max]``. Pure; ``grid_spec`` and ``free_samples`` are
    static under jit (see :data:`update_grid_jit`).

    Args:
      logodds: ``(H, W) float32`` current grid (``empty_grid`` to start).
      points: ``(N, 2) or (N, 3) float32`` base frame, metres (ground points; z ignored).
      valid: ``(N,) bool``.
      weight: ``() float32`` >= 0, the frame's weight (e.g. :func:`blur_weight`).
      pose: ``(3,) float32`` robot (x, y, yaw) in the world frame from odometry.
      grid_spec: the grid.
      free_samples: samples per ray for free space (static); 0 = occupied only.
    Returns:
      ``(H, W) float32`` updated grid.
    """
    points = jnp.asarray(points, jnp.float32)
    valid = jnp.asarray(valid, bool)
    world = base_to_world(points, pose)
    hit = _cell_mask(world, valid, grid_spec)
    update = jnp.where(hit, jnp.float32(grid_spec.logodds_occupied), 0.0)
    if free_samples > 0:
        robot = jnp.asarray(pose, jnp.float32)[:2]
        t = (jnp.arange(free_samples, dtype=jnp.float32) + 0.5) / free_samples
        samples = robot + t[:, None, None] * (world - robot)[None]           # (S, N, 2)
        ray_valid = jnp.broadcast_to(valid, (free_samples,) + valid.shape)
        free = _cell_mask(samples.reshape(-1, 2), ray_valid.reshape(-1), grid_spec) & ~hit
        update = update + jnp.where(free, jnp.float32(grid_spec.logodds_free), 0.0)
    updated = logodds + jnp.asarray(weight, jnp.float32) * update
    return jnp.clip(updated, grid_spec.logodds_min, grid_spec.logodds_max)


update_grid_jit = jax.jit(update_grid, static_argnames=("grid_spec", "free_samples"))


def accumulate_grid(points: jax.Array, valid: jax.Array, weights: jax.Array, poses: jax.Array,
                    grid_spec: GridSpec, free_samples: int = 0,
                    logodds: jax.Array | None = None) -> jax.Array:
    """Fold a sequence of frames into one grid with :func:`update_grid` (``lax.scan``).

    Args:
      points: ``(T, N, 2|3) float32``; valid: ``(T, N) bool``; weights: ``(T,) float32``;
      poses: ``(T, 3) float32`` (x, y, yaw) per frame.
      grid_spec, free_samples: as in :func:`update_grid` (static).
      logodds: ``(H, W) float32`` starting grid, or None (empty).
    Returns:
      ``(H, W) float32``.
    """
    start = empty_grid(grid_spec) if logodds is None else logodds

    def step(grid, frame):
        return update_grid(grid, *frame, grid_spec, free_samples), None

    grid, _ = jax.lax.scan(step, start, (points, valid, weights, poses))
    return grid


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


def grid_to_png(logodds, path, grid_spec: GridSpec | None = None, poses=None) -> None:
    """Write :func:`grid_to_image` to a PNG file."""
    import cv2

    path = Path(path)
    if path.suffix.lower() != ".png":
        raise FsjaxError(f"{path}: occupancy grid picture must be a .png file")
    if not path.parent.is_dir():
        raise FsjaxError(f"{path}: folder {path.parent} does not exist")
    if not cv2.imwrite(str(path), grid_to_image(logodds, grid_spec, poses)):
        raise FsjaxError(f"{path}: cannot write PNG file")
