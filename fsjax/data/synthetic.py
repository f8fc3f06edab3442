"""Procedural indoor scenes rendered by ray casting in JAX, with exact ground truth.

Every frame comes with its RGB image, the freespace mask, depth, and the exact boundary of the
free space on the ground plane in the robot frame -- ground truth no public dataset has, least
of all for negative obstacles (ledges, downward stairs, holes).

**World** (REP 103 robot/base frame: x forward, y left, z up, metres; the robot stands at the
origin; the ground is z = 0). A :class:`Scene` is a fixed-size set of primitives (arrays, so
rendering jits and vmaps):

* the *upper floor*, the plane z = 0, present everywhere except beyond the drop-off and inside
  holes;
* one optional *drop-off*: a ledge line through ``drop_point`` with unit normal ``drop_normal``
  (pointing towards the drop). With ``s`` the signed distance past the line, the floor beyond it
  descends in ``drop_steps`` steps: tread ``k`` (0-based) lies at ``z = -(k + 1) * drop_rise``
  for ``s`` in ``[k * drop_run, (k + 1) * drop_run)``, the last one extends forever. One step is a
  ledge, several are downward stairs. (Risers face away from a camera on the upper floor and are
  never seen, so they are not modelled.)
* up to ``MAX_HOLES`` *holes*: yaw-rotated rectangles where the floor is missing, above a pit
  ``hole_depth`` deep (bottom and four inner walls);
* up to ``MAX_BOXES`` yaw-rotated *boxes* spanning ``box_z = (bottom, top)``: obstacles standing
  on the floor (bottom 0), walls (long, thin, tall; bottom below 0 so they also stand over a
  drop), and *overhangs* (bottom above the floor: table tops, shelves).

**Labels.** A pixel is free when its first hit is the upper floor at z = 0 and that floor point
is *drivable*: not beyond the drop-off, not in a hole, and not under the footprint of a box whose
bottom is lower than the robot's height (``Scene.clearance``: the camera height + 0.1 m for
sampled scenes). So the floor visible under a low overhang is not free (the robot cannot pass),
the floor under a high overhang is. Everything else (boxes, walls, lower floor, pits, sky) is 0.

**Depth** is the optical-frame z of the first hit (the depth-image convention), metres; 0 where
the ray hits nothing.

**Boundary** (:func:`scene_boundary`): the edges of the drivable region -- footprints of boxes
lower than the clearance, hole rims, and the ledge line (clipped to 16 m centred on the robot) --
each sampled at ``EDGE_SAMPLES`` points at most 1 cm apart (edges up to 16 m; longer ones are
truncated). A sample is kept when the floor 2 mm to its free side is drivable, visible from the
camera (the segment from the camera to it crosses no box), inside the image and within
``max_range_m``. Fixed size: ``points (M, 3)``, ``valid (M,)`` and ``connected (M,)`` (sample
``i`` and ``i + 1`` are both valid and on the same edge, so the segment between them is
boundary), with ``M = EDGE_COUNT * EDGE_SAMPLES``.

**Pixel rays** are exactly those of :mod:`fsjax.geometry` (pinhole, no distortion): the ray of
pixel ``(u, v)`` has direction ``R @ ((u - cx) / fx, (v - cy) / fy, 1)`` from the camera origin
of ``geometry.camera_to_base``, so a ground point the renderer finds projects back
(``geometry.ground_to_pixels``) onto the pixel that saw it.

**Appearance**: floors are procedural tiles, wood planks or carpet noise (colours per scene),
boxes and walls get flat colours with noise, pits are dark; Lambert shading from a random light
plus ambient, a gain and colour tint, Gaussian sensor noise, optional motion blur (the mean of
three sub-frames with the camera moved forward and turned slightly; labels, depth and boundary
belong to the middle one).

Scenes are sampled on the host with NumPy from a seed (:func:`sample_scene`, deterministic), then
rendered on device by :func:`render` (jitted, vmapped over pixels and over the batch).
:func:`render_batch` does both; :func:`load_synthetic` makes a :class:`~fsjax.data.Dataset`
(the ``synthetic`` dataset spec); :func:`write_folder` writes a split as image/mask files.
On CPU, pixels are traced in chunks of 16384 rays and frames one after another (much faster
there than one vmap over everything); on accelerators the whole batch is one vmap.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from fsjax import geometry
from fsjax.config import CameraConfig, to_dict
from fsjax.data.dataset import Dataset, SPLITS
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

_EPS_T = 1e-4
_INF = jnp.inf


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


class Frame(NamedTuple):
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


# --------------------------------------------------------------------------- building scenes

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


def _rect_corners(center, half, yaw) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * np.asarray(half)
    return local @ np.array([[c, s], [-s, c]]) + np.asarray(center)


def _rects_overlap(a, b, margin: float) -> bool:
    """Separating-axis test of two oriented rectangles (center, half, yaw), ``a`` grown by
    ``margin``."""
    ca = _rect_corners(a[0], np.asarray(a[1]) + margin, a[2])
    cb = _rect_corners(*b)
    for corners in (ca, cb):
        for i in range(2):
            axis = corners[i + 1] - corners[i]
            pa, pb = ca @ axis, cb @ axis
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def sample_camera(rng: np.random.Generator, width: int, height: int) -> CameraConfig:
    """A random robot camera: height 0.2-1.0 m, pitch 5-35 deg down, roll +-2 deg, horizontal
    field of view 55-90 deg, centred principal point, no distortion, range MAX_RANGE_M."""
    hfov = math.radians(rng.uniform(55.0, 90.0))
    focal = (width / 2) / math.tan(hfov / 2)
    return CameraConfig(width=width, height=height, fx=focal, fy=focal, cx=(width - 1) / 2,
                        cy=(height - 1) / 2, height_m=float(rng.uniform(0.2, 1.0)),
                        pitch_deg=float(rng.uniform(5.0, 35.0)),
                        roll_deg=float(rng.uniform(-2.0, 2.0)), max_range_m=MAX_RANGE_M)


def _palette(rng: np.random.Generator) -> np.ndarray:
    base = rng.uniform(0.15, 0.85, 3)
    alt = np.clip(base + rng.normal(0, 0.12, 3), 0, 1)
    grout = np.clip(base * rng.uniform(0.3, 1.4), 0, 1)
    return np.stack([base, alt, grout])


def sample_scene(seed, width: int = 480, height: int = 360, motion_blur: bool = False,
                 fixed_camera: bool = False) -> tuple[Scene, CameraConfig]:
    """A random scene and camera, deterministic from ``seed`` (an int or a tuple of ints).

    With ``fixed_camera`` every scene is seen by the documented default camera
    (``CameraConfig.default_for(width, height)``: 0.5 m high, 20 deg down; range MAX_RANGE_M),
    e.g. for ``fsjax infer``, which takes one camera for all frames.

    Contents, each drawn at random: a ledge (p 0.35) or downward stairs (p 0.25) 1-4 m ahead,
    0-2 holes, 0-6 boxes, 0-2 overhangs (half of them high enough to drive under), a back wall
    and side walls. Objects do not overlap each other, the holes or the drop, and keep 0.8 m
    from the robot.
    """
    rng = np.random.default_rng(seed)
    cam = sample_camera(rng, width, height)  # drawn either way, so scenes do not change
    if fixed_camera:
        cam = CameraConfig.default_for(width, height, max_range_m=MAX_RANGE_M)
    clearance = cam.height_m + 0.1
    rects: list[tuple] = []   # (center, half, yaw) of everything placed, for overlap tests
    boxes: list[dict] = []
    dropoff = None

    def colour():
        return tuple(rng.uniform(0.05, 0.95, 3))

    for side in (1, -1):  # side walls
        if rng.random() < 0.5:
            y = side * rng.uniform(1.5, 4.0)
            rect = ((4.0, y + side * 0.05), (6.0, 0.05), 0.0)
            boxes.append(dict(center=rect[0], half=rect[1], yaw=0.0,
                              z=(-5.0, rng.uniform(1.5, 3.0)), color=colour()))
            rects.append(rect)
    if rng.random() < 0.7:  # back wall
        yaw = rng.uniform(-0.4, 0.4)
        rect = ((rng.uniform(3.0, 8.0), rng.uniform(-1, 1)), (0.05, 6.0), yaw)
        boxes.append(dict(center=rect[0], half=rect[1], yaw=yaw, z=(-5.0, rng.uniform(1.5, 3.0)),
                          color=colour()))
        rects.append(rect)

    kind = rng.random()
    if kind < 0.6:
        angle = rng.uniform(-0.7, 0.7)
        distance = rng.uniform(1.0, 4.0)
        point = distance * np.array([math.cos(angle), math.sin(angle)])
        tilt = angle + rng.uniform(-0.3, 0.3)
        normal = np.array([math.cos(tilt), math.sin(tilt)])
        if kind < 0.35:
            dropoff = dict(point=point, normal=normal, rise=rng.uniform(0.3, 1.0), steps=1)
        else:
            dropoff = dict(point=point, normal=normal, rise=rng.uniform(0.12, 0.2),
                           run=rng.uniform(0.25, 0.35), steps=int(rng.integers(3, MAX_STEPS + 1)))

    def clear_of_drop(center, half, yaw, margin=0.15):
        if dropoff is None:
            return True
        s = (_rect_corners(center, half, yaw) - dropoff["point"]) @ dropoff["normal"]
        return bool(np.all(s < -margin))

    def place(half, min_dist, max_dist, tries=20):
        for _ in range(tries):
            angle, dist = rng.uniform(-0.9, 0.9), rng.uniform(min_dist, max_dist)
            center = dist * np.array([math.cos(angle), math.sin(angle)])
            yaw = rng.uniform(0, math.pi)
            rect = (center, half, yaw)
            if (np.min(np.linalg.norm(_rect_corners(*rect), axis=1)) > 0.8
                    and clear_of_drop(*rect)
                    and not any(_rects_overlap(rect, other, 0.1) for other in rects)):
                rects.append(rect)
                return rect
        return None

    holes = []
    for _ in range(int(rng.integers(0, MAX_HOLES + 1))):
        rect = place(rng.uniform(0.15, 0.6, 2), 1.0, 5.0)
        if rect is not None:
            holes.append(dict(center=rect[0], half=rect[1], yaw=rect[2],
                              depth=rng.uniform(0.2, 1.0)))
    for _ in range(int(rng.integers(0, 7))):
        rect = place(rng.uniform(0.1, 0.6, 2), 0.8, 6.0)
        if rect is not None:
            boxes.append(dict(center=rect[0], half=rect[1], yaw=rect[2],
                              z=(0.0, rng.uniform(0.1, 1.2)), color=colour()))
    for _ in range(int(rng.integers(0, 3))):
        rect = place(rng.uniform(0.2, 0.7, 2), 1.0, 5.0)
        if rect is not None:
            low = rng.random() < 0.5  # half block the robot, half let it pass underneath
            bottom = rng.uniform(0.15, clearance) if low else rng.uniform(clearance, clearance + 0.5)
            boxes.append(dict(center=rect[0], half=rect[1], yaw=rect[2],
                              z=(bottom, bottom + rng.uniform(0.03, 0.4)), color=colour()))

    elevation, azimuth = rng.uniform(0.35, 1.4), rng.uniform(-math.pi, math.pi)
    light = (math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth),
             math.sin(elevation))
    seeds = rng.integers(0, 2 ** 32, 2, dtype=np.uint64)
    scene = make_scene(
        boxes, holes, dropoff, clearance,
        floor_kind=int(rng.integers(0, 3)), floor_colors=_palette(rng),
        floor_scale=rng.uniform(0.15, 0.6), floor_angle=rng.uniform(0, math.pi),
        floor_offset=rng.uniform(-10, 10, 2), floor_seed=int(seeds[0]),
        lower_tint=rng.uniform(0.45, 1.0), pit_color=rng.uniform(0.05, 0.35, 3),
        sky_color=rng.uniform(0.4, 0.95, 3), light_dir=light, ambient=rng.uniform(0.3, 0.7),
        gain=rng.uniform(0.6, 1.3), tint=1.0 + rng.uniform(-0.1, 0.1, 3),
        noise_sigma=rng.uniform(1.0, 6.0), noise_seed=int(seeds[1]),
        blur_shift=rng.uniform(0.0, 0.05) if motion_blur else 0.0,
        blur_yaw=math.radians(rng.uniform(-1.0, 1.0)) if motion_blur else 0.0)
    return scene, cam


def stack(items: Sequence) -> object:
    """Stack pytrees (scenes, Cameras) along a new leading axis."""
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *items)


# --------------------------------------------------------------------------- ray casting

def _rotate(xy, yaw):
    """Rotate ``(..., 2)`` by ``yaw`` (counter-clockwise); ``yaw`` broadcasts with ``xy[..., 0]``."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1)


