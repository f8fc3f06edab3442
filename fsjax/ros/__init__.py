"""ROS 2: messages and bags (:mod:`fsjax.ros.messages`, no ROS install needed), decoding of
camera messages (:mod:`fsjax.ros.decode`), the per-frame work (:mod:`fsjax.ros.processor`) and
the live node ``fsjax ros2`` (:mod:`fsjax.ros.node`, needs the ``[ros]`` extra: rclpy and the
message packages as wheels).

This module holds the ``fsjax ros2`` command: :func:`add_arguments` and :func:`run`.
"""

from __future__ import annotations

import argparse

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
    """The flags of ``fsjax ros2``: each is also a ROS parameter (:data:`fsjax.ros.params.TABLE`),
    so a params file configures the node; a flag given here wins over the file."""
    from fsjax.ros import params
    from fsjax.runtime import add_runtime_arguments

    add_runtime_arguments(parser)  # where the network runs: jax | onnxruntime | openvino
    parser.add_argument("--node-name", default="fsjax",
                        help="ROS node name (default fsjax; or -r __node:=NAME)")
    params.add_flags(parser)
    parser.add_argument("--ros-args", nargs=argparse.REMAINDER, default=[],
                        help="the rest goes to ROS: -r image:=/camera/image_raw -p pitch_deg:=25 "
                             "--params-file fsjax/ros/params.yaml")


def run(args) -> int:
    """``fsjax ros2``: run the node until Ctrl-C or SIGTERM."""
    require_rclpy()
    from fsjax.ros import node

    return node.main(args)
