"""Navigation accuracy of border points: how well projected points match a true boundary.

The border points of a freespace map (fsjax.border), projected to the ground (fsjax.geometry),
are what the navigation stack sees. Given the true boundary of the drivable floor -- a set of
polylines on the ground plane, sampled densely, as :func:`fsjax.data.synthetic.scene_boundary`
returns it (``points (M, 3)``, ``valid (M,)``, ``connected (M,)``: sample ``i`` joins ``i + 1``)
-- these pure functions measure, in the ground plane (x, y; metres):

* :func:`distances_to_boundary` -- each projected point's distance to the nearest boundary
  segment (the *error* of that point);
* :func:`boundary_coverage` -- which boundary samples lie within ``tol`` of some projected point
  (the *coverage*: with samples <= 1 cm apart, the covered share of the boundary's length);
* :func:`beyond_dropoff` -- projected points lying more than ``tol`` inside a drop-off region
  (past a ledge line, inside a hole): *false free points*, since the costmap clears the ray up to
  a border point, so such a point tells the robot the floor goes on over the drop;
* :func:`summarize` -- pooled counts -> coverage share, median / 95th-percentile error in cm,
  false-free share (host side, NumPy).

:func:`evaluate_border_methods` composes them over synthetic scenes for each border method and
point budget, with true masks or a model's (the driver behind ``fsjax eval-nav`` and
``experiments/border_methods.py``).
"""

from __future__ import annotations

from typing import Callable, Iterable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from fsjax import border, geometry

TOLERANCE_M = 0.05


