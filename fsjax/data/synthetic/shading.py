"""Appearance: procedural materials, lights, contact shadows and floor reflections of every
pixel's first hit (:func:`shade`, frame-level passes). All of it is texture and light: nothing
here changes a label.

* Floors (``Scene.floor_kind``): tiles with grout, wood planks with grain and staggered ends,
  carpet, concrete, vinyl with flecks, marble with veins; rugs (free) drawn over them.
* Boxes (``Scene.box_material``): painted plaster with a baseboard, wood grain, fabric, metal,
  windows (emissive, with mullions).
* Light: ambient times a soft contact-shadow term (under and around boxes, where walls meet
  the floor, which also dims the direct light there), a directional fill, and up to MAX_LIGHTS
  ceiling point lights with inverse-square fall-off; the ceiling shows the light panels.
* Glossy floors mirror boxes, ceiling and lights (Fresnel-weighted, fading with distance,
  a stand-in for a rough reflection).
* Photo patches (``Scene.photos``, :mod:`~fsjax.data.synthetic.photos`) replace the floor's or a
  box's material where the scene says so; light and shadow apply to them as to any material.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fsjax.data.synthetic.photos import PHOTO_METRES, photo_texel
from fsjax.data.synthetic.raycast import map_rays, rotate, to_local, upward_hit
from fsjax.data.synthetic.scene import (BOX, CEILING, FLOOR, LOWER_FLOOR, PIT_BOTTOM, PIT_WALL,
                                        SKY, WINDOW, Scene)

_PANEL_HALF_M = 0.3        # ceiling light panels: squares this half size around each light
_PANEL_GLOW = 2.2          # their radiance (1 = white paper in full light)
_REFLECTION_FADE_M = 2.5  # a reflected ray's colour fades over this distance (rough gloss)
REFLECTED_BOXES = 8       # mirror rays test only the first boxes: walls, doors, windows
_BOX_FIELDS = ("box_center", "box_half", "box_yaw", "box_z", "box_color", "box_valid",
               "box_material", "box_base")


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


def _fbm(x, y, seed):
    """Two octaves of value noise, in [0, 1)."""
    return 0.67 * _value_noise(x, y, seed) + 0.33 * _value_noise(2.7 * x, 2.7 * y, seed + 1)


def _cell_hash(q, seed):
    return _hash(jnp.floor(q[0]).astype(jnp.int32), jnp.floor(q[1]).astype(jnp.int32), seed)


def _tiles(q, xy, fade, fine, lines, c0, c1, c2, seed):
    """Tiles: a slight per-tile shade, grout lines."""
    f = q - jnp.floor(q)
    grout = jnp.any((f < 0.03) | (f > 0.97))
    return jnp.where(grout & lines, c2, c0 + 0.35 * (c1 - c0) * _cell_hash(q, seed))


def _wood(q, xy, fade, fine, lines, c0, c1, c2, seed):
    """Wood: planks along x (width 1, length 5, staggered per row), grain along the plank."""
    row = jnp.floor(q[1])
    along = q[0] + 5.0 * _hash(row.astype(jnp.int32), jnp.int32(3), seed)
    plank = _hash(row.astype(jnp.int32), jnp.floor(along / 5.0).astype(jnp.int32), seed + 5)
    grain = jnp.sin(28.0 * q[1] + 9.0 * _value_noise(along * 0.4, q[1] * 3.0, seed) + 30.0 * plank)
    wood = (c0 + (c1 - c0) * plank) * (0.9 + 0.1 * grain * fade)
    gap = ((q[1] - row < 0.025) | (along / 5.0 - jnp.floor(along / 5.0) < 0.006)) & lines
    return jnp.where(gap, c2, wood)


def _carpet(q, xy, fade, fine, lines, c0, c1, c2, seed):
    """Carpet: soft blotches plus fibre noise."""
    blotch = _value_noise(q[0] * 2.0, q[1] * 2.0, seed)
    fibre = _cell_hash(xy / 0.004, seed + 3) - 0.5
    return (c0 + 0.5 * (c1 - c0) * blotch) * (1.0 + 0.3 * fibre * fine)


def _concrete(q, xy, fade, fine, lines, c0, c1, c2, seed):
    """Concrete: cloudy multi-scale noise and fine speckle."""
    cloud = _fbm(xy[0] * 0.8, xy[1] * 0.8, seed + 7)
    return (c0 + (c1 - c0) * cloud) * (1.0 + 0.12 * (_cell_hash(xy / 0.003, seed + 9) - 0.5) * fine)


def _vinyl(q, xy, fade, fine, lines, c0, c1, c2, seed):
    """Vinyl: a near-uniform sheet with flecks and faint seams every 4 units."""
    cloud = _fbm(xy[0] * 0.8, xy[1] * 0.8, seed + 7)
    fleck = (_cell_hash(xy / 0.004, seed + 13) > 0.9) & (fine > 0.3)
    vinyl = c0 * (0.97 + 0.06 * cloud) + fleck * 0.5 * (c1 - c0)
    seam = jnp.any(jnp.abs(q / 4.0 - jnp.round(q / 4.0)) < 0.004) & lines
    return jnp.where(seam, 0.85 * c0, vinyl)


def _marble(q, xy, fade, fine, lines, c0, c1, c2, seed):
    """Marble: large slabs, dark veins from turbulent stripes."""
    slab = q / 2.0
    fs = slab - jnp.floor(slab)
    turb = _fbm(slab[0] * 1.7, slab[1] * 1.7, seed + 17)
    vein = jnp.exp(-14.0 * jnp.abs(jnp.sin(2.5 * (slab[0] + 0.6 * slab[1]) + 6.0 * turb)))
    marble = c0 + (c2 - c0) * 0.75 * vein * fade + 0.1 * (c1 - c0) * _cell_hash(slab, seed)
    return jnp.where(jnp.any((fs < 0.004) | (fs > 0.996)) & lines, c2, marble)


# Indexed by Scene.floor_kind (FLOOR_TILES ... FLOOR_MARBLE).
_FLOOR_MATERIALS = (_tiles, _wood, _carpet, _concrete, _vinyl, _marble)


def _floor_mean(scene: Scene):
    """The colour each material fades to where its detail is finer than a pixel."""
    c0, c1, _ = scene.floor_colors
    return jnp.stack([c0, 0.5 * (c0 + c1), c0 + 0.25 * (c1 - c0), 0.5 * (c0 + c1), c0, c0]
                     )[scene.floor_kind]


def _material_pixel(material, xy, footprint, scene: Scene):
    """One floor material at one ``(2,)`` floor point; detail finer than ``footprint`` (metres
    per pixel) fades to the material's mean colour, a cheap stand-in for texture filtering."""
    q = rotate(xy + scene.floor_offset, scene.floor_angle) / scene.floor_scale
    c0, c1, c2 = scene.floor_colors
    fade = jnp.clip(1.0 - 3.0 * footprint / scene.floor_scale, 0.0, 1.0)
    fine = jnp.clip(1.0 - footprint / 0.01, 0.0, 1.0)   # millimetre-scale detail
    lines = fade > 0.3                                   # grout and gaps only where resolvable
    texture = material(q, xy, fade, fine, lines, c0, c1, c2, scene.floor_seed)
    mean = _floor_mean(scene)
    return mean + (texture - mean) * jnp.maximum(fade, 0.15)


