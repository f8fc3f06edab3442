"""Rendering: every pixel of a batch of scenes traced, shaded and labelled on device."""

from __future__ import annotations

import functools
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from fsjax import geometry
from fsjax.config import CameraConfig
from fsjax.data.synthetic.boundary import Boundary, scene_boundary
from fsjax.data.synthetic.photos import FLOOR_SHARE
from fsjax.data.synthetic.raycast import drivable, map_rays, ray_chunk, rotate, trace
from fsjax.data.synthetic.sampling import sample_scene
from fsjax.data.synthetic.scene import FLOOR, SKY, Scene, stack
from fsjax.data.synthetic.shading import shade
from fsjax.errors import FsjaxError


class RenderedFrame(NamedTuple):
    """A rendered frame (a leading batch axis from :func:`render`).

    Attributes:
      rgb: ``(H, W, 3) uint8``.
      free: ``(H, W) uint8`` 1 = free (drivable floor at ground level), 0 = not.
      depth: ``(H, W) float32`` optical-frame z of the first hit, metres; 0 = no hit.
      surface: ``(H, W) int32`` what the pixel's ray hit first (SKY, FLOOR, LOWER_FLOOR, BOX,
        PIT_BOTTOM, PIT_WALL).
      points: ``(H, W, 3) float32`` base-frame first-hit points (0 where no hit).
      boundary: :class:`Boundary`, or None when rendered with ``boundary=False``.
    """

    rgb: jax.Array
    free: jax.Array
    depth: jax.Array
    surface: jax.Array
    points: jax.Array
    boundary: Boundary


def _camera_rays(cam: geometry.Camera, width: int, height: int):
    """``(H*W, 3)`` base-frame ray directions (optical z = 1) and the ``(3,)`` origin."""
    u, v = jnp.meshgrid(jnp.arange(width, dtype=jnp.float32), jnp.arange(height, dtype=jnp.float32))
    rays = jnp.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, jnp.ones_like(u)], -1)
    transform = cam.camera_to_base
    return rays.reshape(-1, 3) @ transform[:3, :3].T, transform[:3, 3]


def _sub_frame(scene: Scene, cam: geometry.Camera, width: int, height: int, offset):
    """Trace every pixel with the camera moved ``offset`` sub-frame steps (motion blur)."""
    rays, origin = _camera_rays(cam, width, height)
    yaw = offset * scene.blur_yaw
    rays = jnp.concatenate([rotate(rays[:, :2], yaw), rays[:, 2:]], -1)
    forward = rotate(jnp.array([1.0, 0.0]), yaw) * offset * scene.blur_shift
    origin = origin.at[:2].add(forward)

    chunk = ray_chunk()
    t, surface, normal, box = map_rays(lambda d: trace(origin, d, scene), rays, chunk)
    rgb = shade(origin, rays, t, surface, normal, box, cam.fx, scene, chunk)
    return origin, rays, t, surface, rgb


def _camera_effects(rgb, scene: Scene):
    """``(H, W, 3)`` scene radiance -> the camera's picture (before noise), in [0, 1]: motion
    blur along a line of ``scene.blur_px`` pixels, exposure and white balance, vignetting, a
    soft highlight roll-off. Labels stay those of the sharp frame."""
    height, width, _ = rgb.shape
    step = 0.25 * scene.blur_px * jnp.array([jnp.sin(scene.blur_angle), jnp.cos(scene.blur_angle)])
    rows, cols = jnp.arange(height), jnp.arange(width)

    def shifted(k):  # the frame moved k steps along the blur, edges repeated
        dy, dx = jnp.round(k * step).astype(jnp.int32)
        return rgb[jnp.clip(rows - dy, 0, height - 1)][:, jnp.clip(cols - dx, 0, width - 1)]

    rgb = sum(shifted(k) for k in range(-2, 3)) / 5.0
    v, u = jnp.meshgrid(jnp.linspace(-1.0, 1.0, height), jnp.linspace(-1.0, 1.0, width),
                        indexing="ij")
    falloff = 1.0 - scene.vignette * (u * u + v * v) / 2.0
    rgb = rgb * scene.gain * scene.tint * falloff[..., None]
    return jnp.where(rgb < 0.8, rgb, 0.8 + 0.2 * jnp.tanh((rgb - 0.8) / 0.2))


