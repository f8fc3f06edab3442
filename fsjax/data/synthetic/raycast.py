"""Ray casting against a :class:`Scene`: first hits, drivability, segment visibility."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from fsjax.data.synthetic.scene import (BOX, FLOOR, LOWER_FLOOR, MAX_BOXES, MAX_HOLES, MAX_STEPS,
                                        CEILING, PIT_BOTTOM, PIT_WALL, SKY, Scene)

_EPS_T = 1e-4
_INF = jnp.inf


def rotate(xy, yaw):
    """Rotate ``(..., 2)`` by ``yaw`` (counter-clockwise); ``yaw`` broadcasts with ``xy[..., 0]``."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1)


def to_local(xy, center, yaw):
    """World ``(..., 2)`` -> the frame of a rectangle at ``center`` turned by ``yaw``."""
    return rotate(xy - center, -yaw)


def _drop_s(xy, scene: Scene):
    """Signed distance past the ledge line (> 0: over the drop)."""
    return jnp.sum((xy - scene.drop_point) * scene.drop_normal, axis=-1)


def _in_holes(xy, scene: Scene):
    """``(..., K) bool`` strictly inside each valid hole's rectangle."""
    local = to_local(xy[..., None, :], scene.hole_center, scene.hole_yaw)
    inside = jnp.all(jnp.abs(local) < scene.hole_half, axis=-1)
    return inside & scene.hole_valid


def drivable(xy: jax.Array, scene: Scene) -> jax.Array:
    """``(..., 2)`` ground points -> ``(...,) bool``: the robot may drive there (upper floor,
    not past the drop, not in a hole, not under a box lower than ``scene.clearance``)."""
    upper = ~scene.drop_valid | (_drop_s(xy, scene) < 0)
    local = to_local(xy[..., None, :], scene.box_center, scene.box_yaw)
    under = (jnp.all(jnp.abs(local) <= scene.box_half, axis=-1) & scene.box_valid
             & (scene.box_z[:, 0] < scene.clearance))
    return upper & ~jnp.any(_in_holes(xy, scene), -1) & ~jnp.any(under, -1)


def dropoff_penetration(xy: jax.Array, scene: Scene) -> jax.Array:
    """``(..., 2)`` ground points -> ``(...,) float32``: how far (metres) the point lies inside a
    drop-off region -- past the ledge line or inside a hole rim; <= 0 outside all of them (then
    minus the distance to the nearest one)."""
    s = jnp.where(scene.drop_valid, _drop_s(xy, scene), -_INF)
    local = to_local(xy[..., None, :], scene.hole_center, scene.hole_yaw)
    inside = jnp.min(scene.hole_half - jnp.abs(local), axis=-1)
    outside = -jnp.linalg.norm(jnp.maximum(jnp.abs(local) - scene.hole_half, 0.0), axis=-1)
    hole = jnp.where(scene.hole_valid, jnp.where(inside > 0, inside, outside), -_INF)
    depth = jnp.maximum(s, jnp.max(hole, axis=-1))
    return jnp.where(jnp.isfinite(depth), depth, -1e3).astype(jnp.float32)


def _safe_inverse(x):
    return 1.0 / jnp.where(jnp.abs(x) < 1e-12, jnp.where(x < 0, -1e-12, 1e-12), x)


def _box_slabs(o, d, scene: Scene):
    """Ray ``o + t d`` in every box's local frame: slab entry/exit parameters ``t1, t2``
    ``(B, 3)`` per axis, and the local direction ``(B, 3)``."""
    lo_o = to_local(o[:2], scene.box_center, scene.box_yaw)           # (B, 2)
    ld = rotate(jnp.broadcast_to(d[:2], lo_o.shape), -scene.box_yaw)  # (B, 2)
    lo = jnp.concatenate([lo_o, jnp.broadcast_to(o[2], (lo_o.shape[0], 1))], -1)
    dd = jnp.concatenate([ld, jnp.broadcast_to(d[2], (ld.shape[0], 1))], -1)
    low = jnp.concatenate([-scene.box_half, scene.box_z[:, :1]], -1)
    high = jnp.concatenate([scene.box_half, scene.box_z[:, 1:]], -1)
    inv = _safe_inverse(dd)
    return (low - lo) * inv, (high - lo) * inv, dd


