"""The scene description: fixed-size primitive arrays (:class:`Scene`), built by hand
(:func:`make_scene`) or stacked into a batch (:func:`stack`); the sizes and surface ids every
other module shares."""

from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import jax
import numpy as np

from fsjax.errors import FsjaxError

MAX_BOXES = 20           # walls, doors, windows, furniture legs and tops, people, clutter
MAX_HOLES = 2
MAX_LIGHTS = 2           # ceiling lights (point lights with inverse-square fall-off)
MAX_RUGS = 2             # rugs: floor of another material, still free
MAX_STEPS = 6
EDGE_SAMPLES = 1601       # per edge: <= 1 cm apart for edges up to 16 m
EDGE_SPACING_M = 0.01
LEDGE_LENGTH_M = 16.0     # the ledge line is a segment this long centred on the robot's foot
EDGE_COUNT = 4 * MAX_BOXES + 4 * MAX_HOLES + 1
FREE_SIDE_M = 2e-3        # a boundary sample is tested at this offset into the free side
MAX_RANGE_M = 8.0         # range of sampled cameras (CameraConfig.max_range_m)
# Floor materials (Scene.floor_kind).
FLOOR_TILES, FLOOR_WOOD, FLOOR_CARPET, FLOOR_CONCRETE, FLOOR_VINYL, FLOOR_MARBLE = range(6)
FLOOR_KINDS = 6
# Box materials (Scene.box_material): painted plaster, wood, fabric, metal, window (emissive).
PAINT, WOOD, FABRIC, METAL, WINDOW = range(5)

# Surface ids of the first hit.
SKY, FLOOR, LOWER_FLOOR, BOX, PIT_BOTTOM, PIT_WALL, CEILING = range(7)


