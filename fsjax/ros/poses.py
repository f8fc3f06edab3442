"""Odometry poses at an image's stamp: a short buffer of (stamp, x, y, yaw), interpolated.

A frame is fused into the grid with the robot's pose when the image was taken, not when the
frame is processed: :func:`pose_at` interpolates x, y linearly and yaw along the shorter way
round between the two odometry poses around the stamp. A stamp outside the buffer has no pose
(None): the caller must not guess one. No rclpy here.
"""

from __future__ import annotations

import math
import threading
from collections import deque

import numpy as np


def wrap_angle(angle):
    """Radians to [-pi, pi)."""
    return (np.asarray(angle, np.float64) + math.pi) % (2 * math.pi) - math.pi


def pose_at(stamps, poses, stamp_ns: int):
    """The pose at ``stamp_ns`` between odometry poses, or None outside them.

    Args:
      stamps: ``(T,)`` int nanoseconds, increasing.
      poses: ``(T, 3)`` (x, y, yaw) metres / radians.
      stamp_ns: the image's stamp.
    Returns:
      ``(x, y, yaw)`` floats (yaw in [-pi, pi)), or None when ``stamp_ns`` is before the first
      or after the last stamp.
    """
    stamps = np.asarray(stamps, np.int64)
    poses = np.asarray(poses, np.float64).reshape(-1, 3)
    if len(stamps) == 0 or not stamps[0] <= stamp_ns <= stamps[-1]:
        return None
    after = int(np.searchsorted(stamps, stamp_ns, side="left"))
    if stamps[after] == stamp_ns:
        x, y, yaw = poses[after]
        return float(x), float(y), float(wrap_angle(yaw))
    before = after - 1
    span = float(stamps[after] - stamps[before])
    f = float(stamp_ns - stamps[before]) / span
    a, b = poses[before], poses[after]
    x, y = a[:2] + f * (b[:2] - a[:2])
    yaw = wrap_angle(a[2] + f * wrap_angle(b[2] - a[2]))
    return float(x), float(y), float(yaw)


class PoseBuffer:
    """The latest ``capacity`` odometry poses, oldest first (thread-safe: the executor adds,
    the worker reads). Poses not newer than the last one are ignored."""

    def __init__(self, capacity: int = 400):
        self._entries: deque = deque(maxlen=capacity)
        self._lock = threading.Lock()

    def add(self, stamp_ns: int, pose) -> bool:
        """Append a pose; False (ignored) when it is not newer than the last."""
        with self._lock:
            if self._entries and stamp_ns <= self._entries[-1][0]:
                return False
            self._entries.append((int(stamp_ns), tuple(float(v) for v in pose)))
            return True

    def at(self, stamp_ns: int):
        """:func:`pose_at` over the buffer: the pose at ``stamp_ns`` or None."""
        with self._lock:
            entries = list(self._entries)
        if not entries:
            return None
        return pose_at([s for s, _ in entries], [p for _, p in entries], stamp_ns)

    def span(self):
        """(first, last) stamp in nanoseconds, or None when empty."""
        with self._lock:
            if not self._entries:
                return None
            return self._entries[0][0], self._entries[-1][0]