def _to_local(xy, center, yaw):
    """World ``(..., 2)`` -> the frame of a rectangle at ``center`` turned by ``yaw``."""
    return _rotate(xy - center, -yaw)


def _drop_s(xy, scene: Scene):
    """Signed distance past the ledge line (> 0: over the drop)."""
    return jnp.sum((xy - scene.drop_point) * scene.drop_normal, axis=-1)


def _in_holes(xy, scene: Scene):
    """``(..., K) bool`` strictly inside each valid hole's rectangle."""
    local = _to_local(xy[..., None, :], scene.hole_center, scene.hole_yaw)
    inside = jnp.all(jnp.abs(local) < scene.hole_half, axis=-1)
    return inside & scene.hole_valid


def drivable(xy: jax.Array, scene: Scene) -> jax.Array:
    """``(..., 2)`` ground points -> ``(...,) bool``: the robot may drive there (upper floor,
    not past the drop, not in a hole, not under a box lower than ``scene.clearance``)."""
    upper = ~scene.drop_valid | (_drop_s(xy, scene) < 0)
    local = _to_local(xy[..., None, :], scene.box_center, scene.box_yaw)
    under = (jnp.all(jnp.abs(local) <= scene.box_half, axis=-1) & scene.box_valid
             & (scene.box_z[:, 0] < scene.clearance))
    return upper & ~jnp.any(_in_holes(xy, scene), -1) & ~jnp.any(under, -1)