def _rug_pixel(xy, footprint, floor, scene: Scene):
    """Rugs over the floor colour at one point: a field with a woven pattern and an 8 cm border
    band. Returns (RGB, on a rug)."""
    fine = jnp.clip(1.0 - footprint / 0.01, 0.0, 1.0)
    fibre = _cell_hash(xy / 0.004, scene.floor_seed + 3) - 0.5
    local = to_local(xy[None], scene.rug_center, scene.rug_yaw)                # (R, 2)
    inside = jnp.all(jnp.abs(local) < scene.rug_half, -1) & scene.rug_valid
    border = jnp.any(jnp.abs(local) > scene.rug_half - 0.08, -1)
    weave = _value_noise(local[:, 0] * 6.0, local[:, 1] * 6.0, scene.floor_seed + 21)
    field = scene.rug_colors[:, 0] * (0.85 + 0.3 * weave[:, None])
    rug = jnp.where(border[:, None], scene.rug_colors[:, 1], field)
    rug = rug * (1.0 + 0.25 * fibre * fine)
    on_rug = jnp.any(inside)
    return jnp.where(on_rug, rug[jnp.argmax(inside)], floor), on_rug


def floor_albedo(xy, footprint, scene: Scene, chunk):
    """``(N, 2)`` floor points -> ``(N, 3)`` RGB and ``(N,)`` on a rug. The scene's one material
    is chosen once per frame (``lax.switch``), so only it is computed for every pixel."""
    def branch(material):
        def run():
            pixel = lambda x, f: _material_pixel(material, x, f, scene)  # noqa: E731
            return map_rays(lambda a: pixel(*a), (xy, footprint), chunk)
        return run

    floor = jax.lax.switch(scene.floor_kind, [branch(m) for m in _FLOOR_MATERIALS])

    def photo_floor():  # patch 0 instead of the material, fading to its mean colour far away
        q = rotate(xy + scene.floor_offset, scene.floor_angle)
        texel = photo_texel(scene.photos, 0, q[:, 0], q[:, 1])
        texel_m = PHOTO_METRES / scene.photos.shape[1]
        far = jnp.clip(footprint / (4.0 * texel_m) - 0.25, 0.0, 1.0)[:, None]
        return (1.0 - far) * texel + far * jnp.mean(scene.photos[0], axis=(0, 1))

    floor = jax.lax.cond(scene.floor_photo, photo_floor, lambda: floor)
    rugs = lambda: map_rays(lambda a: _rug_pixel(*a, scene), (xy, footprint, floor), chunk)  # noqa: E731
    return jax.lax.cond(jnp.any(scene.rug_valid), rugs,
                        lambda: (floor, jnp.zeros(floor.shape[:1], bool)))


