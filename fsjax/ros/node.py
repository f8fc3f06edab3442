"""The live rclpy node behind ``fsjax ros2``: camera frames in, costmap inputs out.

Threads: the rclpy executor (main thread) runs the subscriptions and the stats timer; their
callbacks only store the latest message. One worker thread takes the newest image (frames that
arrived while it was busy are dropped and counted, never queued), decodes it, runs
:class:`~fsjax.ros.processor.FrameProcessor` and publishes. Bad input (see
:mod:`fsjax.ros.decode`) is logged, rate-limited, and the frame skipped.

Parameters (:mod:`fsjax.ros.params`): ``ros2 param set`` is checked in the executor's callback
(a wrong value is refused with its reason) and applied by the worker before its next frame,
recompiling there when the compiled programs depend on it; frames arriving meanwhile are
dropped as usual. While idle the worker compiles ahead for a new camera_info or mounting.

Imports rclpy: import this module only after :func:`fsjax.ros.require_rclpy`.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
import signal
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np
import rclpy
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from fsjax import calibration, checkpoint, compile_cache, geometry, runtime
from fsjax.config import CameraConfig
from fsjax.errors import FsjaxError
from fsjax.ros import decode, messages, params, tf
from fsjax.ros.poses import PoseBuffer
from fsjax.ros.processor import FrameProcessor

OUTPUTS = {"points": "sensor_msgs/msg/PointCloud2", "scan": "sensor_msgs/msg/LaserScan",
           "freespace": "sensor_msgs/msg/Image", "grid": "nav_msgs/msg/OccupancyGrid",
           "overlay": "sensor_msgs/msg/Image"}
# How long a frame waits for the odometry to pass its stamp (odometry often lags the camera).
ODOM_WAIT_S = 0.1


def _subscription_qos(reliable: bool) -> QoSProfile:
    """Reliable (depth 10) or the sensor-data, best-effort profile."""
    return (QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE) if reliable
            else qos_profile_sensor_data)


class Ros2Publisher:
    """Publish :class:`~fsjax.ros.messages.RosMessage`s live: the rclpy twin of
    :class:`~fsjax.ros.messages.BagWriter` (same messages, built with rclpy's classes).

    Args:
      node: the rclpy node.
      topics: output name -> (message type, topic), e.g. ``{"points":
        ("sensor_msgs/msg/PointCloud2", "~/points")}``; each publisher is made by
        :meth:`ensure` or its first :meth:`publish` (a parameter can turn an output on).
      qos_depth: reliable publishers of this depth (best-effort subscribers such as Nav2's
        obstacle layer match them too).
    """

    def __init__(self, node: Node, topics: dict[str, tuple[str, str]], qos_depth: int = 10):
        self._node, self._topics = node, topics
        self._qos = QoSProfile(depth=qos_depth, reliability=ReliabilityPolicy.RELIABLE)
        self._publishers = {}

    def ensure(self, name: str):
        if name not in self._publishers:
            msgtype, topic = self._topics[name]
            self._publishers[name] = self._node.create_publisher(
                messages.rclpy_type(msgtype), topic, self._qos)
        return self._publishers[name]

    def publish(self, name: str, message: messages.RosMessage) -> None:
        self.ensure(name).publish(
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
    """The fsjax node (see module doc). Built by :func:`main` from the parsed flags."""

    def __init__(self, args, cache_on: bool = False):
        super().__init__(args.node_name)
        self.problems = RateLimitedLog(self.get_logger())
        self.stats = Stats()
        self.slot = LatestSlot()
        self._stop = threading.Event()
        self._cache_on = cache_on
        self._lock = threading.Lock()
        self._pending = None          # accepted settings the worker has not applied yet
        self.settings = self._declare_parameters(args)  # what the worker runs with
        self._accepted = self.settings                  # the newest accepted settings
        s = self.settings
        self._fallback = "the --camera file" if s["camera"] else "the default camera"
        if not s["checkpoint"]:
            raise FsjaxError("parameter 'checkpoint' (--checkpoint) is empty: give a "
                             "`fsjax train --out` folder or a shipped model's name (indoor)")
        model_config, variables, meta = checkpoint.load_for_inference(Path(s["checkpoint"]))
        predictor = runtime.predictor_from_args(
            runtime_arguments(s), model_config, variables, meta, log=self.get_logger().info)
        geometry.check_ground_visible(self._mounted(self.base_camera, s), where="parameters")
        self.processor = FrameProcessor(model_config, variables, fuse=bool(s["odom"]),
                                        network=predictor.apply, **processor_options(s))
        self.info_camera: CameraConfig | None = None
        self.pose, self.odom_frame = None, None
        self.poses = PoseBuffer()
        self._frame_size = None
        self._tf_buffer, self._tf_frames = self._start_tf(s)
        self.publisher = Ros2Publisher(self, {name: (msgtype, f"~/{name}")
                                              for name, msgtype in OUTPUTS.items()})
        outputs = [name for name in OUTPUTS if self._publishes(name, s)]
        for name in outputs:
            self.publisher.ensure(name)
        qos = _subscription_qos(s["reliable"])
        if not s["no_camera_info"]:
            self.create_subscription(CameraInfo, s["camera_info_topic"], self._on_info, qos)
            self._wait_for(lambda: self.info_camera is not None, s["camera_info_wait_s"],
                           f"no camera_info on {self.resolve_topic_name(s['camera_info_topic'])}"
                           f" after {s['camera_info_wait_s']:g} s")
        if s["odom"]:
            self.create_subscription(Odometry, s["odom"], self._on_odom, qos)
            self._wait_for(lambda: self.pose is not None, s["camera_info_wait_s"],
                           f"no odometry on {self.resolve_topic_name(s['odom'])} after "
                           f"{s['camera_info_wait_s']:g} s", fallback="no grid")
            if self.pose is not None:  # the fused grid is centred on the first pose
                self.processor.fused_grid_for(*self.pose[:2])
        self._prepare(self._target_camera())  # compile before the first frame arrives
        self.worker = threading.Thread(target=self._work, name="fsjax-worker", daemon=True)
        self.worker.start()
        image_topic = self.resolve_topic_name(s["image_topic"])
        if s["compressed"]:  # image_transport's name for it: the raw topic + /compressed
            image_topic += "/compressed"
        publishers = self.get_publishers_info_by_topic(image_topic)
        reliable = params.image_reliable(s["reliable"], [
            p.qos_profile.reliability == ReliabilityPolicy.RELIABLE for p in publishers])
        self.create_subscription(CompressedImage if s["compressed"] else Image, image_topic,
                                 self._on_image, _subscription_qos(reliable))
        found = "all reliable" if reliable else "not all reliable" if publishers else "none yet"
        why = "parameter reliable" if s["reliable"] else f"{len(publishers)} publisher(s), {found}"
        self.get_logger().info(f"{image_topic}: subscribed "
                               f"{'reliable' if reliable else 'best effort'} ({why})")
        self._timer = self.create_timer(s["stats_period_s"], self._report)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.get_logger().info(f"ready: {image_topic} -> " + ", ".join(
            self.resolve_topic_name(f"~/{name}") for name in outputs))

    # ------------------------------------------------------------------ parameters

    def _declare_parameters(self, args) -> dict:
        """Declare every parameter of :data:`fsjax.ros.params.TABLE` and return their values,
        checked: a flag given on the command line, else ROS's (-p, --params-file), else the
        ``--camera`` file's mounting, else the table's default. Sets ``self.base_camera``."""
        flags = params.flag_values(args)
        values = {}
        for name in sorted(set(getattr(self, "_parameter_overrides", {})) - set(params.BY_NAME)):
            if name != "use_sim_time" and not name.startswith("qos_overrides."):
                self.get_logger().warning(f"parameter '{name}' (from --params-file or -p): not "
                                          f"a parameter of fsjax ros2; ignored")

        def declare(p: params.Parameter, default) -> None:
            given = p.name in flags
            descriptor = ParameterDescriptor(
                description=p.help + ("" if p.live else " (read at start)"),
                read_only=not p.live, dynamic_typing=True)
            value = self.declare_parameter(p.name, flags[p.name] if given else default,
                                           descriptor, ignore_override=given).value
            values[p.name] = params.convert(p, value)

        for p in params.TABLE:
            if not p.from_camera:
                declare(p, p.default)
        camera = _base_camera(values, flags)
        for p in params.TABLE:
            if p.from_camera:
                declare(p, getattr(camera, p.name))
        params.check_together(values)
        self.base_camera = camera
        return values

    def _on_set_parameters(self, changed) -> SetParametersResult:
        """``ros2 param set``: check the change alone and with the rest; the worker applies it
        before its next frame (recompiling there when it must)."""
        changes = {p.name: p.value for p in changed}
        try:
            new = params.update(self._accepted, changes)
            moved = sorted(set(changes) & set(params.MOUNTING))
            if moved:
                geometry.check_ground_visible(self._mounted(self.base_camera, new),
                                              where=f"parameter {', '.join(moved)}")
        except FsjaxError as error:
            self.get_logger().warning(f"rejected: {error}")
            return SetParametersResult(successful=False, reason=str(error))
        if new["stats_period_s"] != self._accepted["stats_period_s"]:
            self._timer.cancel()
            self.destroy_timer(self._timer)
            self._timer = self.create_timer(new["stats_period_s"], self._report)
        self._accepted = new
        with self._lock:
            self._pending = new
        self.get_logger().info("parameters set: " + ", ".join(
            f"{name}={new[name]!r}" for name in changes))
        return SetParametersResult(successful=True)

    def _apply_pending(self) -> None:
        with self._lock:
            new, self._pending = self._pending, None
        if new is not None:
            self.settings = new
            self.processor.reconfigure(**processor_options(new))

    def _mounted(self, camera: CameraConfig, settings: dict) -> CameraConfig:
        """``camera`` with the mounting parameters (only max_range_m with a full
        camera_to_base transform, which replaces the rest)."""
        names = ("max_range_m",) if camera.camera_to_base else params.MOUNTING
        mounting = {name: settings[name] for name in names}
        if all(getattr(camera, name) == value for name, value in mounting.items()):
            return camera
        return dataclasses.replace(camera, **mounting)

    def _info_fields(self) -> dict:
        c = self.base_camera
        return {name: getattr(c, name) for name in params.MOUNTING + ("frame_id",
                                                                      "camera_to_base")}

    def _wait_for(self, done, seconds: float, message: str, fallback: str = "") -> None:
        deadline = time.monotonic() + seconds
        while not done() and time.monotonic() < deadline and rclpy.ok():
            rclpy.spin_once(self, timeout_sec=0.05)
        if not done():
            self.get_logger().warning(f"{message}; using {fallback or self._fallback} until "
                                      f"it arrives")

    def _publishes(self, name: str, settings: dict) -> bool:
        if name == "scan":
            return settings["border"] == "polar"
        return name != "overlay" or settings["overlay"]

    # ------------------------------------------------------------------ TF

    def _start_tf(self, settings: dict):
        """A tf2 buffer and listener where tf2_ros imports, else None (one log line either
        way); and the set of camera frames already looked up."""
        if settings["no_camera_info"]:
            self.get_logger().info("mounting: from the parameters (TF needs camera_info's "
                                   "frame_id)")
            return None, set()
        if not tf.tf2_available():
            self.get_logger().info("mounting: from the parameters height_m, pitch_deg, roll_deg, "
                                   "yaw_deg, x_m, y_m (tf2_ros is not importable: no sourced "
                                   "ROS 2 install)")
            return None, set()
        import tf2_ros

        buffer = tf2_ros.Buffer()
        self._tf_listener = tf2_ros.TransformListener(buffer, self)
        self.get_logger().info(f"mounting: from TF, {settings['frame_id']} <- camera_info's "
                               f"frame_id, once it is known (the parameters until then)")
        return buffer, set()

    def _mounting_from_tf(self, camera_frame: str) -> None:
        """Look up ``frame_id <- camera_frame`` once and set the mounting parameters from it
        (through the same checks as ros2 param set)."""
        if self._tf_buffer is None or not camera_frame or camera_frame in self._tf_frames:
            return
        base = self._accepted["frame_id"]
        try:
            mounting = tf.lookup_mounting(self._tf_buffer, base, camera_frame)
        except Exception as error:  # tf2's lookup errors: not yet available, or no such frame
            self.problems.warn(f"mounting: no TF {base} <- {camera_frame} yet "
                               f"({type(error).__name__}); using the parameters")
            return
        self._tf_frames.add(camera_frame)
        result = self.set_parameters([Parameter(name, value=float(value))
                                      for name, value in mounting.items()])
        problems = [r.reason for r in result if not r.successful]
        text = ", ".join(f"{name}={value:.3f}" for name, value in mounting.items())
        if problems:
            self.get_logger().warning(f"mounting: TF {base} <- {camera_frame} gives {text}, "
                                      f"not used: {problems[0]}")
        else:
            self.get_logger().info(f"mounting: from TF {base} <- {camera_frame}: {text}")

    # ------------------------------------------------------------------ callbacks

    def _on_info(self, msg) -> None:
        try:
            camera = decode.camera_from_info(msg, **self._info_fields())
        except FsjaxError as error:
            self.problems.warn(str(error) + "; keeping the previous calibration")
            return
        self._mounting_from_tf(msg.header.frame_id)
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
        camera = self._mounted(self.info_camera or self.base_camera, self.settings)
        return decode.camera_for_frame(camera, width, height)

    def _target_camera(self) -> CameraConfig:
        """The camera the next frame will most likely need: camera_info's (else the fallback)
        at the size of the last frame (else its own)."""
        camera = self._mounted(self.info_camera or self.base_camera, self.settings)
        return camera if self._frame_size is None else \
            decode.camera_for_frame(camera, *self._frame_size)

    def _prepare(self, camera: CameraConfig) -> None:
        """Compile for ``camera`` unless done, with one log line: how long, from the cache?"""
        if self.processor.is_prepared(camera):
            return
        before, tic = compile_cache.counts(), time.perf_counter()
        self.processor.prepare(camera)
        self.get_logger().info(
            f"pipeline compiled for {camera.width}x{camera.height} in "
            f"{time.perf_counter() - tic:.1f} s "
            f"({compile_cache.describe(before, compile_cache.counts(), self._cache_on)})")
        view = self.processor.compiled.scan_view
        if view is not None:
            self.get_logger().info(
                f"scan: {math.degrees(view.angle_min):.1f} to {math.degrees(view.angle_max):.1f}"
                f" deg, the floor seen from {view.nearest_m:.2f} m; set the costmap's "
                f"raytrace_min_range to at least {view.near_m:.2f} m so that it clears only seen "
                f"floor")

    def _prepare_ahead(self) -> None:
        """Idle: compile for a new camera_info (or mounting, or parameters) now, not when the
        next frame comes."""
        if self.processor.fuse:
            if self.pose is None:
                return
            self.processor.fused_grid_for(*self.pose[:2])
        try:
            camera = self._target_camera()
        except FsjaxError:  # frames of another aspect ratio: reported when a frame comes
            return
        self._prepare(camera)

    def _work(self) -> None:
        while not self._stop.is_set():
            msg = self.slot.take(timeout=0.1)
            self._apply_pending()  # after the wait: a frame sent after a set sees it
            try:
                if msg is None:
                    self._prepare_ahead()
                else:
                    self._handle(msg)
            except FsjaxError as error:
                if msg is None:
                    self.problems.warn(f"compiling ahead: {error}")
                    continue
                self.stats.rejected += 1
                self.problems.warn(f"frame {decode.stamp_ns(msg.header)}: {error}; skipped")
            except Exception as error:  # a bug: log it and keep the node alive
                self.stats.rejected += 1
                where = "compiling ahead" if msg is None else \
                    f"frame {decode.stamp_ns(msg.header)}"
                self.get_logger().error(f"{where}: {type(error).__name__}: {error}")

    def _handle(self, msg) -> None:
        stamp = decode.stamp_ns(msg.header)
        frame = (decode.compressed_to_rgb(msg) if self.settings["compressed"]
                 else decode.image_to_rgb(msg))
        camera = self._camera_for(frame.shape[1], frame.shape[0])
        self._frame_size = (frame.shape[1], frame.shape[0])
        pose, grid_frame = (0.0, 0.0, 0.0), None
        if self.processor.fuse:
            if self.pose is None:
                raise FsjaxError("no odometry received yet; the fused grid needs a pose")
            self.processor.fused_grid_for(*self.pose[:2])
            pose, grid_frame = self._pose_at(stamp), self.odom_frame
        self._prepare(camera)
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


# FrameProcessor option <- parameter (the processor's own names).
PROCESSOR_OPTIONS = {"method": "border", "n_points": "points", "blur_scale": "blur_scale",
                     "frame_id": "frame_id", "overlay": "overlay",
                     "grid_resolution_m": "grid_resolution_m", "grid_size_m": "grid_size_m",
                     "blur_reference": "blur_reference"}


def processor_options(settings: dict) -> dict:
    options = {option: settings[name] for option, name in PROCESSOR_OPTIONS.items()}
    options["thresholds"] = (settings["free_thresh"], settings["occupied_thresh"])
    return options


def runtime_arguments(settings: dict) -> argparse.Namespace:
    """The parameters as :func:`fsjax.runtime.predictor_from_args` reads flags (empty: unset)."""
    return argparse.Namespace(**{name: settings[name] or None for name in (
        "checkpoint", "runtime", "precision", "calibration", "export_cache", "runtime_threads")})


def _base_camera(values: dict, flags: dict) -> CameraConfig:
    """The camera before any camera_info: the --camera YAML (with the mounting flags given) or
    the default camera for image_width x image_height."""
    mounting = {name: flags[name] for name in params.MOUNTING + ("frame_id",) if name in flags}
    if values["camera"]:
        return calibration.load_camera_yaml(values["camera"], **mounting)
    return CameraConfig.default_for(values["image_width"], values["image_height"], **mounting)


def _interrupt(*_) -> None:
    """SIGTERM (systemd, ros2 launch, docker stop) ends the node like Ctrl-C."""
    raise KeyboardInterrupt


def main(args) -> int:
    """Run the node until Ctrl-C / SIGTERM (see :func:`fsjax.ros.run`)."""
    cache = compile_cache.enable()  # before anything compiles: JAX decides once per process
    rclpy.init(args=["fsjax", "--ros-args", *args.ros_args] if args.ros_args else None)
    signal.signal(signal.SIGTERM, _interrupt)
    node = None
    try:
        node = FreespaceNode(args, cache_on=cache is not None)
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
