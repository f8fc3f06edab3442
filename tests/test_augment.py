"""Tests of fsjax.data.augment: geometry, photometry, and jit / vmap / key behaviour."""

import colorsys
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsjax.data.augment import (AugmentConfig, affine_matrix, augment, augment_batch,
                                gaussian_blur, hsv_to_rgb, jitter_hsv, no_augmentation,
                                rgb_to_hsv, warp_image, warp_label)
from fsjax.errors import FsjaxError

H, W = 24, 32


def random_image(seed=0, shape=(H, W, 3)):
    return jnp.asarray(np.random.default_rng(seed).integers(0, 256, shape), jnp.float32)


def random_label(seed=1, shape=(H, W)):
    values = np.array([0, 1, 255], np.uint8)
    return jnp.asarray(np.random.default_rng(seed).choice(values, shape))


def block_label():
    """Labels in 4x4 blocks, so most pixels lie well inside a region."""
    blocks = np.random.default_rng(2).choice(np.array([0, 1, 255], np.uint8), (H // 4, W // 4))
    return jnp.asarray(np.kron(blocks, np.ones((4, 4), np.uint8)))


only = lambda **fields: dataclasses.replace(no_augmentation(), **fields)
augment_jit = jax.jit(augment, static_argnames="cfg")
augment_batch_jit = jax.jit(augment_batch, static_argnames="cfg")


def test_identity_matrix_and_identity_augmentation():
    np.testing.assert_array_equal(affine_matrix(H, W), np.eye(3, dtype=np.float32))
    image, label = random_image(), random_label()
    out_image, out_label = augment(jax.random.key(3), image, label, no_augmentation())
    assert out_image.dtype == jnp.float32 and out_label.dtype == jnp.uint8
    np.testing.assert_allclose(out_image, image, atol=1e-4)
    np.testing.assert_array_equal(out_label, label)


def test_flip_flips_frame_and_mask_identically():
    image, label = random_image(), random_label()
    out_image, out_label = augment(jax.random.key(4), image, label, only(flip_prob=1.0))
    np.testing.assert_allclose(out_image, image[:, ::-1], atol=1e-4)
    np.testing.assert_array_equal(out_label, label[:, ::-1])


def test_shift_fills_borders_by_reflection():
    image, label = random_image(), random_label()
    matrix = affine_matrix(H, W, shift=(2 / W, 0.0))  # content moves 2 px right
    source = np.array([1, 0] + list(range(W - 2)))  # abc|cba reflection at the left edge
    np.testing.assert_allclose(warp_image(image, matrix), image[:, source], atol=1e-4)
    np.testing.assert_array_equal(warp_label(label, matrix), label[:, source])


def test_warp_moves_content_where_the_matrix_says():
    label = np.zeros((40, 40), np.uint8)
    label[9:12, 25:28] = 1  # a 3x3 blob centred on (x, y) = (26, 10)
    matrix = affine_matrix(40, 40, rotation_deg=30.0, zoom=1.2, shear_deg=5.0,
                           shift=(0.05, -0.1))
    expected = np.asarray(matrix) @ np.array([26.0, 10.0, 1.0])
    ys, xs = np.nonzero(np.asarray(warp_label(jnp.asarray(label), matrix)))
    assert len(xs) >= 9
    np.testing.assert_allclose([xs.mean(), ys.mean()], expected[:2], atol=1.0)
    image = np.asarray(warp_image(jnp.asarray(label, jnp.float32)[..., None] * 100, matrix))
    ys, xs = np.nonzero(image[..., 0] > 50)
    np.testing.assert_allclose([xs.mean(), ys.mean()], expected[:2], atol=1.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_frame_and_label_get_the_same_geometry(seed):
    label = block_label()
    image = jnp.stack([label.astype(jnp.float32)] * 3, axis=-1)
    draws = np.random.default_rng(seed).normal(size=5) * [5.0, 5.0, 0.05, 0.05, 0.1]
    rotation, shear, dx, dy, zoom = draws
    matrix = affine_matrix(H, W, rotation, shear, (dx, dy), 1 + zoom, flip=seed == 1)
    warped_image, warped_label = warp_image(image, matrix), warp_label(label, matrix)
    # Wherever bilinear sampling stayed inside one region, nearest must give that region.
    inside = np.isin(np.asarray(warped_image[..., 0]), [0.0, 1.0, 255.0])
    assert inside.mean() > 0.5
    np.testing.assert_array_equal(np.asarray(warped_image[..., 0])[inside],
                                  np.asarray(warped_label)[inside])


def test_label_values_stay_in_the_label_set():
    images = jnp.stack([random_image(i) for i in range(4)])
    labels = jnp.stack([random_label(i) for i in range(4)])
    _, out = augment_batch_jit(jax.random.key(6), images, labels, AugmentConfig())
    assert out.dtype == jnp.uint8
    assert set(np.unique(np.asarray(out))) <= {0, 1, 255}


def test_jit_equals_plain_and_is_deterministic():
    image, label = random_image(), random_label()
    cfg = AugmentConfig(hsv_jitter=True)
    key = jax.random.key(7)
    plain = augment(key, image, label, cfg)
    jitted = augment_jit(key, image, label, cfg)
    np.testing.assert_allclose(jitted[0], plain[0], atol=1e-2)
    np.testing.assert_array_equal(jitted[1], plain[1])
    again = augment_jit(key, image, label, cfg)
    np.testing.assert_array_equal(again[0], jitted[0])
    other = augment_jit(jax.random.key(8), image, label, cfg)
    assert not np.allclose(other[0], jitted[0])
    assert 0.0 <= float(jitted[0].min()) and float(jitted[0].max()) <= 255.0


def test_vmap_equals_loop():
    images = jnp.stack([random_image(i) for i in range(4)])
    labels = jnp.stack([random_label(i) for i in range(4)])
    key = jax.random.key(9)
    batch_images, batch_labels = augment_batch_jit(key, images, labels, AugmentConfig())
    for i, k in enumerate(jax.random.split(key, 4)):
        image, label = augment_jit(k, images[i], labels[i], AugmentConfig())
        np.testing.assert_allclose(batch_images[i], image, atol=1e-2)
        np.testing.assert_array_equal(batch_labels[i], label)
    assert not np.allclose(batch_images[0], batch_images[1])


def test_uint8_input_and_gradient():
    image, label = random_image(), random_label()
    key = jax.random.key(10)
    from_uint8, _ = augment(key, image.astype(jnp.uint8), label, only(flip_prob=1.0))
    assert from_uint8.dtype == jnp.float32
    np.testing.assert_allclose(from_uint8, image[:, ::-1], atol=1e-4)
    grad = jax.jit(jax.grad(lambda x: augment(key, x, label, AugmentConfig())[0].sum()))(image)
    assert grad.shape == image.shape and bool(jnp.isfinite(grad).all())


def test_brightness_scales_every_pixel_alike():
    image = random_image() * 0.5  # stays below 255 after a moderate gain
    out, _ = augment(jax.random.key(11), image, random_label(), only(brightness_std=0.12))
    ratio = np.asarray(out) / np.maximum(np.asarray(image), 1e-6)
    bright = np.asarray(image) > 1
    assert np.ptp(ratio[bright]) < 1e-4 and abs(ratio[bright].mean() - 1) > 1e-4


def test_blur():
    image = random_image()
    np.testing.assert_allclose(gaussian_blur(image, 0.0), image, atol=1e-4)
    np.testing.assert_allclose(gaussian_blur(jnp.full((H, W, 3), 80.0), 1.0), 80.0, atol=1e-3)
    blurred = gaussian_blur(image, 1.0)
    assert float(blurred.std()) < 0.8 * float(image.std())
    np.testing.assert_allclose(blurred.mean(), image.mean(), rtol=0.02)


def test_hsv_matches_colorsys_and_round_trips():
    rgb = np.random.default_rng(12).random((50, 3)).astype(np.float32)
    rgb[0] = (0.5, 0.5, 0.5)  # grey: no hue
    rgb[1:4] = [(0.8, 0.8, 0.2), (0.3, 0.9, 0.9), (0.7, 0.1, 0.7)]  # two channels share the max
    expected = np.array([colorsys.rgb_to_hsv(*pixel) for pixel in rgb])
    np.testing.assert_allclose(rgb_to_hsv(jnp.asarray(rgb)), expected, atol=1e-5)
    np.testing.assert_allclose(hsv_to_rgb(rgb_to_hsv(jnp.asarray(rgb))), rgb, atol=1e-5)
    image = random_image()
    np.testing.assert_allclose(jitter_hsv(image, 0.0, 1.0), image, atol=1e-3)
    grey = jitter_hsv(image, 40.0, 0.0)
    np.testing.assert_allclose(grey[..., 0], grey[..., 1], atol=1e-3)


@pytest.mark.parametrize("fields", [{"rotation_std_deg": -1.0}, {"flip_prob": 1.5},
                                    {"blur_radius": 1.5}, {"zoom_std": "big"}])
def test_config_rejects_bad_values(fields):
    with pytest.raises(FsjaxError, match="augment config: field"):
        AugmentConfig(**fields)
