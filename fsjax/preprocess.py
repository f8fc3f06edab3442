"""Frame preprocessing: crop, resize, normalise, greyscale, gradient filters, blur factor.

The network input (docs/DESIGN.md, "Input"): the undistorted RGB frame's bottom 2/3, resized to
S x S (S a multiple of 16, default 224), scaled from [0, 255] to [-1, 1]. The auxiliary input
("Auxiliary input"): |Sobel X|, |Sobel Y| and |Laplacian| of the resized frame's greyscale,
saturated at 255 like OpenCV's ``convertScaleAbs``, 2x2-mean downsampled to S/2 x S/2 and
scaled to [-1, 1].

Everything except :class:`Undistorter` is a pure JAX function that accepts one image or any
number of leading batch axes (``(..., H, W, C)``), and composes under ``jit`` and ``vmap``.
Arguments that fix output shapes (``size``, ``keep``) must be static under ``jit``::

    image, aux = jax.jit(preprocess, static_argnames=("size", "keep"))(frames, size=224)

:class:`Undistorter` is host-side OpenCV (remap tables cached per image size); run it on
each decoded frame before :func:`preprocess`.
"""

from __future__ import annotations

import functools
from typing import Sequence

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from fsjax.config import DEFAULT_KEEP, check_camera_matrix, opencv_distortion
from fsjax.checks import check_integer
from fsjax.errors import FsjaxError

DEFAULT_SIZE = 224

# cv2.cvtColor(RGB2GRAY) on uint8 in OpenCV 5: (9798 R + 19235 G + 3735 B + 2^14) >> 15, i.e.
# the 0.299/0.587/0.114 weights in 15-bit fixed point, rounded (OpenCV 4 used 14 bits and can
# differ by 1 grey level). Every partial sum is an integer below 2^24, so float32 computes it
# exactly for integer input.
_GREY_WEIGHTS = (9798.0, 19235.0, 3735.0)
_GREY_SHIFT = 32768.0

# Cross-correlation kernels (as cv2.filter2D applies them; lax convs do not flip).
SOBEL_X_KERNEL = np.array([[-1, 0, 1], [-2, 0, 2], [-1, 0, 1]], np.float32)
SOBEL_Y_KERNEL = SOBEL_X_KERNEL.T.copy()
LAPLACIAN_KERNEL = np.array([[0, 1, 0], [1, -4, 1], [0, 1, 0]], np.float32)  # cv2 ksize=1


# --------------------------------------------------------------------------- geometry of frames

def crop_top(height: int, keep: float = DEFAULT_KEEP) -> int:
    """The first row of a ``height``-row frame that the model sees.

    The crop rule, defined here only: the bottom ``max(1, round(height * keep))`` rows are
    kept (the rest is above the horizon in the paper's setting). Training data, inference,
    evaluation's inverse (:func:`logits_to_frame`) and the camera geometry all use this.
    """
    if not 0.0 < keep <= 1.0:
        raise FsjaxError(f"preprocess: 'keep' must be a fraction in (0, 1], got {keep!r}")
    return height - max(1, int(round(height * keep)))


def crop_bottom(frames: jax.Array, keep: float = DEFAULT_KEEP) -> jax.Array:
    """The bottom ``keep`` fraction of the rows (the part of the frame below the horizon).

    Args:
      frames: ``(..., H, W, C)`` any dtype.
      keep: static fraction of rows to keep, in (0, 1]; rows from :func:`crop_top` on are kept.

    Returns:
      ``(..., H - crop_top(H, keep), W, C)``, same dtype.
    """
    return frames[..., crop_top(frames.shape[-3], keep):, :, :]


def crop_bottom_mask(masks: jax.Array, keep: float = DEFAULT_KEEP) -> jax.Array:
    """:func:`crop_bottom` for label maps: ``(..., H, W)`` -> ``(..., H - crop_top(H), W)``."""
    return masks[..., crop_top(masks.shape[-2], keep):, :]


