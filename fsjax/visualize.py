"""Pictures for people, drawn with OpenCV (no matplotlib): overlays, bird's-eye plots, panels.

All functions are host-side and return ``uint8`` RGB numpy images (write them with
``cv2.imwrite(path, cv2.cvtColor(image, cv2.COLOR_RGB2BGR))`` or :func:`write_png`).

* :func:`free_to_frame` -- the model-frame freespace map back onto the frame's pixels.
* :func:`overlay` -- the frame with free space tinted green and the border points drawn.
* :class:`BirdsEye` / :func:`birdseye` -- a top-down plot of base-frame points (x forward = up,
  y left = left), 1 m grid, the robot at the bottom centre.
* :func:`input_panels` -- RGB | Sobel X | Sobel Y | Laplacian side by side, the network's inputs.
* :func:`contact_sheet` -- frames, each beside its own bird's-eye plot, in a grid.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import jax.numpy as jnp
import numpy as np

from fsjax import geometry, preprocess
from fsjax.errors import FsjaxError

FREE_TINT = (0, 255, 0)        # RGB green
HIT_COLOR = (255, 40, 40)      # border points that met an obstacle
RANGE_COLOR = (255, 220, 0)    # "no return" points at the max range
POINT_COLOR = (255, 80, 40)


def _frame(frame) -> np.ndarray:
    frame = np.asarray(frame)
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        raise FsjaxError(f"visualize: expected an (H, W, 3) uint8 RGB frame, got {frame.dtype} "
                         f"with shape {frame.shape}")
    return frame


def free_to_frame(free, frame_hw: tuple[int, int], keep: float = preprocess.DEFAULT_KEEP
                  ) -> np.ndarray:
    """``(S, S)`` model-frame map -> ``(H, W) bool`` at frame resolution
    (:func:`fsjax.preprocess.to_frame`): a float free margin (``PipelineOutput.margin``) is
    resampled as evaluation resamples it, a bool mask nearest."""
    return np.asarray(preprocess.to_frame(np.asarray(free), tuple(frame_hw), keep))


def border_to_frame(uv_model, size: int, frame_hw: tuple[int, int],
                    keep: float = preprocess.DEFAULT_KEEP) -> np.ndarray:
    """``(n, 2)`` model-frame border pixels -> ``(n, 2) float32`` frame pixels."""
    return np.asarray(geometry.model_to_image(jnp.asarray(uv_model), size, tuple(frame_hw), keep))


def overlay(frame, free, uv=None, valid=None, hit=None, keep: float = preprocess.DEFAULT_KEEP,
            alpha: float = 0.45, size: int | None = None) -> np.ndarray:
    """The frame with free space tinted green and the border points drawn.

    Args:
      frame: ``(H, W, 3) uint8`` RGB, the frame the model saw.
      free: ``(S, S)`` model-frame map: the pipeline's ``margin`` (then free is what
        evaluation scores) or a bool mask (see :func:`free_to_frame`); or an ``(H, W)`` bool
        frame-size map.
      uv: ``(n, 2)`` border points in model-frame pixels (S from ``free``), or None.
      valid: ``(n,) bool`` which points to draw (None: all).
      hit: ``(n,) bool`` real borders drawn red; other valid points (max range) yellow.
      keep: the crop fraction the pipeline used.
      alpha: tint strength in [0, 1].
      size: model input size S (of ``uv``, and of ``free`` when it is ``(S, S)``); default:
        the side of a ``free`` that is not frame-sized.

    Returns:
      ``(H, W, 3) uint8`` RGB.
    """
    frame = _frame(frame)
    height, width = frame.shape[:2]
    free = np.asarray(free)
    # With size given, an (S, S) map is the model frame even when the frame is S x S too.
    model_frame = free.shape != (height, width) or (size is not None and free.shape == (size, size))
    if size is None:
        if not model_frame and uv is not None:
            raise FsjaxError("visualize: with a frame-size map, give the model size S of uv")
        size = free.shape[0]
    if model_frame:
        free = free_to_frame(free, (height, width), keep)
    out = frame.astype(np.float32)
    out[free] = (1 - alpha) * out[free] + alpha * np.asarray(FREE_TINT, np.float32)
    out = np.clip(np.round(out), 0, 255).astype(np.uint8)
    if uv is None:
        return out
    points = border_to_frame(uv, size, (height, width), keep)
    n = len(points)
    valid = np.ones(n, bool) if valid is None else np.asarray(valid, bool)
    hit = valid if hit is None else np.asarray(hit, bool)
    radius = max(2, round(min(height, width) / 120))
    for (u, v), ok, real in zip(points, valid, hit):
        if ok:
            cv2.circle(out, (int(round(u)), int(round(v))), radius,
                       HIT_COLOR if real else RANGE_COLOR, -1, cv2.LINE_AA)
    return out


class BirdsEye:
    """A top-down plot of base-frame points, drawn incrementally (bounded memory).

    x (forward) points up, y (left) points left; the robot (base origin) sits at the bottom
    centre; grid lines every ``grid_m`` metres; the view spans ``range_m`` metres forward and
    ``range_m`` metres across.

    Args:
      range_m: metres shown ahead of the robot (and across the width).
      size_px: image height = width, pixels.
      grid_m: grid spacing, metres.
    """

    def __init__(self, range_m: float = 10.0, size_px: int = 480, grid_m: float = 1.0):
        if not range_m > 0 or not grid_m > 0 or size_px < 64:
            raise FsjaxError(f"bird's-eye plot: need range_m > 0, grid_m > 0, size_px >= 64, "
                             f"got {range_m}, {grid_m}, {size_px}")
        self.range_m, self.size_px, self.grid_m = float(range_m), int(size_px), float(grid_m)
        self.margin = max(8, size_px // 24)
        self.scale = (size_px - 2 * self.margin) / self.range_m   # pixels per metre
        self.origin = (size_px / 2.0, size_px - self.margin)      # robot, in pixels
        self.count = 0
        self._canvas = self._background()

    @classmethod
    def for_camera(cls, camera, model_size: int, keep: float = preprocess.DEFAULT_KEEP,
                   size_px: int = 480) -> "BirdsEye":
        """A plot spanning the ground the model sees: out to the farthest point of the crop's
        top row (10 % margin), or the camera's max range when part of that row sees beyond it.
        """
        u = np.arange(model_size, dtype=np.float32)
        top_row = np.stack([u, np.zeros_like(u)], axis=-1)
        points, valid = geometry.model_pixels_to_ground(top_row, None, camera, model_size, keep)
        points, valid = np.asarray(points), np.asarray(valid)
        range_m = camera.max_range_m
        if valid.all():
            farthest = float(np.max(np.hypot(points[:, 0], points[:, 1])))
            range_m = min(range_m, math.ceil(11 * farthest) / 10)
        grid_m = 1.0 if range_m > 4 else 0.5
        return cls(range_m, size_px, grid_m)

    def to_pixels(self, points) -> np.ndarray:
        """``(M, 2+)`` base-frame x, y metres -> ``(M, 2) float64`` pixel (col, row)."""
        points = np.asarray(points, np.float64).reshape(-1, np.shape(points)[-1])
        return np.stack([self.origin[0] - points[:, 1] * self.scale,
                         self.origin[1] - points[:, 0] * self.scale], axis=1)

    def _background(self) -> np.ndarray:
        size = self.size_px
        canvas = np.full((size, size, 3), 255, np.uint8)
        lines = int(math.ceil(self.range_m / self.grid_m)) + 1
        for k in range(-lines, lines + 1):
            offset = k * self.grid_m * self.scale
            col = int(round(self.origin[0] + offset))
            row = int(round(self.origin[1] - offset))
            cv2.line(canvas, (col, 0), (col, size - 1), (225, 225, 225), 1)
            cv2.line(canvas, (0, row), (size - 1, row), (225, 225, 225), 1)
        robot = (int(round(self.origin[0])), int(round(self.origin[1])))
        # The robot: a small triangle whose tip is the base origin, pointing forward.
        half = max(3, self.margin // 2)
        triangle = np.array([robot, (robot[0] - half, robot[1] + 2 * half),
                             (robot[0] + half, robot[1] + 2 * half)], np.int32)
        cv2.fillPoly(canvas, [triangle], (60, 60, 60), cv2.LINE_AA)
        cv2.putText(canvas, f"grid {self.grid_m:g} m", (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (90, 90, 90), 1, cv2.LINE_AA)
        return canvas

    def add(self, points, valid=None, color=POINT_COLOR) -> None:
        """Draw the valid ones of ``(M, 3)`` base-frame points."""
        points = np.asarray(points, np.float64).reshape(-1, 3)
        valid = np.ones(len(points), bool) if valid is None else np.asarray(valid, bool).reshape(-1)
        pixels = self.to_pixels(points[valid])
        for col, row in np.round(pixels).astype(np.int64):
            if 0 <= col < self.size_px and 0 <= row < self.size_px:
                cv2.circle(self._canvas, (int(col), int(row)), 2, color, -1, cv2.LINE_AA)
        self.count += int(valid.sum())

    def image(self) -> np.ndarray:
        """``(size_px, size_px, 3) uint8`` RGB, with the number of points drawn."""
        out = self._canvas.copy()
        cv2.putText(out, f"{self.count} points", (6, 34), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (90, 90, 90), 1, cv2.LINE_AA)
        return out


def birdseye(points, valid=None, range_m: float = 10.0, size_px: int = 480) -> np.ndarray:
    """``(M, 3)`` base-frame points (``(M,)`` valid) -> ``(size_px, size_px, 3) uint8`` RGB
    top-down plot (see :class:`BirdsEye`)."""
    plot = BirdsEye(range_m, size_px)
    plot.add(points, valid)
    return plot.image()


def input_panels(frame, labels: bool = False) -> np.ndarray:
    """The frame and its gradient inputs side by side: RGB | |Sobel X| | |Sobel Y| | |Laplacian|.

    The gradients are those of the network's auxiliary input (:func:`fsjax.preprocess.gradients`
    of the greyscale, saturated at 255), here at the frame's own resolution.

    Args:
      frame: ``(H, W, 3) uint8`` RGB.
      labels: write each panel's name in its top-left corner.

    Returns:
      ``(H, 4 W, 3) uint8`` RGB.
    """
    frame = _frame(frame)
    grads = np.asarray(preprocess.gradients(preprocess.to_grey(jnp.asarray(frame))), np.uint8)
    panels = [frame.copy()] + [np.repeat(grads[..., k:k + 1], 3, axis=2) for k in range(3)]
    if labels:
        scale = max(0.4, frame.shape[0] / 600)
        for panel, name in zip(panels, ("RGB", "Sobel X", "Sobel Y", "Laplacian")):
            cv2.putText(panel, name, (6, int(22 * scale) + 4), cv2.FONT_HERSHEY_SIMPLEX, scale,
                        (255, 255, 0), max(1, int(2 * scale)), cv2.LINE_AA)
    return np.concatenate(panels, axis=1)


def contact_sheet(pairs, tile_height: int = 240, per_row: int = 2) -> np.ndarray:
    """Each (overlay, bird's-eye) pair side by side at ``tile_height`` pixels, ``per_row`` pairs
    to a row, rows stacked; a short last row is padded white.

    Args:
      pairs: sequence of ``(overlay, plot)``, each ``(H, W, 3) uint8`` RGB (any sizes).
      tile_height: height of every tile; widths keep each image's aspect ratio.
      per_row: pairs per row.

    Returns:
      ``(rows * tile_height, width, 3) uint8`` RGB, width that of the widest row.
    """
    if not pairs or tile_height < 16 or per_row < 1:
        raise FsjaxError(f"contact sheet: need at least one pair, tile_height >= 16 and "
                         f"per_row >= 1, got {len(pairs)}, {tile_height}, {per_row}")

    def fit(image):
        image = np.asarray(image, np.uint8)
        width = max(1, round(image.shape[1] * tile_height / image.shape[0]))
        return cv2.resize(image, (width, tile_height), interpolation=cv2.INTER_AREA)

    gap = np.full((tile_height, max(2, tile_height // 40), 3), 255, np.uint8)
    tiles = [np.concatenate([fit(a), gap, fit(b), gap, gap], axis=1) for a, b in pairs]
    rows = [np.concatenate(tiles[k:k + per_row], axis=1) for k in range(0, len(tiles), per_row)]
    width = max(row.shape[1] for row in rows)
    rows = [np.pad(row, ((0, 0), (0, width - row.shape[1]), (0, 0)), constant_values=255)
            for row in rows]
    return np.concatenate(rows, axis=0)


def write_png(path: str | Path, image: np.ndarray) -> None:
    """Write an ``(H, W, 3) uint8`` RGB image as PNG; FsjaxError when that fails."""
    path = Path(path)
    if not cv2.imwrite(str(path), cv2.cvtColor(np.asarray(image), cv2.COLOR_RGB2BGR)):
        raise FsjaxError(f"{path}: cannot write PNG file")
