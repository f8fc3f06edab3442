"""fsjax.ros.messages: LaserScan binning, message building (rosbags and rclpy style), rosbag2
bags that rosbags' Reader and AnyReader open; fsjax.ros.decode: Image / CompressedImage /
CameraInfo decoding; fsjax.ros.params: the parameter table, its checks, the params YAML and the
launch file; fsjax.ros.tf: the mounting from a transform."""

import array
import ast
import dataclasses
import math
import tomllib
from pathlib import Path
from types import SimpleNamespace

import cv2
import jax
import numpy as np
import pytest
import yaml
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from fsjax import geometry, grid as grid_lib
from fsjax.config import CameraConfig
from fsjax.errors import FsjaxError
from fsjax.cli import build_parser
from fsjax.ros import decode, params, tf
from fsjax.ros import messages as m

RNG = np.random.default_rng(0)
POINTS = RNG.uniform(-5, 5, (7, 3)).astype(np.float32)
VALID = np.array([True, False, True, True, False, True, True])
TYPESTORE = get_typestore(Stores.ROS2_HUMBLE)


# ----------------------------------------------------------------------------- LaserScan


def test_points_to_scan_hand_made():
    # 5 rays at -90, -45, 0, 45, 90 degrees.
    points = np.array([[2.0, 0.0, 0.0],    # 0 deg, r 2
                       [1.0, 0.05, 0.0],   # ~3 deg -> ray 2, nearer: wins
                       [3.0, 3.0, 0.0],    # 45 deg, r 4.24
                       [0.0, -1.5, 0.0],   # -90 deg, r 1.5
                       [0.5, 0.0, 0.0],    # 0 deg but invalid
                       [-1.0, 0.0, 0.0]],  # 180 deg: outside the scan
                      np.float32)
    valid = np.array([True, True, True, True, False, True])
    ranges = np.asarray(m.points_to_scan(points, valid, -math.pi / 2, math.pi / 2, 5))
    assert ranges.shape == (5,) and ranges.dtype == np.float32
    np.testing.assert_allclose(ranges[[0, 2, 3]], [1.5, math.hypot(1.0, 0.05), math.hypot(3, 3)],
                               rtol=1e-6)
    assert np.isnan(ranges[1]) and np.isnan(ranges[4])  # no point: no measurement, not +inf


def test_points_to_scan_jit_vmap_match_plain():
    points = RNG.uniform(-4, 4, (3, 40, 3)).astype(np.float32)
    valid = RNG.uniform(size=(3, 40)) > 0.3
    plain = np.stack([m.points_to_scan(p, v, -1.0, 1.2, 16) for p, v in zip(points, valid)])
    scan = jax.jit(m.points_to_scan, static_argnums=(2, 3, 4))
    batched = jax.vmap(lambda p, v: scan(p, v, -1.0, 1.2, 16))(points, valid)
    np.testing.assert_array_equal(np.asarray(batched), plain)


def view_of(camera, size, angles, distance):
    """``(n, M) bool``: the ground at ``distance`` (M,) along each ray ``angles`` (n,) from the
    base origin falls on the model frame (geometry's forward projection, pinhole: the frames
    are undistorted)."""
    pinhole = dataclasses.replace(camera, distortion_model="none", distortion=())
    ground = np.stack(np.broadcast_arrays(distance[None, :] * np.cos(angles)[:, None],
                                          distance[None, :] * np.sin(angles)[:, None],
                                          0.0 * distance[None, :]), axis=-1)
    uv, ok = geometry.ground_to_pixels(ground.astype(np.float32), pinhole)
    model = np.asarray(geometry.image_to_model(uv, size, (camera.height, camera.width)))
    return np.asarray(ok) & np.all((model >= -0.5) & (model < size - 0.5), axis=-1), model


def scan_angles(angle_min, angle_max, n):
    return angle_min + np.arange(n) * m.scan_increment(angle_min, angle_max, n)


