"""Ground truth: the visible boundary of the drivable floor, sampled along its edges."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from fsjax import geometry
from fsjax.data.synthetic.raycast import drivable, map_rays, ray_chunk, rotate, segment_blocked
from fsjax.data.synthetic.scene import (EDGE_SAMPLES, EDGE_SPACING_M, FREE_SIDE_M, LEDGE_LENGTH_M,
                                        Scene)


class Boundary(NamedTuple):
    """The visible boundary of the drivable floor, sampled along its edges.

    Attributes:
      points: ``(M, 3) float32`` base-frame points on z = 0 (0 where not valid).
      valid: ``(M,) bool`` the sample is on the visible boundary.
      connected: ``(M,) bool`` samples ``i`` and ``i + 1`` are valid and on the same edge.
    """

    points: jax.Array
    valid: jax.Array
    connected: jax.Array


def _edges(scene: Scene, origin_xy):
    """``(E, 2)`` starts, ends, unit normals towards the free side, ``(E,)`` valid."""
    corners = jnp.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])  # counter-clockwise

    def rectangles(center, half, yaw, valid):
        pts = rotate(corners[None] * half[:, None], yaw[:, None]) + center[:, None]  # (N, 4, 2)
        start, end = pts, jnp.roll(pts, -1, axis=1)
        e = end - start
        normal = jnp.stack([e[..., 1], -e[..., 0]], -1)  # outward for counter-clockwise corners
        normal = normal / jnp.linalg.norm(normal, axis=-1, keepdims=True)
        return (start.reshape(-1, 2), end.reshape(-1, 2), normal.reshape(-1, 2),
                jnp.repeat(valid, 4))

    blocking = scene.box_valid & (scene.box_z[:, 0] < scene.clearance)
    boxes = rectangles(scene.box_center, scene.box_half, scene.box_yaw, blocking)
    holes = rectangles(scene.hole_center, scene.hole_half, scene.hole_yaw, scene.hole_valid)
    tangent = jnp.array([-scene.drop_normal[1], scene.drop_normal[0]])
    foot = scene.drop_point + jnp.dot(origin_xy - scene.drop_point, tangent) * tangent
    half = 0.5 * LEDGE_LENGTH_M * tangent
    ledge = ((foot - half)[None], (foot + half)[None], -scene.drop_normal[None],
             scene.drop_valid[None])
    return tuple(jnp.concatenate(parts) for parts in zip(boxes, holes, ledge))


def scene_boundary(scene: Scene, cam: geometry.Camera) -> Boundary:
    """The visible boundary of the drivable floor of one scene (module docstring, "Boundary").

    Args:
      scene: one :class:`Scene` (no batch axis).
      cam: its :class:`fsjax.geometry.Camera`.

    Returns:
      :class:`Boundary` with ``M = EDGE_COUNT * EDGE_SAMPLES`` samples.
    """
    origin = cam.camera_to_base[:3, 3]
    start, end, normal, edge_valid = _edges(scene, origin[:2])
    length = jnp.linalg.norm(end - start, axis=-1)                                 # (E,)
    count = jnp.clip(jnp.ceil(length / EDGE_SPACING_M) + 1, 2, EDGE_SAMPLES)
    j = jnp.arange(EDGE_SAMPLES, dtype=jnp.float32)
    fraction = jnp.minimum(j[None] / (count[:, None] - 1), 1.0)
    xy = start[:, None] + fraction[..., None] * (end - start)[:, None]              # (E, S, 2)
    on_edge = edge_valid[:, None] & (j[None] < count[:, None])
    probe = xy + FREE_SIDE_M * normal[:, None]
    probe3 = jnp.concatenate([probe, jnp.zeros(probe.shape[:-1] + (1,))], -1).reshape(-1, 3)
    blocked = map_rays(lambda q: segment_blocked(origin, q, scene), probe3, ray_chunk())
    points = jnp.concatenate([xy, jnp.zeros(xy.shape[:-1] + (1,))], -1).reshape(-1, 3)
    uv, in_front = geometry.ground_to_pixels(points, cam)
    offset = points[:, :2] - origin[:2]
    in_range = jnp.sum(offset * offset, -1) <= cam.max_range_m ** 2
    valid = (on_edge.reshape(-1) & drivable(probe.reshape(-1, 2), scene) & ~blocked & in_front
             & geometry.inside_image(uv, cam.width, cam.height) & in_range)
    same_edge = (j[None] + 1 < count[:, None]).reshape(-1)
    connected = valid & jnp.roll(valid, -1) & same_edge
    return Boundary(jnp.where(valid[:, None], points, 0.0), valid, connected)
