"""ROS 2: messages and bags (:mod:`fsjax.ros.messages`, no ROS install needed), decoding of
camera messages (:mod:`fsjax.ros.decode`), the per-frame work (:mod:`fsjax.ros.processor`) and
the live node ``fsjax ros2`` (:mod:`fsjax.ros.node`, needs the ``[ros]`` extra: rclpy and the
message packages as wheels).

This module holds the ``fsjax ros2`` command: :func:`add_arguments` and :func:`run`.
"""

from __future__ import annotations

import argparse

from fsjax.argtypes import positive_float, positive_int
from fsjax.errors import FsjaxError

INSTALL = 'fsjax ros2 needs rclpy and the ROS 2 message packages: pip install -e ".[ros]"'


def require_rclpy() -> None:
    """Raise FsjaxError with the install command unless rclpy and the messages import."""
    try:
        import nav_msgs.msg  # noqa: F401
        import rclpy  # noqa: F401
        import sensor_msgs.msg  # noqa: F401
    except ImportError:
        raise FsjaxError(INSTALL) from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``fsjax ros2``; mounting and grid flags are also ROS parameters."""
    from fsjax.runtime import add_runtime_arguments

    parser.add_argument("--checkpoint", required=True, help="a `fsjax train --out` folder")
    add_runtime_arguments(parser)  # where the network runs: jax | onnxruntime | openvino
    parser.add_argument("--node-name", default="fsjax", help="ROS node name (default fsjax)")
    parser.add_argument("--image-topic", default="image",
                        help="sensor_msgs/Image input (default image; or remap image:=...)")
    parser.add_argument("--camera-info-topic", default="camera_info",
                        help="sensor_msgs/CameraInfo input (default camera_info)")
    parser.add_argument("--no-camera-info", action="store_true",
                        help="ignore camera_info; use --camera or the default camera")
    parser.add_argument("--camera-info-wait", type=float, default=5.0, metavar="S",
                        help="seconds to wait for camera_info (and --odom) before compiling (default 5)")
    parser.add_argument("--camera", metavar="CALIB.yaml",
                        help="camera_info YAML used until (or instead of) camera_info arrives")
    parser.add_argument("--width", type=positive_int, default=640,
                        help="frame width the default camera and the warm-up assume (default 640)")
    parser.add_argument("--height", type=positive_int, default=480,
                        help="frame height the default camera and the warm-up assume (default 480)")
    for flag, text in (("--height-m", "camera height above the ground, m (default 0.5)"),
                       ("--pitch-deg", "camera tilt, positive down, deg (default 20)"),
                       ("--roll-deg", "camera roll, deg (default 0)"),
                       ("--yaw-deg", "camera yaw in base_link, positive left, deg (default 0)"),
                       ("--x-m", "camera x (forward) in base_link, m (default 0)"),
                       ("--y-m", "camera y (left) in base_link, m (default 0)"),
                       ("--max-range-m", "drop ground points farther than this (default 10)")):
        parser.add_argument(flag, type=float, help=text)
    parser.add_argument("--frame-id", help="base frame of points, scan, grid (default base_link)")
    parser.add_argument("--border", choices=("polar", "vertical", "contour"), default="polar",
                        help="border extraction method (default polar; the scan needs polar)")
    parser.add_argument("--points", type=positive_int, default=64,
                        help="border points per frame (default 64)")
    parser.add_argument("--blur-scale", type=float, default=1.0,
                        help="point intensity = blur factor x this (default 1)")
    parser.add_argument("--blur-reference", type=positive_float, default=100.0,
                        help="blur factor of a frame that counts fully in the fused grid (default 100)")
    parser.add_argument("--odom", metavar="TOPIC",
                        help="nav_msgs/Odometry topic: fuse the grid over frames in its frame")
    parser.add_argument("--grid-resolution-m", type=positive_float, default=0.05,
                        help="grid cell size, m (default 0.05)")
    parser.add_argument("--grid-size-m", type=positive_float, default=20.0,
                        help="side of the fused (--odom) grid, m (default 20)")
    parser.add_argument("--overlay", action="store_true", help="also publish ~/overlay (rgb8)")
    parser.add_argument("--reliable", action="store_true",
                        help="subscribe reliable (default: the sensor-data, best-effort profile)")
    parser.add_argument("--stats-period", type=positive_float, default=5.0, metavar="S",
                        help="seconds between the fps / latency / drops log lines (default 5)")
    parser.add_argument("--ros-args", nargs=argparse.REMAINDER, default=[],
                        help="the rest goes to ROS: -r image:=/camera/image_raw -p pitch_deg:=25")


def run(args) -> int:
    """``fsjax ros2``: run the node until Ctrl-C or SIGTERM."""
    require_rclpy()
    from fsjax.ros import node

    return node.main(args)
