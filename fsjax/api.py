"""Load a trained checkpoint and run it: the two functions most users need first.

Both return jitted functions with the weights frozen in (:func:`fsjax.model.inference_fn`), so
XLA compiles them once per frame shape and does the weight-only work at compile time.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import jax

from fsjax import checkpoint, pipeline
from fsjax.config import CameraConfig
from fsjax.evaluate import make_predict_fn
from fsjax.model import FreespaceNet


def load_predictor(folder: str | Path, kernels=None) -> Callable:
    """``frames (B, H, W, 3) uint8 -> (B, H, W) uint8`` freespace maps (1 = free), at the
    frames' own resolution, from a training run's folder (its ``best/`` checkpoint).

    ``kernels``: see :func:`fsjax.model.select_kernels` (default: the backend's choice).
    """
    config, variables, _ = checkpoint.load_for_inference(Path(folder))
    predict = make_predict_fn(FreespaceNet(config, kernels))
    variables = jax.device_put(variables)
    return jax.jit(lambda frames: predict(variables, frames))


def load_pipeline(folder: str | Path, camera: CameraConfig, method: str = "polar",
                  n_points: int = pipeline.DEFAULT_POINTS, blur_scale: float = 1.0) -> Callable:
    """``frames (B, H, W, 3) uint8 -> PipelineOutput``: the whole system of ``fsjax infer``
    (freespace map, border points, their 3D positions on the ground in the robot's base frame,
    intensities from the blur factor) for frames of ``camera``'s size, already undistorted
    (:func:`fsjax.pipeline.undistorter_for`). See :func:`fsjax.pipeline.make_pipeline`."""
    config, variables, _ = checkpoint.load_for_inference(Path(folder))
    run = pipeline.make_pipeline(config, camera, method, n_points, blur_scale)
    return pipeline.freeze(run, jax.device_put(variables))
