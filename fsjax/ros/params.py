"""The parameters of ``fsjax ros2``: one table, from which come the command's flags, the ROS
parameters the node declares, the checks on both and the params YAML (``fsjax/ros/params.yaml``).

Each :class:`Parameter` is a flag and a ROS parameter of the same meaning. Where a value comes
from, first found wins: the flag given on the command line; ``--ros-args -p`` / ``--params-file``;
for the mounting, the ``--camera`` file's ``mounting:``; the table's default. Live parameters
take ``ros2 param set`` while the node runs; the others are read once at start (read-only).

No rclpy here: the table, its checks and the YAML are used and tested without ROS.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import numbers
from typing import Any, Callable, NamedTuple

from fsjax.border import METHODS
from fsjax.config import CameraConfig
from fsjax.errors import FsjaxError
from fsjax.grid import BLUR_REFERENCE, MAP_FREE_THRESH, MAP_OCCUPIED_THRESH
from fsjax.pipeline import DEFAULT_POINTS
from fsjax.runtime import PRECISIONS, RUNTIMES

# A check takes a value already of the parameter's kind and returns the problem, or None.
Check = Callable[[Any], "str | None"]


class Parameter(NamedTuple):
    flag: str                 # "--points"
    name: str                 # the ROS parameter, "points"
    kind: type                # bool, int, float or str
    default: Any
    check: Check
    help: str
    live: bool = False        # ros2 param set applies it while running
    from_camera: bool = False  # without the flag or a ROS value: the --camera file's mounting


# ----------------------------------------------------------------------------- checks


def image_reliable(reliable: bool, publishers_reliable: list[bool]) -> bool:
    """Whether the image subscription is reliable: when parameter ``reliable`` says so, or when
    the topic has publishers and all are reliable (a best-effort subscriber of a reliable
    camera loses every large frame one of whose UDP fragments is dropped while the network
    has both cores). Else best effort, which matches any publisher, one that starts later too."""
    return bool(reliable) or (bool(publishers_reliable) and all(publishers_reliable))


def anything(_value) -> None:
    return None


def non_empty(value: str) -> str | None:
    return None if value else "must be a non-empty string"


def one_of(*choices: str) -> Check:
    def check(value):
        return None if value in choices else \
            f"must be one of {', '.join(repr(c) for c in choices)}, got {value!r}"
    return check


def at_least(minimum: float) -> Check:
    def check(value):
        return None if math.isfinite(value) and value >= minimum else \
            f"must be at least {minimum:g}, got {value!r}"
    return check


def positive(value) -> str | None:
    return None if math.isfinite(value) and value > 0 else \
        f"must be a finite number > 0, got {value!r}"


def finite(value) -> str | None:
    return None if math.isfinite(value) else f"must be a finite number, got {value!r}"


def within(low: float, high: float, open_: bool = False, why: str = "") -> Check:
    def check(value):
        inside = low < value < high if open_ else low <= value <= high
        if inside:
            return None
        span = f"({low:g}, {high:g})" if open_ else f"[{low:g}, {high:g}]"
        return f"must be in {span}{why}, got {value!r}"
    return check


# Unknown cells have p = 0.5 exactly: a threshold on the wrong side of it would call them free
# (or occupied) although the camera never saw them.
UNSEEN = ": unseen cells (p = 0.5) must stay unknown"

CAMERA = {f.name: f.default for f in dataclasses.fields(CameraConfig)}
MOUNTING = ("height_m", "pitch_deg", "roll_deg", "yaw_deg", "x_m", "y_m", "max_range_m")

TABLE: tuple[Parameter, ...] = (
    Parameter("--checkpoint", "checkpoint", str, "indoor", anything,
              "a `fsjax train --out` folder, or a shipped model's name (indoor: fsjax.models)"),
    Parameter("--runtime", "runtime", str, "jax", one_of(*RUNTIMES),
              "where the network runs: jax, onnxruntime or openvino"),
    Parameter("--precision", "precision", str, "", one_of("", *PRECISIONS),
              "float32, bfloat16 or int8; empty: the checkpoint's dtype on jax, else float32"),
    Parameter("--calibration", "calibration", str, "", anything,
              "int8: dataset spec of the frames to calibrate on"),
    Parameter("--export-cache", "export_cache", str, "", anything,
              "folder of the cached ONNX exports (empty: CHECKPOINT/export)"),
    Parameter("--runtime-threads", "runtime_threads", int, 0, at_least(0),
              "threads of the ONNX runtime (0: all cores)"),
    Parameter("--image-topic", "image_topic", str, "image", non_empty,
              "sensor_msgs/Image input (or remap image:=...)"),
    Parameter("--compressed", "compressed", bool, False, anything,
              "subscribe to IMAGE_TOPIC/compressed (sensor_msgs/CompressedImage, jpeg or png) "
              "instead of the raw image"),
    Parameter("--camera-info-topic", "camera_info_topic", str, "camera_info", non_empty,
              "sensor_msgs/CameraInfo input"),
    Parameter("--no-camera-info", "no_camera_info", bool, False, anything,
              "ignore camera_info; use --camera or the default camera"),
    Parameter("--camera-info-wait", "camera_info_wait_s", float, 5.0, at_least(0),
              "seconds to wait for camera_info (and --odom) before compiling"),
    Parameter("--camera", "camera", str, "", anything,
              "camera_info YAML used until (or instead of) camera_info arrives"),
    Parameter("--width", "image_width", int, 640, at_least(1),
              "frame width the default camera assumes"),
    Parameter("--height", "image_height", int, 480, at_least(1),
              "frame height the default camera assumes"),
    Parameter("--odom", "odom", str, "", anything,
              "nav_msgs/Odometry topic: fuse the grid over frames in its frame"),
    Parameter("--reliable", "reliable", bool, False, anything,
              "subscribe reliable (default: reliable when every publisher of the image "
              "topic is, else the sensor-data best-effort profile)"),
    Parameter("--height-m", "height_m", float, CAMERA["height_m"], positive,
              "camera height above the ground, m", live=True, from_camera=True),
    Parameter("--pitch-deg", "pitch_deg", float, CAMERA["pitch_deg"], within(-90, 90),
              "camera tilt, positive down, deg", live=True, from_camera=True),
    Parameter("--roll-deg", "roll_deg", float, CAMERA["roll_deg"], within(-180, 180),
              "camera roll, deg", live=True, from_camera=True),
    Parameter("--yaw-deg", "yaw_deg", float, CAMERA["yaw_deg"], within(-180, 180),
              "camera yaw in base_link, positive left, deg", live=True, from_camera=True),
    Parameter("--x-m", "x_m", float, CAMERA["x_m"], finite,
              "camera x (forward) in base_link, m", live=True, from_camera=True),
    Parameter("--y-m", "y_m", float, CAMERA["y_m"], finite,
              "camera y (left) in base_link, m", live=True, from_camera=True),
    Parameter("--max-range-m", "max_range_m", float, CAMERA["max_range_m"], positive,
              "drop ground points farther than this, m", live=True, from_camera=True),
    Parameter("--frame-id", "frame_id", str, CAMERA["frame_id"], non_empty,
              "base frame of points, scan and grid", live=True, from_camera=True),
    Parameter("--border", "border", str, "polar", one_of(*METHODS),
              "border extraction method (the scan needs polar)", live=True),
    Parameter("--points", "points", int, DEFAULT_POINTS, at_least(1),
              "border points per frame (polar: at least 2)", live=True),
    Parameter("--blur-scale", "blur_scale", float, 1.0, at_least(0),
              "point intensity = blur factor x this", live=True),
    Parameter("--blur-reference", "blur_reference", float, BLUR_REFERENCE, positive,
              "blur factor of a frame that counts fully in the fused grid", live=True),
    Parameter("--free-thresh", "free_thresh", float, MAP_FREE_THRESH, within(0, 0.5, True, UNSEEN),
              "grid cells below this occupancy probability are free (0)", live=True),
    Parameter("--occupied-thresh", "occupied_thresh", float, MAP_OCCUPIED_THRESH, within(0.5, 1, True, UNSEEN),
              "grid cells above this occupancy probability are occupied (100)", live=True),
    Parameter("--grid-resolution-m", "grid_resolution_m", float, 0.05, positive,
              "grid cell size, m", live=True),
    Parameter("--grid-size-m", "grid_size_m", float, 20.0, positive,
              "side of the fused (--odom) grid, m", live=True),
    Parameter("--overlay", "overlay", bool, False, anything,
              "also publish ~/overlay (rgb8)", live=True),
    Parameter("--stats-period", "stats_period_s", float, 5.0, positive,
              "seconds between the fps / latency / drops log lines", live=True),
)
BY_NAME = {p.name: p for p in TABLE}
# Flags of `fsjax ros2` that are no parameter, and why.
NOT_PARAMETERS = {
    "--debug": "shared by every fsjax command",
    "--kernels": "shared by every fsjax command (sets $FSJAX_KERNELS before the node starts)",
    "--node-name": "the node needs its name before it has parameters (or: -r __node:=NAME)",
    "--ros-args": "the arguments ROS itself reads",
}
# The flags add_runtime_arguments defines (the table holds their ROS side and defaults).
RUNTIME_FLAGS = ("--runtime", "--precision", "--calibration", "--export-cache",
                 "--runtime-threads")


# ----------------------------------------------------------------------------- values


def convert(parameter: Parameter, value: Any) -> Any:
    """``value`` as the parameter's kind and checked; FsjaxError naming the parameter."""
    kind = parameter.kind

    def fail(problem: str):
        raise FsjaxError(f"parameter '{parameter.name}': {problem}")

    if kind is bool:
        if not isinstance(value, bool):
            fail(f"must be true or false, got {value!r}")
    elif kind is int:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            fail(f"must be an integer, got {value!r}")
        value = int(value)
    elif kind is float:
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            fail(f"must be a number, got {value!r}")
        value = float(value)
    elif not isinstance(value, str):
        fail(f"must be a string, got {value!r}")
    problem = parameter.check(value)
    if problem:
        fail(problem)
    return value


