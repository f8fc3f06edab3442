"""`fsjax ros2` as a real ROS 2 node: a subprocess running the node and an rclpy test node in
this process exchange Image / CameraInfo and PointCloud2 / LaserScan / Image / OccupancyGrid.

Needs the [ros] extra (rclpy and the message wheels): skipped without it, and a failure under
FSJAX_REQUIRE_ASSETS=1 (CI installs it with the dev extra).
"""

import array
import dataclasses
import functools
import math
import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from fsjax import calibration, geometry
from fsjax.cli import main
from fsjax.pointcloud import read_pcd
from fsjax.ros import messages
from helpers import SMALL, write_checkpoint
from test_pipeline import wired_variables

ROOT = Path(__file__).resolve().parents[1]
WIDTH, HEIGHT, POINTS, FRAMES = 160, 120, 32, 24
MODEL = dataclasses.replace(SMALL, size=64)  # hand-wired: the architecture only needs the aux path
# The CameraInfo the test camera sends (and the same calibration as a YAML for `fsjax infer`).
K = [125.0, 0.0, 79.5, 0.0, 125.0, 59.5, 0.0, 0.0, 1.0]
D = [-0.05, 0.01, 0.0, 0.0, 0.0]
ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8")
STATS = re.compile(r"totals: (\d+) received, (\d+) published, (\d+) dropped, (\d+) rejected")


def require_rclpy():
    """Import rclpy, or skip (fail under FSJAX_REQUIRE_ASSETS=1: CI must run these tests)."""
    try:
        import rclpy  # noqa: F401
        from nav_msgs.msg import OccupancyGrid  # noqa: F401
        from sensor_msgs.msg import CameraInfo, Image, LaserScan, PointCloud2  # noqa: F401
    except ImportError as error:
        message = f"needs the [ros] extra (rclpy): {error}"
        if os.environ.get("FSJAX_REQUIRE_ASSETS") == "1":
            pytest.fail(message + " and FSJAX_REQUIRE_ASSETS=1 is set")
        pytest.skip(message)


def scene(k: int) -> np.ndarray:
    """Frame k: a flat grey floor, a textured wall from row 52..96 (moving with k) and a
    textured box on the floor at a column that moves with k. RGB (H, W, 3) uint8."""
    rng = np.random.default_rng(100 + k)
    frame = np.full((HEIGHT, WIDTH, 3), 120, np.uint8)
    wall = 52 + (k * 7) % 45
    frame[:wall] = rng.integers(0, 256, (wall, WIDTH, 3))
    col = 10 + (k * 13) % 120
    frame[wall + 10:wall + 18, col:col + 20] = rng.integers(0, 256, (8, 20, 3))
    return frame


def calibration_yaml(path: Path) -> Path:
    path.write_text(f"image_width: {WIDTH}\nimage_height: {HEIGHT}\n"
                    f"camera_matrix: {{rows: 3, cols: 3, data: {K}}}\n"
                    f"distortion_model: plumb_bob\n"
                    f"distortion_coefficients: {{rows: 1, cols: 5, data: {D}}}\n")
    return path


@pytest.fixture(scope="module")
def checkpoint_dir(tmp_path_factory):
    """A `fsjax train --out` folder with the hand-wired size-64 network (flat = free)."""
    out = tmp_path_factory.mktemp("run")
    variables = wired_variables(MODEL)
    # The texture test on the centre tap alone (x 9, the same threshold as the 3x3 window sum):
    # the zero-padded frame corners are then free too, so a flat frame has no border at all.
    kernel = variables["params"]["aux_conv"]["kernel"]
    kernel[:, :, 2, 0] = 0.0
    kernel[1, 1, 2, 0] = 9.0
    return write_checkpoint(out, MODEL, variables)


