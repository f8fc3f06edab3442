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
  drop), and *overhangs* (bottom above the floor: table tops, shelves);
* an optional *ceiling*, the plane z = ``ceiling_z``, with up to ``MAX_LIGHTS`` point lights.

**Labels.** A pixel is free when its first hit is the upper floor at z = 0 and that floor point
is *drivable*: not beyond the drop-off, not in a hole, and not under the footprint of a box whose
bottom is lower than the robot's height (``Scene.clearance``: the camera height + 0.1 m for
sampled scenes). So the floor visible under a low overhang is not free (the robot cannot pass),
the floor under a high overhang is. Everything else (boxes, walls, lower floor, pits, ceiling, sky) is 0.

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

**Appearance** (:mod:`.sampling` and :mod:`.shading`): rooms, corridors and halls of
realistic size with a ceiling and lights; walls in mostly neutral paint with baseboards, doors
and windows; tables with legs, chairs, people-like shapes, sofas, shelves, clutter, cables, rugs
(free); six floor materials (tiles, wood, carpet, concrete, vinyl, marble) in real-world
palettes, some scenes in saturated colours; ceiling point lights with fall-off, a directional
fill, soft contact shadows, mirror reflections on glossy floors; exposure and white balance,
vignetting, image-space motion blur, a highlight roll-off, Gaussian sensor noise, JPEG
compression (host, :func:`load_synthetic`), optional sub-frame motion blur (the mean of three
sub-frames with the camera moved forward and turned slightly; labels, depth and boundary belong
to the middle one). None of it changes a label. Cameras are a robot's (0.2-1.0 m high) or
hand-held (1.0-1.6 m), 0-35 deg down, 50-90 deg field of view.

**Shading passes** (per frame): trace every ray; the floor's one material, chosen per scene with
``lax.switch`` (a per-pixel select of six materials cost more than the trace); rugs only in
scenes that have one; lighting per pixel; mirror rays only in scenes with a glossy floor
(``lax.cond``). On CPU frames are rendered one after another (a scan) so these stay branches.

Scenes are sampled on the host with NumPy from a seed (:func:`sample_scene`, deterministic), then
rendered on device by :func:`render` (jitted, vmapped over pixels and over the batch).
:func:`render_batch` does both; :func:`load_synthetic` makes a :class:`~fsjax.data.Dataset`
(the ``synthetic`` dataset spec); :func:`write_folder` writes a split as image/mask files.
On CPU, pixels are traced in chunks of 16384 rays and frames one after another (much faster
there than one vmap over everything); on accelerators the whole batch is one vmap.

Modules: :mod:`.scene` (the arrays), :mod:`.sampling` (random scenes), :mod:`.raycast`,
:mod:`.shading`, :mod:`.boundary`, :mod:`.rendering`, :mod:`.dataset`.
"""

from fsjax.data.synthetic.boundary import Boundary, scene_boundary
from fsjax.data.synthetic.dataset import DEFAULT_SIZES, load_synthetic, split_seed, write_folder
from fsjax.data.synthetic.raycast import drivable, dropoff_penetration
from fsjax.data.synthetic.rendering import RenderedFrame, cameras, render, render_batch
from fsjax.data.synthetic.sampling import sample_camera, sample_scene
from fsjax.data.synthetic.scene import (BOX, CEILING, EDGE_COUNT, EDGE_SAMPLES, EDGE_SPACING_M,
                                        FLOOR, FLOOR_CARPET, FLOOR_CONCRETE, FLOOR_MARBLE,
                                        FLOOR_TILES, FLOOR_VINYL, FLOOR_WOOD, FREE_SIDE_M,
                                        LEDGE_LENGTH_M, LOWER_FLOOR, MAX_BOXES, MAX_HOLES,
                                        MAX_LIGHTS, MAX_RANGE_M, MAX_RUGS, MAX_STEPS, PIT_BOTTOM,
                                        PIT_WALL, SKY, Scene, make_scene, stack)

__all__ = ["BOX", "Boundary", "CEILING", "DEFAULT_SIZES", "EDGE_COUNT", "EDGE_SAMPLES",
           "EDGE_SPACING_M", "FLOOR", "FLOOR_CARPET", "FLOOR_CONCRETE", "FLOOR_MARBLE",
           "FLOOR_TILES", "FLOOR_VINYL", "FLOOR_WOOD", "FREE_SIDE_M", "LEDGE_LENGTH_M",
           "LOWER_FLOOR", "MAX_BOXES", "MAX_HOLES", "MAX_LIGHTS", "MAX_RANGE_M", "MAX_RUGS",
           "MAX_STEPS", "PIT_BOTTOM", "PIT_WALL", "RenderedFrame", "SKY", "Scene", "cameras",
           "drivable", "dropoff_penetration", "load_synthetic", "make_scene", "render",
           "render_batch", "sample_camera", "sample_scene", "scene_boundary", "split_seed",
           "stack", "write_folder"]
