"""The live rclpy node behind ``fsjax ros2``: camera frames in, costmap inputs out.

Threads: the rclpy executor (main thread) runs the subscriptions and the stats timer; their
callbacks only store the latest message. One worker thread takes the newest image (frames that
arrived while it was busy are dropped and counted, never queued), decodes it, runs
:class:`~fsjax.ros.processor.FrameProcessor` and publishes. Bad input (see
:mod:`fsjax.ros.decode`) is logged, rate-limited, and the frame skipped.

Imports rclpy: import this module only after :func:`fsjax.ros.require_rclpy`.
"""

from __future__ import annotations

import dataclasses
import math
import re
import signal
import sys
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np
import rclpy
from nav_msgs.msg import Odometry
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, Image

from fsjax import calibration, checkpoint, geometry, runtime
from fsjax.config import CameraConfig
from fsjax.errors import FsjaxError
from fsjax.ros import decode, messages
from fsjax.ros.poses import PoseBuffer
from fsjax.ros.processor import FrameProcessor

# ROS parameters (name, type) that take their defaults from the flags / calibration file.
MOUNTING_PARAMETERS = ("height_m", "pitch_deg", "roll_deg", "yaw_deg", "x_m", "y_m",
                       "max_range_m")
OUTPUTS = {"points": "sensor_msgs/msg/PointCloud2", "scan": "sensor_msgs/msg/LaserScan",
           "freespace": "sensor_msgs/msg/Image", "grid": "nav_msgs/msg/OccupancyGrid",
           "overlay": "sensor_msgs/msg/Image"}
# How long a frame waits for the odometry to pass its stamp (odometry often lags the camera).
ODOM_WAIT_S = 0.1


class Ros2Publisher:
    """Publish :class:`~fsjax.ros.messages.RosMessage`s live: the rclpy twin of
    :class:`~fsjax.ros.messages.BagWriter` (same messages, built with rclpy's classes).

    Args:
      node: the rclpy node.
      topics: output name -> (message type, topic), e.g. ``{"points":
        ("sensor_msgs/msg/PointCloud2", "~/points")}``.
      qos_depth: reliable publishers of this depth (best-effort subscribers such as Nav2's
        obstacle layer match them too).
    """

    def __init__(self, node: Node, topics: dict[str, tuple[str, str]], qos_depth: int = 10):
        qos = QoSProfile(depth=qos_depth, reliability=ReliabilityPolicy.RELIABLE)
        self._publishers = {name: node.create_publisher(messages.rclpy_type(msgtype), topic, qos)
                            for name, (msgtype, topic) in topics.items()}

    def publish(self, name: str, message: messages.RosMessage) -> None:
        self._publishers[name].publish(
            messages.build_message(message, messages.rclpy_type, messages.rclpy_array))


class LatestSlot:
    """A one-item mailbox: :meth:`put` replaces what the worker has not taken yet (a drop)."""

    def __init__(self):
        self._item = None
        self._ready = threading.Condition()
        self.dropped = 0

    def put(self, item) -> None:
        with self._ready:
            if self._item is not None:
                self.dropped += 1
            self._item = item
            self._ready.notify()

    def take(self, timeout: float):
        with self._ready:
            if self._item is None:
                self._ready.wait(timeout)
            item, self._item = self._item, None
            return item


class RateLimitedLog:
    """Log each kind of problem at most once per ``period_s``, counting the ones held back."""

    def __init__(self, logger, period_s: float = 5.0):
        self._logger, self._period = logger, period_s
        self._last: dict[str, tuple[float, int]] = {}

    def warn(self, text: str) -> None:
        kind = re.sub(r"[-\d.]+", "#", text)  # same problem, other numbers: one kind
        now = time.monotonic()
        last, held = self._last.get(kind, (-float("inf"), 0))
        if now - last < self._period:
            self._last[kind] = (last, held + 1)
            return
        suffix = f" ({held} more like this since the last report)" if held else ""
        self._logger.warning(text + suffix)
        self._last[kind] = (now, 0)


