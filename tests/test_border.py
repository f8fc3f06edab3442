"""Tests for fsjax.border: known borders, OpenCV contours, jit/vmap equivalence, random masks."""

import functools
import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsjax import border
from fsjax.errors import FsjaxError

H, W = 64, 80  # vertical / polar test frames
CH, CW = 48, 64  # contour test frames


def half_plane(free_from_row: int, height: int = H, width: int = W) -> np.ndarray:
    """(H, W) uint8: free (1) at rows >= free_from_row, obstacle above."""
    mask = np.zeros((height, width), np.uint8)
    mask[free_from_row:] = 1
    return mask


def random_masks(seed: int, count: int, height: int, width: int) -> np.ndarray:
    """(count, H, W) uint8 blobby random masks, plus pure noise in the last one."""
    rng = np.random.default_rng(seed)
    masks = [(cv2.GaussianBlur(rng.random((height, width)).astype(np.float32), (0, 0), 2.5) > 0.5)
             for _ in range(count - 1)]
    masks.append(rng.random((height, width)) > 0.4)
    return np.stack(masks).astype(np.uint8)


def assert_points_equal(a: border.BorderPoints, b: border.BorderPoints):
    np.testing.assert_array_equal(np.asarray(a.uv), np.asarray(b.uv))
    np.testing.assert_array_equal(np.asarray(a.valid), np.asarray(b.valid))
    np.testing.assert_array_equal(np.asarray(a.hit), np.asarray(b.hit))


# --- vertical -----------------------------------------------------------------------------------

def test_vertical_columns_are_bin_centres():
    cols = border.vertical_columns(W, 4)
    np.testing.assert_array_equal(cols, [10, 30, 50, 70])
    cols = border.vertical_columns(W, 7)
    bins = np.floor(cols / (W / 7))
    np.testing.assert_array_equal(bins, np.arange(7))  # one column in each of 7 equal bins


def test_vertical_half_plane_reports_first_obstacle_row():
    result = border.vertical_border(half_plane(40), 16)
    uv = np.asarray(result.uv)
    np.testing.assert_array_equal(uv[:, 1], 39)  # convention: first non-free pixel going up
    np.testing.assert_array_equal(uv[:, 0], border.vertical_columns(W, 16))
    assert np.all(np.asarray(result.hit)) and np.all(np.asarray(result.valid))


def test_vertical_column_cases():
    mask = np.ones((H, W), np.uint8)
    cols = border.vertical_columns(W, 4)
    mask[H - 1, cols[0]] = 0             # obstacle at the bottom row
    mask[20, cols[1]] = 0                # obstacle ...
    mask[50, cols[1]] = 0                # ... and a lower one: the lower one counts
    mask[:30, cols[2]] = 0               # obstacle from the top down to row 29
    # cols[3] stays all free: no return
    result = border.vertical_border(mask, 4)
    np.testing.assert_array_equal(np.asarray(result.uv)[:, 1], [H - 1, 50, 29, 0])
    np.testing.assert_array_equal(np.asarray(result.hit), [True, True, True, False])
    np.testing.assert_array_equal(np.asarray(result.valid), [True, True, True, False])


def test_vertical_matches_column_scan_reference():
    for mask in random_masks(1, 3, H, W):
        result = border.vertical_border(mask, 23)
        for i, col in enumerate(border.vertical_columns(W, 23)):
            rows = [r for r in range(H - 1, -1, -1) if mask[r, col] == 0]
            assert bool(result.hit[i]) == bool(rows)
            assert float(result.uv[i, 1]) == (rows[0] if rows else 0)
            assert float(result.uv[i, 0]) == col


def test_vertical_max_range():
    mask = half_plane(40)  # border 24 rows above the bottom row
    near = border.vertical_border(mask, 8, max_range_px=30)
    np.testing.assert_array_equal(np.asarray(near.uv)[:, 1], 39)
    assert np.all(np.asarray(near.hit))
    far = border.vertical_border(mask, 8, max_range_px=20)
    np.testing.assert_array_equal(np.asarray(far.uv)[:, 1], H - 1 - 20)
    assert not np.any(np.asarray(far.hit)) and np.all(np.asarray(far.valid))
    beyond = border.vertical_border(np.ones((H, W), np.uint8), 8, max_range_px=1000)
    np.testing.assert_array_equal(np.asarray(beyond.uv)[:, 1], 0)  # clipped to the top row
    assert not np.any(np.asarray(beyond.hit)) and np.all(np.asarray(beyond.valid))


# --- polar --------------------------------------------------------------------------------------