def _check_size(size: int) -> int:
    return check_integer(size, "preprocess: field 'size'")


# Fixed-point bits of the resize weights for uint8 input, rows then columns. Integer sums are
# exact in any order, so the result does not depend on batching, fusion or device; the total
# 255 * 2^(12 + 11) still fits int32. (OpenCV's bilinear resize also uses 11-bit weights.)
_ROW_BITS, _COL_BITS = 12, 11


@functools.lru_cache(maxsize=64)
def _resize_taps(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray]:
    """Source indices and weights of an antialiased bilinear resize along one axis.

    The triangle kernel of jax.image.resize(..., "linear", antialias=True): half-pixel centres,
    the kernel widened by n_in / n_out when shrinking, taps outside the image dropped and the
    rest renormalised. Returns ``(n_out, T)`` int32 indices and ``(n_out, T)`` float64 weights.
    """
    support = max(1.0, n_in / n_out)  # kernel half-width in input pixels
    centres = (np.arange(n_out) + 0.5) * (n_in / n_out) - 0.5
    n_taps = int(np.ceil(2 * support)) + 1
    taps = np.floor(centres - support)[:, None] + 1 + np.arange(n_taps)
    weights = np.maximum(0.0, 1.0 - np.abs(taps - centres[:, None]) / support)
    weights[(taps < 0) | (taps >= n_in)] = 0.0
    weights /= weights.sum(axis=1, keepdims=True)
    return np.clip(taps, 0, n_in - 1).astype(np.int32), weights


def _fixed_point(weights: np.ndarray, bits: int) -> np.ndarray:
    """Weights as integers summing to exactly 2^bits per row (the rounding slack on the largest)."""
    fixed = np.round(weights * 2 ** bits).astype(np.int64)
    rows = np.arange(len(fixed))
    fixed[rows, weights.argmax(axis=1)] += 2 ** bits - fixed.sum(axis=1)
    return fixed.astype(np.int32)


def _resample_axis(x: jax.Array, axis: int, size: int, bits: int | None) -> jax.Array:
    """Weighted sum of gathered taps along ``axis`` (int32 weights when ``bits`` is given)."""
    indices, weights = _resize_taps(x.shape[axis], size)
    weights = _fixed_point(weights, bits) if bits is not None else weights.astype(np.float32)
    trailing = (1,) * (x.ndim - axis - 1)  # broadcast the per-output weight over later axes
    out = None
    for tap in range(indices.shape[1]):
        term = jnp.take(x, indices[:, tap], axis=axis) * weights[:, tap].reshape((size,) + trailing)
        out = term if out is None else out + term
    return out


def resize(frames: jax.Array, size: int) -> jax.Array:
    """Bilinear resize to ``size x size`` (antialiased when shrinking, half-pixel centres).

    The kernel is that of ``jax.image.resize(method="linear", antialias=True)``. uint8 input
    is resampled in integer fixed point (weights to 2^-12 and 2^-11), so the result is
    bit-identical whatever the batching, ``jit``/``vmap`` or device; float input uses float32
    weights and agrees with that to float rounding only.

    Args:
      frames: ``(..., H, W, C)`` uint8 or float, values in [0, 255].
      size: static output height = width.

    Returns:
      ``(..., size, size, C)`` float32, not rounded.
    """
    size = _check_size(size)
    rows_axis, cols_axis = frames.ndim - 3, frames.ndim - 2
    if frames.dtype == jnp.uint8:
        fixed = _resample_axis(frames.astype(jnp.int32), rows_axis, size, _ROW_BITS)
        fixed = _resample_axis(fixed, cols_axis, size, _COL_BITS)
        return fixed.astype(jnp.float32) * (2.0 ** -(_ROW_BITS + _COL_BITS))
    out = _resample_axis(frames.astype(jnp.float32), rows_axis, size, None)
    return _resample_axis(out, cols_axis, size, None)


