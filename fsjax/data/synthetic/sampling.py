"""Random scenes and cameras, drawn on the host with NumPy, deterministic from a seed."""

from __future__ import annotations

import math

import numpy as np

from fsjax.config import CameraConfig
from fsjax.data.synthetic.scene import (MAX_HOLES, MAX_RANGE_M, MAX_STEPS, Scene, make_scene,
                                        rect_corners, rects_overlap)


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
        s = (rect_corners(center, half, yaw) - dropoff["point"]) @ dropoff["normal"]
        return bool(np.all(s < -margin))

    def place(half, min_dist, max_dist, tries=20):
        for _ in range(tries):
            angle, dist = rng.uniform(-0.9, 0.9), rng.uniform(min_dist, max_dist)
            center = dist * np.array([math.cos(angle), math.sin(angle)])
            yaw = rng.uniform(0, math.pi)
            rect = (center, half, yaw)
            if (np.min(np.linalg.norm(rect_corners(*rect), axis=1)) > 0.8
                    and clear_of_drop(*rect)
                    and not any(rects_overlap(rect, other, 0.1) for other in rects)):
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
