"""Tests for fsjax.pointcloud: PCD files, rosbag2 output, LaserScan binning, occupancy grid."""

import array
import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from fsjax import pointcloud as pc
from fsjax.errors import FsjaxError

RNG = np.random.default_rng(0)
POINTS = RNG.uniform(-5, 5, (7, 3)).astype(np.float32)
VALID = np.array([True, False, True, True, False, True, True])
TYPESTORE = get_typestore(Stores.ROS2_HUMBLE)


def expected_pcd_header(n, data):
    # PCL 1.x pcl::PCDWriter::generateHeader + "DATA <kind>\n", fields x y z intensity.
    return (b"# .PCD v0.7 - Point Cloud Data file format\n"
            b"VERSION 0.7\n"
            b"FIELDS x y z intensity\n"
            b"SIZE 4 4 4 4\n"
            b"TYPE F F F F\n"
            b"COUNT 1 1 1 1\n"
            + f"WIDTH {n}\n".encode()
            + b"HEIGHT 1\n"
            b"VIEWPOINT 0 0 0 1 0 0 0\n"
            + f"POINTS {n}\n".encode()
            + f"DATA {data}\n".encode())


# ----------------------------------------------------------------------------- PCD


@pytest.mark.parametrize("binary", [True, False])
def test_pcd_round_trip_and_header(tmp_path, binary):
    intensity = RNG.uniform(0, 100, 7).astype(np.float32)
    path = tmp_path / "cloud.pcd"
    written = pc.write_pcd(path, POINTS, intensity, VALID, binary=binary)
    n = int(VALID.sum())
    assert written == n

    raw = path.read_bytes()
    header = expected_pcd_header(n, "binary" if binary else "ascii")
    assert raw[:len(header)] == header
    body = raw[len(header):]
    if binary:
        assert len(body) == 16 * n
        table = np.frombuffer(body, "<f4").reshape(n, 4)
    else:
        lines = body.decode("ascii").splitlines()
        assert len(lines) == n
        table = np.array([[float(v) for v in line.split()] for line in lines], np.float32)
    np.testing.assert_array_equal(table[:, :3], POINTS[VALID])
    np.testing.assert_array_equal(table[:, 3], intensity[VALID])

    points, read_intensity = pc.read_pcd(path)
    assert points.dtype == np.float32 and read_intensity.dtype == np.float32
    np.testing.assert_array_equal(points, POINTS[VALID])
    np.testing.assert_array_equal(read_intensity, intensity[VALID])


def test_pcd_scalar_intensity_and_all_valid(tmp_path):
    path = tmp_path / "c.pcd"
    assert pc.write_pcd(path, POINTS, 2.5) == len(POINTS)
    points, intensity = pc.read_pcd(path)
    np.testing.assert_array_equal(points, POINTS)
    np.testing.assert_array_equal(intensity, np.full(len(POINTS), 2.5, np.float32))