def _nearest_indices(n_in: int, n_out: int) -> np.ndarray:
    # Source index of each output pixel centre; static, so the gather has fixed shape.
    return np.minimum(((np.arange(n_out) + 0.5) * n_in / n_out).astype(np.int64), n_in - 1)


def resize_mask(masks: jax.Array, size: int) -> jax.Array:
    """Nearest-neighbour resize of label maps to ``size x size`` (labels never mix).

    Args:
      masks: ``(..., H, W)`` integer (e.g. uint8) class indices.
      size: static output height = width.

    Returns:
      ``(..., size, size)``, same dtype as ``masks``.
    """
    size = _check_size(size)
    rows = _nearest_indices(masks.shape[-2], size)
    cols = _nearest_indices(masks.shape[-1], size)
    return jnp.take(jnp.take(masks, rows, axis=-2), cols, axis=-1)


# --------------------------------------------------------------------------- value scaling

def normalize(frames: jax.Array) -> jax.Array:
    """[0, 255] -> [-1, 1], ``(x - 127.5) / 127.5``: ``(...)`` any dtype -> ``(...)`` float32."""
    # Subtract, then multiply: no multiply-add for XLA to fuse into an FMA under jit, so plain
    # and jitted calls round identically (x / 127.5 - 1 would not).
    return (frames.astype(jnp.float32) - 127.5) * (1.0 / 127.5)


def denormalize(frames: jax.Array) -> jax.Array:
    """Inverse of :func:`normalize`: ``(...)`` float in [-1, 1] -> ``(...)`` float32 in [0, 255].

    For an overlay image: ``jnp.clip(jnp.round(denormalize(x)), 0, 255).astype(jnp.uint8)``.
    """
    return (frames.astype(jnp.float32) + 1.0) * 127.5  # add, then multiply: no FMA either


def to_grey(frames: jax.Array) -> jax.Array:
    """Greyscale with OpenCV's weights and rounding (``cv2.cvtColor(RGB2GRAY)``).

    Args:
      frames: ``(..., H, W, 3)`` uint8 or float in [0, 255], RGB order.

    Returns:
      ``(..., H, W)`` float32, integer-valued in [0, 255]; bit-equal to OpenCV 5 for uint8 (or
      integer-valued) input. For other float input, ``jit`` may fuse the weighted sum into FMAs,
      so a value on a rounding boundary can differ by 1 from the eager result.
    """
    rgb = frames.astype(jnp.float32)
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    weighted = _GREY_WEIGHTS[0] * r + _GREY_WEIGHTS[1] * g + _GREY_WEIGHTS[2] * b
    return jnp.floor((weighted + _GREY_SHIFT / 2) / _GREY_SHIFT)


# --------------------------------------------------------------------------- gradient filters

def _filter3x3_reference(grey: jax.Array, kernels: np.ndarray) -> jax.Array:
    """Cross-correlate ``(..., H, W)`` with ``(3, 3, K)`` kernels -> ``(..., H, W, K)`` float32.

    Borders are reflect-101 (OpenCV's default BORDER_REFLECT_101, numpy's "reflect").
    """
    lead, (height, width) = grey.shape[:-2], grey.shape[-2:]
    images = grey.astype(jnp.float32).reshape((-1, height, width, 1))
    padded = jnp.pad(images, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="reflect")
    out = jax.lax.conv_general_dilated(
        padded, jnp.asarray(kernels[:, :, None, :]), window_strides=(1, 1), padding="VALID",
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
        precision=jax.lax.Precision.HIGHEST)  # no TF32/bf16 passes on GPU: keep exact sums
    return out.reshape(lead + (height, width, kernels.shape[-1]))