class Scene(NamedTuple):
    """One scene's primitives and appearance; all arrays (a leading batch axis when stacked).

    Geometry: ``box_center (B, 2)``, ``box_half (B, 2)`` half sizes along the box's own x/y,
    ``box_yaw (B,)`` radians, ``box_z (B, 2)`` bottom/top, ``box_color (B, 3)`` in [0, 1],
    ``box_valid (B,) bool``; ``hole_center (K, 2)``, ``hole_half (K, 2)``, ``hole_yaw (K,)``,
    ``hole_depth (K,)``, ``hole_valid (K,)``; ``drop_point (2,)``, ``drop_normal (2,)`` unit,
    ``drop_rise ()``, ``drop_run ()``, ``drop_steps () int32`` in 1..MAX_STEPS,
    ``drop_valid () bool``; ``clearance ()`` robot height, metres; ``ceiling_z ()`` and
    ``ceiling_valid () bool`` (a ceiling plane: not free, like everything but the floor).
    Appearance: ``box_material (B,) int32`` (PAINT, WOOD, FABRIC, METAL, WINDOW),
    ``box_base (B,)`` baseboard height on the box (0: none), ``base_color (3,)``;
    ``rug_center (R, 2)``, ``rug_half (R, 2)``, ``rug_yaw (R,)``, ``rug_colors (R, 2, 3)``,
    ``rug_valid (R,)`` (rugs are texture only: free floor);
    ``light_pos (L, 3)``, ``light_power (L,)``, ``light_valid (L,)`` ceiling point lights
    (inverse-square fall-off); ``occlusion ()`` strength of the soft
    contact shadows (under and around boxes, where walls meet the floor); ``floor_gloss ()``
    mirror reflection of boxes, ceiling and lights in the floor (0: matte);
    ``ceiling_color (3,)``; ``vignette ()`` corner darkening; ``blur_px ()`` image-space motion
    blur length in pixels, ``blur_angle ()`` its direction;
    ``floor_kind () int32`` (FLOOR_TILES ... FLOOR_MARBLE), ``floor_colors (3, 3)``,
    ``floor_scale ()`` metres, ``floor_angle ()``, ``floor_offset (2,)``, ``floor_seed () uint32``,
    ``lower_tint ()``, ``pit_color (3,)``, ``sky_color (3,)``, ``light_dir (3,)`` unit towards the
    light, ``ambient ()``, ``gain ()``, ``tint (3,)``, ``noise_sigma ()`` (0-255 units),
    ``noise_seed () uint32``, ``blur_shift ()`` metres forward between sub-frames,
    ``blur_yaw ()`` radians between sub-frames.
    Photo textures (:mod:`fsjax.data.synthetic.photos`): ``photos (P, S, S, 3)`` patches in
    [0, 1] (a single black texel when the scene has none), ``box_photo (B,) int32`` the patch a
    box wears (-1: its own material), ``floor_photo () bool`` the floor wears patch 0.
    """

    box_center: np.ndarray
    box_half: np.ndarray
    box_yaw: np.ndarray
    box_z: np.ndarray
    box_color: np.ndarray
    box_valid: np.ndarray
    hole_center: np.ndarray
    hole_half: np.ndarray
    hole_yaw: np.ndarray
    hole_depth: np.ndarray
    hole_valid: np.ndarray
    drop_point: np.ndarray
    drop_normal: np.ndarray
    drop_rise: np.ndarray
    drop_run: np.ndarray
    drop_steps: np.ndarray
    drop_valid: np.ndarray
    clearance: np.ndarray
    ceiling_z: np.ndarray
    ceiling_valid: np.ndarray
    box_material: np.ndarray
    box_base: np.ndarray
    base_color: np.ndarray
    rug_center: np.ndarray
    rug_half: np.ndarray
    rug_yaw: np.ndarray
    rug_colors: np.ndarray
    rug_valid: np.ndarray
    light_pos: np.ndarray
    light_power: np.ndarray
    light_valid: np.ndarray
    occlusion: np.ndarray
    floor_gloss: np.ndarray
    ceiling_color: np.ndarray
    vignette: np.ndarray
    blur_px: np.ndarray
    blur_angle: np.ndarray
    floor_kind: np.ndarray
    floor_colors: np.ndarray
    floor_scale: np.ndarray
    floor_angle: np.ndarray
    floor_offset: np.ndarray
    floor_seed: np.ndarray
    lower_tint: np.ndarray
    pit_color: np.ndarray
    sky_color: np.ndarray
    light_dir: np.ndarray
    ambient: np.ndarray
    gain: np.ndarray
    tint: np.ndarray
    noise_sigma: np.ndarray
    noise_seed: np.ndarray
    blur_shift: np.ndarray
    blur_yaw: np.ndarray
    photos: np.ndarray
    box_photo: np.ndarray
    floor_photo: np.ndarray