def test_polar_angles_and_directions():
    np.testing.assert_allclose(border.polar_angles(5), np.linspace(0, np.pi, 5), atol=1e-7)
    u0, v0 = border.polar_origin(H, W)
    mask = np.ones((H, W), np.uint8)
    mask[int(v0) - 3: int(v0) + 1, W - 5:] = 0     # right of the origin
    mask[:5, int(u0) - 2: int(u0) + 3] = 0          # straight above it
    mask[int(v0) - 3: int(v0) + 1, :5] = 0          # left of it
    result = border.polar_border(mask, 5)
    np.testing.assert_array_equal(np.asarray(result.hit), [True, False, True, False, True])
    uv = np.asarray(result.uv)
    assert uv[0, 0] == W - 5 and uv[0, 1] == v0     # angle 0: first obstacle column going right
    assert uv[2, 1] == 4                            # pi/2: lowest obstacle row going up
    assert uv[4, 0] == 4 and uv[4, 1] == v0         # pi: first obstacle column going left


def test_polar_half_plane_hits_known_row():
    mask = half_plane(40)
    n = 37
    result = border.polar_border(mask, n)
    u0, v0 = border.polar_origin(H, W)
    rise = v0 - 39  # rows from the origin up to the obstacle row
    for theta, uv, hit in zip(border.polar_angles(n), np.asarray(result.uv),
                              np.asarray(result.hit)):
        cot = math.cos(theta) / max(math.sin(theta), 1e-12)
        reach = u0 + (rise + 0.5) * cot  # where the ray crosses into row 39
        if -0.5 + 1 < reach < W - 0.5 - 1:
            assert hit, theta
            assert uv[1] == 39
            # The hit sample lies within half a step of row 39's lower edge along the ray.
            assert abs(uv[0] - (u0 + rise * cot)) <= 0.5 * abs(cot) + 0.5 + 1e-4, theta
        elif not -0.5 - 1 < reach < W - 0.5 + 1:
            assert not hit, theta
            assert uv[0] in (0, W - 1)  # no return: reported on the side edge


def test_polar_disk_hits_at_radius():
    height, width, radius = 61, 81, 25.0  # odd width: the origin is a pixel centre
    u0, v0 = border.polar_origin(height, width)
    rows, cols = np.mgrid[:height, :width]
    mask = ((cols - u0) ** 2 + (rows - v0) ** 2 <= radius ** 2).astype(np.uint8)
    n = 31
    result = border.polar_border(mask, n)
    uv = np.asarray(result.uv)
    assert np.all(np.asarray(result.hit))
    dist = np.hypot(uv[:, 0] - u0, uv[:, 1] - v0)
    assert np.all(dist > radius) and np.all(dist <= radius + 2.5)
    angle = np.arctan2(v0 - uv[:, 1], uv[:, 0] - u0)
    angle = np.where(angle < -np.pi / 2, angle + 2 * np.pi, angle)  # pi stays near pi
    np.testing.assert_allclose(angle, border.polar_angles(n), atol=math.atan2(1.5, radius))
    assert np.all(mask[uv[:, 1].astype(int), uv[:, 0].astype(int)] == 0)


def test_polar_full_free_no_return_on_frame_edge():
    result = border.polar_border(np.ones((H, W), np.uint8), 19)
    uv = np.asarray(result.uv)
    assert not np.any(np.asarray(result.hit)) and not np.any(np.asarray(result.valid))
    on_edge = (uv[:, 0] == 0) | (uv[:, 0] == W - 1) | (uv[:, 1] == 0)
    assert np.all(on_edge)


def test_polar_max_range_emits_no_returns_at_range():
    u0, v0 = border.polar_origin(H, W)
    result = border.polar_border(np.ones((H, W), np.uint8), 19, max_range_px=30)
    uv = np.asarray(result.uv)
    assert not np.any(np.asarray(result.hit)) and np.all(np.asarray(result.valid))
    dist = np.hypot(uv[:, 0] - u0, uv[:, 1] - v0)
    assert np.all(np.abs(dist - 30) <= 1)  # 30 px fits inside the frame on every ray
    # A border beyond the range is a no return; one within it is a hit.
    mask = half_plane(40)
    far = border.polar_border(mask, 19, max_range_px=20)
    assert not np.any(np.asarray(far.hit))
    near = border.polar_border(mask, 19, max_range_px=30)
    assert bool(near.hit[9]) and float(near.uv[9, 1]) == 39  # the straight-up ray


