"""Random rooms and cameras, drawn on the host with NumPy, deterministic from a seed.

A scene is a room, a corridor or a hall of realistic size (walls with baseboards, doors,
windows, a ceiling with lights) furnished with tables (legs and an overhanging top), chairs,
shelves and cabinets, sofas, people-like upright shapes, boxes, cables and rugs; plus, as
before, an optional ledge or downward stairs and up to two holes. Appearance is randomised
over realistic indoor looks (neutral walls mostly, six floor materials with real-world
palettes, some saturated scenes), lighting (point lights, fill, contact shadows, glossy
floors) and camera (exposure, white balance, vignetting, noise, motion blur).
"""

from __future__ import annotations

import math

import numpy as np

from fsjax.config import CameraConfig
from fsjax.data.synthetic import photos as photo_lib
from fsjax.data.synthetic.scene import (FABRIC, FLOOR_CARPET, FLOOR_CONCRETE, FLOOR_MARBLE,
                                        FLOOR_TILES, FLOOR_VINYL, FLOOR_WOOD, MAX_BOXES,
                                        MAX_HOLES, MAX_LIGHTS, MAX_RANGE_M, MAX_RUGS, MAX_STEPS,
                                        METAL, PAINT, WINDOW, WOOD, Scene, make_scene,
                                        rect_corners, rects_overlap)

WALL_HALF_M = 0.05   # walls are boxes 10 cm thick


def sample_camera(rng: np.random.Generator, width: int, height: int) -> CameraConfig:
    """A random camera: a robot's (height 0.2-1.0 m, p 0.6) or hand-held (1.0-1.6 m), pitch
    0-35 deg down, roll +-3 deg, horizontal field of view 50-90 deg, centred principal point,
    no distortion, range MAX_RANGE_M."""
    hfov = math.radians(rng.uniform(50.0, 90.0))
    focal = (width / 2) / math.tan(hfov / 2)
    robot = rng.random() < 0.6
    height_m = rng.uniform(0.2, 1.0) if robot else rng.uniform(1.0, 1.6)
    return CameraConfig(width=width, height=height, fx=focal, fy=focal, cx=(width - 1) / 2,
                        cy=(height - 1) / 2, height_m=float(height_m),
                        pitch_deg=float(rng.uniform(3.0 if robot else 0.0, 35.0)),
                        roll_deg=float(rng.uniform(-3.0, 3.0)), max_range_m=MAX_RANGE_M)


# --------------------------------------------------------------------------- palettes

_NEUTRAL_WALLS = np.array([[0.93, 0.93, 0.91], [0.90, 0.87, 0.80], [0.80, 0.80, 0.78],
                           [0.86, 0.82, 0.72], [0.70, 0.72, 0.74], [0.95, 0.92, 0.85]])


def _jitter(rng, colour, amount=0.04):
    return np.clip(np.asarray(colour) * rng.uniform(0.85, 1.1) + rng.normal(0, amount, 3), 0, 1)


def _wall_colour(rng):
    if rng.random() < 0.75:
        return _jitter(rng, _NEUTRAL_WALLS[rng.integers(len(_NEUTRAL_WALLS))], 0.02)
    return np.clip(0.5 * rng.uniform(0.2, 1.0, 3) + 0.4, 0, 1)          # pastel paint


def _saturated(rng):
    return rng.uniform(0.05, 0.95, 3)