def check_together(values: dict[str, Any]) -> None:
    """The rules between parameters; FsjaxError naming the parameter."""
    if values.get("border") == "polar" and values.get("points", 2) < 2:
        raise FsjaxError(f"parameter 'points': must be at least 2 with border 'polar' (a scan "
                         f"needs two rays), got {values['points']}")


def update(values: dict[str, Any], changes: dict[str, Any]) -> dict[str, Any]:
    """``values`` with ``changes`` converted and checked, alone and together; FsjaxError naming
    the first parameter that is unknown, read at start only, or wrong."""
    new = dict(values)
    for name, value in changes.items():
        parameter = BY_NAME.get(name)
        if parameter is None:
            raise FsjaxError(f"parameter '{name}': not a parameter of fsjax ros2")
        if not parameter.live:
            raise FsjaxError(f"parameter '{name}': read at start only; restart the node")
        new[name] = convert(parameter, value)
    check_together(new)
    return new


def flag_type(parameter: Parameter) -> Callable[[str], Any]:
    """argparse ``type`` of a flag: its text as the parameter's kind, with the same check."""
    def parse(text: str):
        try:
            value = parameter.kind(text) if parameter.kind is not str else text
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"must be {'an integer' if parameter.kind is int else 'a number'}, "
                f"got {text!r}") from None
        problem = parameter.check(value)
        if problem:
            raise argparse.ArgumentTypeError(problem)
        return value
    parse.__name__ = parameter.kind.__name__
    return parse


