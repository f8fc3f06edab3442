"""Border points of a freespace map: vertical lines, polar rays, contours.

Where free space ends is where the obstacles (and drop-offs) begin. Three ways to sample that
border (docs/DESIGN.md, "Navigation"), each a pure, jit-able function of one
``(H, W)`` map that returns a fixed number of points plus masks:

* :func:`vertical_border` -- ``n`` columns uniformly across the width, the lowest border pixel on
  each (the nearest obstacle straight ahead in that column);
* :func:`polar_border` -- ``n`` rays from the bottom centre at uniform angles over [0, pi], the
  first border pixel on each, like a 2D LIDAR scan;
* :func:`contour_border` -- up to ``n`` pixels on the outer boundary of the free region (the point
  set of OpenCV's ``findContours(RETR_EXTERNAL, CHAIN_APPROX_NONE)``).

Conventions shared by all three:

* input ``free``: ``(H, W)`` bool or integer map, nonzero = free space;
* points ``uv``: ``(n, 2) float32`` pixel coordinates ``(u, v) = (column, row)``, integer-valued
  (pixel centres), always inside the frame, never NaN;
* ``valid (n,) bool``: the point should be used; ``hit (n,) bool``: it is a real border point
  (an obstacle pixel was met), as opposed to a "no return".

The ``*_batch`` variants take ``(B, H, W)`` maps: they are the jitted ``jax.vmap`` of the
single-frame functions. :func:`border_points` picks a method by name and accepts either shape.
Arguments other than ``free`` (``n``, ranges, flags) are static Python values: under ``jax.jit``
close over them or mark them static.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from fsjax.checks import check_integer
from fsjax.errors import FsjaxError

METHODS = ("vertical", "polar", "contour")


class BorderPoints(NamedTuple):
    """Fixed-size border points of one map (or a batch, with a leading ``B`` axis).

    Attributes:
      uv: ``(n, 2) float32`` pixel coordinates (u = column, v = row) of each point.
      valid: ``(n,) bool`` the point is meaningful (a border point, or a "no return" emitted at the
        configured max range).
      hit: ``(n,) bool`` the point is a real border: an obstacle pixel was met there.
    """

    uv: jax.Array
    valid: jax.Array
    hit: jax.Array


# --- argument checks (static values, so they raise at trace time) -------------------------------

def _check_map(free, ndim: int, where: str) -> jax.Array:
    free = jnp.asarray(free)
    if free.ndim != ndim:
        shape = "(B, H, W)" if ndim == 3 else "(H, W)"
        raise FsjaxError(f"{where}: freespace map must have shape {shape}, got {free.shape}")
    return free != 0


def _check_count(n, where: str, minimum: int = 1) -> int:
    return check_integer(n, f"{where}: field 'n'", minimum)


def _check_max_range(max_range_px, where: str) -> float | None:
    if max_range_px is None:
        return None
    if isinstance(max_range_px, bool) or not isinstance(max_range_px, (int, float)) \
            or not max_range_px > 0 or not math.isfinite(max_range_px):
        raise FsjaxError(f"{where}: field 'max_range_px' must be a positive number or None, "
                         f"got {max_range_px!r}")
    return float(max_range_px)


# --- vertical lines -----------------------------------------------------------------------------

def vertical_columns(width: int, n: int) -> np.ndarray:
    """``(n,) int32`` columns the vertical method scans: centres of ``n`` equal bins of the width.

    Column ``i`` is ``floor((i + 1/2) * width / n)``; with ``n > width`` columns repeat.
    """
    i = np.arange(n, dtype=np.int64)
    return (((2 * i + 1) * width) // (2 * n)).astype(np.int32)


def vertical_border(free, n: int, *, max_range_px: float | None = None) -> BorderPoints:
    """Lowest border point on each of ``n`` columns spread uniformly across the width.

    Each column (see :func:`vertical_columns`) is scanned from the bottom row upward; its border
    point is the **first non-free pixel** met, i.e. the lowest obstacle pixel above the free run
    that starts at the bottom row (the bottom row itself when its pixel is not free).

    A column with no non-free pixel is a "no return" (``hit`` False): its point is the top row, with
    ``valid`` False. With ``max_range_px`` set, the scan reaches only ``max_range_px`` rows above
    the bottom row: a border farther up is also a no return, and no returns are emitted with
    ``valid`` True at ``max_range_px`` rows above the bottom (or the top row, whichever is nearer),
    as a LIDAR reports its max range.

    Args:
      free: ``(H, W)`` bool or integer freespace map, nonzero = free.
      n: number of columns (static).
      max_range_px: optional scan length in rows (static), > 0.
    Returns:
      :class:`BorderPoints` with ``uv (n, 2) float32``, ``valid (n,) bool``, ``hit (n,) bool``.
    """
    where = "vertical border"
    free = _check_map(free, 2, where)
    n = _check_count(n, where)
    max_range_px = _check_max_range(max_range_px, where)
    height, width = free.shape
    cols = vertical_columns(width, n)

    # k = rows above the bottom row; the scan covers k <= limit.
    limit = height - 1 if max_range_px is None else min(int(math.floor(max_range_px)), height - 1)
    upward = free[::-1, cols][: limit + 1]                      # (limit + 1, n), row 0 = bottom
    blocked = ~upward
    hit = jnp.any(blocked, axis=0)
    k = jnp.where(hit, jnp.argmax(blocked, axis=0), limit)
    v = (height - 1 - k).astype(jnp.float32)
    uv = jnp.stack([jnp.asarray(cols, jnp.float32), v], axis=-1)
    valid = hit if max_range_px is None else jnp.ones_like(hit)
    return BorderPoints(uv, valid, hit)


# --- polar rays ---------------------------------------------------------------------------------

def polar_angles(n: int) -> np.ndarray:
    """``(n,) float32`` ray angles of the polar method: uniform over [0, pi], both ends included.

    0 points right (+u), pi/2 straight up (-v), pi left (-u). Needs ``n >= 2``.
    """
    n = _check_count(n, "polar border", minimum=2)
    return np.linspace(0.0, np.pi, n).astype(np.float32)


def polar_origin(height: int, width: int) -> tuple[float, float]:
    """The polar rays' origin ``(u, v) = ((W - 1) / 2, H - 1)``: the bottom centre of the frame."""
    return (width - 1) / 2.0, float(height - 1)