def _floor_look(rng) -> dict:
    """Floor material, palette (base, alternate, grout/gap/vein), scale, gloss."""
    kind = int(rng.choice([FLOOR_TILES, FLOOR_WOOD, FLOOR_CARPET, FLOOR_CONCRETE, FLOOR_VINYL,
                           FLOOR_MARBLE], p=[0.2, 0.2, 0.15, 0.15, 0.15, 0.15]))
    if kind == FLOOR_TILES:
        base = _jitter(rng, [[0.85, 0.85, 0.83], [0.8, 0.75, 0.65], [0.6, 0.6, 0.6],
                             [0.65, 0.42, 0.32], [0.3, 0.3, 0.3]][rng.integers(5)])
        colours = [base, base * rng.uniform(0.9, 1.05), base * rng.uniform(0.45, 0.85)]
        scale, gloss = rng.uniform(0.2, 0.6), rng.uniform(0.0, 0.5)
    elif kind == FLOOR_WOOD:
        base = np.clip(np.array([0.55, 0.38, 0.22]) * rng.uniform(0.45, 1.5) + rng.normal(0, 0.03, 3), 0, 1)
        colours = [base, base * rng.uniform(0.7, 0.95), base * 0.35]
        scale, gloss = rng.uniform(0.08, 0.22), rng.uniform(0.0, 0.35)
    elif kind == FLOOR_CARPET:
        hue = rng.uniform(0.1, 0.9, 3)
        base = (0.4 * hue + 0.6 * hue.mean()) * rng.uniform(0.5, 1.2)
        colours = [base, base * rng.uniform(0.8, 1.1), base * 0.7]
        scale, gloss = rng.uniform(0.3, 1.0), 0.0
    elif kind == FLOOR_CONCRETE:
        base = np.full(3, rng.uniform(0.35, 0.7)) + rng.normal(0, 0.02, 3)
        colours = [base, base * rng.uniform(0.75, 0.95), base * 0.6]
        scale, gloss = rng.uniform(0.8, 1.5), rng.uniform(0.0, 0.3)
    elif kind == FLOOR_VINYL:
        base = _jitter(rng, [[0.75, 0.75, 0.72], [0.8, 0.76, 0.66], [0.62, 0.68, 0.7],
                             [0.6, 0.7, 0.6], [0.55, 0.55, 0.58]][rng.integers(5)])
        colours = [base, base * rng.choice([0.6, 1.25]), base * 0.8]
        scale, gloss = rng.uniform(0.4, 1.0), rng.uniform(0.2, 0.7)
    else:
        base = _jitter(rng, [[0.9, 0.9, 0.88], [0.88, 0.84, 0.76], [0.3, 0.3, 0.32]][rng.integers(3)], 0.02)
        colours = [base, base * 0.95, np.clip(base * rng.uniform(0.4, 0.7), 0, 1)]
        scale, gloss = rng.uniform(0.3, 0.7), rng.uniform(0.3, 0.8)
    # Many real floors are matte; a matte scene also skips the reflection pass (shading.shade).
    if rng.random() >= {FLOOR_VINYL: 0.7, FLOOR_MARBLE: 0.8}.get(kind, 0.4):
        gloss = 0.0
    if rng.random() < 0.15:  # some scenes keep the old saturated look
        base = _saturated(rng)
        colours = [base, np.clip(base + rng.normal(0, 0.12, 3), 0, 1), base * rng.uniform(0.3, 1.2)]
    return dict(floor_kind=kind, floor_colors=np.clip(np.stack(colours), 0, 1),
                floor_scale=scale, floor_gloss=gloss)


def _object_colour(rng, material):
    if material == WOOD:
        return np.clip(np.array([0.5, 0.34, 0.2]) * rng.uniform(0.4, 1.6), 0, 1)
    if material == METAL:
        return np.full(3, rng.uniform(0.25, 0.8))
    if rng.random() < 0.5:
        return _jitter(rng, _NEUTRAL_WALLS[rng.integers(len(_NEUTRAL_WALLS))] * rng.uniform(0.2, 1.0))
    return _saturated(rng)


# --------------------------------------------------------------------------- objects

def _box(center, half, z, material=PAINT, color=(0.5, 0.5, 0.5), base=0.0, yaw=0.0):
    return dict(center=tuple(center), half=tuple(half), z=tuple(z), material=material,
                color=tuple(color), base=base, yaw=yaw)


def _table(rng):
    """Legs and an overhanging top (the robot sees the floor under it, blocked or not)."""
    hx, hy = rng.uniform(0.3, 0.9), rng.uniform(0.3, 0.5)
    top, thick, leg = rng.uniform(0.45, 0.78), rng.uniform(0.025, 0.05), rng.uniform(0.015, 0.035)
    material = int(rng.choice([WOOD, PAINT, METAL], p=[0.6, 0.25, 0.15]))
    colour = _object_colour(rng, material)
    parts = [_box((0, 0), (hx, hy), (top - thick, top), material, colour)]
    inset = leg + rng.uniform(0.0, 0.06)
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(_box((sx * (hx - inset), sy * (hy - inset)), (leg, leg), (0, top - thick),
                              material, colour * 0.9))
    return (hx, hy), parts


