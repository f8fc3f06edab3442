"""Tests for fsjax.pointcloud: PCD files and the blur-factor intensity helpers."""

import jax.numpy as jnp
import numpy as np
import pytest

from fsjax import pointcloud as pc
from fsjax.errors import FsjaxError

RNG = np.random.default_rng(0)
POINTS = RNG.uniform(-5, 5, (7, 3)).astype(np.float32)
VALID = np.array([True, False, True, True, False, True, True])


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


# ----------------------------------------------------------------------------- intensity


def test_blur_helpers():
    np.testing.assert_allclose(pc.intensity_from_blur(jnp.array([2.0, 4.0]), 0.5), [1.0, 2.0])
    np.testing.assert_allclose(pc.blur_weight(jnp.array([-1.0, 50.0, 300.0]), 100.0),
                               [0.0, 0.5, 1.0])
    with pytest.raises(FsjaxError, match="reference"):
        pc.blur_weight(1.0, 0.0)