def test_read_pcd_other_layout(tmp_path):
    # A PCL-style file with different field order, a double field and no intensity.
    path = tmp_path / "other.pcd"
    rec = np.zeros(2, np.dtype([("rgb", "<u4"), ("z", "<f4"), ("x", "<f8"), ("y", "<f4")]))
    rec["x"], rec["y"], rec["z"], rec["rgb"] = [1.0, 4.0], [2.0, 5.0], [3.0, 6.0], [7, 8]
    header = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS rgb z x y\n"
              "SIZE 4 4 8 4\nTYPE U F F F\nCOUNT 1 1 1 1\nWIDTH 2\nHEIGHT 1\n"
              "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA binary\n")
    path.write_bytes(header.encode() + rec.tobytes())
    points, intensity = pc.read_pcd(path)
    np.testing.assert_array_equal(points, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(intensity, [0, 0])


def test_pcd_errors(tmp_path):
    bad = tmp_path / "bad.pcd"
    bad.write_bytes(b"hello\n")
    with pytest.raises(FsjaxError, match="bad.pcd"):
        pc.read_pcd(bad)
    with pytest.raises(FsjaxError, match="missing.pcd"):
        pc.read_pcd(tmp_path / "missing.pcd")
    good = tmp_path / "good.pcd"
    pc.write_pcd(good, POINTS, 1.0)
    truncated = tmp_path / "truncated.pcd"
    truncated.write_bytes(good.read_bytes()[:-5])
    with pytest.raises(FsjaxError, match="truncated"):
        pc.read_pcd(truncated)
    with pytest.raises(FsjaxError, match="shape"):
        pc.write_pcd(tmp_path / "x.pcd", POINTS[:, :2], 1.0)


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
    ranges = np.asarray(pc.points_to_scan(points, valid, -math.pi / 2, math.pi / 2, 5))
    assert ranges.shape == (5,) and ranges.dtype == np.float32
    np.testing.assert_allclose(ranges[[0, 2, 3]], [1.5, math.hypot(1.0, 0.05), math.hypot(3, 3)],
                               rtol=1e-6)
    assert np.isinf(ranges[1]) and np.isinf(ranges[4])


def test_points_to_scan_jit_vmap_match_plain():
    points = RNG.uniform(-4, 4, (3, 40, 3)).astype(np.float32)
    valid = RNG.uniform(size=(3, 40)) > 0.3
    plain = np.stack([pc.points_to_scan(p, v, -1.0, 1.2, 16) for p, v in zip(points, valid)])
    scan = jax.jit(pc.points_to_scan, static_argnums=(2, 3, 4))
    batched = jax.vmap(lambda p, v: scan(p, v, -1.0, 1.2, 16))(points, valid)
    np.testing.assert_array_equal(np.asarray(batched), plain)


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
    increment = pc.scan_increment(angle_min, angle_max, n)
    scans = []
    with pc.BagWriter(path, frame_id="camera_base", storage=storage) as bag:
        for k, stamp in enumerate(stamps):
            bag.write_cloud(POINTS + k, 10.0 + k, VALID, stamp)
            ranges = np.asarray(pc.points_to_scan(POINTS + k, VALID, angle_min, angle_max, n))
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
        pc.BagWriter(existing)
    with pytest.raises(FsjaxError, match="storage"):
        pc.BagWriter(tmp_path / "new", storage="rosbag1")
    bag = pc.BagWriter(tmp_path / "closed")
    with pytest.raises(FsjaxError, match="not open"):
        bag.write_cloud(POINTS, 1.0, None, 0)
    with pc.BagWriter(tmp_path / "stamp") as bag:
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

    message = pc.cloud_message(POINTS, 3.0, VALID, 5_000_000_007, "base_link")
    stub = pc.build_message(message, lambda t: type(t, (Stub,), {}), pc._rclpy_array)
    reference = pc.build_message(message, TYPESTORE.types.__getitem__)
    assert isinstance(stub.data, array.array) and stub.data.typecode == "B"
    assert bytes(stub.data) == reference.data.tobytes()
    assert (stub.header.stamp.sec, stub.header.stamp.nanosec) == (5, 7)
    assert [f.name for f in stub.fields] == [f.name for f in reference.fields]
    assert all(type(getattr(stub, k)) in (int, bool) for k in ("width", "point_step", "is_dense"))

    scan = pc.scan_message(np.array([1.0, np.inf], np.float32), 0.0, 0.5, 0.5, 0, 0.1, 5.0)
    stub = pc.build_message(scan, lambda t: type(t, (Stub,), {}), pc._rclpy_array)
    assert stub.ranges.typecode == "f" and list(stub.ranges) == [1.0, math.inf]
    assert len(stub.intensities) == 0 and type(stub.angle_max) is float


def test_ros2_publisher_without_rclpy():
    try:
        import rclpy  # noqa: F401
    except ImportError:
        with pytest.raises(FsjaxError, match="rclpy"):
            pc.Ros2Publisher()
    else:
        pytest.skip("rclpy is installed; the no-ROS error path does not apply")


# ----------------------------------------------------------------------------- occupancy grid

SPEC = pc.GridSpec(resolution_m=0.5, width_cells=20, height_cells=16, origin_xy=(-5.0, -4.0))


def cell_of(x, y, spec=SPEC):
    """(row, col) of world point (x, y)."""
    return (int(math.floor((y - spec.origin_xy[1]) / spec.resolution_m)),
            int(math.floor((x - spec.origin_xy[0]) / spec.resolution_m)))


def one_point(x, y):
    return np.array([[x, y, 0.0], [0.0, 0.0, 0.0]], np.float32), np.array([True, False])


def test_grid_point_seen_repeatedly_raises_its_cell():
    points, valid = one_point(2.1, 1.3)
    grid = pc.empty_grid(SPEC)
    pose = np.zeros(3, np.float32)
    values = []
    for _ in range(3):
        grid = pc.update_grid(grid, points, valid, 1.0, pose, SPEC)
        values.append(float(grid[cell_of(2.1, 1.3)]))
    assert values[0] > 0 and values[0] < values[1] < values[2]
    others = np.asarray(grid).copy()
    others[cell_of(2.1, 1.3)] = 0
    assert not others.any()
    for _ in range(20):  # clamped
        grid = pc.update_grid(grid, points, valid, 1.0, pose, SPEC)
    assert float(grid.max()) == pytest.approx(SPEC.logodds_max)


def test_grid_odometry_moves_point_to_world_cell():
    points, valid = one_point(1.2, 0.3)             # base frame
    pose = np.array([-2.0, 1.0, math.pi / 2], np.float32)
    # world = (-2, 1) + R(90 deg) (1.2, 0.3) = (-2.3, 2.2)
    grid = pc.update_grid(pc.empty_grid(SPEC), points, valid, 1.0, pose, SPEC)
    rows, cols = np.nonzero(np.asarray(grid))
    assert list(zip(rows, cols)) == [cell_of(-2.3, 2.2)]
    still = pc.update_grid(pc.empty_grid(SPEC), points, valid, 1.0, np.zeros(3), SPEC)
    assert list(zip(*np.nonzero(np.asarray(still)))) == [cell_of(1.2, 0.3)]


def test_grid_weight_scales_contribution():
    points, valid = one_point(0.7, -1.6)
    cell = cell_of(0.7, -1.6)
    low = pc.update_grid(pc.empty_grid(SPEC), points, valid, 0.3, np.zeros(3), SPEC)
    high = pc.update_grid(pc.empty_grid(SPEC), points, valid, 0.9, np.zeros(3), SPEC)
    assert 0 < float(low[cell]) < float(high[cell])
    zero = pc.update_grid(pc.empty_grid(SPEC), points, valid, 0.0, np.zeros(3), SPEC)
    assert not np.asarray(zero).any()


def test_grid_free_space_along_ray():
    points, valid = one_point(3.2, 0.2)
    grid = pc.update_grid(pc.empty_grid(SPEC), points, valid, 1.0, np.zeros(3), SPEC,
                          free_samples=32)
    grid = np.asarray(grid)
    assert grid[cell_of(3.2, 0.2)] > 0
    for x in (0.2, 1.2, 2.2):  # cells between robot and point
        assert grid[cell_of(x, 0.1)] < 0
    assert grid[cell_of(-1.0, 0.2)] == 0 and grid[cell_of(3.2, 2.0)] == 0


def test_grid_jit_and_scan_match_plain():
    points = RNG.uniform(-3, 3, (4, 30, 3)).astype(np.float32)
    valid = RNG.uniform(size=(4, 30)) > 0.2
    weights = pc.blur_weight(jnp.array([50.0, 200.0, 120.0, 10.0]), reference=150.0)
    poses = np.array([[0, 0, 0], [0.4, 0.1, 0.2], [0.8, 0.3, 0.5], [1.1, 0.6, 0.9]], np.float32)
    plain = pc.empty_grid(SPEC)
    jitted = pc.empty_grid(SPEC)
    for t in range(4):
        plain = pc.update_grid(plain, points[t], valid[t], weights[t], poses[t], SPEC, 16)
        jitted = pc.update_grid_jit(jitted, points[t], valid[t], weights[t], poses[t],
                                    grid_spec=SPEC, free_samples=16)
    np.testing.assert_allclose(np.asarray(jitted), np.asarray(plain), atol=1e-6)
    scanned = jax.jit(pc.accumulate_grid, static_argnames=("grid_spec", "free_samples"))(
        points, valid, weights, poses, grid_spec=SPEC, free_samples=16)
    np.testing.assert_allclose(np.asarray(scanned), np.asarray(plain), atol=1e-6)
    assert np.asarray(plain).any()


def test_blur_helpers():
    np.testing.assert_allclose(pc.intensity_from_blur(jnp.array([2.0, 4.0]), 0.5), [1.0, 2.0])
    np.testing.assert_allclose(pc.blur_weight(jnp.array([-1.0, 50.0, 300.0]), 100.0),
                               [0.0, 0.5, 1.0])
    with pytest.raises(FsjaxError, match="reference"):
        pc.blur_weight(1.0, 0.0)


def test_grid_png(tmp_path):
    points, valid = one_point(1.2, 0.3)
    grid = pc.update_grid(pc.empty_grid(SPEC), points, valid, 1.0, np.zeros(3), SPEC,
                          free_samples=16)
    path = tmp_path / "grid.png"
    pc.grid_to_png(grid, path)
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
    pc.grid_to_png(grid, with_poses, SPEC, poses=np.array([[0.2, 0.3, 0.0]]))
    drawn = cv2.imread(str(with_poses))
    r, c = cell_of(0.2, 0.3)
    assert tuple(drawn[SPEC.height_cells - 1 - r, c]) == (0, 0, 255)  # red (BGR)

    with pytest.raises(FsjaxError, match="png"):
        pc.grid_to_png(grid, tmp_path / "grid.jpg")
    with pytest.raises(FsjaxError, match="does not exist"):
        pc.grid_to_png(grid, tmp_path / "nope" / "grid.png")


def test_grid_spec_validation():
    with pytest.raises(FsjaxError, match="resolution_m"):
        pc.GridSpec(resolution_m=0.0)
    with pytest.raises(FsjaxError, match="logodds_free"):
        pc.GridSpec(logodds_free=0.5)
    spec = pc.GridSpec(origin_xy=[1, 2])
    assert spec.origin_xy == (1.0, 2.0) and hash(spec) == hash(pc.GridSpec(origin_xy=(1, 2)))