def _chair(rng):
    h = rng.uniform(0.2, 0.25)
    seat, leg = rng.uniform(0.42, 0.48), rng.uniform(0.012, 0.025)
    material = int(rng.choice([WOOD, FABRIC, METAL, PAINT]))
    colour = _object_colour(rng, material)
    parts = [_box((0, 0), (h, h), (seat - 0.04, seat), material, colour),
             _box((-h + 0.02, 0), (0.02, h), (seat, seat + rng.uniform(0.35, 0.5)), material, colour)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(_box((sx * (h - leg), sy * (h - leg)), (leg, leg), (0, seat - 0.04),
                              METAL if material == FABRIC else material, colour * 0.8))
    return (h, h), parts


def _person(rng):
    """An upright person-like shape: legs, torso, head."""
    s = rng.uniform(0.85, 1.1)
    trousers = _jitter(rng, [[0.15, 0.15, 0.2], [0.2, 0.25, 0.4], [0.35, 0.3, 0.25]][rng.integers(3)])
    shirt, skin = _saturated(rng) * rng.uniform(0.4, 1.0), _jitter(rng, [0.8, 0.6, 0.48]) * rng.uniform(0.45, 1.1)
    parts = [_box((0, 0.09), (0.08, 0.07), (0, 0.85 * s), FABRIC, trousers),
             _box((0, -0.09), (0.08, 0.07), (0, 0.85 * s), FABRIC, trousers),
             _box((0, 0), (0.12, 0.21), (0.85 * s, 1.45 * s), FABRIC, shirt),
             _box((0, 0), (0.09, 0.08), (1.48 * s, 1.72 * s), FABRIC, skin)]
    return (0.12, 0.21), parts


def _sofa(rng):
    hx, hy = rng.uniform(0.35, 0.5), rng.uniform(0.7, 1.1)
    colour = _object_colour(rng, FABRIC)
    return (hx, hy), [_box((0, 0), (hx, hy), (0, rng.uniform(0.35, 0.45)), FABRIC, colour),
                      _box((-hx + 0.1, 0), (0.1, hy), (0, rng.uniform(0.75, 0.9)), FABRIC, colour * 0.9)]


def _clutter(rng):
    """A box, bin, appliance or pot: one block."""
    hx, hy = rng.uniform(0.1, 0.5, 2)
    material = int(rng.choice([PAINT, FABRIC, METAL, WOOD]))
    return (hx, hy), [_box((0, 0), (hx, hy), (0, rng.uniform(0.1, 1.2)), material,
                           _object_colour(rng, material))]


def _cable(rng):
    length = rng.uniform(0.3, 1.2)
    colour = np.full(3, rng.choice([0.05, 0.2, 0.9])) + rng.normal(0, 0.02, 3)
    return (length, 0.006), [_box((0, 0), (length, 0.006), (0, 0.012), PAINT, np.clip(colour, 0, 1))]


def _overhang(rng, clearance):
    """A free-standing high shelf or bar top: half block the robot, half let it pass."""
    hx, hy = rng.uniform(0.2, 0.7, 2)
    low = rng.random() < 0.5
    bottom = rng.uniform(0.15, clearance) if low else rng.uniform(clearance, clearance + 0.5)
    material = int(rng.choice([WOOD, PAINT, METAL]))
    return (hx, hy), [_box((0, 0), (hx, hy), (bottom, bottom + rng.uniform(0.03, 0.3)), material,
                           _object_colour(rng, material))]


def _transform(parts, center, yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    out = []
    for part in parts:
        x, y = part["center"]
        out.append(dict(part, center=(center[0] + c * x - s * y, center[1] + s * x + c * y),
                        yaw=part["yaw"] + yaw))
    return out


# --------------------------------------------------------------------------- scenes

def sample_scene(seed, width: int = 480, height: int = 360, motion_blur: bool = False,
                 fixed_camera: bool = False, photos: str | None = None,
                 photo_floor: float = photo_lib.FLOOR_SHARE) -> tuple[Scene, CameraConfig]:
    """A random scene and camera, deterministic from ``seed`` (an int or a tuple of ints).

    With ``fixed_camera`` every scene is seen by the documented default camera
    (``CameraConfig.default_for(width, height)``: 0.5 m high, 20 deg down; range MAX_RANGE_M),
    e.g. for ``fsjax infer``, which takes one camera for all frames.

    Contents (module docstring), each drawn at random: a room (p 0.5), corridor (0.35) or hall;
    a ledge (p 0.35) or downward stairs (p 0.25) 1-4 m ahead, 0-2 holes, furniture and clutter
    up to MAX_BOXES boxes. Objects do not overlap each other, the holes or the drop, stay
    inside the walls and keep 0.8 m from the robot; rugs (free) may lie under furniture.
    ``motion_blur`` adds the sub-frame blur of a moving camera (:func:`render`'s
    ``sub_frames``); image-space blur is drawn either way. ``photos`` (a folder of images)
    dresses the scene in photo patches (:func:`dress_in_photos`; its floor with probability
    ``photo_floor``); everything else about the scene stays as without it.
    """
    rng = np.random.default_rng(seed)
    cam = sample_camera(rng, width, height)  # drawn either way, so scenes do not change
    if fixed_camera:
        cam = CameraConfig.default_for(width, height, max_range_m=MAX_RANGE_M)
    clearance = cam.height_m + 0.1
    rects: list[tuple] = []   # (center, half, yaw) of everything placed, for overlap tests
    boxes: list[dict] = []

    # The room, in its own frame (x ahead, y left; the robot at the origin), turned by `turn`.
    layout = rng.choice(["room", "corridor", "hall"], p=[0.5, 0.35, 0.15])
    if layout == "room":
        front, back, left, right = rng.uniform(2.5, 8.0), rng.uniform(0.5, 3.0), rng.uniform(1.0, 4.0), rng.uniform(1.0, 4.0)
        ceiling = rng.uniform(2.4, 3.2)
    elif layout == "corridor":
        width_m = rng.uniform(1.4, 3.0)
        left = rng.uniform(0.35, 0.65) * width_m
        right, front, back = width_m - left, rng.uniform(6.0, 20.0), rng.uniform(0.5, 3.0)
        ceiling = rng.uniform(2.4, 3.0)
    else:
        front, back, left, right = rng.uniform(7.0, 15.0), rng.uniform(1.0, 4.0), rng.uniform(4.0, 8.0), rng.uniform(4.0, 8.0)
        ceiling = rng.uniform(3.0, 5.0)
    turn = rng.uniform(-0.5, 0.5) if layout != "corridor" else rng.uniform(-0.25, 0.25)
    wall_colour, base_height = _wall_colour(rng), rng.uniform(0.06, 0.15) if rng.random() < 0.7 else 0.0
    # (along-wall direction unit, inward normal, centre, half length) per wall, room frame
    walls = [((0, 1), (-1, 0), (front + WALL_HALF_M, (left - right) / 2), (left + right) / 2 + 0.2),
             ((1, 0), (0, -1), ((front - back) / 2, left + WALL_HALF_M), (front + back) / 2 + 0.2),
             ((1, 0), (0, 1), ((front - back) / 2, -right - WALL_HALF_M), (front + back) / 2 + 0.2),
             ((0, 1), (1, 0), (-back - WALL_HALF_M, (left - right) / 2), (left + right) / 2 + 0.2)]
    colours = [wall_colour if rng.random() < 0.8 else _wall_colour(rng) for _ in walls]
    for (along, _, centre, half), colour in zip(walls, colours):
        yaw = math.atan2(along[1], along[0])
        boxes += _transform([_box((0, 0), (half, WALL_HALF_M), (-5.0, ceiling), PAINT, colour,
                                  base_height)], centre, 0.0)
        boxes[-1]["yaw"] = yaw
    boxes = _transform(boxes, (0.0, 0.0), turn)
    for b in boxes:
        rects.append((np.array(b["center"]), np.array(b["half"]), b["yaw"]))

    def room_frame(center, yaw):  # object pose in the room frame -> world pose
        (c,) = _transform([_box(center, (0, 0), (0, 0))], (0.0, 0.0), turn)
        return np.array(c["center"]), yaw + turn

    dropoff = None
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
        s = (rect_corners(center, half, yaw) - dropoff["point"]) @ dropoff["normal"]
        return bool(np.all(s < -margin))

    def inside_room(center, half, yaw, margin=0.02):
        c, s = math.cos(-turn), math.sin(-turn)
        local = rect_corners(center, half, yaw) @ np.array([[c, s], [-s, c]])
        return bool(np.all((local[:, 0] < front - margin) & (local[:, 0] > -back + margin)
                           & (local[:, 1] < left - margin) & (local[:, 1] > -right + margin)))

    def fits(rect, near=0.8, margin=0.02):
        return (np.min(np.linalg.norm(rect_corners(*rect), axis=1)) > near and clear_of_drop(*rect)
                and inside_room(*rect, margin)
                and not any(rects_overlap(rect, other, 0.1) for other in rects[4:]))

    def place(half, min_dist, max_dist, tries=20):
        for _ in range(tries):
            angle, dist = rng.uniform(-0.9, 0.9), rng.uniform(min_dist, max_dist)
            center = dist * np.array([math.cos(angle), math.sin(angle)])
            rect = (center, np.asarray(half), rng.uniform(0, math.pi))
            if fits(rect):
                rects.append(rect)
                return rect
        return None

    def on_wall(half_along, depth, tries=10):
        """A pose flush with a random wall (not the one behind), facing into the room."""
        for _ in range(tries):
            along, inward, centre, half = walls[int(rng.integers(3))]
            offset = rng.uniform(-half + half_along + 0.3, half - half_along - 0.3) if half > half_along + 0.3 else None
            if offset is None:
                continue
            point = (np.array(centre) + offset * np.array(along)
                     + (WALL_HALF_M + depth) * np.array(inward))
            center, yaw = room_frame(point, math.atan2(along[1], along[0]))
            rect = (center, np.array([half_along, depth]), yaw)
            if fits(rect, near=0.5, margin=-0.01):
                rects.append(rect)
                return rect
        return None

    holes = []
    for _ in range(int(rng.integers(0, MAX_HOLES + 1))):
        rect = place(rng.uniform(0.15, 0.6, 2), 1.0, 5.0)
        if rect is not None:
            holes.append(dict(center=rect[0], half=rect[1], yaw=rect[2],
                              depth=rng.uniform(0.2, 1.0)))

    def add(parts, rect):
        if rect is not None and len(boxes) + len(parts) <= MAX_BOXES:
            boxes.extend(_transform(parts, rect[0], rect[2]))

    # Doors and windows on the walls; then furniture, people and clutter in the room.
    for _ in range(int(rng.integers(0, 3))):
        w = rng.uniform(0.4, 0.55)
        rect = on_wall(w + 0.05, 0.03)
        open_door = rng.random() < 0.35
        frame = _object_colour(rng, WOOD) if rng.random() < 0.4 else _jitter(rng, [0.92, 0.92, 0.9])
        leaf = np.full(3, rng.uniform(0.03, 0.15)) if open_door else (
            _object_colour(rng, WOOD) if rng.random() < 0.5 else _object_colour(rng, PAINT))
        add([_box((0, 0), (w + 0.05, 0.03), (0, 2.1), WOOD, frame),
             _box((0, 0.015), (w, 0.03), (0, 2.05), PAINT if open_door else WOOD, leaf)], rect)
    if rng.random() < 0.5:
        w = rng.uniform(0.4, 1.0)
        rect = on_wall(w, 0.02)
        bottom = rng.uniform(0.7, 1.0)
        add([_box((0, 0), (w, 0.02), (bottom, min(bottom + rng.uniform(1.0, 1.5), ceiling - 0.2)),
                  WINDOW, (1, 1, 1))], rect)
    if rng.random() < 0.4:   # cabinet or bookcase against a wall
        w, depth = rng.uniform(0.3, 1.0), rng.uniform(0.15, 0.3)
        rect = on_wall(w, depth)
        material = int(rng.choice([WOOD, PAINT, METAL]))
        add([_box((0, 0), (w, depth), (0, rng.uniform(0.7, 2.1)), material,
                  _object_colour(rng, material))], rect)
    makers = [_table, _chair, _person, _sofa, _clutter, _cable, _overhang]
    weights = np.array([0.17, 0.15, 0.12, 0.08, 0.22, 0.13, 0.13])
    for _ in range(int(rng.integers(1, 9))):
        maker = makers[int(rng.choice(len(makers), p=weights / weights.sum()))]
        half, parts = maker(rng, clearance) if maker is _overhang else maker(rng)
        add(parts, place(half, 0.8, 6.0))

    rugs = []
    for _ in range(int(rng.integers(0, MAX_RUGS + 1)) if rng.random() < 0.4 else 0):
        for _ in range(10):
            angle, dist = rng.uniform(-0.8, 0.8), rng.uniform(0.5, 4.0)
            rect = (dist * np.array([math.cos(angle), math.sin(angle)]),
                    np.array([rng.uniform(0.5, 1.5), rng.uniform(0.4, 1.0)]), rng.uniform(0, math.pi))
            if clear_of_drop(*rect, margin=0.05) and inside_room(*rect):
                field = _saturated(rng) * rng.uniform(0.5, 1.0)
                border = _jitter(rng, [0.85, 0.8, 0.65]) if rng.random() < 0.5 else field * 0.5
                rugs.append(dict(center=rect[0], half=rect[1], yaw=rect[2], colors=(field, border)))
                break

    lights = []
    for _ in range(int(rng.integers(1, MAX_LIGHTS + 1))):
        pos, _ = room_frame((rng.uniform(0.0, min(front, 6.0)), rng.uniform(-right, left)), 0.0)
        lights.append(dict(pos=(pos[0], pos[1], ceiling - 0.02),
                           power=rng.uniform(0.4, 1.2) * ceiling ** 2))
    has_ceiling = rng.random() < 0.9
    ambient = rng.uniform(0.25, 0.6)
    elevation, azimuth = rng.uniform(0.35, 1.4), rng.uniform(-math.pi, math.pi)
    sun = (math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth),
           math.sin(elevation))
    # Auto-exposure on the floor 2 m ahead, then a random exposure error of about +-1/2 stop.
    ahead = np.array([2.0, 0.0, 0.0])
    irradiance = ambient + (1 - ambient) * sun[2] + sum(
        li["power"] * (li["pos"][2]) / np.linalg.norm(np.array(li["pos"]) - ahead) ** 3 for li in lights)
    warm = rng.uniform(-0.1, 0.1)
    seeds = rng.integers(0, 2 ** 32, 2, dtype=np.uint64)
    blur = rng.random() < 0.3
    scene = make_scene(
        boxes, holes, dropoff, clearance, ceiling=ceiling if has_ceiling else None,
        lights=lights, rugs=rugs, **_floor_look(rng), floor_angle=rng.uniform(0, math.pi) if layout != "corridor" else turn + rng.choice([0, math.pi / 2]),
        floor_offset=rng.uniform(-10, 10, 2), floor_seed=int(seeds[0]),
        lower_tint=rng.uniform(0.45, 1.0), pit_color=rng.uniform(0.05, 0.35, 3),
        sky_color=_jitter(rng, [0.75, 0.85, 0.95]), light_dir=sun, ambient=ambient,
        gain=rng.uniform(0.7, 1.4) / irradiance,
        tint=np.array([1 + warm, 1.0, 1 - warm]) + rng.uniform(-0.04, 0.04, 3),
        noise_sigma=rng.uniform(1.0, 7.0), noise_seed=int(seeds[1]),
        base_color=_jitter(rng, [0.92, 0.92, 0.9]) if rng.random() < 0.6 else _object_colour(rng, WOOD),
        occlusion=rng.uniform(0.4, 0.9), ceiling_color=_jitter(rng, [0.92, 0.92, 0.9], 0.02),
        vignette=rng.uniform(0.0, 0.5), blur_px=rng.uniform(1.0, 8.0) * width / 480 if blur else 0.0,
        blur_angle=rng.uniform(-0.4, 0.4) if rng.random() < 0.7 else rng.uniform(0, math.pi),
        blur_shift=rng.uniform(0.0, 0.05) if motion_blur else 0.0,
        blur_yaw=math.radians(rng.uniform(-1.0, 1.0)) if motion_blur else 0.0)
    if photos is not None:
        scene = dress_in_photos(scene, photo_lib.load_bank(photos),
                                np.random.default_rng([*np.atleast_1d(seed).tolist(), 23]),
                                photo_floor)
    return scene, cam


def dress_in_photos(scene: Scene, bank, rng: np.random.Generator,
                    floor_share: float = photo_lib.FLOOR_SHARE) -> Scene:
    """``scene`` with photo patches from ``bank``: the floor wears patch 0 with probability
    ``floor_share``, each box but windows wears patch 1 with probability BOX_SHARE. Drawn from
    ``rng`` alone, so the scene's geometry and its other looks do not change."""
    patches = photo_lib.draw_patches(bank, rng)
    wears = (rng.random(MAX_BOXES) < photo_lib.BOX_SHARE) & (scene.box_material != WINDOW)
    return scene._replace(photos=patches, box_photo=np.where(wears, 1, -1).astype(np.int32),
                          floor_photo=np.asarray(rng.random() < floor_share))