def polar_border(free, n: int, *, max_range_px: float | None = None,
                 step_px: float = 1.0) -> BorderPoints:
    """First border point on each of ``n`` rays from the bottom centre, like a 2D LIDAR scan.

    Rays start at :func:`polar_origin` with the angles of :func:`polar_angles`. Each is sampled
    at distances ``0, step_px, 2 step_px, ...`` (``ceil(hypot(H, W) / step_px) + 1`` samples, enough
    to leave any frame) at the nearest pixel (``floor(x + 1/2)``); the border point is the **first
    non-free pixel** sampled (the origin pixel itself when it is not free). ``hit`` is True there.

    A ray that leaves the frame without meeting one is a "no return" (``hit`` False): its point is
    the last pixel sampled inside the frame (on the frame edge), with ``valid`` False. With
    ``max_range_px`` set, samples beyond that distance are ignored too (a farther border is a no
    return), and no returns are emitted with ``valid`` True at the max range or the frame edge,
    whichever is nearer, as a LIDAR reports its max range.

    A step of 1 px can step over an obstacle only one pixel thick along a diagonal; a smaller
    ``step_px`` samples more densely.

    Args:
      free: ``(H, W)`` bool or integer freespace map, nonzero = free.
      n: number of rays (static), >= 2.
      max_range_px: optional max range in pixels (static), > 0.
      step_px: sample spacing along each ray in pixels (static), in (0, 1].
    Returns:
      :class:`BorderPoints` with ``uv (n, 2) float32``, ``valid (n,) bool``, ``hit (n,) bool``.
    """
    where = "polar border"
    free = _check_map(free, 2, where)
    angles = polar_angles(n)
    max_range_px = _check_max_range(max_range_px, where)
    if isinstance(step_px, bool) or not isinstance(step_px, (int, float)) \
            or not 0 < step_px <= 1:
        raise FsjaxError(f"{where}: field 'step_px' must be a number in (0, 1], got {step_px!r}")
    height, width = free.shape
    u0, v0 = polar_origin(height, width)

    samples = int(math.ceil(math.hypot(height, width) / step_px)) + 1
    dist = jnp.arange(samples, dtype=jnp.float32) * step_px                      # (S,)
    cos = jnp.asarray(np.cos(angles.astype(np.float64)), jnp.float32)[:, None]  # (n, 1)
    sin = jnp.asarray(np.sin(angles.astype(np.float64)), jnp.float32)[:, None]
    cols = jnp.floor(u0 + dist * cos + 0.5).astype(jnp.int32)                     # (n, S)
    rows = jnp.floor(v0 - dist * sin + 0.5).astype(jnp.int32)
    inside = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
    if max_range_px is not None:
        inside &= dist <= max_range_px
    sampled = free[jnp.clip(rows, 0, height - 1), jnp.clip(cols, 0, width - 1)]

    blocked = inside & ~sampled
    hit = jnp.any(blocked, axis=1)
    # Sample 0 (the origin) is always inside, so the last inside sample exists.
    last = jnp.max(jnp.where(inside, jnp.arange(samples), 0), axis=1)
    index = jnp.where(hit, jnp.argmax(blocked, axis=1), last)[:, None]
    u = jnp.take_along_axis(cols, index, axis=1)[:, 0]
    v = jnp.take_along_axis(rows, index, axis=1)[:, 0]
    uv = jnp.stack([u, v], axis=-1).astype(jnp.float32)
    valid = hit if max_range_px is None else jnp.ones_like(hit)
    return BorderPoints(uv, valid, hit)