class CameraSide:
    """The rclpy side of the test: publishes frames + CameraInfo, collects the node's outputs
    by image stamp."""

    def __init__(self, rclpy, node_name="fsjax"):
        from nav_msgs.msg import OccupancyGrid
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import CameraInfo, Image, LaserScan, PointCloud2

        self.rclpy, self.Image, self.CameraInfo = rclpy, Image, CameraInfo
        self.node = rclpy.create_node("fsjax_test_camera")
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        from sensor_msgs.msg import CompressedImage

        self.CompressedImage = CompressedImage
        self.image_pub = self.node.create_publisher(Image, "/test_camera/image", reliable)
        self.compressed_pub = self.node.create_publisher(
            CompressedImage, "/test_camera/image/compressed", reliable)
        self._parameter_clients = {}
        self.raw_answers = {}  # scene k -> the points the first node answered for it (raw Image)
        self.info_pub = self.node.create_publisher(CameraInfo, "/test_camera/camera_info",
                                                   reliable)
        self.received = {"points": {}, "scan": {}, "freespace": {}, "grid": {}}
        # (output, frame stamp, when the node published it: DDS source time, ns since the epoch)
        self.arrivals = []
        for name, kind in (("points", PointCloud2), ("scan", LaserScan),
                           ("freespace", Image), ("grid", OccupancyGrid)):
            self.node.create_subscription(kind, f"/{node_name}/{name}",
                                          functools.partial(self._got, name), reliable)
        self.info = self.info_message(K)
        self.node.create_timer(0.2, lambda: self.info_pub.publish(self.info))

    def _got(self, name, msg, info):
        # The publish time, not the time this test handles the answer: under load the test's
        # executor runs late, and an answer published mid-flood would look like a late one.
        stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        self.received[name][stamp] = msg
        self.arrivals.append((name, stamp, info["source_timestamp"]))

    def info_message(self, k, width=WIDTH, height=HEIGHT):
        info = self.CameraInfo()
        info.header.frame_id = "camera_optical"
        info.width, info.height = width, height
        info.k = [float(v) for v in k]
        info.d = [float(v) for v in D]
        info.distortion_model = "plumb_bob"
        return info

    def image_message(self, rgb, stamp_ns, encoding="rgb8"):
        pixels = {"rgb8": rgb, "bgr8": rgb[..., ::-1],
                  "rgba8": np.concatenate([rgb, np.full(rgb.shape[:2] + (1,), 255, np.uint8)], -1),
                  "bgra8": np.concatenate([rgb[..., ::-1],
                                           np.full(rgb.shape[:2] + (1,), 255, np.uint8)], -1)
                  }[encoding]
        pixels = np.ascontiguousarray(pixels)
        msg = self.Image()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 10**9)
        msg.header.frame_id = "camera_optical"
        msg.height, msg.width = pixels.shape[:2]
        msg.encoding, msg.is_bigendian = encoding, 0
        msg.step = pixels.shape[1] * pixels.shape[2]
        msg.data = array.array("B", pixels.tobytes())  # bytes would be checked per element
        return msg

    def compressed_message(self, rgb, stamp_ns, fmt="png"):
        """``rgb`` as image_transport's compressed publisher sends it (encoded from BGR)."""
        codec = ".png" if "png" in fmt else ".jpg"
        msg = self.CompressedImage()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 10**9)
        msg.header.frame_id = "camera_optical"
        msg.format = fmt
        msg.data = array.array("B", cv2.imencode(codec, rgb[..., ::-1])[1].tobytes())
        return msg

    def set_parameters(self, process, node_name="fsjax", **values):
        """``ros2 param set`` through the node's SetParameters service: name -> its result."""
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        client = self._parameter_clients.get(node_name)
        if client is None:
            client = self._parameter_clients[node_name] = self.node.create_client(
                SetParameters, f"/{node_name}/set_parameters")
        self.spin_until(client.service_is_ready, 60, "the set_parameters service", process)
        future = client.call_async(SetParameters.Request(parameters=[
            Parameter(name, value=value).to_parameter_msg() for name, value in values.items()]))
        self.spin_until(future.done, 60, "the set_parameters answer", process)
        return dict(zip(values, future.result().results))

    def answer(self, msg, process, what="the answer"):
        """Send ``msg`` (its stamp new) and return the node's messages for it."""
        stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        (self.compressed_pub if isinstance(msg, self.CompressedImage) else self.image_pub
         ).publish(msg)
        self.spin_until(lambda: self.answered(stamp), 120, what, process)
        return {name: by_stamp[stamp] for name, by_stamp in self.received.items()}

    def spin(self, seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.rclpy.spin_once(self.node, timeout_sec=0.01)

    def spin_until(self, done, seconds, what, process=None):
        end = time.monotonic() + seconds
        while not done():
            if process is not None and process.poll() is not None:
                pytest.fail(f"the node exited ({process.returncode}) while waiting for {what}")
            if time.monotonic() > end:
                pytest.fail(f"timed out after {seconds} s waiting for {what}")
            self.rclpy.spin_once(self.node, timeout_sec=0.02)

    def send(self, msg):
        self.image_pub.publish(msg)

    def answered(self, stamp):
        return all(stamp in by_stamp for by_stamp in self.received.values())


class NodeProcess:
    """`fsjax ros2` in a subprocess, its log (stderr) in a file. Without a checkpoint the
    flags are left to the params file in ``ros_args``."""

    def __init__(self, checkpoint_dir, log: Path, *extra, ros_args=(), env=None):
        self.log = log
        flags = [] if checkpoint_dir is None else [
            "--checkpoint", str(checkpoint_dir), "--points", str(POINTS), "--stats-period", "1",
            "--camera-info-wait", "60"]
        command = [sys.executable, "-m", "fsjax.cli", "ros2", *flags, *extra, "--ros-args",
                   *ros_args, "-r", "image:=/test_camera/image",
                   "-r", "camera_info:=/test_camera/camera_info"]
        self.stream = open(log, "w")
        self.env = dict(os.environ if env is None else env)
        self.process = subprocess.Popen(command, stdout=self.stream, stderr=subprocess.STDOUT,
                                        cwd=ROOT, env=self.env)

    def compile_lines(self) -> list[str]:
        return [line for line in self.text().splitlines() if "pipeline compiled for" in line]

    def text(self) -> str:
        return self.log.read_text()

    def totals(self):
        found = STATS.findall(self.text())
        return tuple(map(int, found[-1])) if found else None

    def stop(self) -> int:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self.stream.close()
        return self.process.returncode


@pytest.fixture(scope="module")
def ros(checkpoint_dir, tmp_path_factory):
    """The node (subprocess) and the test camera (this process), on a private ROS domain."""
    require_rclpy()
    import rclpy

    domain = random.randint(1, 200)  # keep concurrent test runs on this machine apart
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    from rclpy.context import Context

    context = Context()
    rclpy.init(context=context, domain_id=domain)
    rclpy_in_context = _ContextRclpy(rclpy, context)
    camera = CameraSide(rclpy_in_context)
    # The node's own compilation cache ($FSJAX_CACHE/jax), new and empty: a second node start
    # then finds its programs there (test_params_file_compressed_input_and_the_compile_cache).
    env = {key: value for key, value in os.environ.items()
           if key != "JAX_COMPILATION_CACHE_DIR"}
    env["FSJAX_CACHE"] = str(tmp_path_factory.mktemp("fsjax-cache"))
    node = NodeProcess(checkpoint_dir, tmp_path_factory.mktemp("node") / "node.log", env=env)
    try:
        camera.spin_until(lambda: camera.image_pub.get_subscription_count() > 0, 600,
                          "the node to subscribe (ready)", node.process)
        yield camera, node
    finally:
        node.stop()
        camera.node.destroy_node()
        rclpy.shutdown(context=context)


class _ContextRclpy:
    """rclpy's create_node / spin_once bound to one context (so the test owns its own)."""

    def __init__(self, rclpy, context):
        self._rclpy, self._context = rclpy, context

    def create_node(self, name):
        return self._rclpy.create_node(name, context=self._context)

    def spin_once(self, node, timeout_sec):
        executor = getattr(self, "_executor", None)
        if executor is None:
            from rclpy.executors import SingleThreadedExecutor

            executor = self._executor = SingleThreadedExecutor(context=self._context)
            executor.add_node(node)
        executor.spin_once(timeout_sec=timeout_sec)


def cloud_points(msg) -> np.ndarray:
    table = np.frombuffer(bytes(msg.data), "<f4").reshape(msg.width, 4)
    return table[:, :3]


def test_node_answers_frames_like_fsjax_infer(ros, tmp_path, capsys):
    camera, node = ros
    frames = [scene(k) for k in range(FRAMES)]
    stamps = []
    for k, frame in enumerate(frames):
        stamp = time.time_ns()  # the camera's clock: the node's latency is measured from it
        stamps.append(stamp)
        camera.send(camera.image_message(frame, stamp, ENCODINGS[k % len(ENCODINGS)]))
        camera.spin_until(lambda: camera.answered(stamp), 120, f"the answer to frame {k}",
                          node.process)

    # the test camera publishes reliable, so the node subscribed reliable (no frame lost to a
    # dropped UDP fragment)
    assert "/test_camera/image: subscribed reliable (1 publisher(s), all reliable)" in node.text()

    # `fsjax infer` on the same frames and calibration.
    folder = tmp_path / "frames"
    folder.mkdir()
    for k, frame in enumerate(frames):
        cv2.imwrite(str(folder / f"f{k:03d}.png"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    out = tmp_path / "infer"
    assert main(["infer", "--checkpoint", str(ros_checkpoint(node)), "--input", str(folder),
                 "--out", str(out), "--camera", str(calibration_yaml(tmp_path / "cam.yaml")),
                 "--points", str(POINTS), "--pcd"]) == 0, capsys.readouterr().err

    # The scan spans at most the calibrated camera's view of the floor: the azimuth of the
    # image's bottom corners on the ground (the frames are undistorted first).
    calibrated = calibration.load_camera_yaml(tmp_path / "cam.yaml")
    corners, _ = geometry.pixels_to_ground(np.array([[-0.5, HEIGHT - 0.5], [WIDTH - 0.5,
                                                                           HEIGHT - 0.5]]),
                                           calibrated, distorted=False)
    edge = float(np.abs(np.arctan2(corners[:, 1], corners[:, 0])).max())
    assert edge < math.radians(45)
    view = messages.scan_view(calibrated, MODEL.size)
    assert f"raytrace_min_range to at least {view.near_m:.2f} m" in node.text()
    total = 0
    for k, stamp in enumerate(stamps):
        cloud = camera.received["points"][stamp]
        assert cloud.header.frame_id == "base_link"
        expected, _ = read_pcd(out / "pcd" / f"f{k:03d}.pcd")
        got = cloud_points(cloud)
        assert got.shape == expected.shape, k
        np.testing.assert_allclose(got, expected, atol=1e-4, err_msg=f"frame {k}")
        assert np.isfinite(got).all() and (got[:, 0] > 0).all()
        total += len(got)

        scan = camera.received["scan"][stamp]
        assert scan.header.frame_id == "base_link" and len(scan.ranges) == POINTS
        assert -edge <= scan.angle_min < scan.angle_max <= edge, "rays outside the view"
        ranges = np.asarray(scan.ranges)
        assert np.isfinite(ranges).any()
        # The camera sees the floor to ~2.6 m, short of the 10 m range: no ray is "clear".
        assert not np.isinf(ranges).any() and scan.range_max == 10.0
        np.testing.assert_allclose(np.sort(ranges[np.isfinite(ranges)]),
                                   np.sort(nearest_per_ray(got, scan)), rtol=1e-5)

        free = camera.received["freespace"][stamp]
        assert free.header.frame_id == "camera_optical" and free.encoding == "mono8"
        assert (free.width, free.height) == (WIDTH, HEIGHT)
        mask = np.frombuffer(bytes(free.data), np.uint8).reshape(HEIGHT, WIDTH)
        assert set(np.unique(mask)) <= {0, 255} and mask[-1].mean() > 128  # floor free

        grid = camera.received["grid"][stamp]
        assert grid.header.frame_id == "base_link"
        cells = np.asarray(grid.data, np.int8).reshape(grid.info.height, grid.info.width)
        assert (cells == -1).any(), "unknown cells"
        assert ((cells >= 0) & (cells < 50)).any(), "free cells"
        assert set(np.unique(cells)) <= {-1, 0, 100}, "Nav2 reads only 100 as lethal"
        occupied = np.argwhere(cells > 50)
        assert len(occupied), "occupied cells"
        res, ox, oy = grid.info.resolution, grid.info.origin.position.x, grid.info.origin.position.y
        point_cells = np.floor((got[:, [1, 0]] - [oy, ox]) / res)  # (row, col) of each point
        gap = np.abs(occupied[:, None, :] - point_cells[None]).max(axis=2).min(axis=1)
        assert gap.max() <= 1, f"frame {k}: an occupied cell {gap.max()} cells from every point"
        camera.raw_answers[k] = got
    assert total >= FRAMES * 4
    # The first compile, for camera_info's camera, found nothing in the new cache.
    first = node.compile_lines()[0]
    assert f"compiled for {WIDTH}x{HEIGHT}" in first and "(from cache: no" in first, first


def ros_checkpoint(node):
    command = node.process.args
    return command[command.index("--checkpoint") + 1]


def nearest_per_ray(points, scan):
    """The nearest point's range in each ray (the LaserScan's rule), for the rays that have one."""
    index = np.round((np.arctan2(points[:, 1], points[:, 0]) - scan.angle_min)
                     / scan.angle_increment).astype(int)
    ranges = np.hypot(points[:, 0], points[:, 1])
    return np.array([ranges[index == i].min() for i in np.unique(index)
                     if 0 <= i < len(scan.ranges)], np.float32)


def test_bad_messages_are_logged_and_the_node_keeps_answering(ros):
    camera, node = ros
    good = scene(0)
    reference = None
    bad_cases = [
        ("encoding", lambda s: _with(camera.image_message(good, s), encoding="yuv422"),
         "encoding 'yuv422' is not supported"),
        ("short data", lambda s: _with(camera.image_message(good, s),
                                       data=array.array("B", bytes(1000))),
         "fewer than step x height"),
        ("frame size", lambda s: camera.image_message(np.full((100, 100, 3), 90, np.uint8), s),
         "another aspect ratio"),
        ("camera_info K zeros", None, "(fx, the focal length) must be positive"),
        # A black frame (lens cap on): flat, so all free; no ray meets a border.
        ("nothing projects", lambda s: camera.image_message(np.zeros((HEIGHT, WIDTH, 3),
                                                                     np.uint8), s),
         "no border point meets the ground"),
    ]
    for name, make, message in bad_cases:
        stamp = time.time_ns()
        if make is None:
            good_info, camera.info = camera.info, camera.info_message([0.0] * 9)
            camera.spin_until(lambda: message in node.text(), 30, f"the log of {name}",
                              node.process)
            camera.info = good_info
        else:
            camera.send(make(stamp))
            camera.spin_until(lambda: message in node.text(), 60, f"the log of {name}",
                              node.process)
        if name == "nothing projects":  # answered, with an empty cloud
            camera.spin_until(lambda: camera.answered(stamp), 60, "the empty answer")
            assert camera.received["points"][stamp].width == 0
        else:
            assert stamp not in camera.received["points"], name
        stamp = time.time_ns()  # then a good frame: still answered, with the good calibration
        camera.send(camera.image_message(good, stamp))
        camera.spin_until(lambda: camera.answered(stamp), 60, f"a good frame after {name}",
                          node.process)
        points = cloud_points(camera.received["points"][stamp])
        reference = points if reference is None else reference
        np.testing.assert_allclose(points, reference, atol=1e-5, err_msg=name)
    assert node.process.poll() is None
    for _, _, message in bad_cases:
        assert node.text().count(message) >= 1
    for by_stamp in camera.received.values():  # nothing NaN, infinite or behind the camera
        for msg in by_stamp.values():
            if hasattr(msg, "point_step"):
                points = cloud_points(msg)
                assert np.isfinite(points).all() and (points[:, 0] > 0).all()


def _with(msg, **fields):
    for key, value in fields.items():
        setattr(msg, key, value)
    return msg


def test_parameters_change_live_and_wrong_values_are_refused_with_the_reason(ros):
    camera, node = ros
    frame = scene(5)
    image = lambda: camera.image_message(frame, time.time_ns())  # noqa: E731
    before = camera.answer(image(), node.process, "the answer before")
    assert len(before["scan"].ranges) == POINTS
    results = camera.set_parameters(node.process, points=16, frame_id="base_footprint")
    assert all(r.successful for r in results.values()), results
    # Recompiled on the worker for 16 points; the next frame has them, in the new frame.
    after = camera.answer(image(), node.process, "the answer with 16 points")
    assert len(after["scan"].ranges) == 16
    assert {after[name].header.frame_id for name in ("points", "scan", "grid")} == \
        {"base_footprint"}
    assert len(cloud_points(after["points"])) > 0
    # Twice as high: the same pixels' rays meet the floor twice as far out (x_m = y_m = 0).
    assert camera.set_parameters(node.process, height_m=1.0)["height_m"].successful
    higher = camera.answer(image(), node.process, "the answer at 1 m")
    np.testing.assert_allclose(cloud_points(higher["points"]), 2 * cloud_points(after["points"]),
                               rtol=1e-4, atol=1e-4)
    wrong = {"points": (0, "parameter 'points': must be at least 1, got 0"),
             "border": ("diagonal", "parameter 'border': must be one of"),
             "pitch_deg": (120.0, "parameter 'pitch_deg': must be in [-90, 90], got 120.0"),
             "free_thresh": (0.6, "parameter 'free_thresh': must be in (0, 0.5): unseen cells"),
             "height_m": ("high", "parameter 'height_m': must be a number, got 'high'"),
             "checkpoint": ("/tmp", "read-only parameter: checkpoint")}
    for name, (value, reason) in wrong.items():
        result = camera.set_parameters(node.process, **{name: value})[name]
        assert not result.successful and reason in result.reason, (name, result.reason)
    # Checked together with the mounting: looking 60 deg up, no pixel sees the floor.
    up = camera.set_parameters(node.process, pitch_deg=-60.0)["pitch_deg"]
    assert not up.successful and "parameter pitch_deg: no ground is visible" in up.reason, \
        up.reason
    assert "rejected: parameter 'points': must be at least 1" in node.text()
    unchanged = camera.answer(image(), node.process, "the answer after the refusals")
    np.testing.assert_allclose(cloud_points(unchanged["points"]),
                               cloud_points(higher["points"]), atol=1e-5)
    assert len(unchanged["scan"].ranges) == 16
    restored = camera.set_parameters(node.process, points=POINTS, frame_id="base_link",
                                     height_m=0.5)
    assert all(r.successful for r in restored.values()), restored
    again = camera.answer(image(), node.process, "the answer with the parameters restored")
    np.testing.assert_allclose(cloud_points(again["points"]), cloud_points(before["points"]),
                               atol=1e-5)
    assert again["points"].header.frame_id == "base_link"
    assert node.process.poll() is None


def test_a_flood_is_dropped_not_queued(ros):
    camera, node = ros
    camera.spin_until(lambda: node.totals() is not None, 30, "a stats line", node.process)
    time.sleep(1.5)  # a stats line with the idle totals
    before = node.totals()
    frames = [scene(k) for k in range(4)]
    camera.arrivals.clear()
    start, stamps = time.time_ns(), []
    for k in range(100):  # 200 Hz
        stamps.append(time.time_ns())
        camera.send(camera.image_message(frames[k % 4], stamps[-1]))
        camera.spin(0.005)
    flood_over = time.time_ns()
    camera.spin_until(lambda: camera.answered(stamps[-1]), 60, "the answer to the last frame",
                      node.process)
    camera.spin(2.5)  # the next stats lines
    after = node.totals()
    answers = [(stamp, published) for name, stamp, published in camera.arrivals
               if name == "points" and stamp >= start]
    got = [stamp for stamp, _ in answers]
    assert got == sorted(set(got)), "published stamps must increase"
    assert len(got) < 100, "a node slower than 200 Hz must drop frames"
    # Latest-first: once the flood is over, at most the frame in flight and the newest one are
    # still answered (a queueing node would still be working through the backlog).
    assert all(published > 0 for _, published in answers), "the middleware gives publish times"
    assert sum(published > flood_over for _, published in answers) <= 2
    received, published, dropped, rejected = (a - b for a, b in zip(after, before))
    assert rejected == 0 and published == len(got)
    assert dropped >= 1 and received == published + dropped
    assert re.search(r"\d+ fps, latency p50 [\d.]+ ms p95 [\d.]+ ms", node.text())


def test_node_stops_cleanly_on_sigterm(ros):
    _, node = ros
    assert node.stop() == 0
    assert "stopped; " in node.text()
    assert "Traceback" not in node.text()


def test_params_file_compressed_input_and_the_compile_cache(ros, checkpoint_dir, tmp_path):
    """A second node (the first has stopped), configured only by a copy of the packaged params
    file: CompressedImage in, its programs from the first node's compilation cache."""
    camera, first = ros
    assert first.process.poll() is not None, "runs after test_node_stops_cleanly_on_sigterm"
    settings = yaml.safe_load((ROOT / "fsjax" / "ros" / "params.yaml").read_text())
    values = settings["/**"]["ros__parameters"]
    values.update(checkpoint=str(checkpoint_dir), points=POINTS, stats_period_s=1.0,
                  camera_info_wait_s=60.0, compressed=True, frame_id="yaml_base")
    params_file = tmp_path / "fsjax.yaml"
    params_file.write_text(yaml.safe_dump(settings))
    node = NodeProcess(None, tmp_path / "node.log", ros_args=["--params-file", str(params_file)],
                       env=first.env)
    try:
        camera.spin_until(lambda: camera.compressed_pub.get_subscription_count() > 0, 600,
                          "the node to subscribe to image/compressed", node.process)
        compiled = node.compile_lines()[0]
        assert f"compiled for {WIDTH}x{HEIGHT}" in compiled and "(from cache: yes" in compiled, \
            compiled
        for k in range(3):  # PNG is lossless: the raw image's answer
            got = camera.answer(camera.compressed_message(scene(k), time.time_ns()),
                                node.process, f"the answer to compressed frame {k}")
            assert got["points"].header.frame_id == "yaml_base"
            np.testing.assert_allclose(cloud_points(got["points"]), camera.raw_answers[k],
                                       atol=1e-4, err_msg=f"frame {k}")
        jpeg = camera.answer(camera.compressed_message(scene(0), time.time_ns(),
                                                       "rgb8; jpeg compressed bgr8"),
                             node.process, "the answer to a jpeg frame")
        assert len(jpeg["scan"].ranges) == POINTS
        for fmt, data, message in (("jpeg", b"\xff\xd8 not a jpeg", "does not decode as jpeg"),
                                   ("16UC1; compressedDepth png", b"\x00" * 8,
                                    "format '16UC1; compressedDepth png' is not supported")):
            bad = camera.CompressedImage(format=fmt, data=array.array("B", data))
            stamp = time.time_ns()
            bad.header.stamp.sec, bad.header.stamp.nanosec = divmod(stamp, 10**9)
            camera.compressed_pub.publish(bad)
            camera.spin_until(lambda: message in node.text(), 60, f"the log of {fmt}",
                              node.process)
            assert stamp not in camera.received["points"]
        after = camera.answer(camera.compressed_message(scene(1), time.time_ns()), node.process,
                              "a good frame after the bad ones")
        np.testing.assert_allclose(cloud_points(after["points"]), camera.raw_answers[1],
                                   atol=1e-4)
        assert "mounting: from the parameters" in node.text()  # no tf2_ros here
    finally:
        assert node.stop() == 0
    assert "Traceback" not in node.text()


def test_a_wrong_value_in_the_params_file_exits_2_naming_the_parameter(checkpoint_dir, tmp_path):
    require_rclpy()
    params_file = tmp_path / "fsjax.yaml"
    params_file.write_text(yaml.safe_dump({"/**": {"ros__parameters": {
        "checkpoint": str(checkpoint_dir), "pitch_deg": 120, "pitch": 20.0}}}))
    node = NodeProcess(None, tmp_path / "node.log", ros_args=["--params-file", str(params_file)])
    node.process.wait(timeout=120)
    assert node.stop() == 2
    lines = node.text().strip().splitlines()
    assert "parameter 'pitch' (from --params-file or -p): not a parameter" in node.text()
    assert lines[-1] == "fsjax: error: parameter 'pitch_deg': must be in [-90, 90], got 120.0"


def test_ros2_without_the_extra_exits_2_with_the_install_line(checkpoint_dir, monkeypatch,
                                                              capsys):
    monkeypatch.setitem(sys.modules, "rclpy", None)  # import rclpy -> ImportError
    code = main(["ros2", "--checkpoint", str(checkpoint_dir)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert err[0].startswith("fsjax: error: ") and 'pip install -e ".[ros]"' in err[0]


def test_rclpy_messages_carry_the_bag_content():
    """build_message with rclpy's own classes gives the rosbags message's content."""
    require_rclpy()
    from rosbags.typesys import Stores, get_typestore

    from fsjax import grid as grid_lib
    from fsjax.ros import messages

    store = get_typestore(Stores.ROS2_HUMBLE)
    rng = np.random.default_rng(3)
    points = rng.uniform(-3, 3, (9, 3)).astype(np.float32)
    spec = grid_lib.GridSpec(resolution_m=0.5, width_cells=3, height_cells=2)
    logodds = np.array([[0.0, 0.85, -0.4], [0.3, 0.0, 0.0]], np.float32)
    cases = [messages.cloud_message(points, 2.0, points[:, 0] > 0, 5_000_000_007, "base_link"),
             messages.scan_message(np.array([1.0, math.inf], np.float32), 0.0, 0.5, 0.5, 3,
                                   0.0, 5.0, 1.5),
             messages.image_message(rng.integers(0, 256, (4, 5, 3), dtype=np.uint8), 9, "cam"),
             messages.grid_message(logodds, spec, 11, "odom")]
    for message in cases:
        live = messages.build_message(message, messages.rclpy_type, messages.rclpy_array)
        stored = messages.build_message(message, store.types.__getitem__)
        for field in ("data", "ranges", "intensities"):
            if hasattr(stored, field):
                np.testing.assert_array_equal(np.asarray(getattr(live, field)),
                                              np.asarray(getattr(stored, field)))
        assert live.header.stamp.nanosec == stored.header.stamp.nanosec
        assert live.header.frame_id == stored.header.frame_id
    grid = messages.build_message(cases[3], messages.rclpy_type, messages.rclpy_array)
    assert list(grid.data) == [-1, 100, 0, 100, -1, -1]