class Stats:
    """Frames published, latencies (image stamp -> publish) and pipeline times per report."""

    def __init__(self):
        self.published = self.received = self.rejected = self.unposed = 0
        self._latency, self._pipeline = deque(), deque()
        self._since = time.monotonic()
        self._lock = threading.Lock()

    def record(self, latency_s: float, pipeline_s: float) -> None:
        with self._lock:
            self.published += 1
            self._latency.append(latency_s)
            self._pipeline.append(pipeline_s)

    def report(self, dropped: int) -> str:
        """The line for the period since the last report (and start a new period)."""
        with self._lock:
            latency, pipeline_s = np.asarray(self._latency), np.asarray(self._pipeline)
            self._latency.clear()
            self._pipeline.clear()
        now = time.monotonic()
        fps = len(latency) / max(now - self._since, 1e-9)
        self._since = now
        if len(latency):
            p50, p95 = np.percentile(latency, [50, 95]) * 1e3
            own50, own95 = np.percentile(pipeline_s, [50, 95]) * 1e3
            timing = (f"latency p50 {p50:.1f} ms p95 {p95:.1f} ms (pipeline p50 {own50:.1f} ms "
                      f"p95 {own95:.1f} ms)")
        else:
            timing = "no frames"
        unposed = f", {self.unposed} not fused (no odometry at their stamp)" if self.unposed else ""
        return (f"{fps:.1f} fps, {timing}; totals: {self.received} received, "
                f"{self.published} published, {dropped} dropped, {self.rejected} rejected"
                f"{unposed}")


