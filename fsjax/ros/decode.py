"""Incoming ROS messages -> what the pipeline takes: ``sensor_msgs/Image`` and
``sensor_msgs/CompressedImage`` -> an RGB frame, ``sensor_msgs/CameraInfo`` -> a
:class:`~fsjax.config.CameraConfig`.

Both read only the message's fields (an rclpy message, a rosbags one or any object with the
same attributes) and raise :class:`~fsjax.errors.FsjaxError` with one line naming the field
and the problem for anything they cannot use, so a node can log it and go on.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from fsjax.calibration import scaled_to_frames
from fsjax.config import CameraConfig, check_camera_matrix, check_distortion
from fsjax.errors import FsjaxError

# encoding -> (channels, bytes per channel, channel order to RGB, or None for grey)
ENCODINGS = {
    "rgb8": (3, 1, (0, 1, 2)), "bgr8": (3, 1, (2, 1, 0)),
    "rgba8": (4, 1, (0, 1, 2)), "bgra8": (4, 1, (2, 1, 0)),
    "mono8": (1, 1, None), "8UC1": (1, 1, None),
    "mono16": (1, 2, None), "16UC1": (1, 2, None),
}


def _size(msg, where: str) -> tuple[int, int]:
    height, width = int(msg.height), int(msg.width)
    if height < 1 or width < 1:
        raise FsjaxError(f"{where}: width x height must be positive, got {width}x{height}")
    return height, width


def image_to_rgb(msg: Any) -> np.ndarray:
    """A ``sensor_msgs/Image`` as an ``(H, W, 3) uint8`` RGB frame.

    Encodings: rgb8, bgr8, rgba8, bgra8 (alpha dropped), mono8 / 8UC1 (grey to three channels),
    mono16 / 16UC1 (scaled to 8 bits: value * 255 / 65535, either byte order). Rows may be
    padded (``step`` > width * pixel bytes).
    """
    encoding = str(msg.encoding)
    if encoding not in ENCODINGS:
        raise FsjaxError(f"image: encoding {encoding!r} is not supported (use one of "
                         f"{', '.join(ENCODINGS)})")
    channels, depth, order = ENCODINGS[encoding]
    height, width = _size(msg, "image")
    step, row_bytes = int(msg.step), width * channels * depth
    if step < row_bytes:
        raise FsjaxError(f"image: step {step} is less than width x pixel bytes ({row_bytes}) "
                         f"for {encoding}")
    data = np.frombuffer(msg.data, np.uint8)
    if data.size < step * height:
        raise FsjaxError(f"image: data has {data.size} bytes, fewer than step x height "
                         f"({step} x {height} = {step * height})")
    rows = data[:step * height].reshape(height, step)[:, :row_bytes]
    if depth == 2:
        dtype = ">u2" if msg.is_bigendian else "<u2"
        return _grey16_to_rgb(np.ascontiguousarray(rows).view(dtype).reshape(height, width))
    pixels = rows.reshape(height, width, channels)
    if order is None:
        return np.repeat(pixels, 3, axis=2)
    return np.ascontiguousarray(pixels[..., list(order)])


def _grey16_to_rgb(wide: np.ndarray) -> np.ndarray:
    grey = np.round(wide.astype(np.float32) * (255.0 / 65535.0)).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=2)


COMPRESSED_CODECS = ("jpeg", "jpg", "png")


def compressed_to_rgb(msg: Any) -> np.ndarray:
    """A ``sensor_msgs/CompressedImage`` (jpeg or png) as an ``(H, W, 3) uint8`` RGB frame.

    ``format`` as image_transport writes it: ``"jpeg"``, ``"png"``, or ``"<encoding>; <codec>
    compressed <encoding>"`` (``"rgb8; jpeg compressed bgr8"``); empty: the data decides. The
    bytes decode to BGR unless the format says ``compressed rgb...`` (the publisher encoded an
    RGB array as is). Grey images go to three channels, 16-bit ones scaled as mono16. Depth
    (``compressedDepth``) is not an image the network reads.
    """
    import cv2

    text = str(msg.format).strip().lower()
    codec = next((c for c in COMPRESSED_CODECS if c in text.replace(";", " ").split()), None)
    if "compresseddepth" in text or (text and codec is None):
        raise FsjaxError(f"compressed image: format {msg.format!r} is not supported (use jpeg "
                         f"or png, e.g. 'jpeg' or 'rgb8; jpeg compressed bgr8')")
    data = np.frombuffer(bytes(msg.data), np.uint8)
    if data.size == 0:
        raise FsjaxError("compressed image: field 'data' is empty")
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise FsjaxError(f"compressed image: field 'data' ({data.size} bytes) does not decode "
                         f"as {codec or 'jpeg or png'}")
    if image.dtype == np.uint16:
        if image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY if image.shape[2] == 4
                                 else cv2.COLOR_BGR2GRAY)
        return _grey16_to_rgb(image)
    if image.dtype != np.uint8:
        raise FsjaxError(f"compressed image: decodes to {image.dtype} pixels, not 8 or 16 bit")
    if image.ndim == 2:
        return np.repeat(image[..., None], 3, axis=2)
    in_rgb = "compressed rgb" in text
    if image.shape[2] == 4:
        return np.ascontiguousarray(image[..., :3] if in_rgb else image[..., 2::-1])
    return np.ascontiguousarray(image if in_rgb else image[..., ::-1])


def camera_from_info(msg: Any, **mounting: Any) -> CameraConfig:
    """A ``sensor_msgs/CameraInfo`` (K, D, distortion_model, width, height) as a camera with
    the given mounting (height_m, pitch_deg, ... as in CameraConfig).

    K and D get the same checks as a calibration file (:func:`fsjax.config.check_camera_matrix`,
    :func:`fsjax.config.check_distortion`), plus a principal point inside the image. Raises
    FsjaxError for a non-positive focal length or principal point outside the image (zeros in
    K: an uncalibrated driver), a skewed K, an unknown distortion model, or a zero width / height.
    """
    height, width = _size(msg, "camera_info")
    fx, fy, cx, cy = check_camera_matrix(list(msg.k), "K", prefix="camera_info: ")
    if not (0 < cx < width and 0 < cy < height):  # zeros here: an uncalibrated driver
        raise FsjaxError(f"camera_info: K's principal point ({cx:g}, {cy:g}) is outside "
                         f"the {width}x{height} image")
    d = [float(v) for v in msg.d]
    if not any(d):
        model, d = "none", ()
    else:
        model, d = check_distortion(str(msg.distortion_model), d, "D", prefix="camera_info: ")
    return CameraConfig(width=width, height=height, fx=fx, fy=fy, cx=cx, cy=cy,
                        distortion_model=model, distortion=d, **mounting)


def camera_for_frame(camera: CameraConfig, width: int, height: int) -> CameraConfig:
    """``camera`` for ``width x height`` frames: itself, or rescaled when only the resolution
    differs (same aspect ratio within 1 %); FsjaxError for another aspect ratio."""
    return scaled_to_frames(camera, width, height, where="image")


def stamp_ns(header: Any) -> int:
    """A header's stamp as integer nanoseconds."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def yaw_of(quaternion: Any) -> float:
    """Rotation about z of a ``geometry_msgs/Quaternion`` (x, y, z, w), radians."""
    x, y, z, w = (float(quaternion.x), float(quaternion.y), float(quaternion.z),
                  float(quaternion.w))
    return float(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))
