"""Appearance: procedural textures and the shading of one pixel's first hit."""

from __future__ import annotations

import jax.numpy as jnp

from fsjax.data.synthetic.raycast import rotate
from fsjax.data.synthetic.scene import BOX, FLOOR, LOWER_FLOOR, PIT_BOTTOM, PIT_WALL, SKY, Scene


def _hash(ix, iy, seed):
    """Integer lattice -> uniform [0, 1) (a small avalanche hash on uint32)."""
    h = (ix.astype(jnp.uint32) * jnp.uint32(0x8DA6B343)) ^ (iy.astype(jnp.uint32) * jnp.uint32(0xD8163841))
    h = h ^ seed.astype(jnp.uint32) * jnp.uint32(0xCB1AB31F)
    h = h ^ (h >> 13)
    h = h * jnp.uint32(0x5BD1E995)
    h = h ^ (h >> 15)
    return h.astype(jnp.float32) / 4294967296.0


def _value_noise(x, y, seed):
    """Smooth noise in [0, 1) with unit lattice spacing."""
    ix, iy = jnp.floor(x), jnp.floor(y)
    fx, fy = x - ix, y - iy
    fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    ix, iy = ix.astype(jnp.int32), iy.astype(jnp.int32)
    a, b = _hash(ix, iy, seed), _hash(ix + 1, iy, seed)
    c, e = _hash(ix, iy + 1, seed), _hash(ix + 1, iy + 1, seed)
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + e * fx) * fy


def _floor_texture(xy, footprint, scene: Scene):
    """``(2,)`` floor point -> RGB in [0, 1]; detail finer than ``footprint`` (metres per pixel)
    fades to the palette mean, a cheap stand-in for texture filtering."""
    q = rotate(xy + scene.floor_offset, scene.floor_angle) / scene.floor_scale
    c0, c1, c2 = scene.floor_colors
    seed = scene.floor_seed
    fade = jnp.clip(1.0 - 3.0 * footprint / scene.floor_scale, 0.0, 1.0)
    # Tiles: per-tile shade, grout lines.
    cell = jnp.floor(q)
    f = q - cell
    grout = jnp.any((f < 0.04) | (f > 0.96))
    tile = c0 + (c1 - c0) * _hash(cell[0].astype(jnp.int32), cell[1].astype(jnp.int32), seed)
    tiles = jnp.where(grout & (fade > 0.3), c2, tile)
    # Wood: planks along x, grain as noisy stripes, dark gaps.
    plank = jnp.floor(q[1])
    shade = _hash(plank.astype(jnp.int32), jnp.int32(7), seed)
    grain = jnp.sin(6.0 * q[0] + 4.0 * _value_noise(q[0] * 0.7, q[1] * 6.0, seed) + 20.0 * shade)
    wood = (c0 + (c1 - c0) * (0.5 + 0.5 * grain * fade)) * (0.8 + 0.4 * shade)
    wood = jnp.where((q[1] - plank < 0.03) & (fade > 0.3), c2, wood)
    # Carpet: soft blotches plus fibre noise.
    blotch = _value_noise(q[0] * 2.0, q[1] * 2.0, seed)
    fibre = _hash(jnp.floor(xy[0] / 0.004).astype(jnp.int32), jnp.floor(xy[1] / 0.004).astype(jnp.int32),
                  seed + 3)
    fibre_fade = jnp.clip(1.0 - footprint / 0.01, 0.0, 1.0)
    carpet = (c0 + (c1 - c0) * blotch) * (1.0 + 0.3 * (fibre - 0.5) * fibre_fade)
    texture = jnp.stack([tiles, wood, carpet])[scene.floor_kind]
    mean = 0.5 * (c0 + c1)
    return mean + (texture - mean) * jnp.maximum(fade, 0.15)


def shade_pixel(o, d, t, surface, normal, box, fx, scene: Scene):
    """RGB in [0, 1] of one pixel's first hit."""
    p = o + t * d
    distance = t * jnp.linalg.norm(d)
    cos_view = jnp.abs(jnp.dot(normal, d)) / jnp.linalg.norm(d)
    footprint = distance / (fx * jnp.maximum(cos_view, 0.05))
    floor = _floor_texture(p[:2], footprint, scene)
    speckle = _value_noise(p[0] * 8.0 + p[2] * 5.0, p[1] * 8.0 - p[2] * 5.0, scene.floor_seed + 11)
    box_rgb = scene.box_color[box] * (0.85 + 0.3 * speckle)
    pit_rgb = scene.pit_color * (0.8 + 0.4 * speckle)
    colour = jnp.select(
        [surface == FLOOR, surface == LOWER_FLOOR, surface == PIT_BOTTOM, surface == PIT_WALL,
         surface == BOX],
        [floor, floor * scene.lower_tint, floor * 0.5 * scene.lower_tint, pit_rgb, box_rgb],
        scene.sky_color)
    lambert = jnp.maximum(jnp.dot(normal, scene.light_dir), 0.0)
    light = scene.ambient + (1.0 - scene.ambient) * lambert
    light = jnp.where(surface == SKY, 1.0, light)
    return colour * light
