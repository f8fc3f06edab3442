"""Navigation metrics against hand-computed distances, coverage and drop-off counts."""

import numpy as np
import pytest

from fsjax import navmetrics as nm


def line_boundary(valid_from_to=None):
    """Samples every 1 cm along the x axis from 0 to 1 m, all connected."""
    x = np.arange(101) / 100.0
    points = np.stack([x, np.zeros_like(x), np.zeros_like(x)], -1).astype(np.float32)
    valid = np.ones(101, bool)
    if valid_from_to:
        valid[valid_from_to[0]:valid_from_to[1]] = False
    connected = valid & np.roll(valid, -1)
    connected[-1] = False
    return points, valid, connected


def test_point_segment_distance():
    a, b = np.array([-1.0, 0.0]), np.array([1.0, 0.0])
    d = nm.point_segment_distance(np.array([[0.0, 1.0], [3.0, 0.0], [-1.0, -0.5]]), a, b)
    np.testing.assert_allclose(np.asarray(d), [1.0, 2.0, 0.5], atol=1e-6)
    assert float(nm.point_segment_distance(np.array([3.0, 4.0]), a * 0, a * 0)) == pytest.approx(5.0)


def test_distances_follow_segments_but_not_across_gaps():
    points, valid, connected = line_boundary()
    projected = np.array([[0.505, 0.03, 0.0], [2.0, 0.0, 0.0], [0.5, 0.0, 0.0]], np.float32)
    d = nm.distances_to_boundary(projected, np.array([True, True, False]), points, valid, connected)
    np.testing.assert_allclose(np.asarray(d[:2]), [0.03, 1.0], atol=1e-6)
    assert np.isinf(d[2])
    gap = line_boundary((41, 60))   # samples 0.41..0.59 missing: nearest are 0.40 and 0.60
    d = nm.distances_to_boundary(projected[2:], np.array([True]), *gap)
    assert float(d[0]) == pytest.approx(0.1, abs=1e-6)


def test_coverage_counts_samples_within_tolerance():
    points, valid, _ = line_boundary()
    covered = nm.boundary_coverage(np.array([[0.5, 0.0, 0.0], [0.9, 0.5, 0.0]], np.float32),
                                   np.array([True, True]), points, valid, 0.055)
    assert np.flatnonzero(np.asarray(covered)).tolist() == list(range(45, 56))
    none = nm.boundary_coverage(np.array([[0.5, 0.0, 0.0]], np.float32), np.array([False]),
                                points, valid, 0.05)
    assert not np.asarray(none).any()


def test_beyond_dropoff_and_summary():
    beyond = nm.beyond_dropoff(np.array([0.1, 0.04, -1.0, 0.2]), np.array([True, True, True, False]))
    assert np.asarray(beyond).tolist() == [True, False, False, False]
    s = nm.summarize(np.array([0.01, 0.02, 0.03, np.inf]), covered=3, boundary=4, false_free=1,
                     points=4)
    assert s["coverage"] == 0.75 and s["false_free"] == 0.25
    assert s["error_median_cm"] == pytest.approx(2.0) and s["error_p95_cm"] == pytest.approx(2.9)
    empty = nm.summarize(np.zeros(0), 0, 0, 0, 0)
    assert np.isnan(empty["coverage"]) and np.isnan(empty["error_median_cm"])


def test_compact_boundary_keeps_order_and_connections():
    points, valid, connected = line_boundary((10, 95))
    c_points, c_valid, c_connected = nm.compact_boundary(points[None], valid[None],
                                                         connected[None], multiple=8)
    assert c_points.shape == (1, 16, 3) and c_valid.sum() == valid.sum()
    np.testing.assert_array_equal(c_points[0, :10, 0], points[:10, 0])
    # Sample 9 was the end of the first run: still not connected to its new neighbour (0.95).
    assert c_connected[0, 8] and not c_connected[0, 9]
    d = nm.distances_to_boundary(np.array([[0.5, 0.0, 0.0]], np.float32), np.array([True]),
                                 c_points[0], c_valid[0], c_connected[0])
    assert float(d[0]) == pytest.approx(0.41, abs=1e-6)