def test_polar_finer_step():
    mask = half_plane(40)
    coarse = border.polar_border(mask, 9)
    fine = border.polar_border(mask, 9, step_px=0.25)
    np.testing.assert_array_equal(np.asarray(fine.hit), np.asarray(coarse.hit))
    hits = np.asarray(fine.hit)
    np.testing.assert_array_equal(np.asarray(fine.uv)[hits, 1], 39)


# --- contour ------------------------------------------------------------------------------------

def contour_masks() -> dict:
    masks = {}
    m = np.zeros((CH, CW), np.uint8)
    m[10:30, 5:40] = 1
    masks["rectangle"] = m
    m = np.zeros((CH, CW), np.uint8)
    cv2.circle(m, (30, 25), 12, 1, -1)
    cv2.ellipse(m, (38, 30), (9, 5), 30, 0, 360, 1, -1)
    masks["blob"] = m
    m = np.zeros((CH, CW), np.uint8)
    cv2.circle(m, (15, 20), 9, 1, -1)
    cv2.ellipse(m, (48, 30), (10, 6), 30, 0, 360, 1, -1)
    masks["two blobs"] = m
    m = np.zeros((CH, CW), np.uint8)
    m[20:] = 1
    cv2.circle(m, (0, 20), 10, 1, -1)
    masks["touching the frame"] = m
    m = np.zeros((CH, CW), np.uint8)
    m[5:45, 5:60] = 1
    m[15:35, 20:45] = 0     # a hole ...
    m[22:28, 28:36] = 1     # ... with an island in it
    m[8, 8] = m[9, 9] = 0   # and a diagonal hole (open to nothing: 4-connected background)
    masks["hole and island"] = m
    masks["random"] = random_masks(3, 2, CH, CW)[0]
    masks["noise"] = random_masks(4, 1, CH, CW)[0]
    return masks