def _box_albedo(p, normal, box, scene: Scene):
    """RGB of a point on box ``box``, and whether it glows (a window)."""
    colour = scene.box_color[box]
    seed = scene.floor_seed + 31 + box
    local = to_local(p[:2], scene.box_center[box], scene.box_yaw[box])
    half = scene.box_half[box]
    bottom, top = scene.box_z[box, 0], scene.box_z[box, 1]
    long_x = half[0] >= half[1]
    along = jnp.where(long_x, local[0], local[1])          # along the box's long side
    across = jnp.where(long_x, local[1], local[0])
    horizontal = jnp.abs(normal[2]) > 0.5
    material = scene.box_material[box]
    a = along / jnp.maximum(jnp.maximum(half[0], half[1]), 1e-3)           # -1..1 across the pane
    b = 2.0 * (p[2] - bottom) / jnp.maximum(top - bottom, 1e-3) - 1.0
    grain_v = jnp.where(horizontal, across, p[2])
    # One value-noise lookup per pixel, at the coordinates of the box's material (a noise call
    # per material for every pixel cost more than the ray's box test).
    noise_x = jnp.stack([p[0] * 9.0 + p[2] * 7.0, along * 1.5, p[0] * 40.0 + p[2] * 30.0,
                         along * 2.0, a * 3.0])[material]
    noise_y = jnp.stack([p[1] * 9.0 - p[2] * 7.0, grain_v * 6.0, p[1] * 40.0, p[2] * 60.0,
                         b * 3.0])[material]
    noise = _value_noise(noise_x, noise_y, seed)
    paint = colour * (0.96 + 0.08 * noise)
    paint = jnp.where((p[2] < scene.box_base[box]) & ~horizontal, scene.base_color, paint)
    wood = colour * (0.88 + 0.12 * jnp.sin(40.0 * grain_v + 7.0 * noise))
    fabric = colour * (0.8 + 0.35 * noise)
    metal = colour * (0.85 + 0.25 * noise)
    mullion = (jnp.abs(a) > 0.93) | (jnp.abs(b) > 0.9) | (jnp.abs(a) < 0.02) | (jnp.abs(b) < 0.03)
    window = jnp.where(mullion, scene.base_color * 0.8, scene.sky_color * (1.4 + 0.3 * noise))
    rgb = jnp.stack([paint, wood, fabric, metal, window])[material]
    # A photo patch (synthetic:?photos=DIR) over the material, baseboards and windows kept. On
    # an upright face one of the box's local x/y is constant, so their sum runs along it.
    photo_index = scene.box_photo[box]
    photo = photo_texel(scene.photos, jnp.maximum(photo_index, 0),
                        jnp.where(horizontal, local[0], local[0] + local[1]),
                        jnp.where(horizontal, local[1], p[2]))
    wears_photo = (photo_index >= 0) & (material != WINDOW)
    wears_photo &= horizontal | (p[2] >= scene.box_base[box])
    rgb = jnp.where(wears_photo, photo, rgb)
    return rgb, (material == WINDOW) & ~mullion