# --- contours -----------------------------------------------------------------------------------

def _any_neighbour(mask: jax.Array, outside_value: bool) -> jax.Array:
    """``(H, W) bool``: some 4-neighbour is in ``mask``; pixels beyond the frame count as
    ``outside_value``."""
    p = jnp.pad(mask, 1, constant_values=outside_value)
    return p[:-2, 1:-1] | p[2:, 1:-1] | p[1:-1, :-2] | p[1:-1, 2:]


def _spread_along(reached: jax.Array, free: jax.Array, axis: int) -> jax.Array:
    """Spread ``reached`` both ways along ``axis`` through runs of non-free pixels.

    A non-free pixel becomes reached when a reached pixel lies on its row (or column) with no free
    pixel in between: running max/min of indices do a whole sweep in one parallel step.
    """
    size = free.shape[axis]
    index = jax.lax.broadcasted_iota(jnp.int32, free.shape, axis)
    last_free = jax.lax.cummax(jnp.where(free, index, -1), axis=axis)
    last_reached = jax.lax.cummax(jnp.where(reached, index, -1), axis=axis)
    next_free = jax.lax.cummin(jnp.where(free, index, size), axis=axis, reverse=True)
    next_reached = jax.lax.cummin(jnp.where(reached, index, size), axis=axis, reverse=True)
    return ~free & ((last_reached > last_free) | (next_reached < next_free))