def dropoff_penetration(xy: jax.Array, scene: Scene) -> jax.Array:
    """``(..., 2)`` ground points -> ``(...,) float32``: how far (metres) the point lies inside a
    drop-off region -- past the ledge line or inside a hole rim; <= 0 outside all of them (then
    minus the distance to the nearest one)."""
    s = jnp.where(scene.drop_valid, _drop_s(xy, scene), -_INF)
    local = _to_local(xy[..., None, :], scene.hole_center, scene.hole_yaw)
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
    lo_o = _to_local(o[:2], scene.box_center, scene.box_yaw)           # (B, 2)
    ld = _rotate(jnp.broadcast_to(d[:2], lo_o.shape), -scene.box_yaw)  # (B, 2)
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
    normal = jnp.concatenate([_rotate(local_normal[:, :2], scene.box_yaw),
                              local_normal[:, 2:]], -1)
    return jnp.where(hit, t_near, _INF), normal


def _segment_blocked(o, q, scene: Scene):
    """``()`` bool: the segment from ``o`` to ``q`` (3-vectors) crosses a valid box."""
    t1, t2, _ = _box_slabs(o, q - o, scene)
    t_near = jnp.max(jnp.minimum(t1, t2), -1)
    t_far = jnp.min(jnp.maximum(t1, t2), -1)
    return jnp.any(scene.box_valid & (t_near <= t_far) & (t_near < 1.0) & (t_far > 0.0))