def _ceiling_albedo(p, scene: Scene):
    """RGB of a ceiling point and whether it is a (glowing) light panel."""
    offset = jnp.abs(p[None, :2] - scene.light_pos[:, :2])                       # (L, 2)
    panel = jnp.any(jnp.all(offset < _PANEL_HALF_M, -1) & scene.light_valid)
    return scene.ceiling_color, panel


def _floor_occlusion(xy, scene: Scene):
    """Soft contact shadow on the floor, 0 (none) .. 1: strongest at a box's foot and under
    low overhangs, fading with the distance from the footprint and the box's height above."""
    local = to_local(xy[None], scene.box_center, scene.box_yaw)                  # (B, 2)
    outside = jnp.linalg.norm(jnp.maximum(jnp.abs(local) - scene.box_half, 0.0), axis=-1)
    lift = jnp.maximum(scene.box_z[:, 0], 0.0)
    exponent = jnp.where(scene.box_valid, -outside / (0.08 + 0.4 * lift) - lift / 1.2, -30.0)
    return jnp.exp(jnp.max(exponent))   # the strongest box's shadow; one exp per pixel


def _direct_light(p, normal, scene: Scene):
    """Irradiance from the directional fill and the point lights (1 = full white light).
    Unshadowed: a shadow ray costs as much as the primary ray's box test (measured: +35 %
    render time for one light), so shadows are the soft contact term of the caller."""
    sun = jnp.maximum(jnp.dot(normal, scene.light_dir), 0.0)
    to_light = scene.light_pos - p                                               # (L, 3)
    r2 = jnp.sum(to_light * to_light, -1)
    cos = jnp.maximum(to_light @ normal, 0.0) / jnp.sqrt(r2)
    point = scene.light_power * cos / jnp.maximum(r2, 0.25) * scene.light_valid
    return (1.0 - scene.ambient) * sun + jnp.sum(point)


def _reflection(p, d, scene: Scene):
    """Colour the floor at ``p`` mirrors for view direction ``d``, and its weight."""
    mirrored = d * jnp.array([1.0, 1.0, -1.0])
    # Only the first REFLECTED_BOXES boxes are mirrored (sample_scene puts walls, doors and
    # windows there): a mirror ray costs a box test, the most expensive part of a pixel.
    mirror_scene = scene._replace(**{f: getattr(scene, f)[:REFLECTED_BOXES] for f in _BOX_FIELDS})
    t, surface, normal, box = upward_hit(p, mirrored, mirror_scene)
    q = p + jnp.where(jnp.isfinite(t), t, 0.0) * mirrored
    # Reflections are blurred: flat box colours (windows glow), no texture.
    box_rgb = scene.box_color[box]
    box_glow = scene.box_material[box] == WINDOW
    ceiling_rgb, panel = _ceiling_albedo(q, scene)
    lit = scene.ambient + (1.0 - scene.ambient) * jnp.abs(jnp.dot(normal, scene.light_dir))
    rgb = jnp.where(surface == BOX, jnp.where(box_glow, 1.4 * scene.sky_color, box_rgb * lit),
                    jnp.where(surface == CEILING,
                              jnp.where(panel, _PANEL_GLOW, ceiling_rgb * lit), scene.sky_color))
    cos = jnp.abs(d[2]) / jnp.linalg.norm(d)
    fresnel = 0.2 + 0.8 * (1.0 - cos) ** 3
    distance = jnp.where(jnp.isfinite(t), t * jnp.linalg.norm(d), _REFLECTION_FADE_M * 4)
    weight = scene.floor_gloss * fresnel * jnp.exp(-distance / _REFLECTION_FADE_M)
    return rgb, weight


