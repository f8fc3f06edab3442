"""Reading a camera's calibration: ROS/OpenCV camera_info YAML files and the camera's mounting.

Host-side and strict: every mistake raises one :class:`~fsjax.errors.FsjaxError` naming the
file and the field. The checks themselves (:func:`fsjax.config.check_camera_matrix`,
:func:`fsjax.config.check_distortion`) are shared with ROS CameraInfo messages and the OpenCV
undistorter, so a calibration is judged the same way wherever it comes from. The camera maths
is :mod:`fsjax.geometry`.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from fsjax.config import CameraConfig, check_camera_matrix, check_distortion, from_dict
from fsjax.checks import check_integer
from fsjax.errors import FsjaxError
from fsjax.geometry import check_ground_visible

MOUNTING_FIELDS = ("height_m", "pitch_deg", "roll_deg", "yaw_deg", "x_m", "y_m", "max_range_m",
                   "frame_id", "camera_to_base")


def _yaml_number(path, field, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise FsjaxError(f"{path}: field '{field}' must be a finite number, got {value!r}")
    return float(value)


def _yaml_matrix(path, data: dict, field: str, shape: tuple[int, int] | None) -> list[float]:
    if field not in data:
        raise FsjaxError(f"{path}: missing field '{field}'")
    matrix = data[field]
    if not isinstance(matrix, dict) or "data" not in matrix:
        raise FsjaxError(f"{path}: field '{field}' must be a mapping with rows, cols and data")
    values = matrix["data"]
    if not isinstance(values, list):
        raise FsjaxError(f"{path}: field '{field}.data' must be a list of numbers, got {values!r}")
    values = [_yaml_number(path, f"{field}.data[{i}]", x) for i, x in enumerate(values)]
    if shape is not None:
        rows, cols = matrix.get("rows", shape[0]), matrix.get("cols", shape[1])
        if (rows, cols) != shape or len(values) != shape[0] * shape[1]:
            raise FsjaxError(f"{path}: field '{field}' must be {shape[0]}x{shape[1]} "
                             f"({shape[0] * shape[1]} numbers), got rows={rows}, cols={cols}, "
                             f"{len(values)} numbers")
    return values


def _intrinsics(path, data: dict) -> dict[str, Any]:
    for field in ("image_width", "image_height", "camera_matrix", "distortion_model"):
        if field not in data:
            raise FsjaxError(f"{path}: missing field '{field}' (a ROS camera_info calibration "
                             f"needs image_width, image_height, camera_matrix, distortion_model, "
                             f"distortion_coefficients)")
    size = {}
    for field in ("image_width", "image_height"):
        size[field] = check_integer(data[field], f"{path}: field '{field}'")
    fx, fy, cx, cy = check_camera_matrix(_yaml_matrix(path, data, "camera_matrix", (3, 3)),
                                         "camera_matrix.data", prefix=f"{path}: ")
    model = data["distortion_model"]
    if model == "none" and "distortion_coefficients" not in data:
        coefficients = []
    else:
        coefficients = _yaml_matrix(path, data, "distortion_coefficients", None)
    model, coefficients = check_distortion(model, coefficients, "distortion_coefficients",
                                           prefix=f"{path}: ")
    return dict(width=size["image_width"], height=size["image_height"], fx=fx, fy=fy, cx=cx,
                cy=cy, distortion_model=model, distortion=coefficients)


def load_camera_yaml(path: str | Path, *, height_m: float | None = None,
                     pitch_deg: float | None = None, roll_deg: float | None = None,
                     yaw_deg: float | None = None, x_m: float | None = None,
                     y_m: float | None = None, max_range_m: float | None = None,
                     frame_id: str | None = None) -> CameraConfig:
    """A camera from a ROS/OpenCV camera_info YAML file plus its mounting.

    The file holds image_width, image_height, camera_matrix {rows, cols, data},
    distortion_model and distortion_coefficients {data} (rectification/projection matrices are
    ignored), and optionally a ``mounting:`` mapping with any of height_m, pitch_deg, roll_deg,
    yaw_deg, x_m, y_m, max_range_m, frame_id, camera_to_base. Mounting keywords given here
    override the file; whatever neither gives takes the CameraConfig default.

    Raises:
      FsjaxError naming the file and field: unreadable file, missing or ill-typed field,
      non-positive focal length, a mounting from which no ground is visible. Warns when all
      visible ground is beyond max_range_m.
    """
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as error:
        raise FsjaxError(f"{path}: cannot read camera calibration ({error.strerror})") from None
    except yaml.YAMLError as error:
        problem = str(error).splitlines()[0]
        raise FsjaxError(f"{path}: not a valid YAML camera calibration ({problem})") from None
    if not isinstance(data, dict):
        raise FsjaxError(f"{path}: a camera calibration must be a YAML mapping of fields")
    values = _intrinsics(path, data)
    mounting = data.get("mounting") or {}
    if not isinstance(mounting, dict):
        raise FsjaxError(f"{path}: field 'mounting' must be a mapping of "
                         f"{', '.join(MOUNTING_FIELDS)}")
    unknown = sorted(map(str, set(mounting) - set(MOUNTING_FIELDS)))
    if unknown:
        raise FsjaxError(f"{path}: unknown field(s) mounting.{', mounting.'.join(unknown)}; "
                         f"known: {', '.join(MOUNTING_FIELDS)}")
    overrides = dict(height_m=height_m, pitch_deg=pitch_deg, roll_deg=roll_deg, yaw_deg=yaw_deg,
                     x_m=x_m, y_m=y_m, max_range_m=max_range_m, frame_id=frame_id)
    mounting = {**mounting, **{k: v for k, v in overrides.items() if v is not None}}
    if mounting.get("camera_to_base") is not None and not isinstance(
            mounting["camera_to_base"], (list, tuple)):
        raise FsjaxError(f"{path}: field 'mounting.camera_to_base' must be a list of 16 numbers")
    try:
        camera = from_dict(CameraConfig, {**values, **mounting}, where=f"{path}: mounting")
    except FsjaxError as error:
        message = str(error)
        if not message.startswith(str(path)):
            message = f"{path}: {message}"
        raise FsjaxError(message) from None
    check_ground_visible(camera, where=str(path))
    return camera


def camera_for_frames(width: int, height: int, calibration: str | Path | None = None,
                      log=lambda line: print(line, file=sys.stderr), **mounting) -> CameraConfig:
    """The camera for ``width x height`` frames: the ``calibration`` YAML (scaled to the frames
    when only the resolution differs, same aspect ratio) or, without one, the documented
    default camera (:meth:`CameraConfig.default_for`); ``mounting`` keywords (height_m,
    pitch_deg, ...) override either. ``log`` gets one line saying which camera was chosen when
    that is not simply the file as it stands."""
    mounting = {k: v for k, v in mounting.items() if v is not None}
    if calibration is None:
        camera = CameraConfig.default_for(width, height, **mounting)
        check_ground_visible(camera, where="mounting flags")
        log(f"fsjax: no --camera given: using the default camera for {width}x{height} "
            f"(fx = fy = {camera.fx:g} px, centred, no distortion, {camera.height_m:g} m high, "
            f"pitched {camera.pitch_deg:g} deg down; see CameraConfig)")
        return camera
    camera = load_camera_yaml(calibration, **mounting)
    if (camera.width, camera.height) != (width, height):
        log(f"fsjax: {calibration}: calibration scaled from {camera.width}x{camera.height} to "
            f"the frames' {width}x{height}")
        camera = scaled_to_frames(camera, width, height, where=str(calibration))
    return camera


def scaled_to_frames(camera: CameraConfig, width: int, height: int,
                     where: str = "calibration") -> CameraConfig:
    """``camera`` for ``width x height`` frames: itself, or rescaled when only the resolution
    differs (the same aspect ratio within 1 %); FsjaxError naming ``where`` otherwise."""
    if (camera.width, camera.height) == (width, height):
        return camera
    if abs(camera.width * height - camera.height * width) > 0.01 * camera.height * width:
        raise FsjaxError(f"{where}: calibrated for {camera.width}x{camera.height} images but the "
                         f"frames are {width}x{height} (another aspect ratio); calibrate the "
                         f"camera at the frames' size")
    return camera.scaled_to(width, height)