def make_scene(boxes: Sequence[dict] = (), holes: Sequence[dict] = (), dropoff: dict | None = None,
               clearance: float = 1.0, ceiling: float | None = None, lights: Sequence[dict] = (),
               rugs: Sequence[dict] = (), **appearance) -> Scene:
    """A :class:`Scene` (NumPy arrays) from lists of primitives, e.g. for a hand-built test.

    Args:
      boxes: dicts with ``center (x, y)``, ``half (hx, hy)``, ``z (bottom, top)``, optional
        ``yaw`` (radians), ``color`` (RGB in [0, 1]), ``material`` (PAINT ...) and ``base``
        (baseboard height); at most MAX_BOXES.
      holes: dicts with ``center``, ``half``, ``depth``, optional ``yaw``; at most MAX_HOLES.
      dropoff: dict with ``point (x, y)``, ``normal (x, y)`` (towards the drop), ``rise``,
        optional ``run`` (default 0.3) and ``steps`` (default 1: a ledge), or None.
      clearance: robot height; boxes whose bottom is lower block the floor under them.
      ceiling: height of a ceiling plane, or None (open above).
      lights: dicts with ``pos (x, y, z)`` and ``power``; at most MAX_LIGHTS.
      rugs: dicts with ``center``, ``half``, optional ``yaw`` and ``colors`` (2 RGB: field,
        border); at most MAX_RUGS.
      appearance: any appearance field of :class:`Scene` (defaults: grey tiles, soft light,
        no noise, no blur).
    """
    if (len(boxes) > MAX_BOXES or len(holes) > MAX_HOLES or len(lights) > MAX_LIGHTS
            or len(rugs) > MAX_RUGS):
        raise FsjaxError(f"synthetic scene: at most {MAX_BOXES} boxes, {MAX_HOLES} holes, "
                         f"{MAX_LIGHTS} lights and {MAX_RUGS} rugs, got {len(boxes)}, "
                         f"{len(holes)}, {len(lights)} and {len(rugs)}")
    f32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
    box = dict(center=np.zeros((MAX_BOXES, 2)), half=np.full((MAX_BOXES, 2), 0.1),
               yaw=np.zeros(MAX_BOXES), z=np.tile([0.0, 0.1], (MAX_BOXES, 1)),
               color=np.full((MAX_BOXES, 3), 0.5), valid=np.zeros(MAX_BOXES, bool),
               material=np.zeros(MAX_BOXES, np.int32), base=np.zeros(MAX_BOXES))
    for i, b in enumerate(boxes):
        box["center"][i], box["half"][i], box["z"][i] = b["center"], b["half"], b["z"]
        box["yaw"][i] = b.get("yaw", 0.0)
        box["color"][i] = b.get("color", (0.6, 0.3, 0.2))
        box["material"][i] = b.get("material", PAINT)
        box["base"][i] = b.get("base", 0.0)
        box["valid"][i] = True
    light = dict(pos=np.tile([0.0, 0.0, 2.5], (MAX_LIGHTS, 1)), power=np.zeros(MAX_LIGHTS),
                 valid=np.zeros(MAX_LIGHTS, bool))
    for i, li in enumerate(lights):
        light["pos"][i], light["power"][i], light["valid"][i] = li["pos"], li["power"], True
    rug = dict(center=np.zeros((MAX_RUGS, 2)), half=np.full((MAX_RUGS, 2), 0.1),
               yaw=np.zeros(MAX_RUGS), colors=np.full((MAX_RUGS, 2, 3), 0.5),
               valid=np.zeros(MAX_RUGS, bool))
    for i, r in enumerate(rugs):
        rug["center"][i], rug["half"][i] = r["center"], r["half"]
        rug["yaw"][i] = r.get("yaw", 0.0)
        rug["colors"][i] = r.get("colors", ((0.5, 0.2, 0.2), (0.8, 0.7, 0.5)))
        rug["valid"][i] = True
    hole = dict(center=np.zeros((MAX_HOLES, 2)), half=np.full((MAX_HOLES, 2), 0.1),
                yaw=np.zeros(MAX_HOLES), depth=np.full(MAX_HOLES, 0.5),
                valid=np.zeros(MAX_HOLES, bool))
    for i, h in enumerate(holes):
        hole["center"][i], hole["half"][i], hole["depth"][i] = h["center"], h["half"], h["depth"]
        hole["yaw"][i] = h.get("yaw", 0.0)
        hole["valid"][i] = True
    drop = dropoff or {}
    normal = np.asarray(drop.get("normal", (1.0, 0.0)), np.float64)
    steps = int(drop.get("steps", 1))
    if not 1 <= steps <= MAX_STEPS:
        raise FsjaxError(f"synthetic scene: dropoff 'steps' must be in 1..{MAX_STEPS}, got {steps}")
    look = dict(floor_kind=FLOOR_TILES, floor_colors=[[0.55, 0.55, 0.55], [0.65, 0.65, 0.62],
                                                      [0.3, 0.3, 0.3]],
                floor_scale=0.4, floor_angle=0.0, floor_offset=(0.0, 0.0), floor_seed=1,
                lower_tint=0.8, pit_color=(0.25, 0.22, 0.2), sky_color=(0.7, 0.8, 0.9),
                light_dir=(0.3, 0.2, 0.93), ambient=0.5, gain=1.0, tint=(1.0, 1.0, 1.0),
                noise_sigma=0.0, noise_seed=0, blur_shift=0.0, blur_yaw=0.0,
                base_color=(0.9, 0.9, 0.88), occlusion=0.0, floor_gloss=0.0,
                ceiling_color=(0.9, 0.9, 0.9), vignette=0.0, blur_px=0.0, blur_angle=0.0)
    unknown = sorted(set(appearance) - set(look))
    if unknown:
        raise FsjaxError(f"synthetic scene: unknown appearance field(s) {', '.join(unknown)}")
    look.update(appearance)
    sun = f32(look["light_dir"])
    return Scene(
        box_center=f32(box["center"]), box_half=f32(box["half"]), box_yaw=f32(box["yaw"]),
        box_z=f32(box["z"]), box_color=f32(box["color"]), box_valid=box["valid"],
        hole_center=f32(hole["center"]), hole_half=f32(hole["half"]), hole_yaw=f32(hole["yaw"]),
        hole_depth=f32(hole["depth"]), hole_valid=hole["valid"],
        drop_point=f32(drop.get("point", (0.0, 0.0))),
        drop_normal=f32(normal / max(np.linalg.norm(normal), 1e-12)),
        drop_rise=f32(drop.get("rise", 0.5)), drop_run=f32(drop.get("run", 0.3)),
        drop_steps=np.asarray(steps, np.int32), drop_valid=np.asarray(dropoff is not None),
        clearance=f32(clearance), ceiling_z=f32(1e3 if ceiling is None else ceiling),
        ceiling_valid=np.asarray(ceiling is not None), box_material=box["material"],
        box_base=f32(box["base"]), base_color=f32(look["base_color"]),
        rug_center=f32(rug["center"]), rug_half=f32(rug["half"]), rug_yaw=f32(rug["yaw"]),
        rug_colors=f32(rug["colors"]), rug_valid=rug["valid"], light_pos=f32(light["pos"]),
        light_power=f32(light["power"]), light_valid=light["valid"],
        occlusion=f32(look["occlusion"]), floor_gloss=f32(look["floor_gloss"]),
        ceiling_color=f32(look["ceiling_color"]), vignette=f32(look["vignette"]),
        blur_px=f32(look["blur_px"]), blur_angle=f32(look["blur_angle"]), floor_kind=np.asarray(look["floor_kind"], np.int32),
        floor_colors=f32(look["floor_colors"]), floor_scale=f32(look["floor_scale"]),
        floor_angle=f32(look["floor_angle"]), floor_offset=f32(look["floor_offset"]),
        floor_seed=np.asarray(look["floor_seed"], np.uint32), lower_tint=f32(look["lower_tint"]),
        pit_color=f32(look["pit_color"]), sky_color=f32(look["sky_color"]),
        light_dir=sun / np.linalg.norm(sun), ambient=f32(look["ambient"]),
        gain=f32(look["gain"]), tint=f32(look["tint"]), noise_sigma=f32(look["noise_sigma"]),
        noise_seed=np.asarray(look["noise_seed"], np.uint32), blur_shift=f32(look["blur_shift"]),
        blur_yaw=f32(look["blur_yaw"]), photos=np.zeros((1, 1, 1, 3), np.float32),
        box_photo=np.full(MAX_BOXES, -1, np.int32), floor_photo=np.asarray(False))


def rect_corners(center, half, yaw) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * np.asarray(half)
    return local @ np.array([[c, s], [-s, c]]) + np.asarray(center)


def rects_overlap(a, b, margin: float) -> bool:
    """Separating-axis test of two oriented rectangles (center, half, yaw), ``a`` grown by
    ``margin``."""
    ca = rect_corners(a[0], np.asarray(a[1]) + margin, a[2])
    cb = rect_corners(*b)
    for corners in (ca, cb):
        for i in range(2):
            axis = corners[i + 1] - corners[i]
            pa, pb = ca @ axis, cb @ axis
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def stack(items: Sequence) -> object:
    """Stack pytrees (scenes, Cameras) along a new leading axis."""
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *items)
