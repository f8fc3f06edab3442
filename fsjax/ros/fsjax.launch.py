"""ROS 2 launch file: ``fsjax ros2`` with a params file (default: the one next to this file).

    ros2 launch fsjax/ros/fsjax.launch.py params_file:=my_fsjax.yaml

Copy ``params.yaml`` and set ``checkpoint``, the topics (``image_topic``,
``camera_info_topic``) and the mounting in the copy. Needs a sourced ROS 2 install (the
``launch`` package) and the ``fsjax`` command on the PATH.
"""

from pathlib import Path

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, ExecuteProcess
from launch.substitutions import LaunchConfiguration

PARAMS_FILE = Path(__file__).with_name("params.yaml")
EXECUTABLE = ["fsjax", "ros2"]


def generate_launch_description() -> LaunchDescription:
    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value=str(PARAMS_FILE),
                              description="fsjax ros2 parameters (a copy of params.yaml)"),
        # SIGTERM ends the node cleanly; it may take a while to finish the frame in hand.
        ExecuteProcess(
            cmd=[*EXECUTABLE, "--ros-args", "--params-file", LaunchConfiguration("params_file")],
            output="screen", sigterm_timeout="30"),
    ])