class FreespaceNode(Node):
    """The fsjax node (see module doc). Built by :func:`run` from the parsed flags."""

    def __init__(self, args, model_config, variables, base_camera: CameraConfig, network=None):
        super().__init__(args.node_name)
        self.problems = RateLimitedLog(self.get_logger())
        self.stats = Stats()
        self.slot = LatestSlot()
        self._stop = threading.Event()
        self._fallback = "the --camera file" if args.camera else "the default camera"
        self.base_camera = self._with_parameters(args, base_camera)
        p = self._parameter
        self.processor = FrameProcessor(
            model_config, variables, args.border, args.points, p("blur_scale"),
            frame_id=self.base_camera.frame_id, overlay=args.overlay, fuse=bool(args.odom),
            grid_resolution_m=p("grid_resolution_m"), grid_size_m=p("grid_size_m"),
            blur_reference=p("blur_reference"), network=network)
        self.info_camera: CameraConfig | None = None
        self.pose, self.odom_frame = None, None
        self.poses = PoseBuffer()
        outputs = {name: (msgtype, f"~/{name}") for name, msgtype in OUTPUTS.items()
                   if name != "overlay" or args.overlay}
        if args.border != "polar":
            outputs.pop("scan")
        self.publisher = Ros2Publisher(self, outputs)
        qos = (QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE) if args.reliable
               else qos_profile_sensor_data)
        if not args.no_camera_info:
            self.create_subscription(CameraInfo, args.camera_info_topic, self._on_info, qos)
            self._wait_for(lambda: self.info_camera is not None, args.camera_info_wait,
                           f"no camera_info on {self.resolve_topic_name(args.camera_info_topic)}"
                           f" after {args.camera_info_wait:g} s")
        if args.odom:
            self.create_subscription(Odometry, args.odom, self._on_odom, qos)
            self._wait_for(lambda: self.pose is not None, args.camera_info_wait,
                           f"no odometry on {self.resolve_topic_name(args.odom)} after "
                           f"{args.camera_info_wait:g} s", fallback="no grid")
            if self.pose is not None:  # the fused grid is centred on the first pose
                self.processor.fused_grid_for(*self.pose[:2])
        camera = self.info_camera or self.base_camera
        tic = time.perf_counter()
        self.processor.prepare(camera)  # warm-up: compile before the first frame arrives
        self.get_logger().info(f"pipeline compiled for {camera.width}x{camera.height} in "
                               f"{time.perf_counter() - tic:.1f} s")
        view = self.processor.compiled.scan_view
        if view is not None:
            self.get_logger().info(
                f"scan: {math.degrees(view.angle_min):.1f} to {math.degrees(view.angle_max):.1f}"
                f" deg, the floor seen from {view.nearest_m:.2f} m; set the costmap's "
                f"raytrace_min_range to at least {view.near_m:.2f} m so that it clears only seen "
                f"floor")
        self.worker = threading.Thread(target=self._work, name="fsjax-worker", daemon=True)
        self.worker.start()
        self.create_subscription(Image, args.image_topic, self._on_image, qos)
        self.create_timer(p("stats_period_s"), self._report)
        self.get_logger().info(f"ready: {self.resolve_topic_name(args.image_topic)} -> "
                               f"{', '.join(self.resolve_topic_name(t) for _, t in outputs.values())}")

    # ------------------------------------------------------------------ parameters

    def _with_parameters(self, args, camera: CameraConfig) -> CameraConfig:
        """Declare the ROS parameters (defaults: flags, else the calibration file / defaults)
        and return the camera with the mounting they set."""
        defaults = {name: float(getattr(camera, name)) for name in MOUNTING_PARAMETERS}
        defaults.update(frame_id=camera.frame_id, blur_scale=float(args.blur_scale),
                        blur_reference=float(args.blur_reference),
                        grid_resolution_m=float(args.grid_resolution_m),
                        grid_size_m=float(args.grid_size_m),
                        stats_period_s=float(args.stats_period))
        for name, value in defaults.items():
            self.declare_parameter(name, value)
        mounting = {name: self._parameter(name) for name in MOUNTING_PARAMETERS}
        if camera.camera_to_base:
            mounting = {"max_range_m": mounting["max_range_m"]}
        camera = dataclasses.replace(camera, frame_id=self._parameter("frame_id"), **mounting)
        geometry.check_ground_visible(camera, where="ROS parameters")
        return camera

    def _parameter(self, name: str):
        return self.get_parameter(name).value

    def _mounting(self) -> dict:
        c = self.base_camera
        names = MOUNTING_PARAMETERS + ("frame_id", "camera_to_base")
        return {name: getattr(c, name) for name in names}

    def _wait_for(self, done, seconds: float, message: str, fallback: str = "") -> None:
        deadline = time.monotonic() + seconds
        while not done() and time.monotonic() < deadline and rclpy.ok():
            rclpy.spin_once(self, timeout_sec=0.05)
        if not done():
            self.get_logger().warning(f"{message}; using {fallback or self._fallback} until "
                                      f"it arrives")

    # ------------------------------------------------------------------ callbacks

    def _on_info(self, msg) -> None:
        try:
            camera = decode.camera_from_info(msg, **self._mounting())
        except FsjaxError as error:
            self.problems.warn(str(error) + "; keeping the previous calibration")
            return
        if camera != self.info_camera:
            self.info_camera = camera

    def _on_odom(self, msg) -> None:
        p = msg.pose.pose
        pose = (float(p.position.x), float(p.position.y), decode.yaw_of(p.orientation))
        stamp = decode.stamp_ns(msg.header)
        if not self.poses.add(stamp, pose):
            self.problems.warn(f"odometry {stamp}: field 'header.stamp' is not newer than the "
                               f"last pose; ignored")
            return
        self.pose = pose
        self.odom_frame = msg.header.frame_id or "odom"

    def _on_image(self, msg) -> None:
        self.stats.received += 1
        self.slot.put(msg)

    def _report(self) -> None:
        self.get_logger().info(self.stats.report(self.slot.dropped))

    # ------------------------------------------------------------------ worker

    def _camera_for(self, width: int, height: int) -> CameraConfig:
        return decode.camera_for_frame(self.info_camera or self.base_camera, width, height)

    def _work(self) -> None:
        while not self._stop.is_set():
            msg = self.slot.take(timeout=0.1)
            if msg is None:
                continue
            try:
                self._handle(msg)
            except FsjaxError as error:
                self.stats.rejected += 1
                self.problems.warn(f"frame {decode.stamp_ns(msg.header)}: {error}; skipped")
            except Exception as error:  # a bug: log it and keep the node alive
                self.stats.rejected += 1
                self.get_logger().error(f"frame {decode.stamp_ns(msg.header)}: "
                                        f"{type(error).__name__}: {error}")

    def _handle(self, msg) -> None:
        stamp = decode.stamp_ns(msg.header)
        frame = decode.image_to_rgb(msg)
        camera = self._camera_for(frame.shape[1], frame.shape[0])
        pose, grid_frame = (0.0, 0.0, 0.0), None
        if self.processor.fuse:
            if self.pose is None:
                raise FsjaxError("no odometry received yet; the fused grid needs a pose")
            self.processor.fused_grid_for(*self.pose[:2])
            pose, grid_frame = self._pose_at(stamp), self.odom_frame
        result = self.processor.process(frame, stamp, camera, msg.header.frame_id or "camera",
                                        pose, grid_frame)
        if result.dropped_points:
            self.problems.warn(f"frame {stamp}: {result.dropped_points} points were NaN, "
                               f"infinite or behind the camera; not published")
        if result.points == 0:
            self.problems.warn(f"frame {stamp}: no border point meets the ground within "
                               f"{camera.max_range_m:g} m (the border is at or above the "
                               f"horizon, or farther); publishing an empty cloud")
        for name, message in result.messages:
            self.publisher.publish(name, message)
        now = self.get_clock().now().nanoseconds
        self.stats.record((now - stamp) * 1e-9, result.pipeline_s)

    def _pose_at(self, stamp: int):
        """The odometry pose at the image's stamp (waiting up to ODOM_WAIT_S for odometry to
        pass it), or None, reported and counted: the frame is then not fused."""
        deadline = time.monotonic() + ODOM_WAIT_S
        while (self.poses.span() or (0, -1))[1] < stamp and time.monotonic() < deadline:
            time.sleep(0.005)
        pose = self.poses.at(stamp)
        if pose is None:
            self.stats.unposed += 1
            first, last = self.poses.span() or (0, 0)
            self.problems.warn(f"frame {stamp}: no odometry around its stamp (poses from "
                               f"{first} to {last}); not fused into the grid")
        return pose

    def stop(self) -> None:
        self._stop.set()
        self.worker.join(timeout=10)