def _box_hits(o, d, scene: Scene):
    """Slab test of one ray against every box: ``(B,)`` entry t (inf: miss), ``(B, 3)`` normals."""
    t1, t2, dd = _box_slabs(o, d, scene)
    near, far = jnp.minimum(t1, t2), jnp.maximum(t1, t2)
    t_near, t_far = jnp.max(near, -1), jnp.min(far, -1)
    hit = scene.box_valid & (t_near <= t_far) & (t_near > _EPS_T)
    axis = jnp.argmax(near, -1)
    local_normal = -jnp.sign(jnp.take_along_axis(dd, axis[:, None], 1)) * jax.nn.one_hot(axis, 3)
    normal = jnp.concatenate([rotate(local_normal[:, :2], scene.box_yaw),
                              local_normal[:, 2:]], -1)
    return jnp.where(hit, t_near, _INF), normal


def segment_blocked(o, q, scene: Scene):
    """``()`` bool: the segment from ``o`` to ``q`` (3-vectors) crosses a valid box."""
    t1, t2, _ = _box_slabs(o, q - o, scene)
    t_near = jnp.max(jnp.minimum(t1, t2), -1)
    t_far = jnp.min(jnp.maximum(t1, t2), -1)
    return jnp.any(scene.box_valid & (t_near <= t_far) & (t_near < 1.0) & (t_far > 0.0))


def _ceiling_t(o, d, scene: Scene):
    """Ray parameter to the ceiling plane (inf: no ceiling, or the ray does not go up)."""
    up = scene.ceiling_valid & (d[2] > 1e-9)
    return jnp.where(up, (scene.ceiling_z - o[2]) / jnp.where(up, d[2], 1.0), _INF)


def upward_hit(o, d, scene: Scene):
    """First hit of a ray that leaves the floor upwards (a reflection): only boxes and the
    ceiling can be hit. Returns t (inf: none), surface id (BOX, CEILING or SKY), normal, box."""
    t_box, box_n = _box_hits(o, d, scene)
    first = jnp.argmin(t_box)
    t_ceiling = _ceiling_t(o, d, scene)
    on_box = t_box[first] < t_ceiling
    t = jnp.minimum(t_box[first], t_ceiling)
    surface = jnp.where(jnp.isfinite(t), jnp.where(on_box, BOX, CEILING), SKY)
    normal = jnp.where(on_box, box_n[first], jnp.array([0.0, 0.0, -1.0]))
    return t, surface, normal, first