def _trace(o, d, scene: Scene):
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
    local = _to_local(o[:2] + t_bottom[:, None] * d[:2], scene.hole_center, scene.hole_yaw)
    bottom_ok = scene.hole_valid & jnp.all(jnp.abs(local) <= scene.hole_half, -1) & down
    lo_o = _to_local(o[:2], scene.hole_center, scene.hole_yaw)            # (K, 2)
    ld = _rotate(jnp.broadcast_to(d[:2], lo_o.shape), -scene.hole_yaw)   # (K, 2)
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
    wall_n = _rotate(wall_local_n, scene.hole_yaw[:, None, None])            # (K, 2, 2, 2)
    wall_n = jnp.concatenate([wall_n, jnp.zeros(wall_n.shape[:-1] + (1,))], -1).reshape(-1, 3)
    # Boxes.
    t_box, box_n = _box_hits(o, d, scene)

    def ok_t(t, ok):
        return jnp.where(ok & (t > _EPS_T), t, _INF).reshape(-1)

    ts = jnp.concatenate([ok_t(t_floor, floor_ok), ok_t(t_tread, tread_ok),
                          ok_t(t_bottom, bottom_ok), ok_t(t_wall, wall_ok), t_box])
    n_k, n_h = MAX_STEPS, MAX_HOLES
    surfaces = np.concatenate([[FLOOR], [LOWER_FLOOR] * n_k, [PIT_BOTTOM] * n_h,
                               [PIT_WALL] * 4 * n_h, [BOX] * MAX_BOXES]).astype(np.int32)
    box_index = np.concatenate([np.zeros(1 + n_k + 5 * n_h, np.int32),
                                np.arange(MAX_BOXES, dtype=np.int32)])
    normals = jnp.concatenate([jnp.broadcast_to(up_n, (1 + n_k + n_h, 3)), wall_n, box_n])
    first = jnp.argmin(ts)
    t = ts[first]
    hit = jnp.isfinite(t)
    return (jnp.where(hit, t, 0.0), jnp.where(hit, jnp.asarray(surfaces)[first], SKY),
            normals[first], jnp.asarray(box_index)[first])