def _base_camera(args) -> CameraConfig:
    """The camera before any camera_info: --camera YAML (with the mounting flags) or the
    default camera for --width x --height."""
    mounting = {name: getattr(args, name) for name in MOUNTING_PARAMETERS + ("frame_id",)
                if getattr(args, name, None) is not None}
    if args.camera:
        return calibration.load_camera_yaml(args.camera, **mounting)
    return CameraConfig.default_for(args.width, args.height, **mounting)


def _interrupt(*_) -> None:
    """SIGTERM (systemd, ros2 launch, docker stop) ends the node like Ctrl-C."""
    raise KeyboardInterrupt


def main(args) -> int:
    """Run the node until Ctrl-C / SIGTERM (see :func:`fsjax.ros.run`)."""
    model_config, variables, meta = checkpoint.load_for_inference(Path(args.checkpoint))
    predictor = runtime.predictor_from_args(args, model_config, variables, meta,
                                            log=lambda line: print(f"fsjax: {line}", file=sys.stderr))
    base_camera = _base_camera(args)
    rclpy.init(args=["fsjax", "--ros-args", *args.ros_args] if args.ros_args else None)
    signal.signal(signal.SIGTERM, _interrupt)
    node = None
    try:
        node = FreespaceNode(args, model_config, variables, base_camera, predictor.apply)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while rclpy.ok():  # a timeout, so that Python's signal handlers run when idle too
            executor.spin_once(timeout_sec=0.25)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.stop()
            node.get_logger().info("stopped; " + node.stats.report(node.slot.dropped))
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