def _filter3x3(grey: jax.Array, kernels: np.ndarray) -> jax.Array:
    """Equals :func:`_filter3x3_reference`: each kernel as a sum of shifted copies of the
    padded image, one per non-zero tap (XLA:CPU runs a one-channel convolution of a full
    camera frame about 15x slower). Exact for integer-valued images, as the taps are."""
    height, width = grey.shape[-2:]
    pad = [(0, 0)] * (grey.ndim - 2) + [(1, 1), (1, 1)]
    padded = jnp.pad(grey.astype(jnp.float32), pad, mode="reflect")
    outputs = []
    for k in range(kernels.shape[-1]):
        taps = [float(kernels[i, j, k]) * padded[..., i:i + height, j:j + width]
                for i in range(3) for j in range(3) if kernels[i, j, k] != 0]
        outputs.append(functools.reduce(jnp.add, taps))
    return jnp.stack(outputs, axis=-1)


def sobel_x(grey: jax.Array) -> jax.Array:
    """Signed 3x3 Sobel d/dx (``cv2.Sobel(grey, CV_64F, 1, 0, ksize=3)``).

    ``(..., H, W)`` float -> ``(..., H, W)`` float32; reflect-101 borders.
    """
    return _filter3x3(grey, SOBEL_X_KERNEL[..., None])[..., 0]


def sobel_y(grey: jax.Array) -> jax.Array:
    """Signed 3x3 Sobel d/dy (``cv2.Sobel(grey, CV_64F, 0, 1, ksize=3)``).

    ``(..., H, W)`` float -> ``(..., H, W)`` float32; reflect-101 borders.
    """
    return _filter3x3(grey, SOBEL_Y_KERNEL[..., None])[..., 0]


def laplacian(grey: jax.Array) -> jax.Array:
    """Signed 4-neighbour discrete Laplacian (``cv2.Laplacian(grey, CV_64F, ksize=1)``).

    ``(..., H, W)`` float -> ``(..., H, W)`` float32; reflect-101 borders.
    """
    return _filter3x3(grey, LAPLACIAN_KERNEL[..., None])[..., 0]


def convert_scale_abs(x: jax.Array) -> jax.Array:
    """``cv2.convertScaleAbs``: saturate(round(|x|)) -> float32 integer-valued in [0, 255].

    Rounding is half-to-even, like OpenCV's cvRound. Any shape.
    """
    return jnp.clip(jnp.round(jnp.abs(x.astype(jnp.float32))), 0.0, 255.0)


def gradients(grey: jax.Array) -> jax.Array:
    """|Sobel X|, |Sobel Y|, |Laplacian| saturated at 255, in one convolution.

    ``(..., H, W)`` float -> ``(..., H, W, 3)`` float32 integer-valued in [0, 255]
    (channels: sobel x, sobel y, laplacian).
    """
    kernels = np.stack([SOBEL_X_KERNEL, SOBEL_Y_KERNEL, LAPLACIAN_KERNEL], axis=-1)
    return convert_scale_abs(_filter3x3(grey, kernels))