# --------------------------------------------------------------------------- textures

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
    q = _rotate(xy + scene.floor_offset, scene.floor_angle) / scene.floor_scale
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


def _shade_pixel(o, d, t, surface, normal, box, fx, scene: Scene):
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


# --------------------------------------------------------------------------- rendering

def _pixel_rays(cam: geometry.Camera, width: int, height: int):
    """``(H*W, 3)`` base-frame ray directions (optical z = 1) and the ``(3,)`` origin."""
    u, v = jnp.meshgrid(jnp.arange(width, dtype=jnp.float32), jnp.arange(height, dtype=jnp.float32))
    rays = jnp.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, jnp.ones_like(u)], -1)
    transform = cam.camera_to_base
    return rays.reshape(-1, 3) @ transform[:3, :3].T, transform[:3, 3]


def _chunk() -> int | None:
    """Rays per chunk: on CPU, mapping over cache-sized chunks is ~4x faster than one vmap over
    all pixels; accelerators take the whole frame (and batch) at once."""
    return 16384 if jax.default_backend() == "cpu" else None


def _map(fn, xs, chunk: int | None):
    """``vmap(fn)(xs)``, or the same computed ``chunk`` items at a time."""
    if chunk is None:
        return jax.vmap(fn)(xs)
    return jax.lax.map(fn, xs, batch_size=chunk)


