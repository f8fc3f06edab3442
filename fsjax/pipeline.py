"""The whole per-frame chain as one jit-compiled function: frames -> freespace -> border -> 3D.

frames ``(B, H, W, 3) uint8`` -> :func:`fsjax.preprocess.preprocess` (bottom 2/3, S x S, aux
input) -> :class:`~fsjax.model.FreespaceNet` -> freespace map (argmax, from the free margin of
the logits) -> border points
(:mod:`fsjax.border`: polar, vertical or contour) -> each border point through the crop/resize
back to image pixels and onto the ground (:func:`fsjax.geometry.model_pixels_to_ground`, the
pinhole model plus the camera's mounting) -> every point gets the frame's blur factor as its
intensity (the variance of |Laplacian| of the whole frame's greyscale, at frame resolution,
times ``blur_scale``; :func:`fsjax.pointcloud.intensity_from_blur`).

Undistortion. Undistorting a frame is host-side OpenCV work (:class:`fsjax.preprocess.Undistorter`)
and is done, when the camera has distortion, *before* the frames reach this function, with the
undistorted image keeping the camera matrix (``new_K`` = K, the Undistorter's default). The
projection then treats border pixels as ideal pinhole pixels (``frames_undistorted=True``, the
default and the paper's pipeline). Pass ``frames_undistorted=False`` to feed raw frames instead:
the border pixels are then undistorted point-wise (Newton's method) before the projection. Either
way the camera's width x height must equal the frames' (use ``CameraConfig.scaled_to``).

:func:`make_frame_fn` is the single-frame function; :func:`make_pipeline` is its ``jax.vmap``
over a batch, jitted (compiled once per frame shape and batch size).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from fsjax import border as border_lib
from fsjax import geometry, preprocess, tta as tta_lib
from fsjax.config import CameraConfig, ModelConfig
from fsjax.checks import check_integer
from fsjax.errors import FsjaxError
from fsjax.model import FreespaceNet
from fsjax.pointcloud import intensity_from_blur

DEFAULT_POINTS = 64


class PipelineOutput(NamedTuple):
    """What one frame (or, with a leading ``B`` axis on every field, a batch) yields.

    Attributes:
      free: ``(S, S) bool`` freespace map in the model frame (the S x S view of the frame's
        bottom ``keep`` rows): ``margin > 0``.
      uv: ``(n, 2) float32`` border points (u, v) in model-frame pixels.
      border_valid: ``(n,) bool`` the border method's validity mask.
      hit: ``(n,) bool`` a real border (an obstacle pixel was met), not a "no return".
      points: ``(n, 3) float32`` base-frame ground points, metres (0 where invalid).
      point_valid: ``(n,) bool`` the border point is valid and its ray meets the ground
        within the camera's max range.
      intensity: ``(n,) float32`` the frame's blur intensity on valid points, 0 elsewhere.
      blur: ``() float32`` the frame's blur factor (variance of |Laplacian|).
      margin: ``(S, S) float32`` the free margin (:func:`fsjax.preprocess.free_margin`);
        :func:`fsjax.visualize.free_to_frame` maps it to the frame pixels evaluation scores.
    """

    free: jax.Array
    uv: jax.Array
    border_valid: jax.Array
    hit: jax.Array
    points: jax.Array
    point_valid: jax.Array
    intensity: jax.Array
    blur: jax.Array
    margin: jax.Array


def _check_options(method: str, n_points: int, blur_scale: float) -> None:
    if method not in border_lib.METHODS:
        raise FsjaxError(f"pipeline: border method must be one of "
                         f"{', '.join(border_lib.METHODS)}, got {method!r}")
    minimum = 2 if method == "polar" else 1
    check_integer(n_points, "pipeline: field 'n_points' (border points per frame)", minimum)
    if isinstance(blur_scale, bool) or not isinstance(blur_scale, (int, float)) \
            or not blur_scale >= 0:
        raise FsjaxError(f"pipeline: blur_scale must be a number >= 0, got {blur_scale!r}")


def _stages(model_config: ModelConfig, camera: CameraConfig, method: str, n_points: int,
            blur_scale: float, frames_undistorted: bool,
            max_range_px: float | None, apply: Callable | None = None,
            tta: str = "none") -> tuple[Callable, Callable]:
    """The pipeline's two stages: ``network(variables, frames (B,H,W,3)) -> margin (B,S,S)``
    on a whole batch, and ``navigate(margin (S,S), frame (H,W,3)) -> PipelineOutput`` per frame."""
    _check_options(method, n_points, blur_scale)
    tta_lib.check_tta(tta)
    model = FreespaceNet(model_config)
    size, keep = model_config.size, model_config.keep

    def network(variables, frames):
        if frames.ndim != 4 or frames.shape[-1] != 3:
            raise FsjaxError(f"pipeline: expected (B, H, W, 3) frames, got shape {frames.shape}")
        if tuple(frames.shape[1:3]) != (camera.height, camera.width):
            raise FsjaxError(f"pipeline: frames are {frames.shape[2]}x{frames.shape[1]} but the "
                             f"camera is calibrated for {camera.width}x{camera.height}; use "
                             f"CameraConfig.scaled_to")
        logits = tta_lib.frame_logits(model, variables, frames.astype(jnp.uint8), tta, apply)
        return preprocess.free_margin(logits)

    def navigate(margin, frame) -> PipelineOutput:
        free = margin > 0  # the argmax
        found = border_lib.border_points(free, method, n_points, max_range_px=max_range_px)
        points, point_valid = geometry.model_pixels_to_ground(
            found.uv, found.valid, camera, size, keep, distorted=not frames_undistorted)
        blur = preprocess.blur_factor(preprocess.to_grey(frame.astype(jnp.uint8)))
        intensity = jnp.where(point_valid, intensity_from_blur(blur, blur_scale), 0.0)
        return PipelineOutput(free, found.uv, found.valid, found.hit, points, point_valid,
                              intensity, blur, margin)

    return network, navigate


def make_frame_fn(model_config: ModelConfig, camera: CameraConfig, method: str = "polar",
                  n_points: int = DEFAULT_POINTS, blur_scale: float = 1.0,
                  frames_undistorted: bool = True,
                  max_range_px: float | None = None, network: Callable | None = None,
                  tta: str = "none") -> Callable:
    """The single-frame pipeline ``(variables, frame (H, W, 3) uint8) -> PipelineOutput``.

    Pure and not jitted. All arguments here are static. To run many frames, use
    :func:`make_pipeline`, which runs the network once on the whole batch.

    Args:
      model_config: the network (its ``size`` is S; it sees its ``keep`` of the rows).
      camera: calibration and mounting; width x height must be the frames' size.
      method: "polar" (the paper's choice), "vertical" or "contour".
      n_points: border points per frame.
      blur_scale: intensity = blur factor * blur_scale.
      frames_undistorted: True when frames were undistorted (same K) before this function or
        the camera has no distortion; False to undistort the border pixels here.
      max_range_px: polar/vertical no-return range in model pixels (see fsjax.border).
      network: ``(variables, image, aux) -> logits``, where the network runs (default
        ``FreespaceNet(model_config).apply``; a :class:`fsjax.runtime.Predictor`'s ``apply``
        runs it on another runtime or precision, the rest of the pipeline unchanged).
      tta: "none" or "flip" (average with the mirrored frame, :mod:`fsjax.tta`; 2x the network).
    """
    network, navigate = _stages(model_config, camera, method, n_points, blur_scale,
                                frames_undistorted, max_range_px, network, tta)

    def frame_fn(variables, frame) -> PipelineOutput:
        if frame.ndim != 3 or frame.shape[-1] != 3:
            raise FsjaxError(f"pipeline: expected an (H, W, 3) frame, got shape {frame.shape}")
        return navigate(network(variables, frame[None])[0], frame)

    return frame_fn


def make_pipeline(model_config: ModelConfig, camera: CameraConfig, method: str = "polar",
                  n_points: int = DEFAULT_POINTS, blur_scale: float = 1.0,
                  frames_undistorted: bool = True,
                  max_range_px: float | None = None, network: Callable | None = None,
                  tta: str = "none") -> Callable:
    """The batched pipeline, jitted: ``(variables, frames (B, H, W, 3) uint8) -> PipelineOutput``
    with a leading ``B`` axis on every field (see :class:`PipelineOutput`); arguments as
    :func:`make_frame_fn`.

    The network runs once on the whole batch, so it picks the kernels ``fsjax bench`` picks at
    that batch size (a ``vmap`` would show it batch 1); the border and the projection are
    ``vmap``-ed per frame. Each frame's result does not depend on the others in its batch. The
    returned function has ``.lower`` for ahead-of-time compilation.
    """
    network, navigate = _stages(model_config, camera, method, n_points, blur_scale,
                                frames_undistorted, max_range_px, network, tta)
    return jax.jit(lambda variables, frames: jax.vmap(navigate)(network(variables, frames), frames))


def freeze(pipeline_fn: Callable, variables) -> Callable:
    """``frames -> PipelineOutput``: a pipeline from :func:`make_pipeline` with the weights
    frozen in, jitted (has ``.lower``). XLA then does the weight-only work once at compile
    time (see :func:`fsjax.model.inference_fn`); use it while the weights stay fixed."""
    return jax.jit(lambda frames: pipeline_fn(variables, frames))


def undistorter_for(camera: CameraConfig) -> preprocess.Undistorter | None:
    """The host-side Undistorter that makes frames fit ``frames_undistorted=True``, or None
    when the camera has no distortion. It keeps the camera matrix (new_K = K)."""
    if camera.distortion_model == "none" or not any(camera.distortion):
        return None
    matrix = [[camera.fx, 0.0, camera.cx], [0.0, camera.fy, camera.cy], [0.0, 0.0, 1.0]]
    return preprocess.Undistorter(matrix, camera.coefficients, camera.distortion_model)