def trace(o, d, scene: Scene):
    """First hit of one ray ``o + t d`` (t > 0): t (inf: none), surface id, normal, box index."""
    down = d[2] < -1e-9
    inv_dz = 1.0 / jnp.where(down, d[2], -1.0)

    def plane(z):  # ray parameter to the plane z, inf when the ray does not go down
        return jnp.where(down, (z - o[2]) * inv_dz, _INF)

    up_n = jnp.array([0.0, 0.0, 1.0])
    # Upper floor: present before the ledge and outside holes.
    t_floor = plane(0.0)
    xy = o[:2] + t_floor * d[:2]
    floor_ok = down & (~scene.drop_valid | (_drop_s(xy, scene) < 0)) & ~jnp.any(_in_holes(xy, scene))
    # Treads of the drop-off.
    k = jnp.arange(MAX_STEPS)
    t_tread = plane(-(k + 1.0) * scene.drop_rise)
    s = _drop_s(o[:2] + t_tread[:, None] * d[:2], scene)
    start = k * scene.drop_run
    end = jnp.where(k == scene.drop_steps - 1, _INF, (k + 1.0) * scene.drop_run)
    tread_ok = scene.drop_valid & (k < scene.drop_steps) & (s >= start) & (s < end) & down
    # Pits under holes: bottom, then the four inner walls (x = +-hx, y = +-hy in the hole frame).
    t_bottom = plane(-scene.hole_depth)
    local = to_local(o[:2] + t_bottom[:, None] * d[:2], scene.hole_center, scene.hole_yaw)
    bottom_ok = scene.hole_valid & jnp.all(jnp.abs(local) <= scene.hole_half, -1) & down
    lo_o = to_local(o[:2], scene.hole_center, scene.hole_yaw)            # (K, 2)
    ld = rotate(jnp.broadcast_to(d[:2], lo_o.shape), -scene.hole_yaw)   # (K, 2)
    signs = jnp.array([1.0, -1.0])
    planes = signs[None, :, None] * scene.hole_half[:, None, :]                    # (K, 2 sign, 2 axis)
    t_wall = (planes - lo_o[:, None, :]) * _safe_inverse(ld)[:, None, :]
    at = lo_o[:, None, None, :] + t_wall[..., None] * ld[:, None, None, :]         # (K, 2, 2, 2)
    within = jnp.abs(at) <= scene.hole_half[:, None, None, :]                      # [k, s, a, c]
    other = jnp.stack([within[:, :, 0, 1], within[:, :, 1, 0]], -1)                # c = the other axis
    z_wall = o[2] + t_wall * d[2]
    wall_ok = (scene.hole_valid[:, None, None] & other & (z_wall <= 0.0)
               & (z_wall >= -scene.hole_depth[:, None, None]))
    wall_local_n = -signs[None, :, None, None] * jnp.eye(2)[None, None]            # (1, 2, 2, 2) inward
    wall_n = rotate(wall_local_n, scene.hole_yaw[:, None, None])            # (K, 2, 2, 2)
    wall_n = jnp.concatenate([wall_n, jnp.zeros(wall_n.shape[:-1] + (1,))], -1).reshape(-1, 3)
    # Boxes and the ceiling.
    t_box, box_n = _box_hits(o, d, scene)
    t_ceiling = _ceiling_t(o, d, scene)

    def ok_t(t, ok):
        return jnp.where(ok & (t > _EPS_T), t, _INF).reshape(-1)

    ts = jnp.concatenate([ok_t(t_floor, floor_ok), ok_t(t_tread, tread_ok),
                          ok_t(t_bottom, bottom_ok), ok_t(t_wall, wall_ok), t_box, t_ceiling[None]])
    n_k, n_h = MAX_STEPS, MAX_HOLES
    surfaces = np.concatenate([[FLOOR], [LOWER_FLOOR] * n_k, [PIT_BOTTOM] * n_h,
                               [PIT_WALL] * 4 * n_h, [BOX] * MAX_BOXES, [CEILING]]).astype(np.int32)
    box_index = np.concatenate([np.zeros(1 + n_k + 5 * n_h, np.int32),
                                np.arange(MAX_BOXES, dtype=np.int32), [0]])
    normals = jnp.concatenate([jnp.broadcast_to(up_n, (1 + n_k + n_h, 3)), wall_n, box_n,
                               -up_n[None]])
    first = jnp.argmin(ts)
    t = ts[first]
    hit = jnp.isfinite(t)
    return (jnp.where(hit, t, 0.0), jnp.where(hit, jnp.asarray(surfaces)[first], SKY),
            normals[first], jnp.asarray(box_index)[first])


def ray_chunk() -> int | None:
    """Rays per chunk: on CPU, mapping over cache-sized chunks is ~4x faster than one vmap over
    all pixels; accelerators take the whole frame (and batch) at once."""
    return 16384 if jax.default_backend() == "cpu" else None


def map_rays(fn, xs, chunk: int | None):
    """``vmap(fn)(xs)``, or the same computed ``chunk`` items at a time."""
    if chunk is None:
        return jax.vmap(fn)(xs)
    return jax.lax.map(fn, xs, batch_size=chunk)