def _lit_pixel(o, d, t, surface, normal, box, floor, on_rug, fx, scene: Scene):
    """RGB (linear-ish, 1 = white in full light; may exceed 1) of one pixel's first hit,
    before any floor reflection; ``floor`` is its floor albedo (:func:`floor_albedo`)."""
    p = o + t * d
    box_rgb, box_glow = _box_albedo(p, normal, box, scene)
    ceiling_rgb, panel = _ceiling_albedo(p, scene)
    speckle = _value_noise(p[0] * 8.0 + p[2] * 5.0, p[1] * 8.0 - p[2] * 5.0, scene.floor_seed + 11)
    pit_rgb = scene.pit_color * (0.8 + 0.4 * speckle)
    on_floor = (surface == FLOOR) | (surface == LOWER_FLOOR) | (surface == PIT_BOTTOM)
    colour = jnp.select(
        [surface == FLOOR, surface == LOWER_FLOOR, surface == PIT_BOTTOM, surface == PIT_WALL,
         surface == BOX, surface == CEILING],
        [floor, floor * scene.lower_tint, floor * 0.5 * scene.lower_tint, pit_rgb, box_rgb,
         ceiling_rgb], scene.sky_color)
    # Contact shadows: on the floor around boxes; on boxes near the floor (wall-floor corners).
    near_floor = jnp.exp(-jnp.maximum(p[2], 0.0) / 0.1) * (jnp.abs(normal[2]) < 0.5)
    occlusion = jnp.where(on_floor, _floor_occlusion(p[:2], scene),
                          jnp.where(surface == BOX, 0.6 * near_floor, 0.0))
    ambient = scene.ambient * (1.0 - scene.occlusion * occlusion)
    light = ambient + _direct_light(p, normal, scene) * (1.0 - 0.7 * occlusion)
    rgb = colour * light
    glow = ((surface == BOX) & box_glow) | ((surface == CEILING) & panel)
    rgb = jnp.where(glow, jnp.where(surface == CEILING, _PANEL_GLOW, box_rgb), rgb)
    return jnp.where(surface == SKY, scene.sky_color, rgb)


def shade(o, d, t, surface, normal, box, fx, scene: Scene, chunk):
    """``(N, 3)`` RGB of every pixel's first hit (rays ``d (N, 3)`` from ``o``; the trace's
    ``t``, ``surface``, ``normal``, ``box``), frame-level passes: the floor material (one per
    scene), lighting per pixel, then floor reflections -- only in scenes with a glossy floor
    (``lax.cond``), as a mirror ray costs a box test, the dearest part of a pixel."""
    p = o + t[:, None] * d
    distance = t * jnp.linalg.norm(d, axis=-1)
    cos_view = jnp.abs(jnp.sum(normal * d, -1)) / jnp.linalg.norm(d, axis=-1)
    footprint = distance / (fx * jnp.maximum(cos_view, 0.05))
    floor, on_rug = floor_albedo(p[:, :2], footprint, scene, chunk)
    lit = map_rays(lambda a: _lit_pixel(o, *a, fx, scene),
                   (d, t, surface, normal, box, floor, on_rug), chunk)
    plain = (surface != FLOOR) | on_rug

    def reflected():
        mirror, weight = map_rays(lambda a: _reflection(o + a[1] * a[0], a[0], scene), (d, t), chunk)
        weight = jnp.where(plain, 0.0, weight)[:, None]
        return (1.0 - weight) * lit + weight * mirror

    return jax.lax.cond(scene.floor_gloss > 0, reflected, lambda: lit)