def add_flags(parser: argparse.ArgumentParser) -> None:
    """The table's flags (all but the runtime ones, see :data:`RUNTIME_FLAGS`), each with
    default None: the table's default applies after the ROS parameters (see the module doc)."""
    for p in TABLE:
        if p.flag in RUNTIME_FLAGS:
            continue
        shown = "the --camera file's, else " if p.from_camera else ""
        text = f"{p.help} (parameter {p.name}; default {shown}{yaml_value(p.default)})"
        if p.kind is bool:
            parser.add_argument(p.flag, action="store_true", default=None, help=text)
        else:
            parser.add_argument(p.flag, type=flag_type(p), default=None, help=text,
                                metavar=p.name.upper() if p.kind is str else None)
    parser.set_defaults(**{dest(flag): None for flag in RUNTIME_FLAGS})


def dest(flag: str) -> str:
    """argparse's attribute for a flag: ``--height-m`` -> ``height_m``."""
    return flag[2:].replace("-", "_")


def flag_values(args: argparse.Namespace) -> dict[str, Any]:
    """The parameters given as flags on the command line (the rest are None in ``args``)."""
    out = {}
    for p in TABLE:
        value = getattr(args, dest(p.flag), None)
        if value is not None:
            out[p.name] = value
    return out


# ----------------------------------------------------------------------------- the YAML


def yaml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    return repr(value)


def yaml_text() -> str:
    """The params file: every parameter with its default, under ``/**`` (any node name)."""
    lines = ["# fsjax ros2 parameters: fsjax ros2 --ros-args --params-file params.yaml",
             "# Copy and edit; a flag given on the command line wins over this file.",
             "# live: ros2 param set applies it while the node runs; start: read at start.",
             "/**:", "  ros__parameters:"]
    for p in TABLE:
        lines.append(f"    {p.name}: {yaml_value(p.default)}  "
                     f"# {'live' if p.live else 'start'}: {p.help}")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(yaml_text(), end="")