def test_camera_scan_spans_the_view_and_claims_inf_only_where_seen_free_to_range():
    size, n = 32, 24
    camera = CameraConfig.default_for(64, 48, max_range_m=1.5)  # sees the floor to ~2.6 m
    view = m.scan_view(camera, size)
    angles = scan_angles(view.angle_min, view.angle_max, n)
    # Every ray lies in the view: the ground at near_m along it is on the model frame.
    seen_at_near, _ = view_of(camera, size, angles, np.array([view.near_m * 1.001]))
    assert seen_at_near.all(), f"rays outside the view: {np.degrees(angles[~seen_at_near[:, 0]])}"
    assert view.nearest_m < view.near_m < camera.max_range_m

    # Free everywhere but the right third of the model frame (an obstacle region).
    free = np.ones((size, size), bool)
    free[:, 2 * size // 3:] = False
    samples = m.ray_samples(camera, view, n, size)
    nothing = (np.zeros((1, 3), np.float32), np.zeros(1, bool))
    ranges = np.asarray(m.scan_ranges(*nothing, free, samples, view.angle_min, view.angle_max,
                                      n))
    # Independently: +inf is right only where the ground from near_m out to the max range is
    # all on the frame and all free.
    distance = np.linspace(view.near_m, camera.max_range_m, 400)
    seen, model = view_of(camera, size, angles, distance)
    pixel = np.clip(np.floor(model + 0.5).astype(int), 0, size - 1)
    seen_free = seen & free[pixel[..., 1], pixel[..., 0]]
    clear = seen_free.all(axis=1)
    assert np.isinf(ranges[clear]).all() and np.isnan(ranges[~clear]).all()
    assert not (np.isinf(ranges) & ~seen.all(axis=1)).any(), "an out-of-view ray is +inf"
    assert clear.sum() >= n // 4  # the free left part, seen out to 1.5 m
    left = seen[-1]  # the leftmost ray: all it sees is free, but it leaves the view early
    assert left.any() and not left.all() and seen_free[-1][left].all()
    assert np.isnan(ranges[-1])
    # An obstacle point in a ray is its range.
    point = np.array([[np.cos(angles[5]), np.sin(angles[5]), 0.0]], np.float32)
    with_hit = m.scan_ranges(point, np.ones(1, bool), free, samples, view.angle_min,
                             view.angle_max, n)
    assert float(with_hit[5]) == pytest.approx(1.0)

    # All free, but the camera sees the floor only to ~2.6 m: a 10 m scan has no +inf.
    far = dataclasses.replace(camera, max_range_m=10.0)
    far_view, scan = m.make_camera_scan(far, size, n)
    far_ranges = np.asarray(jax.jit(scan)(*nothing, np.ones((size, size), bool)))
    assert np.isnan(far_ranges).all()
    assert far_view.angle_min == pytest.approx(view.angle_min)


# ----------------------------------------------------------------------------- rosbag2


def read_bag(path):
    """[(topic, msgtype, bag timestamp, message)] in file order."""
    with Reader(path) as reader:
        return [(c.topic, c.msgtype, t, TYPESTORE.deserialize_cdr(raw, c.msgtype))
                for c, t, raw in reader.messages()]


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_bag_round_trip(tmp_path, storage):
    path = tmp_path / "bag"
    stamps = [1_700_000_000_123_456_789, 1_700_000_000_223_456_789]
    angle_min, angle_max, n = -1.0, 1.0, 11
    increment = m.scan_increment(angle_min, angle_max, n)
    scans = []
    with m.BagWriter(path, frame_id="camera_base", storage=storage) as bag:
        for k, stamp in enumerate(stamps):
            bag.write_cloud(POINTS + k, 10.0 + k, VALID, stamp)
            ranges = np.asarray(m.points_to_scan(POINTS + k, VALID, angle_min, angle_max, n))
            scans.append(ranges)
            bag.write_scan(ranges, angle_min, angle_max, increment, stamp, 0.1, 8.0, 10.0 + k)

    messages = read_bag(path)
    clouds = [m for m in messages if m[1] == "sensor_msgs/msg/PointCloud2"]
    lasers = [m for m in messages if m[1] == "sensor_msgs/msg/LaserScan"]
    assert len(clouds) == 2 and len(lasers) == 2 and len(messages) == 4
    assert {m[0] for m in clouds} == {"/fsjax/points"}
    assert {m[0] for m in lasers} == {"/fsjax/scan"}

    n_valid = int(VALID.sum())
    for k, (_, _, timestamp, msg) in enumerate(sorted(clouds, key=lambda m: m[2])):
        assert timestamp == stamps[k]
        assert msg.header.frame_id == "camera_base"
        assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == stamps[k]
        assert msg.header.stamp.nanosec < 10**9
        assert (msg.height, msg.width) == (1, n_valid)
        assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
            ("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("intensity", 12, 7, 1)]
        assert msg.point_step == 16 and msg.row_step == 16 * n_valid
        assert msg.is_dense and not msg.is_bigendian
        table = np.frombuffer(msg.data.tobytes(), "<f4").reshape(n_valid, 4)
        np.testing.assert_array_equal(table[:, :3], (POINTS + k)[VALID])
        np.testing.assert_array_equal(table[:, 3], np.full(n_valid, 10.0 + k, np.float32))

    for k, (_, _, timestamp, msg) in enumerate(sorted(lasers, key=lambda m: m[2])):
        assert timestamp == stamps[k]
        assert msg.header.frame_id == "camera_base"
        assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == stamps[k]
        assert msg.angle_min == pytest.approx(angle_min) and msg.angle_max == pytest.approx(
            angle_max)
        assert msg.angle_increment == pytest.approx(increment)
        assert (msg.range_min, msg.range_max) == pytest.approx((0.1, 8.0))
        np.testing.assert_array_equal(msg.ranges, scans[k])
        np.testing.assert_array_equal(msg.intensities, np.full(n, 10.0 + k, np.float32))


def test_bag_errors(tmp_path):
    existing = tmp_path / "exists"
    existing.mkdir()
    with pytest.raises(FsjaxError, match="exists"):
        m.BagWriter(existing)
    with pytest.raises(FsjaxError, match="storage"):
        m.BagWriter(tmp_path / "new", storage="rosbag1")
    bag = m.BagWriter(tmp_path / "closed")
    with pytest.raises(FsjaxError, match="not open"):
        bag.write_cloud(POINTS, 1.0, None, 0)
    with m.BagWriter(tmp_path / "stamp") as bag:
        with pytest.raises(FsjaxError, match="stamp_ns"):
            bag.write_cloud(POINTS, 1.0, None, 1.5)
        with pytest.raises(FsjaxError, match="stamp_ns"):
            bag.write_cloud(POINTS, 1.0, None, -1)


def test_rclpy_style_build_matches_rosbags_build():
    # The live publisher builds its messages with build_message(_, rclpy classes, array.array);
    # check that path on stand-in classes against the rosbags message.
    class Stub:
        def __init__(self, **fields):
            self.__dict__.update(fields)

    message = m.cloud_message(POINTS, 3.0, VALID, 5_000_000_007, "base_link")
    stub = m.build_message(message, lambda t: type(t, (Stub,), {}), m.rclpy_array)
    reference = m.build_message(message, TYPESTORE.types.__getitem__)
    assert isinstance(stub.data, array.array) and stub.data.typecode == "B"
    assert bytes(stub.data) == reference.data.tobytes()
    assert (stub.header.stamp.sec, stub.header.stamp.nanosec) == (5, 7)
    assert [f.name for f in stub.fields] == [f.name for f in reference.fields]
    assert all(type(getattr(stub, k)) in (int, bool) for k in ("width", "point_step", "is_dense"))

    scan = m.scan_message(np.array([1.0, np.inf], np.float32), 0.0, 0.5, 0.5, 0, 0.1, 5.0)
    stub = m.build_message(scan, lambda t: type(t, (Stub,), {}), m.rclpy_array)
    assert stub.ranges.typecode == "f" and list(stub.ranges) == [1.0, math.inf]
    assert len(stub.intensities) == 0 and type(stub.angle_max) is float


def test_bag_with_grid_and_image_opens_with_any_reader(tmp_path):
    path = tmp_path / "points_bag"
    spec = grid_lib.GridSpec(resolution_m=0.5, width_cells=4, height_cells=3, origin_xy=(1, -2))
    logodds = np.zeros((3, 4), np.float32)
    logodds[0, 1], logodds[2, 3] = 0.85, -0.4
    with m.BagWriter(path) as bag:
        bag.write_cloud(POINTS, 2.0, VALID, 7)
        bag.write_grid(logodds, spec, 7, frame_id="odom")
    with AnyReader([path], default_typestore=TYPESTORE) as reader:
        got = {c.topic: reader.deserialize(raw, c.msgtype)
               for c, _, raw in reader.messages(connections=reader.connections)}
    assert set(got) == {"/fsjax/points", "/fsjax/grid"}
    grid = got["/fsjax/grid"]
    assert grid.header.frame_id == "odom" and grid.header.stamp.nanosec == 7
    assert (grid.info.width, grid.info.height, grid.info.resolution) == (4, 3, 0.5)
    assert (grid.info.origin.position.x, grid.info.origin.position.y) == (1.0, -2.0)
    assert grid.info.origin.orientation.w == 1.0
    data = np.asarray(grid.data).reshape(3, 4)
    assert data[0, 1] == 100 and data[2, 3] == 0 and data[1, 1] == -1
    assert got["/fsjax/points"].width == VALID.sum()


def test_grid_cells_are_what_nav2_reads_as_lethal_free_unknown():
    """Nav2's static layer (trinary) calls only 100 lethal: an occupied cell must be 100, not
    its occupancy percent (51..99 would read as free space)."""
    spec = grid_lib.GridSpec(resolution_m=0.5, width_cells=8, height_cells=1)
    # Unseen; one blurred hit (p 0.56); one hit; clamped hits; one free ray; a weak free ray
    # (p 0.475); seen both ways (p 0.51); clamped free.
    logodds = np.array([[0.0, 0.25, 0.85, 3.5, -0.4, -0.1, 0.05, -2.0]], np.float32)
    data = np.asarray(m.grid_message(logodds, spec, 1, "odom").fields["data"])
    assert data.dtype == np.int8
    assert data.tolist() == [-1, 100, 100, 100, 0, -1, -1, 0]
    assert not ((data > 0) & (data < 100)).any()


def test_image_message_mono_and_rgb():
    mono = m.image_message(np.array([[0, 255], [255, 0]], np.uint8), 3, "cam")
    assert mono.fields["encoding"] == "mono8" and mono.fields["step"] == 2
    rgb = m.image_message(np.zeros((2, 3, 3), np.uint8), 3, "cam")
    assert rgb.fields["encoding"] == "rgb8" and rgb.fields["step"] == 9
    assert rgb.fields["data"].size == 18
    back = decode.image_to_rgb(SimpleNamespace(**{k: v for k, v in rgb.fields.items()
                                                  if k != "header"}))
    assert back.shape == (2, 3, 3)
    with pytest.raises(FsjaxError, match="Image"):
        m.image_message(np.zeros((2, 2, 4), np.uint8), 0, "cam")


# ----------------------------------------------------------------------------- decoding


def image_msg(array_, encoding, step=None, bigendian=False, data=None):
    height, width = array_.shape[:2]
    raw = array_.tobytes() if data is None else data
    return SimpleNamespace(height=height, width=width, encoding=encoding,
                           step=step or len(raw) // max(height, 1), is_bigendian=bigendian,
                           data=raw)


def test_decode_every_encoding():
    rgb = RNG.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    alpha = np.full((5, 7, 1), 9, np.uint8)
    cases = {"rgb8": rgb, "bgr8": rgb[..., ::-1], "rgba8": np.concatenate([rgb, alpha], -1),
             "bgra8": np.concatenate([rgb[..., ::-1], alpha], -1)}
    for encoding, pixels in cases.items():
        np.testing.assert_array_equal(
            decode.image_to_rgb(image_msg(np.ascontiguousarray(pixels), encoding)), rgb)
    grey = rgb[..., 0]
    np.testing.assert_array_equal(decode.image_to_rgb(image_msg(grey, "mono8")),
                                  np.repeat(grey[..., None], 3, 2))
    wide = grey.astype(np.uint16) * 257  # 8-bit values spread over 16 bits: scale back exactly
    for bigendian in (False, True):
        raw = wide.astype(">u2" if bigendian else "<u2")
        np.testing.assert_array_equal(
            decode.image_to_rgb(image_msg(raw, "mono16", bigendian=bigendian))[..., 1], grey)
    padded = np.zeros((5, 24), np.uint8)  # step 24 > 7 * 3: rows padded
    padded[:, :21] = rgb.reshape(5, 21)
    np.testing.assert_array_equal(
        decode.image_to_rgb(image_msg(rgb, "rgb8", step=24, data=padded.tobytes())), rgb)


@pytest.mark.parametrize("change, message", [
    (dict(encoding="yuv422"), "encoding 'yuv422' is not supported"),
    (dict(data=b"\0" * 20), "fewer than step x height"),
    (dict(step=5), "step 5 is less than"),
    (dict(width=0), "must be positive"),
])
def test_decode_bad_images(change, message):
    msg = image_msg(np.zeros((4, 6, 3), np.uint8), "rgb8")
    for key, value in change.items():
        setattr(msg, key, value)
    with pytest.raises(FsjaxError, match=message):
        decode.image_to_rgb(msg)


def info_msg(**change):
    fields = dict(width=64, height=48, k=[50.0, 0, 31.5, 0, 50.0, 23.5, 0, 0, 1],
                  d=[-0.1, 0.01, 0, 0, 0], distortion_model="plumb_bob")
    fields.update(change)
    return SimpleNamespace(**fields)


def test_camera_from_info():
    camera = decode.camera_from_info(info_msg(), height_m=0.4, pitch_deg=25.0)
    assert (camera.width, camera.height, camera.fx, camera.cy) == (64, 48, 50.0, 23.5)
    assert camera.distortion_model == "plumb_bob" and camera.distortion[0] == -0.1
    assert (camera.height_m, camera.pitch_deg) == (0.4, 25.0)
    fisheye = decode.camera_from_info(info_msg(distortion_model="equidistant", d=[0.1, 0, 0, 0]))
    assert fisheye.distortion_model == "equidistant"
    assert decode.camera_from_info(info_msg(d=[], distortion_model="")).distortion_model == "none"
    scaled = decode.camera_for_frame(camera, 128, 96)
    assert (scaled.width, scaled.fx) == (128, 100.0)
    with pytest.raises(FsjaxError, match="another aspect ratio"):
        decode.camera_for_frame(camera, 64, 64)


@pytest.mark.parametrize("change, message", [
    (dict(k=[0.0] * 9), r"\(fx, the focal length\) must be positive"),
    (dict(k=[50.0, 0, 0, 0, 50.0, 0, 0, 0, 1]), "principal point"),
    (dict(k=[50.0, 1, 31.5, 0, 50.0, 23.5, 0, 0, 1]), "no skew"),
    (dict(distortion_model="unknown_model"), "'distortion_model' must be one of"),
    (dict(width=0), "must be positive"),
])
def test_bad_camera_info(change, message):
    with pytest.raises(FsjaxError, match=message):
        decode.camera_from_info(info_msg(**change))


def test_yaw_of_quaternion():
    half = 0.3
    q = SimpleNamespace(x=0.0, y=0.0, z=math.sin(half), w=math.cos(half))
    assert decode.yaw_of(q) == pytest.approx(2 * half)


# ----------------------------------------------------------------------------- processor


def test_processor_fuses_the_grid_over_odometry_poses():
    """Without ROS: FrameProcessor's messages, and a grid fused in the odometry frame."""
    from fsjax.config import CameraConfig
    from fsjax.ros.processor import FrameProcessor
    from test_pipeline import MODEL, sample_frames, wired_variables

    camera = CameraConfig.default_for(64, 48)
    frame = sample_frames()[1]  # textured above row 20: a wall ahead
    fused = FrameProcessor(MODEL, wired_variables(), n_points=16, fuse=True,
                           grid_resolution_m=0.1, grid_size_m=8.0, blur_reference=1e-3)
    fused.fused_grid_for(0.0, 0.0)
    cells = []
    for k, x in enumerate((0.0, 1.0)):
        result = fused.process(frame, 10 + k, camera, "cam", pose=(x, 0.0, 0.0),
                               grid_frame_id="odom")
        names = [name for name, _ in result.messages]
        assert names == ["points", "scan", "freespace", "grid"] and result.points > 0
        grid = dict(result.messages)["grid"]
        assert grid.fields["header"].fields["frame_id"] == "odom"
        values = grid.fields["data"].reshape(80, 80)
        cells.append(set(map(tuple, np.argwhere(values > 50))))
    assert cells[0] <= cells[1] and cells[1] - cells[0]  # the wall seen from x = 1 adds cells
    cloud = dict(result.messages)["points"]
    points = np.frombuffer(cloud.fields["data"].tobytes(), "<f4").reshape(-1, 4)[:, :3]
    # The second view's wall points, moved by the pose (x + 1 m) into the odometry frame, are
    # the new occupied cells (cell centres within 1.5 cells of a point).
    world = points[:, :2] + [1.0, 0.0]
    rows_cols = np.array(sorted(cells[1] - cells[0]), np.float64)
    centres = (rows_cols[:, ::-1] + 0.5) * 0.1 - 4.0  # (x, y); the grid's origin is (-4, -4)
    gap = np.linalg.norm(centres[:, None] - world[None], axis=2).min(axis=1)
    assert gap.max() < 0.15
    # A frame with no pose at its stamp is published but not fused: the grid stays as it was.
    before = np.asarray(fused.logodds).copy()
    unposed = fused.process(frame, 12, camera, "cam", pose=None, grid_frame_id="odom")
    assert [name for name, _ in unposed.messages] == names and unposed.points > 0
    np.testing.assert_array_equal(np.asarray(fused.logodds), before)
    assert fused.compiles == 1


def test_processor_scan_lies_in_the_view_and_is_inf_only_over_seen_free_floor():
    """FrameProcessor's LaserScan: rays only inside the camera's view; +inf only on rays whose
    floor from near_m out to the max range is in the published freespace image, and free."""
    from fsjax.ros.processor import FrameProcessor
    from test_pipeline import CAMERA, MODEL, sample_frames, wired_variables

    n = 16
    processor = FrameProcessor(MODEL, wired_variables(), n_points=n)
    frames = sample_frames()
    view = m.scan_view(CAMERA, MODEL.size)
    infinite = {}
    for k in (0, 3):  # all flat (free); a textured strip on the left (an obstacle there)
        result = processor.process(frames[k], 5, CAMERA, "cam")
        scan = dict(result.messages)["scan"].fields
        mask = dict(result.messages)["freespace"].fields["data"].reshape(CAMERA.height,
                                                                          CAMERA.width)
        angles = scan_angles(scan["angle_min"], scan["angle_max"], n)
        assert len(scan["ranges"]) == n
        in_view, _ = view_of(CAMERA, MODEL.size, angles, np.array([view.near_m * 1.001]))
        outside = np.degrees(angles[~in_view[:, 0]])
        assert in_view.all(), f"rays outside the camera's view: {outside}"
        ranges = scan["ranges"]
        distance = np.linspace(view.near_m, scan["range_max"], 200)
        seen, _ = view_of(CAMERA, MODEL.size, angles, distance)
        ground = np.stack(np.broadcast_arrays(distance[None] * np.cos(angles)[:, None],
                                              distance[None] * np.sin(angles)[:, None], 0.0),
                          axis=-1)
        uv, _ = geometry.ground_to_pixels(ground.astype(np.float32), CAMERA)
        pixel = np.clip(np.floor(np.asarray(uv) + 0.5).astype(int), 0,
                        [CAMERA.width - 1, CAMERA.height - 1])
        floor_free = mask[pixel[..., 1], pixel[..., 0]] == 255
        for i in np.flatnonzero(np.isposinf(ranges)):
            assert seen[i].all(), f"frame {k}: ray {i} is +inf but leaves the view"
            assert floor_free[i].all(), f"frame {k}: ray {i} is +inf over non-free floor"
        assert not np.isneginf(ranges).any()
        infinite[k] = np.isposinf(ranges)
    assert infinite[0].sum() >= n // 2 and not infinite[0][[0, -1]].any()  # edges leave early
    assert not infinite[3][-n // 3:].any()  # the textured left strip is no free floor


# ----------------------------------------------------------------------------- poses


def test_a_turning_robot_puts_a_fixed_obstacle_in_one_world_cell():
    """Odometry at 10 Hz of a robot turning in place at 1 rad/s (through yaw +-pi); images
    between odometry messages. The obstacle, seen in the base frame at each image's true pose,
    lands in its own world cell when fused with the pose interpolated to the image's stamp."""
    from fsjax.ros.poses import PoseBuffer, pose_at

    rate, start_yaw, ms = 1.0, 2.9, 1_000_000
    true_yaw = lambda t_ns: start_yaw + rate * t_ns * 1e-9  # noqa: E731
    buffer = PoseBuffer()
    for k in range(11):  # 0 .. 1 s
        buffer.add(k * 100 * ms, (0.0, 0.0, float(np.angle(np.exp(1j * true_yaw(k * 100 * ms))))))
    assert not buffer.add(500 * ms, (0.0, 0.0, 0.0))  # not newer: ignored
    spec = grid_lib.GridSpec(resolution_m=0.05, width_cells=120, height_cells=120,
                             origin_xy=(-3.0, -3.0))
    world = np.array([-2.0, 0.6])  # ahead of the robot at yaw ~2.9 .. 3.9 rad
    cells = []
    for stamp in (130 * ms, 250 * ms, 960 * ms):  # between odometry messages (250: across pi)
        yaw = true_yaw(stamp)
        c, s = math.cos(yaw), math.sin(yaw)
        seen = np.array([[c * world[0] + s * world[1], -s * world[0] + c * world[1], 0.0]],
                        np.float32)  # the obstacle in the base frame at the true pose
        pose = buffer.at(stamp)
        assert pose is not None and abs(math.remainder(pose[2] - yaw, 2 * math.pi)) < 1e-3
        logodds = np.asarray(grid_lib.update_grid(grid_lib.empty_grid(spec), seen,
                                                  np.ones(1, bool), 1.0, np.array(pose), spec))
        cells.append(tuple(np.argwhere(logodds > 0)[0]))
    expected = tuple(np.floor((world[::-1] - [-3.0, -3.0]) / 0.05).astype(int))
    assert cells == [expected] * 3
    # Outside the buffer there is no pose (the latest is not used in its place).
    assert buffer.at(1_000 * ms + 1) is None and buffer.at(-1) is None
    assert pose_at([], np.zeros((0, 3)), 0) is None
    between = pose_at([0, 10], [[0, 0, 3.0], [2, 0, -3.1]], 5)  # the short way, through pi
    assert between == pytest.approx((1.0, 0.0, 3.0 + (2 * math.pi - 6.1) / 2), abs=1e-6)


# ----------------------------------------------------------------------------- parameters

ROS_DIR = Path(__file__).resolve().parents[1] / "fsjax" / "ros"


def test_params_yaml_is_the_table_with_its_defaults():
    """The packaged params file names every parameter with the table's default and kind (and
    is what `python -m fsjax.ros.params` writes)."""
    text = (ROS_DIR / "params.yaml").read_text()
    loaded = yaml.safe_load(text)
    assert list(loaded) == ["/**"]
    values = loaded["/**"]["ros__parameters"]
    assert list(values) == [p.name for p in params.TABLE]
    for p in params.TABLE:
        assert type(values[p.name]) is p.kind, p.name
        assert values[p.name] == p.default, p.name
        assert params.convert(p, values[p.name]) == p.default  # every default passes its check
    assert text == params.yaml_text()


def ros2_parser():
    parser = build_parser()
    action = next(a for a in parser._subparsers._group_actions if "ros2" in a.choices)
    return action.choices["ros2"]


def test_every_ros2_flag_is_a_parameter_defaulting_to_unset():
    parser = ros2_parser()
    flags = {s for a in parser._actions for s in a.option_strings if s.startswith("--")}
    flags -= {"--help"}
    assert flags == {p.flag for p in params.TABLE} | set(params.NOT_PARAMETERS)
    args = parser.parse_args([])
    assert params.flag_values(args) == {}  # unset flags leave the ROS value or the default
    given = parser.parse_args(["--points", "16", "--pitch-deg", "25", "--compressed",
                               "--runtime", "onnxruntime", "--height", "360"])
    assert params.flag_values(given) == {"points": 16, "pitch_deg": 25.0, "compressed": True,
                                         "runtime": "onnxruntime", "image_height": 360}


@pytest.mark.parametrize("flags, message", [
    (["--pitch-deg", "120"], "must be in [-90, 90], got 120.0"),
    (["--points", "0"], "must be at least 1, got 0"),
    (["--free-thresh", "0.5"], "unseen cells (p = 0.5) must stay unknown"),
    (["--border", "diagonal"], "must be one of 'vertical', 'polar', 'contour'"),
    (["--height-m", "high"], "must be a number, got 'high'"),
])
def test_a_wrong_flag_exits_2_with_the_parameters_rule(flags, message, capsys):
    with pytest.raises(SystemExit) as stop:
        build_parser().parse_args(["ros2", *flags])
    assert stop.value.code == 2 and message in capsys.readouterr().err


def test_parameter_updates_are_converted_and_checked():
    start = {p.name: p.default for p in params.TABLE}
    new = params.update(start, {"pitch_deg": 25, "points": 16, "border": "vertical"})
    assert new["pitch_deg"] == 25.0 and type(new["pitch_deg"]) is float  # YAML's 25 is an int
    assert new["points"] == 16 and start["points"] == params.BY_NAME["points"].default
    assert params.update(new, {"points": 1})["points"] == 1  # vertical: one column is fine
    wrong = [({"points": 1}, "parameter 'points': must be at least 2 with border 'polar'"),
             ({"points": 16.5}, "parameter 'points': must be an integer, got 16.5"),
             ({"height_m": True}, "parameter 'height_m': must be a number, got True"),
             ({"height_m": -0.2}, "parameter 'height_m': must be a finite number > 0"),
             ({"max_range_m": math.inf}, "parameter 'max_range_m': must be a finite number"),
             ({"occupied_thresh": 0.5}, "parameter 'occupied_thresh': must be in (0.5, 1)"),
             ({"frame_id": ""}, "parameter 'frame_id': must be a non-empty string"),
             ({"overlay": 1}, "parameter 'overlay': must be true or false, got 1"),
             ({"checkpoint": "runs/x"}, "parameter 'checkpoint': read at start only"),
             ({"pitch": 3.0}, "parameter 'pitch': not a parameter of fsjax ros2")]
    for changes, message in wrong:
        with pytest.raises(FsjaxError) as error:
            params.update(start, changes)
        assert message in str(error.value), changes


def test_occupancy_thresholds_keep_unseen_cells_unknown():
    logodds = np.array([[0.0, -0.3, 0.3, -2.0, 2.0]], np.float32)  # p 0.5, .43, .57, .12, .88
    np.testing.assert_array_equal(grid_lib.occupancy_values(logodds), [[-1, 0, 100, 0, 100]])
    np.testing.assert_array_equal(grid_lib.occupancy_values(logodds, 0.25, 0.75),
                                  [[-1, -1, -1, 0, 100]])
    for free, occupied in ((0.5, 0.6), (0.4, 0.5), (0.6, 0.4)):
        with pytest.raises(FsjaxError, match="unseen cells stay unknown"):
            grid_lib.occupancy_values(logodds, free, occupied)


def test_launch_file_starts_fsjax_ros2_with_the_packaged_params_file():
    """ros2 launch is not installed here: the file is checked as Python, for the executable,
    the params file it names and the launch API it calls."""
    path = ROS_DIR / "fsjax.launch.py"
    tree = ast.parse(path.read_text())
    imported = {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
    assert imported == {"pathlib", "launch", "launch.actions", "launch.substitutions"}
    assigned = {target.id: node.value for node in tree.body if isinstance(node, ast.Assign)
                for target in node.targets}
    assert ast.literal_eval(assigned["EXECUTABLE"]) == ["fsjax", "ros2"]
    scripts = tomllib.loads((ROS_DIR.parents[1] / "pyproject.toml").read_text())
    assert scripts["project"]["scripts"]["fsjax"] == "fsjax.cli:main"
    assert ast.unparse(assigned["PARAMS_FILE"]) == "Path(__file__).with_name('params.yaml')"
    assert (ROS_DIR / "params.yaml").is_file()
    functions = {node.name for node in tree.body if isinstance(node, ast.FunctionDef)}
    assert "generate_launch_description" in functions
    source = ast.unparse(tree)
    assert "'--ros-args', '--params-file', LaunchConfiguration('params_file')" in source
    assert "DeclareLaunchArgument('params_file'" in source


def test_compile_cache_describes_hits():
    from fsjax import compile_cache

    assert compile_cache.describe((3, 1), (7, 5)) == "from cache: yes (4 of 4 programs)"
    assert compile_cache.describe((0, 0), (4, 0)) == "from cache: no (0 of 4 programs)"
    assert compile_cache.describe((0, 0), (4, 1)).startswith("from cache: partly")
    assert compile_cache.describe((2, 2), (2, 2)).startswith("from cache: yes (all programs")
    assert compile_cache.describe((0, 0), (0, 0), enabled=False).startswith("from cache: no")


# ----------------------------------------------------------------------------- TF


def quaternion_of(rotation: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix (Shepperd's method, the largest diagonal term)."""
    r = np.asarray(rotation, np.float64)
    w = math.sqrt(max(0.0, 1 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1 + r[0, 0] - r[1, 1] - r[2, 2])) / 2, r[2, 1] - r[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1 - r[0, 0] + r[1, 1] - r[2, 2])) / 2, r[0, 2] - r[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1 - r[0, 0] - r[1, 1] + r[2, 2])) / 2, r[1, 0] - r[0, 1])
    return x, y, z, w


def test_mounting_from_a_hand_made_transform():
    # A level camera looking forward: optical z = base x, optical x = base -y, optical y = base
    # -z; the quaternion of that rotation is (-0.5, 0.5, -0.5, 0.5).
    mounting = tf.mounting_from_transform((0.12, -0.03, 0.31), (-0.5, 0.5, -0.5, 0.5))
    expected = {"height_m": 0.31, "pitch_deg": 0.0, "roll_deg": 0.0, "yaw_deg": 0.0,
                "x_m": 0.12, "y_m": -0.03}
    assert mounting.keys() == expected.keys()
    for name, value in expected.items():
        assert mounting[name] == pytest.approx(value, abs=1e-9), name


@pytest.mark.parametrize("mounting", [
    dict(height_m=0.5, pitch_deg=20.0, roll_deg=0.0, yaw_deg=0.0, x_m=0.0, y_m=0.0),
    dict(height_m=1.2, pitch_deg=35.0, roll_deg=-4.0, yaw_deg=30.0, x_m=0.25, y_m=-0.1),
    dict(height_m=0.3, pitch_deg=-10.0, roll_deg=170.0, yaw_deg=-120.0, x_m=-0.4, y_m=0.2),
    dict(height_m=2.0, pitch_deg=90.0, roll_deg=15.0, yaw_deg=0.0, x_m=0.0, y_m=0.0),
])
def test_mounting_from_transform_inverts_geometry_mounting(mounting):
    transform = np.asarray(geometry.mounting_transform(**mounting), np.float64)
    got = tf.mounting_from_transform(transform[:3, 3], quaternion_of(transform[:3, :3]))
    for name, value in mounting.items():
        assert got[name] == pytest.approx(value, abs=1e-3), name
    again = np.asarray(geometry.mounting_transform(**got), np.float64)
    np.testing.assert_allclose(again, transform, atol=1e-5)


def test_quaternion_without_rotation_is_refused():
    with pytest.raises(ValueError, match="no rotation"):
        tf.quaternion_matrix(0.0, 0.0, 0.0, 0.0)


# ----------------------------------------------------------------------------- CompressedImage


def compressed(data: bytes, fmt: str):
    return SimpleNamespace(format=fmt, data=array.array("B", data))


def test_compressed_png_and_jpeg_decode_to_rgb():
    rgb = RNG.integers(0, 256, (12, 16, 3), dtype=np.uint8)
    rgb[:, :8] = (200, 30, 10)  # a red half: a channel swap would show
    bgr = np.ascontiguousarray(rgb[..., ::-1])
    png = cv2.imencode(".png", bgr)[1].tobytes()
    for fmt in ("png", "bgr8; png compressed bgr8", "rgb8; png compressed bgr8", ""):
        np.testing.assert_array_equal(decode.compressed_to_rgb(compressed(png, fmt)), rgb, fmt)
    # "compressed rgb8": the publisher handed OpenCV the RGB array as it was.
    as_is = cv2.imencode(".png", rgb)[1].tobytes()
    np.testing.assert_array_equal(
        decode.compressed_to_rgb(compressed(as_is, "rgb8; png compressed rgb8")), rgb)
    jpeg = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    got = decode.compressed_to_rgb(compressed(jpeg, "rgb8; jpeg compressed bgr8"))
    assert got.shape == rgb.shape and got.dtype == np.uint8
    assert got[:, :6].mean(axis=(0, 1))[0] > 150 > got[:, :6].mean(axis=(0, 1))[2]  # still red
    grey = rgb[..., 0]
    np.testing.assert_array_equal(decode.compressed_to_rgb(compressed(
        cv2.imencode(".png", grey)[1].tobytes(), "mono8; png compressed mono8")),
        np.repeat(grey[..., None], 3, axis=2))
    wide = (grey.astype(np.uint16) * 257)
    np.testing.assert_array_equal(decode.compressed_to_rgb(compressed(
        cv2.imencode(".png", wide)[1].tobytes(), "16UC1; png compressed 16UC1")),
        np.repeat(grey[..., None], 3, axis=2))


@pytest.mark.parametrize("data, fmt, message", [
    (b"\xff\xd8 not really a jpeg", "jpeg", "field 'data' (20 bytes) does not decode as jpeg"),
    (b"", "png", "field 'data' is empty"),
    (b"\x00" * 10, "16UC1; compressedDepth png", "format '16UC1; compressedDepth png' is not"),
    (b"\x00" * 10, "tiff", "format 'tiff' is not supported"),
])
def test_bad_compressed_images_name_the_field(data, fmt, message):
    with pytest.raises(FsjaxError) as error:
        decode.compressed_to_rgb(compressed(data, fmt))
    assert message in str(error.value)


def test_the_image_subscription_is_reliable_only_where_every_publisher_is():
    assert params.image_reliable(False, [True]) and params.image_reliable(False, [True, True])
    assert not params.image_reliable(False, [True, False])  # one best-effort camera: best effort
    assert not params.image_reliable(False, [])  # none yet: best effort matches any that comes
    assert params.image_reliable(True, []) and params.image_reliable(True, [False])