def outside_background(free) -> jax.Array:
    """``(H, W) bool``: non-free pixels 4-connected to beyond the frame (not inside a hole).

    This is the background OpenCV's border following sees as "outside" (foreground 8-connected,
    background 4-connected). Computed by alternating row and column sweeps in a
    ``lax.while_loop`` until nothing changes; each sweep crosses a whole run, so the number of
    rounds is the number of turns a path from the frame edge needs, not its length.

    Args:
      free: ``(H, W)`` bool or integer freespace map, nonzero = free.
    """
    free = _check_map(free, 2, "outside background")
    edge = _any_neighbour(jnp.zeros_like(free), True)  # pixels with a neighbour beyond the frame
    seed = ~free & edge

    def step(state):
        reached, _ = state
        grown = _spread_along(_spread_along(reached, free, 1), free, 0)
        return grown, jnp.any(grown != reached)

    reached, _ = jax.lax.while_loop(lambda state: state[1], step, (seed, jnp.array(True)))
    return reached


def boundary_mask(free, *, include_holes: bool = False) -> jax.Array:
    """``(H, W) bool``: free pixels on the boundary of the free region.

    A free pixel is on the boundary when a 4-neighbour is outside background
    (:func:`outside_background`) or beyond the frame: the pixels of OpenCV's
    ``findContours(RETR_EXTERNAL, CHAIN_APPROX_NONE)``, so free islands inside obstacles inside
    the free region are left out. With ``include_holes`` any non-free 4-neighbour counts, which
    adds the borders of obstacles surrounded by free space (OpenCV's ``RETR_LIST`` point set).

    Args:
      free: ``(H, W)`` bool or integer freespace map, nonzero = free.
      include_holes: also take the borders of holes in the free region (static).
    """
    free = _check_map(free, 2, "contour border")
    beyond = ~free if include_holes else outside_background(free)
    return free & _any_neighbour(beyond, True)


@functools.lru_cache(maxsize=16)
def _z_order(height: int, width: int) -> np.ndarray:
    """``(H * W,) int32`` raster indices of the pixels in Morton (Z-curve) order."""
    def spread_bits(x: np.ndarray) -> np.ndarray:  # 16-bit x -> bits at even positions
        x = x.astype(np.uint64) & 0xFFFF
        for shift, mask in ((8, 0x00FF00FF), (4, 0x0F0F0F0F), (2, 0x33333333), (1, 0x55555555)):
            x = (x | (x << np.uint64(shift))) & np.uint64(mask)
        return x

    rows, cols = np.divmod(np.arange(height * width), width)
    code = (spread_bits(rows) << np.uint64(1)) | spread_bits(cols)
    order = np.argsort(code, kind="stable").astype(np.int32)
    order.setflags(write=False)
    return order


def contour_border(free, n: int, *, include_holes: bool = False) -> BorderPoints:
    """Up to ``n`` points on the outer boundary of the free region.

    The point set is :func:`boundary_mask` (OpenCV's ``findContours(RETR_EXTERNAL,
    CHAIN_APPROX_NONE)`` pixels; with ``include_holes`` also hole borders). When it has at most
    ``n`` pixels all are returned, ``valid`` marking the first ``count``; the rest are ``(0, 0)``
    with ``valid`` False. When it has more, ``n`` are taken at a uniform stride along the pixels'
    Morton (Z-curve) order, which spreads them evenly over the image (a raster-order stride can
    alias, e.g. take only one side of a rectangle). Points come in that Z order, not along the
    contour.

    ``hit`` is True for valid points with a non-free 4-neighbour inside the frame: a real border,
    as opposed to where the free region is only cut off by the frame edge.

    Args:
      free: ``(H, W)`` bool or integer freespace map, nonzero = free.
      n: number of points (static).
      include_holes: also take the borders of holes in the free region (static).
    Returns:
      :class:`BorderPoints` with ``uv (n, 2) float32``, ``valid (n,) bool``, ``hit (n,) bool``.
    """
    free = _check_map(free, 2, "contour border")
    n = _check_count(n, "contour border")
    height, width = free.shape
    boundary = boundary_mask(free, include_holes=include_holes)

    order = _z_order(height, width)
    ranked = jnp.cumsum(boundary.reshape(-1)[order].astype(jnp.int32))  # (H*W,) running count
    count = ranked[-1]
    stride = jnp.maximum(count, n).astype(jnp.float32) / n
    target = jnp.floor(jnp.arange(n, dtype=jnp.float32) * stride).astype(jnp.int32)
    valid = target < count
    target = jnp.minimum(target, jnp.maximum(count - 1, 0))
    # Position in Z order of the boundary pixel of rank `target` (0-based).
    position = jnp.searchsorted(ranked, target + 1, side="left")
    pixel = jnp.asarray(order)[jnp.minimum(position, height * width - 1)]
    rows, cols = jnp.divmod(pixel, width)
    uv = jnp.where(valid[:, None], jnp.stack([cols, rows], axis=-1), 0).astype(jnp.float32)

    real = free & _any_neighbour(~free, False)
    hit = valid & real.reshape(-1)[pixel]
    return BorderPoints(uv, valid, hit)


