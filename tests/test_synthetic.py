"""Synthetic scenes: a hand-built scene checked against hand-computed geometry; determinism."""

import math

import jax
import numpy as np
import pytest

from fsjax import geometry
from fsjax.config import CameraConfig
from fsjax.data import synthetic as syn
from fsjax.data.spec import load_dataset
from fsjax.errors import FsjaxError

W, H = 160, 120
CAM = CameraConfig.default_for(W, H, height_m=0.5, pitch_deg=20.0, max_range_m=8.0)
BOX = dict(center=(1.5, 0.3), half=(0.2, 0.2), z=(0.0, 0.4))   # x 1.3..1.7, y 0.1..0.5
LEDGE = dict(point=(3.0, 0.0), normal=(1.0, 0.0), rise=0.5)     # floor ends at x = 3


def render_one(scene, cam=CAM):
    frames = syn.render(syn.stack([scene]), syn.cameras([cam]), width=cam.width, height=cam.height)
    return jax.tree.map(lambda a: np.asarray(a[0]), frames)


@pytest.fixture(scope="module")
def known():
    """Flat floor, one box, one ledge, fixed camera."""
    return render_one(syn.make_scene([BOX], dropoff=LEDGE, clearance=0.6))


def pixel_of(point, cam=CAM):
    uv, ok = geometry.ground_to_pixels(np.asarray(point, np.float32), cam)
    assert bool(ok)
    u, v = np.round(np.asarray(uv)).astype(int)
    assert 0 <= u < cam.width and 0 <= v < cam.height
    return u, v


def test_floor_in_front_of_box_is_free_with_hand_computed_depth(known):
    u, v = pixel_of((1.0, 0.0, 0.0))
    assert known.free[v, u] == 1 and known.surface[v, u] == syn.FLOOR
    # Ray of pixel row v meets z = 0 at optical depth h / (sin(pitch) + cos(pitch) (v - cy) / fy).
    pitch = math.radians(CAM.pitch_deg)
    depth = CAM.height_m / (math.sin(pitch) + math.cos(pitch) * (v - CAM.cy) / CAM.fy)
    assert known.depth[v, u] == pytest.approx(depth, rel=1e-5)
    # The renderer's ground point projects back onto the pixel that saw it.
    uv, _ = geometry.ground_to_pixels(known.points[v, u], CAM)
    np.testing.assert_allclose(np.asarray(uv), [u, v], atol=2e-3)


def test_box_and_ledge_pixels_are_not_free(known):
    u, v = pixel_of((1.3, 0.3, 0.2))               # middle of the box's front face
    assert known.free[v, u] == 0 and known.surface[v, u] == syn.BOX
    assert known.points[v, u, 0] == pytest.approx(1.3, abs=1e-4)
    # Lower floor beyond the ledge: seen past x = 6 (the ray over the edge reaches z = -0.5 there).
    u, v = pixel_of((7.0, 0.0, -0.5))
    assert known.free[v, u] == 0 and known.surface[v, u] == syn.LOWER_FLOOR
    assert known.points[v, u, 2] == pytest.approx(-0.5, abs=1e-4)
    u, v = pixel_of((2.9, -0.5, 0.0))              # just before the ledge
    assert known.free[v, u] == 1
    # Every free pixel's point is drivable floor in front of the ledge, off the box.
    free_points = known.points[known.free == 1]
    assert np.all(free_points[:, 2] == 0) and np.all(free_points[:, 0] < 3.0)
    on_box = (np.abs(free_points[:, 0] - 1.5) < 0.2) & (np.abs(free_points[:, 1] - 0.3) < 0.2)
    assert not on_box.any()
    for name in ("depth", "points"):
        assert np.isfinite(getattr(known, name)).all()


