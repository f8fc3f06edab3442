"""The camera's mounting from TF: a ``base <- camera optical frame`` transform (translation +
quaternion, as ``geometry_msgs/Transform`` holds it) -> the mounting parameters (height_m,
pitch_deg, roll_deg, yaw_deg, x_m, y_m) that give the same transform in
:func:`fsjax.geometry.mounting_transform`.

The base frame must lie on the ground (z = 0 is the floor: base_footprint, or a base_link at
floor height), since ``height_m`` is the camera's z in it. Pure numpy; the lookup itself needs
``tf2_ros`` (a sourced ROS 2 install), see :func:`tf2_available`.
"""

from __future__ import annotations

import math

import numpy as np

from fsjax.geometry import _OPTICAL_TO_BODY


def tf2_available() -> bool:
    """Whether ``tf2_ros`` imports (it comes with a sourced ROS 2 install, not as a wheel)."""
    try:
        import tf2_ros  # noqa: F401
    except ImportError:
        return False
    return True


def quaternion_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    """``(3, 3)`` rotation of a unit quaternion (normalised here)."""
    q = np.array([x, y, z, w], np.float64)
    n = float(np.linalg.norm(q))
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError(f"quaternion ({x}, {y}, {z}, {w}) has no rotation (norm {n:g})")
    x, y, z, w = q / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def mounting_from_transform(translation, quaternion) -> dict[str, float]:
    """The mounting of a camera whose optical frame is at ``translation`` (x, y, z) with
    rotation ``quaternion`` (x, y, z, w) in the base frame.

    The body rotation (optical axes turned to x forward, y left, z up) is split as
    ``Rz(yaw) Ry(pitch) Rx(roll)``, with pitch positive looking down, as in
    :func:`fsjax.geometry.mounting_transform`; at pitch +-90 deg roll takes all the turn.
    """
    body = quaternion_matrix(*quaternion) @ _OPTICAL_TO_BODY.T.astype(np.float64)
    pitch = math.asin(float(np.clip(-body[2, 0], -1.0, 1.0)))
    if abs(math.cos(pitch)) > 1e-6:
        roll = math.atan2(body[2, 1], body[2, 2])
        yaw = math.atan2(body[1, 0], body[0, 0])
    else:  # looking straight down or up: yaw and roll turn about the same axis
        roll, yaw = math.atan2(-body[1, 2], body[1, 1]), 0.0
    x, y, z = (float(v) for v in translation)
    return {"height_m": z, "pitch_deg": math.degrees(pitch), "roll_deg": math.degrees(roll),
            "yaw_deg": math.degrees(yaw), "x_m": x, "y_m": y}


def lookup_mounting(buffer, base_frame: str, camera_frame: str) -> dict[str, float]:
    """The mounting from a ``tf2_ros.Buffer``'s latest ``base_frame <- camera_frame``
    transform; raises what tf2 raises when there is none yet."""
    import rclpy.time

    t = buffer.lookup_transform(base_frame, camera_frame, rclpy.time.Time()).transform
    return mounting_from_transform((t.translation.x, t.translation.y, t.translation.z),
                                   (t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w))