def downsample2(images: jax.Array) -> jax.Array:
    """2x2 mean pooling: ``(..., H, W, C)`` with H, W even -> ``(..., H/2, W/2, C)`` float32."""
    *lead, height, width, channels = images.shape
    if height % 2 or width % 2:
        raise FsjaxError(f"preprocess: downsampling needs an even image size, got {height}x{width}")
    blocks = images.astype(jnp.float32).reshape(
        tuple(lead) + (height // 2, 2, width // 2, 2, channels))
    return blocks.mean(axis=(-4, -2))


def aux_input(frames_resized: jax.Array) -> jax.Array:
    """The network's auxiliary input from the cropped, resized frame.

    round to grey levels -> greyscale -> |Sobel X|, |Sobel Y|, |Laplacian| (convertScaleAbs)
    -> 2x2 mean -> [-1, 1].

    Float input is first rounded to integer levels, as in the reference OpenCV pipeline (uint8
    resize, then cvtColor and Sobel); that also keeps :func:`to_grey` exact, so the result is
    bit-identical under ``jit`` and ``vmap`` for any input.

    Args:
      frames_resized: ``(..., S, S, 3)`` uint8 or float in [0, 255] (not normalised), RGB.

    Returns:
      ``(..., S/2, S/2, 3)`` float32 in [-1, 1].
    """
    if jnp.issubdtype(frames_resized.dtype, jnp.floating):
        frames_resized = jnp.round(frames_resized)
    return normalize(downsample2(gradients(to_grey(frames_resized))))


def crop_and_resize(frames: jax.Array, size: int, keep: float = DEFAULT_KEEP) -> jax.Array:
    """The model's view of a frame: ``resize(crop_bottom(frames, keep), size)``.

    The one path every frame takes to the network, in training (:func:`fsjax.data.prepare`)
    as in inference (:func:`preprocess`). ``(..., H, W, 3)`` uint8 -> ``(..., S, S, 3)``
    float32 in [0, 255], not rounded.
    """
    return resize(crop_bottom(frames, keep), size)


def crop_and_resize_labels(labels: jax.Array, size: int, keep: float = DEFAULT_KEEP) -> jax.Array:
    """:func:`crop_and_resize` for label maps (nearest neighbour): ``(..., H, W)`` ->
    ``(..., S, S)``, same dtype."""
    return resize_mask(crop_bottom_mask(labels, keep), size)


def free_margin(logits: jax.Array) -> jax.Array:
    """``(..., 2)`` logits -> ``(...)`` float32 free margin, logit 1 - logit 0: free where > 0
    (the argmax, :func:`fsjax.model.freespace_map`)."""
    return (logits[..., 1] - logits[..., 0]).astype(jnp.float32)


def to_frame(free: jax.Array, frame_hw: tuple[int, int], keep: float = DEFAULT_KEEP) -> jax.Array:
    """The inverse of :func:`crop_and_resize` for a model-frame map: ``(..., S, S)`` ->
    ``(..., H, W)`` bool at frame resolution, the rows above the crop (:func:`crop_top`) not free.

    A float map is a prediction's :func:`free_margin`: resized bilinearly to the crop, then
    thresholded at 0, so evaluation, overlays and the pipeline's frame maps agree pixel for
    pixel. A bool or integer map is a mask (a label, or a prediction without its margin):
    resized nearest, as :func:`crop_and_resize_labels` resizes labels, so classes never mix.
    """
    height, width = frame_hw
    top = crop_top(height, keep)
    free = jnp.asarray(free)
    if jnp.issubdtype(free.dtype, jnp.floating):
        margin = jax.image.resize(free.astype(jnp.float32),
                                  (*free.shape[:-2], height - top, width), method="linear")
        inside = margin > 0
    else:
        rows = _nearest_indices(free.shape[-2], height - top)
        cols = _nearest_indices(free.shape[-1], width)
        inside = jnp.take(jnp.take(free, rows, axis=-2), cols, axis=-1) != 0
    return jnp.pad(inside, [(0, 0)] * (free.ndim - 2) + [(top, 0), (0, 0)])


def logits_to_frame(logits: jax.Array, frame_hw: tuple[int, int],
                    keep: float = DEFAULT_KEEP) -> jax.Array:
    """``(B, S, S, 2)`` logits -> ``(B, H, W)`` uint8 freespace map of the original frame
    (:func:`to_frame` of their :func:`free_margin`): what evaluation scores."""
    return to_frame(free_margin(logits), frame_hw, keep).astype(jnp.uint8)


def preprocess(frames: jax.Array, size: int = DEFAULT_SIZE,
               keep: float = DEFAULT_KEEP) -> tuple[jax.Array, jax.Array]:
    """Undistorted frames -> (network image, auxiliary input). ``size`` and ``keep`` are static.

    Args:
      frames: ``(..., H, W, 3)`` uint8 RGB, already undistorted (see :class:`Undistorter`).
      size: model input size S, a multiple of 16.
      keep: fraction of rows kept from the bottom (the paper: 2/3).

    Returns:
      image: ``(..., S, S, 3)`` float32 in [-1, 1]: ``normalize(crop_and_resize(frames))``.
      aux: ``(..., S/2, S/2, 3)`` float32 in [-1, 1]: :func:`aux_input` of that resized frame.
    """
    size = _check_size(size)
    if size % 16:
        raise FsjaxError(f"preprocess: 'size' must be a multiple of 16, got {size}")
    resized = crop_and_resize(frames, size, keep)
    return normalize(resized), aux_input(resized)


def blur_factor(grey: jax.Array) -> jax.Array:
    """The paper's blur factor: per-image variance of |4-neighbour Laplacian| (higher = sharper).

    Args:
      grey: ``(..., H, W)`` float or uint8 greyscale in [0, 255] (e.g. :func:`to_grey`).

    Returns:
      ``(...)`` float32, one value per image.
    """
    return jnp.var(jnp.abs(laplacian(grey)), axis=(-2, -1))


# --------------------------------------------------------------------------- undistortion (host)

def _camera_matrix(value, field: str) -> np.ndarray:
    fx, fy, cx, cy = check_camera_matrix(value, field)
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


class Undistorter:
    """Host-side OpenCV undistortion of frames, remap tables cached per image size.

    Args:
      K: ``(3, 3)`` (or 9 numbers, row-major) camera matrix of the distorted camera.
      D: distortion coefficients in OpenCV order (k1 k2 p1 p2 [k3 ...]): for OpenCV's "pinhole"
        4, 5, 8, 12 or 14, for its "fisheye" exactly 4 (k1..k4); for a model of
        fsjax.config.DISTORTION_TABLE, as its check_distortion allows.
      model: "pinhole", "fisheye" (OpenCV's names) or a name in fsjax.config.DISTORTION_TABLE
        (plumb_bob, rational_polynomial, equidistant, none).
      new_K: camera matrix of the undistorted image; default ``K``. The geometry stage must
        project with :attr:`camera_matrix`.

    Call it on an ``(H, W, 3)`` or ``(H, W)`` uint8 frame (or a ``(B, H, W, 3)`` stack); it
    returns the undistorted frame, same shape and dtype (pixels seen by no source pixel are 0).
    """

    def __init__(self, K, D: Sequence[float], model: str = "pinhole", new_K=None):
        self.model, coeffs = opencv_distortion(model, D)
        self.K = _camera_matrix(K, "K")
        self.camera_matrix = self.K if new_K is None else _camera_matrix(new_K, "new_K")
        self.D = np.asarray(coeffs, np.float64)
        self._maps: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}

    def maps(self, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
        """The cv2.remap tables (fixed-point CV_16SC2 pair) for ``height x width`` frames."""
        key = (int(height), int(width))
        if key not in self._maps:
            size = (key[1], key[0])  # OpenCV wants (width, height)
            if self.model == "fisheye":
                self._maps[key] = cv2.fisheye.initUndistortRectifyMap(
                    self.K, self.D, np.eye(3), self.camera_matrix, size, cv2.CV_16SC2)
            else:
                self._maps[key] = cv2.initUndistortRectifyMap(
                    self.K, self.D, np.eye(3), self.camera_matrix, size, cv2.CV_16SC2)
        return self._maps[key]

    def __call__(self, frame: np.ndarray) -> np.ndarray:
        """Undistort ``(H, W, C)`` / ``(H, W)`` uint8, or ``(B, H, W, C)`` frame by frame."""
        frame = np.asarray(frame)
        if frame.dtype != np.uint8 or frame.ndim not in (2, 3, 4):
            raise FsjaxError(f"undistort: expected a uint8 (H, W, 3) frame, got "
                             f"{frame.dtype} with shape {frame.shape}")
        if frame.ndim == 4:
            return np.stack([self(f) for f in frame])
        map1, map2 = self.maps(*frame.shape[:2])
        out = cv2.remap(frame, map1, map2, interpolation=cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return out.reshape(frame.shape)  # cv2 drops a trailing channel axis of size 1