def _sub_frame(scene: Scene, cam: geometry.Camera, width: int, height: int, offset):
    """Trace every pixel with the camera moved ``offset`` sub-frame steps (motion blur)."""
    rays, origin = _pixel_rays(cam, width, height)
    yaw = offset * scene.blur_yaw
    rays = jnp.concatenate([_rotate(rays[:, :2], yaw), rays[:, 2:]], -1)
    forward = _rotate(jnp.array([1.0, 0.0]), yaw) * offset * scene.blur_shift
    origin = origin.at[:2].add(forward)

    def pixel(d):  # one ray: vmapped (or chunk-mapped) over all pixels
        t, surface, normal, box = _trace(origin, d, scene)
        return t, surface, _shade_pixel(origin, d, t, surface, normal, box, cam.fx, scene)

    t, surface, rgb = _map(pixel, rays, _chunk())
    return origin, rays, t, surface, rgb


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
    rgb = rgb_sum / sub_frames * scene.gain * scene.tint
    key = jax.random.PRNGKey(scene.noise_seed)
    noisy = rgb * 255.0 + scene.noise_sigma * jax.random.normal(key, rgb.shape)
    image = jnp.clip(jnp.round(noisy), 0, 255).astype(jnp.uint8).reshape(height, width, 3)
    hit = surface != SKY
    points = jnp.where(hit[:, None], origin + t[:, None] * rays, 0.0)
    points = points.at[:, 2].set(jnp.where(surface == FLOOR, 0.0, points[:, 2]))  # exactly z = 0
    free = (surface == FLOOR) & drivable(points[:, :2], scene)
    return Frame(rgb=image, free=free.astype(jnp.uint8).reshape(height, width),
                 depth=t.reshape(height, width).astype(jnp.float32),
                 surface=surface.reshape(height, width), points=points.reshape(height, width, 3),
                 boundary=scene_boundary(scene, cam) if with_boundary else None)


@functools.partial(jax.jit, static_argnames=("width", "height", "sub_frames", "boundary"))
def render(scenes: Scene, cams: geometry.Camera, width: int, height: int,
           sub_frames: int = 1, boundary: bool = True) -> Frame:
    """Render a batch of scenes, each through its own camera.

    Args:
      scenes: a :class:`Scene` with a leading batch axis ``B`` on every field (:func:`stack`).
      cams: a :class:`fsjax.geometry.Camera` (no distortion) with the same leading axis; its
        static width/height must equal ``width``/``height``.
      width, height: static frame size in pixels.
      sub_frames: static; 1 (no motion blur) or an odd count of sub-frames to average.
      boundary: static; compute :attr:`Frame.boundary` (else None; about a third of the cost
        on CPU).

    Returns:
      :class:`Frame` with a leading ``B`` axis on every field.
    """
    if sub_frames < 1 or sub_frames % 2 == 0:
        raise FsjaxError(f"synthetic render: 'sub_frames' must be odd and >= 1, got {sub_frames}")
    one = lambda sc: _render_one(sc[0], sc[1], width, height, sub_frames, boundary)  # noqa: E731
    return _map(one, (scenes, cams), 1 if _chunk() else None)


# --------------------------------------------------------------------------- boundary

def _edges(scene: Scene, origin_xy):
    """``(E, 2)`` starts, ends, unit normals towards the free side, ``(E,)`` valid."""
    corners = jnp.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])  # counter-clockwise

    def rectangles(center, half, yaw, valid):
        pts = _rotate(corners[None] * half[:, None], yaw[:, None]) + center[:, None]  # (N, 4, 2)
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
    blocked = _map(lambda q: _segment_blocked(origin, q, scene), probe3, _chunk())
    points = jnp.concatenate([xy, jnp.zeros(xy.shape[:-1] + (1,))], -1).reshape(-1, 3)
    uv, in_front = geometry.ground_to_pixels(points, cam)
    offset = points[:, :2] - origin[:2]
    in_range = jnp.sum(offset * offset, -1) <= cam.max_range_m ** 2
    valid = (on_edge.reshape(-1) & drivable(probe.reshape(-1, 2), scene) & ~blocked & in_front
             & geometry.inside_image(uv, cam.width, cam.height) & in_range)
    same_edge = (j[None] + 1 < count[:, None]).reshape(-1)
    connected = valid & jnp.roll(valid, -1) & same_edge
    return Boundary(jnp.where(valid[:, None], points, 0.0), valid, connected)


# --------------------------------------------------------------------------- batches, datasets

def cameras(configs: Sequence[CameraConfig]) -> geometry.Camera:
    """Stack camera configs into one batched :class:`fsjax.geometry.Camera`."""
    return stack([geometry.Camera.from_config(c) for c in configs])