def _render_one(scene: Scene, cam: geometry.Camera, width: int, height: int, sub_frames: int,
                with_boundary: bool):
    offsets = np.arange(sub_frames) - (sub_frames - 1) / 2
    rgb_sum = jnp.zeros((height * width, 3))
    for offset in offsets:  # static, small: 1 or 3
        origin_k, rays_k, t_k, surface_k, rgb = _sub_frame(scene, cam, width, height, float(offset))
        rgb_sum = rgb_sum + rgb
        if offset == 0:
            rays, t, surface = rays_k, t_k, surface_k
            origin = origin_k
    rgb = _camera_effects((rgb_sum / sub_frames).reshape(height, width, 3), scene)
    key = jax.random.PRNGKey(scene.noise_seed)
    noisy = rgb * 255.0 + scene.noise_sigma * jax.random.normal(key, rgb.shape)
    image = jnp.clip(jnp.round(noisy), 0, 255).astype(jnp.uint8)
    hit = surface != SKY
    points = jnp.where(hit[:, None], origin + t[:, None] * rays, 0.0)
    points = points.at[:, 2].set(jnp.where(surface == FLOOR, 0.0, points[:, 2]))  # exactly z = 0
    free = (surface == FLOOR) & drivable(points[:, :2], scene)
    return RenderedFrame(rgb=image, free=free.astype(jnp.uint8).reshape(height, width),
                 depth=t.reshape(height, width).astype(jnp.float32),
                 surface=surface.reshape(height, width), points=points.reshape(height, width, 3),
                 boundary=scene_boundary(scene, cam) if with_boundary else None)


@functools.partial(jax.jit, static_argnames=("width", "height", "sub_frames", "boundary"))
def render(scenes: Scene, cams: geometry.Camera, width: int, height: int,
           sub_frames: int = 1, boundary: bool = True) -> RenderedFrame:
    """Render a batch of scenes, each through its own camera.

    Args:
      scenes: a :class:`Scene` with a leading batch axis ``B`` on every field (:func:`stack`).
      cams: a :class:`fsjax.geometry.Camera` (no distortion) with the same leading axis; its
        static width/height must equal ``width``/``height``.
      width, height: static frame size in pixels.
      sub_frames: static; 1 (no motion blur) or an odd count of sub-frames to average.
      boundary: static; compute :attr:`RenderedFrame.boundary` (else None; about a third of the cost
        on CPU).

    Returns:
      :class:`RenderedFrame` with a leading ``B`` axis on every field.
    """
    if sub_frames < 1 or sub_frames % 2 == 0:
        raise FsjaxError(f"synthetic render: 'sub_frames' must be odd and >= 1, got {sub_frames}")
    one = lambda sc: _render_one(sc[0], sc[1], width, height, sub_frames, boundary)  # noqa: E731
    if ray_chunk() is None:
        return jax.vmap(one)((scenes, cams))
    # CPU: frames one after another (a scan), so each frame's lax.switch / lax.cond on its own
    # scene's floor stays a real branch instead of a select of every branch.
    return jax.lax.map(one, (scenes, cams))


def cameras(configs: Sequence[CameraConfig]) -> geometry.Camera:
    """Stack camera configs into one batched :class:`fsjax.geometry.Camera`."""
    return stack([geometry.Camera.from_config(c) for c in configs])


def render_batch(seeds: Sequence, width: int = 480, height: int = 360, motion_blur: bool = False,
                 boundary: bool = True, fixed_camera: bool = False, photos: str | None = None,
                 photo_floor: float = FLOOR_SHARE
                 ) -> tuple[RenderedFrame, list[CameraConfig], Scene]:
    """Sample one scene per seed (host) and render them (device: one jitted call, on CPU one
    per frame).

    Args:
      seeds: ints or tuples of ints, one per frame (:func:`sample_scene`).
      width, height: frame size in pixels.
      motion_blur: average three sub-frames of a moving camera.
      boundary: also compute the true boundary (``frames.boundary``; else None).
      fixed_camera: the default camera for every frame (:func:`sample_scene`).
      photos: a folder of photographs whose patches dress the scenes (:func:`sample_scene`).
      photo_floor: the probability that a dressed scene's floor wears a patch too.

    Returns:
      ``(frames, camera_configs, scenes)``: a batched :class:`RenderedFrame` (device arrays), the
      ``B`` camera configs, and the batched :class:`Scene` (NumPy).
    """
    sampled = [sample_scene(seed, width, height, motion_blur, fixed_camera, photos, photo_floor)
               for seed in seeds]
    scenes = stack([s for s, _ in sampled])
    configs = [c for _, c in sampled]
    cams = cameras(configs)
    options = dict(width=width, height=height, sub_frames=3 if motion_blur else 1, boundary=boundary)
    if ray_chunk() is None:  # accelerators: the whole batch in one call
        return render(scenes, cams, **options), configs, scenes
    # CPU renders one frame after another in any case: a call per frame compiles one program per
    # frame size, whatever the number of frames
    one = lambda tree, i: jax.tree.map(lambda a: a[i:i + 1], tree)  # noqa: E731
    parts = [render(one(scenes, i), one(cams, i), **options) for i in range(len(configs))]
    frames = jax.device_put(jax.tree.map(lambda *xs: np.concatenate(xs), *parts))
    return frames, configs, scenes