def boundary_segments(points: jax.Array, valid: jax.Array, connected: jax.Array
                      ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Boundary samples -> segments: ``(M, 2)`` starts, ``(M, 2)`` ends, ``(M,)`` valid.

    Sample ``i`` starts a segment to ``i + 1`` where ``connected[i]``; otherwise it is a
    degenerate segment (a lone point), so every valid sample is covered.
    """
    xy = jnp.asarray(points)[..., :2]
    nxt = jnp.roll(xy, -1, axis=-2)
    end = jnp.where(jnp.asarray(connected)[..., None], nxt, xy)
    return xy, end, jnp.asarray(valid)


def point_segment_distance(p: jax.Array, a: jax.Array, b: jax.Array) -> jax.Array:
    """Distance from points ``p (..., 2)`` to segments ``a -> b`` (broadcasting ``(..., 2)``)."""
    ab = b - a
    length2 = jnp.sum(ab * ab, -1)
    t = jnp.clip(jnp.sum((p - a) * ab, -1) / jnp.where(length2 > 0, length2, 1.0), 0.0, 1.0)
    closest = a + t[..., None] * ab
    return jnp.sqrt(jnp.sum((p - closest) ** 2, -1))


@jax.jit
def distances_to_boundary(projected: jax.Array, projected_valid: jax.Array, points: jax.Array,
                          valid: jax.Array, connected: jax.Array) -> jax.Array:
    """Each projected point's distance to the nearest true boundary segment.

    Args:
      projected: ``(P, 2|3)`` ground points (x, y used), metres.
      projected_valid: ``(P,) bool``.
      points, valid, connected: the true boundary, ``(M, 3)``, ``(M,)``, ``(M,)``.

    Returns:
      ``(P,) float32`` metres; ``inf`` where the point is invalid or there is no boundary.
    """
    a, b, seg_valid = boundary_segments(points, valid, connected)
    d = point_segment_distance(projected[:, None, :2], a[None], b[None])      # (P, M)
    nearest = jnp.min(jnp.where(seg_valid[None], d, jnp.inf), axis=1)
    return jnp.where(projected_valid, nearest, jnp.inf)


@jax.jit
def boundary_coverage(projected: jax.Array, projected_valid: jax.Array, points: jax.Array,
                      valid: jax.Array, tol: float = TOLERANCE_M) -> jax.Array:
    """``(M,) bool``: the valid boundary sample lies within ``tol`` metres of a valid projected
    point (``projected (P, 2|3)``, ``projected_valid (P,)``; ``points (M, 3)``, ``valid (M,)``)."""
    d2 = jnp.sum((points[:, None, :2] - projected[None, :, :2]) ** 2, -1)    # (M, P)
    near = jnp.any((d2 <= tol * tol) & projected_valid[None], axis=1)
    return near & valid


def beyond_dropoff(penetration: jax.Array, projected_valid: jax.Array,
                   tol: float = TOLERANCE_M) -> jax.Array:
    """``(P,) bool``: valid projected points more than ``tol`` metres inside a drop-off region.

    Args:
      penetration: ``(P,)`` how far each point lies inside a drop-off region (metres, <= 0
        outside), e.g. fsjax.data.synthetic.dropoff_penetration.
      projected_valid: ``(P,) bool``.
    """
    return jnp.asarray(projected_valid) & (jnp.asarray(penetration) > tol)


def summarize(distances: np.ndarray, covered: int, boundary: int, false_free: int,
              points: int) -> dict:
    """Pooled results -> ``coverage`` (share), ``error_median_cm``, ``error_p95_cm``,
    ``false_free`` (share of points) and the counts; NaN where there is nothing to measure.

    Args:
      distances: finite point-to-boundary distances in metres, all scenes pooled.
      covered, boundary: covered and total valid boundary samples.
      false_free, points: false free points and total valid points.
    """
    distances = np.asarray(distances, np.float64)
    distances = distances[np.isfinite(distances)]
    median, p95 = (np.percentile(distances, [50, 95]) * 100 if distances.size
                   else (float("nan"), float("nan")))
    return {"coverage": covered / boundary if boundary else float("nan"),
            "error_median_cm": float(median), "error_p95_cm": float(p95),
            "false_free": false_free / points if points else float("nan"),
            "points": int(points), "false_free_points": int(false_free),
            "boundary_samples": int(boundary)}


# --------------------------------------------------------------------------- driver

def compact_boundary(points: np.ndarray, valid: np.ndarray, connected: np.ndarray,
                     multiple: int = 1024) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Drop invalid samples of a ``(B, M, ...)`` boundary batch (host side), keeping order.

    The result is padded to a multiple of ``multiple`` samples (few distinct shapes, so few
    compilations); ``connected`` stays right since a connected sample's successor is valid.
    """
    valid = np.asarray(valid)
    keep = max(1, int(valid.sum(axis=1).max()))
    keep = -(-keep // multiple) * multiple
    order = np.argsort(~valid, axis=1, kind="stable")[:, :keep]
    take = lambda a: np.take_along_axis(np.asarray(a), order.reshape(order.shape + (1,) * (np.ndim(a) - 2)), 1)  # noqa: E731
    return take(points), take(valid), take(connected)


def _project(uv, valid, cams: geometry.Camera):
    """``(B, n, 2)`` full-frame pixels of B frames, each with its own camera -> ground."""
    return jax.vmap(lambda p, v, c: geometry.pixels_to_ground(p, c, v, distorted=False))(
        uv, valid, cams)


@jax.jit
def _scene_metrics(projected, ok, penetration, points, valid, connected, tol):
    distances = jax.vmap(distances_to_boundary)(projected, ok, points, valid, connected)
    covered = jax.vmap(boundary_coverage, in_axes=(0, 0, 0, 0, None))(
        projected, ok, points, valid, tol)
    beyond = beyond_dropoff(penetration, ok, tol)
    return distances, jnp.sum(covered), jnp.sum(valid), jnp.sum(beyond), jnp.sum(ok)


def evaluate_border_methods(batches: Iterable[tuple], methods: Sequence[str],
                            budgets: Sequence[int], mask_sources: dict[str, Callable],
                            tol: float = TOLERANCE_M) -> list[dict]:
    """Navigation metrics of every (mask source, method, point budget) over scene batches.

    Args:
      batches: iterable of ``(frames, cams, scenes)`` as
        :func:`fsjax.data.synthetic.render_batch` returns them (frames batched, cams a list
        of CameraConfig, scenes a batched Scene).
      methods: border method names (fsjax.border.METHODS).
      budgets: point counts per frame.
      mask_sources: name -> ``fn(frames) -> (B, H, W)`` freespace maps, e.g.
        ``{"true": lambda f: f.free}``.
      tol: coverage and drop-off tolerance, metres.

    Returns:
      One dict per (source, method, n): ``masks``, ``method``, ``points_per_frame`` and the
      :func:`summarize` fields. Only border points that hit an obstacle (``hit``) and project
      onto the ground within range are scored.
    """
    from fsjax.data import synthetic

    keys = [(s, m, n) for s in mask_sources for m in methods for n in budgets]
    pooled = {key: {"d": [], "covered": 0, "boundary": 0, "false": 0, "points": 0} for key in keys}
    for frames, configs, scenes in batches:
        cams = synthetic.cameras(configs)
        truth = compact_boundary(*jax.device_get(tuple(frames.boundary)))
        for source, mask_fn in mask_sources.items():
            masks = jnp.asarray(mask_fn(frames))
            for method in methods:
                for n in budgets:
                    found = border.border_points(masks, method, n)
                    projected, ok = _project(found.uv, found.valid & found.hit, cams)
                    penetration = jax.vmap(synthetic.dropoff_penetration)(projected[..., :2], scenes)
                    d, cov, total, false, count = jax.device_get(_scene_metrics(
                        projected, ok, penetration, *truth, tol))
                    entry = pooled[(source, method, n)]
                    entry["d"].append(np.asarray(d)[np.isfinite(d)])
                    entry["covered"] += int(cov)
                    entry["boundary"] += int(total)
                    entry["false"] += int(false)
                    entry["points"] += int(count)
    rows = []
    for (source, method, n), entry in pooled.items():
        distances = np.concatenate(entry["d"]) if entry["d"] else np.zeros(0)
        rows.append({"masks": source, "method": method, "points_per_frame": n,
                     **summarize(distances, entry["covered"], entry["boundary"], entry["false"],
                                 entry["points"])})
    return rows


def scene_batches(scenes: int, seed: int = 0, width: int = 480, height: int = 360,
                  batch: int = 8, split: str = "test") -> Iterable[tuple]:
    """Render the ``scenes`` synthetic scenes of ``synthetic:?seed=SEED`` split ``split``, in
    batches of ``batch`` (the last one padded while rendering, so one shape compiles), as
    ``(frames, camera_configs, scenes)`` tuples for :func:`evaluate_border_methods`."""
    from fsjax.data import synthetic

    seeds = [synthetic.split_seed(seed, split, i) for i in range(scenes)]
    batch = max(1, min(batch, scenes))
    for start in range(0, scenes, batch):
        chunk = seeds[start:start + batch]
        count = len(chunk)
        chunk = chunk + [chunk[-1]] * (batch - count)
        frames, configs, batch_scenes = synthetic.render_batch(chunk, width, height)
        cut = lambda a: a[:count]  # noqa: E731
        yield jax.tree.map(cut, frames), configs[:count], jax.tree.map(cut, batch_scenes)


def model_mask_fn(checkpoint_dir) -> Callable:
    """``fn(frames) -> (B, H, W) uint8`` freespace maps of a trained checkpoint (a ``fsjax
    train --out`` folder), predicted on ``frames.rgb`` and mapped back to full frames."""
    from pathlib import Path

    from fsjax import checkpoint, evaluate
    from fsjax.model import FreespaceNet

    config, variables, _ = checkpoint.load_for_inference(Path(checkpoint_dir))
    predict = evaluate.make_predict_fn(FreespaceNet(config))
    return lambda frames: predict(variables, frames.rgb)


def format_rows(rows: Sequence[dict]) -> list[str]:
    """The ``fsjax eval-nav`` table, a header and one line per row."""
    lines = [f"{'masks':<6} {'method':<9} {'points':>6} {'coverage@5cm':>13} {'median cm':>10} "
             f"{'p95 cm':>8} {'false free':>11} {'scored':>7}"]
    for r in rows:
        lines.append(f"{r['masks']:<6} {r['method']:<9} {r['points_per_frame']:>6} "
                     f"{100 * r['coverage']:>12.1f}% {r['error_median_cm']:>10.1f} "
                     f"{r['error_p95_cm']:>8.1f} {100 * r['false_free']:>10.2f}% {r['points']:>7}")
    return lines