def opencv_points(mask: np.ndarray, mode: int) -> np.ndarray:
    contours, _ = cv2.findContours(mask.astype(np.uint8), mode, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return np.zeros((0, 2), np.int64)
    return np.unique(np.concatenate([c.reshape(-1, 2) for c in contours]), axis=0)


def assert_same_within_one_px(ours: np.ndarray, theirs: np.ndarray, name: str):
    assert len(ours) and len(theirs), name
    dist = np.abs(ours[:, None, :] - theirs[None, :, :]).max(-1)  # Chebyshev, (ours, theirs)
    assert dist.min(axis=1).max() <= 1, f"{name}: a point of ours is far from OpenCV's"
    assert dist.min(axis=0).max() <= 1, f"{name}: an OpenCV point is far from ours"


@pytest.mark.parametrize("include_holes,mode", [(False, cv2.RETR_EXTERNAL),
                                                 (True, cv2.RETR_LIST)])
def test_contour_matches_opencv(include_holes, mode):
    contour = jax.jit(functools.partial(border.contour_border, n=CH * CW,
                                        include_holes=include_holes))
    for name, mask in contour_masks().items():
        theirs = opencv_points(mask, mode)
        result = contour(mask)
        ours = np.asarray(result.uv)[np.asarray(result.valid)].astype(np.int64)
        assert len(np.unique(ours, axis=0)) == len(ours), f"{name}: repeated points"
        assert_same_within_one_px(ours, theirs, name)
        # In fact the point sets are identical on all these masks.
        np.testing.assert_array_equal(np.unique(ours, axis=0), theirs, err_msg=name)


def test_contour_fewer_points_than_n():
    mask = contour_masks()["rectangle"]
    boundary = np.asarray(border.boundary_mask(mask))
    count = int(boundary.sum())
    result = border.contour_border(mask, count + 10)
    valid = np.asarray(result.valid)
    np.testing.assert_array_equal(valid, np.arange(count + 10) < count)
    np.testing.assert_array_equal(np.asarray(result.uv)[~valid], 0)


def test_contour_subsample_is_spread_over_the_border():
    mask = contour_masks()["rectangle"]  # rows 10..29, cols 5..39
    count = int(np.asarray(border.boundary_mask(mask)).sum())
    n = count // 2  # a raster-order stride of 2 would take one side of every row pair only
    result = border.contour_border(mask, n)
    assert np.all(np.asarray(result.valid))
    uv = np.asarray(result.uv).astype(int)
    assert len(np.unique(uv, axis=0)) == n
    assert np.all(np.asarray(border.boundary_mask(mask))[uv[:, 1], uv[:, 0]])
    sides = [uv[:, 1] == 10, uv[:, 1] == 29, uv[:, 0] == 5, uv[:, 0] == 39]
    for side, length in zip(sides, (35, 35, 20, 20)):
        # Each side gets about its share of the points.
        assert abs(side.sum() - length * n / count) <= 0.25 * length + 1


def test_contour_hit_marks_real_borders_not_the_frame_edge():
    mask = np.zeros((CH, CW), np.uint8)
    mask[20:] = 1  # free region cut off by the frame on the left, right and bottom
    result = border.contour_border(mask, CH * CW)
    valid = np.asarray(result.valid)
    uv = np.asarray(result.uv)[valid]
    hit = np.asarray(result.hit)[valid]
    np.testing.assert_array_equal(hit, uv[:, 1] == 20)
    assert not np.any(np.asarray(result.hit)[~valid])


def test_outside_background_excludes_holes():
    mask = contour_masks()["hole and island"]
    outside = np.asarray(border.outside_background(mask))
    assert not outside[25, 22] and not outside[8, 8]  # inside the hole, the diagonal hole
    assert outside[0, 0] and outside[47, 63]
    assert not np.any(outside & (mask != 0))


# --- transformations and robustness -------------------------------------------------------------

METHOD_CASES = [
    ("vertical", dict(n=11)),
    ("vertical", dict(n=11, max_range_px=25)),
    ("polar", dict(n=13)),
    ("polar", dict(n=13, max_range_px=25)),
    ("contour", dict(n=200)),
    ("contour", dict(n=200, include_holes=True)),
]
SINGLE = {"vertical": border.vertical_border, "polar": border.polar_border,
          "contour": border.contour_border}
BATCH = {"vertical": border.vertical_border_batch, "polar": border.polar_border_batch,
         "contour": border.contour_border_batch}


@pytest.mark.parametrize("method,kwargs", METHOD_CASES)
def test_jit_equals_plain_and_batch_equals_loop(method, kwargs):
    masks = random_masks(5, 3, CH, CW)
    single = functools.partial(SINGLE[method], **kwargs)
    plain = [single(m) for m in masks]
    assert_points_equal(jax.jit(single)(jnp.asarray(masks[0])), plain[0])
    batched = BATCH[method](masks, **kwargs)
    looped = border.BorderPoints(*(np.stack(f) for f in zip(*plain)))
    assert_points_equal(batched, looped)
    assert_points_equal(border.border_points(masks, method, **kwargs), looped)
    assert_points_equal(border.border_points(masks[1], method, **kwargs), plain[1])


@pytest.mark.parametrize("method,kwargs", METHOD_CASES)
def test_random_masks_give_finite_points_inside_the_frame(method, kwargs):
    masks = np.concatenate([random_masks(6, 4, CH, CW), np.zeros((1, CH, CW), np.uint8),
                            np.ones((1, CH, CW), np.uint8)])
    result = BATCH[method](masks, **kwargs)
    uv = np.asarray(result.uv)
    valid, hit = np.asarray(result.valid), np.asarray(result.hit)
    assert uv.shape == (len(masks), kwargs["n"], 2) and uv.dtype == np.float32
    assert valid.shape == hit.shape == (len(masks), kwargs["n"]) and valid.dtype == bool
    assert np.all(np.isfinite(uv)) and np.all(uv == np.round(uv))
    assert np.all((uv[..., 0] >= 0) & (uv[..., 0] <= CW - 1))
    assert np.all((uv[..., 1] >= 0) & (uv[..., 1] <= CH - 1))
    assert not np.any(hit & ~valid)
    b, i = np.nonzero(hit)
    at = masks[b, uv[b, i, 1].astype(int), uv[b, i, 0].astype(int)]
    # Vertical and polar hits are obstacle pixels; contour points are free pixels.
    assert np.all(at == (1 if method == "contour" else 0))
    if method != "contour":
        assert not np.any(hit[-1]) and np.all(hit[-2])  # all free: no returns; no free: all hit
    else:
        assert not np.any(valid[-2])  # no free pixel: no contour


def test_user_errors_raise_fsjax_error():
    mask = half_plane(40)
    with pytest.raises(FsjaxError, match="'n'"):
        border.vertical_border(mask, 0)
    with pytest.raises(FsjaxError, match="'n'"):
        border.polar_border(mask, 1)
    with pytest.raises(FsjaxError, match="'max_range_px'"):
        border.polar_border(mask, 8, max_range_px=-1.0)
    with pytest.raises(FsjaxError, match="'step_px'"):
        border.polar_border(mask, 8, step_px=2.0)
    with pytest.raises(FsjaxError, match="'method'"):
        border.border_points(mask, "radial", 8)
    with pytest.raises(FsjaxError, match="shape"):
        border.contour_border(mask[None, None], 8)
    with pytest.raises(FsjaxError, match="shape"):
        border.vertical_border_batch(mask, 8)