def test_boundary_lies_on_box_footprint_and_ledge(known):
    pts = known.boundary.points[known.boundary.valid]
    x, y = pts[:, 0], pts[:, 1]
    front = (np.abs(x - 1.3) < 1e-4) & (y > 0.1 - 1e-4) & (y < 0.5 + 1e-4)
    near_side = (np.abs(y - 0.1) < 1e-4) & (x > 1.3 - 1e-4) & (x < 1.7 + 1e-4)
    ledge = np.abs(x - 3.0) < 1e-4
    assert np.all(front | near_side | ledge), pts[~(front | near_side | ledge)][:5]
    assert front.sum() > 30 and near_side.sum() > 30 and ledge.sum() > 100
    # Hidden edges (the far side of the box, the ledge in the box's shadow) are not boundary.
    far_edge = (np.abs(x - 1.7) < 1e-4) & (y > 0.1 + 1e-3)          # corners belong to both
    far_side = (np.abs(y - 0.5) < 1e-4) & (x > 1.3 + 1e-3) & (x < 2)
    assert not np.any(far_edge | far_side)
    assert not np.any(ledge & (y > 0.3) & (y < 0.85))
    # About 1 cm apart along the front edge, the whole 0.4 m of it.
    ys = np.sort(y[front])
    assert np.max(np.diff(ys)) <= 0.0101 and ys[0] < 0.101 and ys[-1] > 0.499
    assert np.all(pts[:, 2] == 0)
    # connected samples are neighbours on the same edge.
    idx = np.flatnonzero(known.boundary.connected)
    gap = np.linalg.norm(known.boundary.points[idx + 1] - known.boundary.points[idx], axis=1)
    assert idx.size and np.all(gap <= 0.0101)


def test_overhang_blocks_floor_only_when_lower_than_the_robot():
    shelf = dict(center=(1.5, 0.0), half=(0.2, 0.2), z=(0.3, 0.35))
    u, v = pixel_of((1.5, 0.0, 0.0))
    low = render_one(syn.make_scene([shelf], clearance=0.6))     # robot 0.6 m tall: blocked
    high = render_one(syn.make_scene([shelf], clearance=0.25))   # robot 0.25 m tall: passes
    assert low.surface[v, u] == high.surface[v, u] == syn.FLOOR
    assert low.free[v, u] == 0 and high.free[v, u] == 1
    assert low.boundary.valid.sum() > 0 and high.boundary.valid.sum() == 0


def test_hole_is_not_free_and_its_rim_is_boundary():
    hole = dict(center=(2.0, 0.0), half=(0.3, 0.3), depth=0.5)
    frame = render_one(syn.make_scene(holes=[hole]))
    u, v = pixel_of((2.0, 0.0, 0.0))               # the ray into the hole
    assert frame.free[v, u] == 0 and frame.surface[v, u] in (syn.PIT_BOTTOM, syn.PIT_WALL)
    pts = frame.boundary.points[frame.boundary.valid]
    rim = np.maximum(np.abs(pts[:, 0] - 2.0), np.abs(pts[:, 1]))
    np.testing.assert_allclose(rim, 0.3, atol=1e-4)
    assert (np.abs(pts[:, 0] - 1.7) < 1e-4).sum() > 30       # the near rim
    depth = syn.dropoff_penetration(np.array([[2.0, 0.0], [2.25, 0.1], [1.0, 0.0]]),
                                    syn.make_scene(holes=[hole]))
    np.testing.assert_allclose(np.asarray(depth), [0.3, 0.05, -0.7], atol=1e-6)


def test_same_seed_same_frame_and_different_seed_different_frame():
    a, cams_a, _ = syn.render_batch([11, 12], 96, 72)
    b, cams_b, _ = syn.render_batch([11, 13], 96, 72)
    for field in ("rgb", "free", "depth"):
        np.testing.assert_array_equal(np.asarray(getattr(a, field))[0], np.asarray(getattr(b, field))[0])
    assert not np.array_equal(np.asarray(a.rgb)[1], np.asarray(b.rgb)[1])
    assert cams_a[0] == cams_b[0] and cams_a[1] != cams_b[1]
    for leaf in jax.tree.leaves(a):
        leaf = np.asarray(leaf)
        assert not (np.issubdtype(leaf.dtype, np.floating) and np.isnan(leaf).any())
    assert 0.2 <= cams_a[0].height_m <= 1.0


