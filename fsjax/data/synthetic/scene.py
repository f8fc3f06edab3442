"""The scene description: fixed-size primitive arrays (:class:`Scene`), built by hand
(:func:`make_scene`) or stacked into a batch (:func:`stack`); the sizes and surface ids every
other module shares."""

from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import jax
import numpy as np

from fsjax.errors import FsjaxError

MAX_BOXES = 12
MAX_HOLES = 2
MAX_STEPS = 6
EDGE_SAMPLES = 1601       # per edge: <= 1 cm apart for edges up to 16 m
EDGE_SPACING_M = 0.01
LEDGE_LENGTH_M = 16.0     # the ledge line is a segment this long centred on the robot's foot
EDGE_COUNT = 4 * MAX_BOXES + 4 * MAX_HOLES + 1
FREE_SIDE_M = 2e-3        # a boundary sample is tested at this offset into the free side
MAX_RANGE_M = 8.0         # range of sampled cameras (CameraConfig.max_range_m)
FLOOR_TILES, FLOOR_WOOD, FLOOR_CARPET = 0, 1, 2

# Surface ids of the first hit.
SKY, FLOOR, LOWER_FLOOR, BOX, PIT_BOTTOM, PIT_WALL = range(6)


class Scene(NamedTuple):
    """One scene's primitives and appearance; all arrays (a leading batch axis when stacked).

    Geometry: ``box_center (B, 2)``, ``box_half (B, 2)`` half sizes along the box's own x/y,
    ``box_yaw (B,)`` radians, ``box_z (B, 2)`` bottom/top, ``box_color (B, 3)`` in [0, 1],
    ``box_valid (B,) bool``; ``hole_center (K, 2)``, ``hole_half (K, 2)``, ``hole_yaw (K,)``,
    ``hole_depth (K,)``, ``hole_valid (K,)``; ``drop_point (2,)``, ``drop_normal (2,)`` unit,
    ``drop_rise ()``, ``drop_run ()``, ``drop_steps () int32`` in 1..MAX_STEPS,
    ``drop_valid () bool``; ``clearance ()`` robot height, metres.
    Appearance: ``floor_kind () int32`` (FLOOR_TILES/WOOD/CARPET), ``floor_colors (3, 3)``,
    ``floor_scale ()`` metres, ``floor_angle ()``, ``floor_offset (2,)``, ``floor_seed () uint32``,
    ``lower_tint ()``, ``pit_color (3,)``, ``sky_color (3,)``, ``light_dir (3,)`` unit towards the
    light, ``ambient ()``, ``gain ()``, ``tint (3,)``, ``noise_sigma ()`` (0-255 units),
    ``noise_seed () uint32``, ``blur_shift ()`` metres forward between sub-frames,
    ``blur_yaw ()`` radians between sub-frames.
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


def make_scene(boxes: Sequence[dict] = (), holes: Sequence[dict] = (), dropoff: dict | None = None,
               clearance: float = 1.0, **appearance) -> Scene:
    """A :class:`Scene` (NumPy arrays) from lists of primitives, e.g. for a hand-built test.

    Args:
      boxes: dicts with ``center (x, y)``, ``half (hx, hy)``, ``z (bottom, top)``, optional
        ``yaw`` (radians) and ``color`` (RGB in [0, 1]); at most MAX_BOXES.
      holes: dicts with ``center``, ``half``, ``depth``, optional ``yaw``; at most MAX_HOLES.
      dropoff: dict with ``point (x, y)``, ``normal (x, y)`` (towards the drop), ``rise``,
        optional ``run`` (default 0.3) and ``steps`` (default 1: a ledge), or None.
      clearance: robot height; boxes whose bottom is lower block the floor under them.
      appearance: any appearance field of :class:`Scene` (defaults: grey tiles, soft light,
        no noise, no blur).
    """
    if len(boxes) > MAX_BOXES or len(holes) > MAX_HOLES:
        raise FsjaxError(f"synthetic scene: at most {MAX_BOXES} boxes and {MAX_HOLES} holes, "
                         f"got {len(boxes)} and {len(holes)}")
    f32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
    box = dict(center=np.zeros((MAX_BOXES, 2)), half=np.full((MAX_BOXES, 2), 0.1),
               yaw=np.zeros(MAX_BOXES), z=np.tile([0.0, 0.1], (MAX_BOXES, 1)),
               color=np.full((MAX_BOXES, 3), 0.5), valid=np.zeros(MAX_BOXES, bool))
    for i, b in enumerate(boxes):
        box["center"][i], box["half"][i], box["z"][i] = b["center"], b["half"], b["z"]
        box["yaw"][i] = b.get("yaw", 0.0)
        box["color"][i] = b.get("color", (0.6, 0.3, 0.2))
        box["valid"][i] = True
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
                noise_sigma=0.0, noise_seed=0, blur_shift=0.0, blur_yaw=0.0)
    unknown = sorted(set(appearance) - set(look))
    if unknown:
        raise FsjaxError(f"synthetic scene: unknown appearance field(s) {', '.join(unknown)}")
    look.update(appearance)
    light = f32(look["light_dir"])
    return Scene(
        box_center=f32(box["center"]), box_half=f32(box["half"]), box_yaw=f32(box["yaw"]),
        box_z=f32(box["z"]), box_color=f32(box["color"]), box_valid=box["valid"],
        hole_center=f32(hole["center"]), hole_half=f32(hole["half"]), hole_yaw=f32(hole["yaw"]),
        hole_depth=f32(hole["depth"]), hole_valid=hole["valid"],
        drop_point=f32(drop.get("point", (0.0, 0.0))),
        drop_normal=f32(normal / max(np.linalg.norm(normal), 1e-12)),
        drop_rise=f32(drop.get("rise", 0.5)), drop_run=f32(drop.get("run", 0.3)),
        drop_steps=np.asarray(steps, np.int32), drop_valid=np.asarray(dropoff is not None),
        clearance=f32(clearance), floor_kind=np.asarray(look["floor_kind"], np.int32),
        floor_colors=f32(look["floor_colors"]), floor_scale=f32(look["floor_scale"]),
        floor_angle=f32(look["floor_angle"]), floor_offset=f32(look["floor_offset"]),
        floor_seed=np.asarray(look["floor_seed"], np.uint32), lower_tint=f32(look["lower_tint"]),
        pit_color=f32(look["pit_color"]), sky_color=f32(look["sky_color"]),
        light_dir=light / np.linalg.norm(light), ambient=f32(look["ambient"]),
        gain=f32(look["gain"]), tint=f32(look["tint"]), noise_sigma=f32(look["noise_sigma"]),
        noise_seed=np.asarray(look["noise_seed"], np.uint32), blur_shift=f32(look["blur_shift"]),
        blur_yaw=f32(look["blur_yaw"]))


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