# --- batches and dispatch -----------------------------------------------------------------------

@functools.partial(jax.jit, static_argnums=(1, 2, 3))
def _vmapped(free, single, n, options):
    """``jax.vmap`` of ``single(free, n, **options)``, jitted; ``options``: (name, value) pairs.

    One positional, hashable key per configuration, so every batch call with the same options
    reuses one compilation (inside a caller's jit it simply inlines).
    """
    return jax.vmap(functools.partial(single, n=n, **dict(options)))(free)


def vertical_border_batch(free, n: int, *, max_range_px: float | None = None) -> BorderPoints:
    """:func:`vertical_border` over a ``(B, H, W)`` batch (jitted); fields gain a leading ``B``."""
    free = _check_map(free, 3, "vertical border")
    return _vmapped(free, vertical_border, n, (("max_range_px", max_range_px),))


def polar_border_batch(free, n: int, *, max_range_px: float | None = None,
                       step_px: float = 1.0) -> BorderPoints:
    """:func:`polar_border` over a ``(B, H, W)`` batch (jitted); fields gain a leading ``B``."""
    free = _check_map(free, 3, "polar border")
    return _vmapped(free, polar_border, n, (("max_range_px", max_range_px), ("step_px", step_px)))


def contour_border_batch(free, n: int, *, include_holes: bool = False) -> BorderPoints:
    """:func:`contour_border` over a ``(B, H, W)`` batch (jitted); fields gain a leading ``B``."""
    free = _check_map(free, 3, "contour border")
    return _vmapped(free, contour_border, n, (("include_holes", include_holes),))


def border_points(free, method: str, n: int, *, max_range_px: float | None = None,
                  include_holes: bool = False) -> BorderPoints:
    """Border points by method name, for a ``(H, W)`` map or a ``(B, H, W)`` batch.

    A batch goes through the jitted ``*_batch`` variant, a single map through the plain function.

    Args:
      free: ``(H, W)`` or ``(B, H, W)`` bool or integer freespace map(s), nonzero = free.
      method: one of :data:`METHODS`: "vertical", "polar" or "contour" (static).
      n: number of points per map (static).
      max_range_px: no-return range of the vertical and polar methods (static); the contour
        method has no rays and ignores it.
      include_holes: contour method only: also take hole borders (static).
    Returns:
      :class:`BorderPoints`, with a leading ``B`` axis on every field for a batch.
    """
    if method not in METHODS:
        raise FsjaxError(f"border: field 'method' must be one of {', '.join(METHODS)}, "
                         f"got {method!r}")
    ndim = jnp.ndim(free)
    if ndim not in (2, 3):
        raise FsjaxError(f"border: freespace map must have shape (H, W) or (B, H, W), "
                         f"got {jnp.shape(free)}")
    batched = ndim == 3
    if method == "vertical":
        fn = vertical_border_batch if batched else vertical_border
        return fn(free, n, max_range_px=max_range_px)
    if method == "polar":
        fn = polar_border_batch if batched else polar_border
        return fn(free, n, max_range_px=max_range_px)
    fn = contour_border_batch if batched else contour_border
    return fn(free, n, include_holes=include_holes)