def render_batch(seeds: Sequence, width: int = 480, height: int = 360, motion_blur: bool = False,
                 boundary: bool = True, fixed_camera: bool = False
                 ) -> tuple[Frame, list[CameraConfig], Scene]:
    """Sample one scene per seed (host) and render them all (device, one jitted call).

    Args:
      seeds: ints or tuples of ints, one per frame (:func:`sample_scene`).
      width, height: frame size in pixels.
      motion_blur: average three sub-frames of a moving camera.
      boundary: also compute the true boundary (``frames.boundary``; else None).
      fixed_camera: the default camera for every frame (:func:`sample_scene`).

    Returns:
      ``(frames, camera_configs, scenes)``: a batched :class:`Frame` (device arrays), the
      ``B`` camera configs, and the batched :class:`Scene` (NumPy).
    """
    sampled = [sample_scene(seed, width, height, motion_blur, fixed_camera) for seed in seeds]
    scenes = stack([s for s, _ in sampled])
    configs = [c for _, c in sampled]
    frames = render(scenes, cameras(configs), width=width, height=height,
                    sub_frames=3 if motion_blur else 1, boundary=boundary)
    return frames, configs, scenes


def split_seed(seed: int, split: str, index: int) -> tuple[int, int, int]:
    """The scene seed of frame ``index`` of ``split``: distinct for every (seed, split, index),
    so the train, val and test splits never share a scene."""
    return (int(seed), SPLITS.index(split), int(index))


DEFAULT_SIZES = {"train": 64, "val": 16, "test": 16}


@functools.lru_cache(maxsize=4)
def load_synthetic(split: str = "train", seed: int = 0, n: int | None = None, width: int = 480,
                   height: int = 360, motion_blur: bool = False, fixed_camera: bool = False,
                   batch: int = 8) -> Dataset:
    """A :class:`~fsjax.data.Dataset` of ``n`` rendered frames (default DEFAULT_SIZES[split])
    with 0/1 labels (no ignore); cached, arrays read-only."""
    if split not in SPLITS:
        raise FsjaxError(f"synthetic: split {split!r} is not one of {', '.join(SPLITS)}")
    n = DEFAULT_SIZES[split] if n is None else n
    seeds = [split_seed(seed, split, i) for i in range(n)]
    images, labels = [], []
    for start in range(0, n, batch):
        frames, _, _ = render_batch(seeds[start:start + batch], width, height, motion_blur,
                                    boundary=False, fixed_camera=fixed_camera)
        images.append(np.asarray(frames.rgb))
        labels.append(np.asarray(frames.free))
    frames_np, labels_np = np.concatenate(images), np.concatenate(labels)
    frames_np.setflags(write=False)
    labels_np.setflags(write=False)
    names = tuple(f"synthetic_{seed}_{split}_{i:05d}" for i in range(n))
    source = f"synthetic:?seed={seed}&n={n}&width={width}&height={height} ({split})"
    return Dataset(frames_np, labels_np, names, source)


def write_folder(root, split: str = "test", seed: int = 0, n: int = 16, width: int = 480,
                 height: int = 360, motion_blur: bool = False, fixed_camera: bool = True) -> Path:
    """Write a split as a folder dataset (``ROOT/images/*.png``, ``ROOT/masks/*.png`` with
    255 = free) plus ``ROOT/cameras.json`` (each frame's CameraConfig), for ``folder:ROOT`` and
    ``fsjax infer --input ROOT/images``. Host side; returns ``ROOT``."""
    import json

    import cv2

    root = Path(root)
    data = load_synthetic(split, seed, n, width, height, motion_blur, fixed_camera)
    seeds = [split_seed(seed, split, i) for i in range(n)]
    configs = [sample_scene(s, width, height, motion_blur, fixed_camera)[1] for s in seeds]
    for sub in ("images", "masks"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    for name, frame, label in zip(data.names, data.frames, data.labels):
        ok = cv2.imwrite(str(root / "images" / f"{name}.png"), frame[..., ::-1])
        ok &= cv2.imwrite(str(root / "masks" / f"{name}.png"), label * np.uint8(255))
        if not ok:
            raise FsjaxError(f"{root}: cannot write synthetic frames there")
    (root / "cameras.json").write_text(json.dumps(
        {name: to_dict(c) for name, c in zip(data.names, configs)}, indent=1))
    return root