def test_sampled_scenes_have_consistent_labels_and_boundaries():
    frames, cams, scenes = syn.render_batch(range(4), 96, 72, motion_blur=True)
    free = np.asarray(frames.free)
    points = np.asarray(frames.points)
    surface = np.asarray(frames.surface)
    assert free.any() and (~free.astype(bool)).any()
    assert np.all(surface[free == 1] == syn.FLOOR)
    for i, cam in enumerate(cams):   # every boundary sample projects into the image
        valid = np.asarray(frames.boundary.valid[i])
        uv, ok = geometry.ground_to_pixels(np.asarray(frames.boundary.points[i]), cam)
        inside = np.asarray(ok & geometry.inside_image(uv, 96, 72))
        assert valid.any() and np.all(inside[valid])
        assert np.all(points[i][free[i] == 1][:, 2] == 0)


def test_dataset_spec_splits_differ_and_options_are_checked():
    train = load_dataset("synthetic:?seed=3&n=2&width=64&height=48", "train")
    val = load_dataset("synthetic:?seed=3&n=2&width=64&height=48", "val")
    assert train.frames.shape == (2, 48, 64, 3) and train.labels.shape == (2, 48, 64)
    assert set(np.unique(train.labels)) <= {0, 1}
    assert not np.array_equal(train.frames, val.frames)
    with pytest.raises(FsjaxError, match="width"):
        load_dataset("synthetic:?width=abc", "train")
    with pytest.raises(FsjaxError, match="unknown option"):
        load_dataset("synthetic:?colour=red", "train")


def test_write_folder_round_trips_through_the_folder_spec(tmp_path):
    root = syn.write_folder(tmp_path / "syn", split="val", seed=3, n=2, width=64, height=48)
    rendered = load_dataset("synthetic:?seed=3&n=2&width=64&height=48&fixed_camera=1", "val")
    folder = load_dataset(f"folder:{root}", "val")
    np.testing.assert_array_equal(folder.frames, rendered.frames)
    np.testing.assert_array_equal(folder.labels, rendered.labels)
    assert (root / "cameras.json").is_file()


def test_frame_level_shading_passes_equal_the_per_pixel_forms():
    """The floor material chosen once per scene (lax.switch) equals the per-pixel select of all
    six, for every material; rugs drawn only when a scene has one and mirror rays only on glossy
    floors (lax.cond) change nothing where they are skipped."""
    from fsjax.data.synthetic import shading

    rng = np.random.default_rng(0)
    xy = rng.uniform(-3, 3, (64, 2)).astype(np.float32)
    footprint = rng.uniform(1e-3, 0.05, 64).astype(np.float32)
    for kind in range(len(shading._FLOOR_MATERIALS)):
        scene = syn.make_scene(floor_kind=kind, floor_scale=0.3,
                               rugs=[dict(center=(0.5, 0.5), half=(1.0, 0.8))])
        scene = jax.tree.map(np.asarray, scene)
        fast, on_rug = shading.floor_albedo(xy, footprint, scene, chunk=16)
        every = [jax.vmap(lambda x, f, m=m: shading._material_pixel(m, x, f, scene))(xy, footprint)
                 for m in shading._FLOOR_MATERIALS]
        plain, plain_rug = jax.vmap(lambda x, f, c: shading._rug_pixel(x, f, c, scene))(
            xy, footprint, np.stack(every)[kind])
        np.testing.assert_allclose(np.asarray(fast), np.asarray(plain), atol=1e-5)
        assert np.array_equal(np.asarray(on_rug), np.asarray(plain_rug)) and np.asarray(on_rug).any()
    bare = syn.make_scene(floor_kind=0)
    assert not np.asarray(shading.floor_albedo(xy, footprint, bare, chunk=16)[1]).any()
    # A glossy floor mirrors the box; the same scene matte is exactly the unreflected shading.
    box = dict(center=(2.0, 0.0), half=(0.3, 0.3), z=(0.0, 1.0), color=(0.9, 0.1, 0.1))
    glossy = render_one(syn.make_scene([box], floor_gloss=0.8, ambient=0.6))
    matte = render_one(syn.make_scene([box], floor_gloss=0.0, ambient=0.6))
    floor = glossy.surface == syn.FLOOR
    assert np.array_equal(glossy.free, matte.free)
    difference = np.abs(glossy.rgb.astype(int) - matte.rgb.astype(int)).sum(-1)
    assert (difference[floor] > 0).mean() > 0.5 and (difference[~floor] == 0).all()
