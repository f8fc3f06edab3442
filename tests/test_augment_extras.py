"""Issue-19 augmentations: identity at zero strength, ranges, plain == jit == vmap, and the
paper's augmentation unchanged when they are off."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import importlib

from fsjax.data.augment import AugmentConfig, augment, augment_batch, no_augmentation
from fsjax.errors import FsjaxError

aug = importlib.import_module("fsjax.data.augment")  # fsjax.data.augment is also a function

RNG = np.random.default_rng(0)
IMAGE = jnp.asarray(RNG.uniform(0, 255, (16, 24, 3)), jnp.float32)
LABEL = jnp.asarray(RNG.integers(0, 2, (16, 24)), jnp.uint8)


def test_ops_are_the_identity_at_zero_strength():
    np.testing.assert_allclose(aug.adjust_contrast(IMAGE, 1.0), IMAGE, atol=1e-4)
    np.testing.assert_allclose(aug.adjust_gamma(IMAGE, 1.0), IMAGE, atol=1e-3)
    np.testing.assert_array_equal(aug.add_noise(jax.random.PRNGKey(0), IMAGE, 0.0), IMAGE)
    # JPEG at the finest quantisation step (1) only rounds DCT coefficients: within ~1 grey level
    fine = aug.jpeg_quantise(IMAGE, 100.0)
    assert float(jnp.max(jnp.abs(fine - IMAGE))) < 3.0
    coarse = aug.jpeg_quantise(IMAGE, 5.0)
    assert float(jnp.mean(jnp.abs(coarse - IMAGE))) > 5 * float(jnp.mean(jnp.abs(fine - IMAGE)))


def test_ops_do_what_they_say():
    grey = lambda x: x @ jnp.array([0.299, 0.587, 0.114])
    low = aug.adjust_contrast(IMAGE, 0.5)
    assert float(jnp.std(grey(low))) == pytest.approx(0.5 * float(jnp.std(grey(IMAGE))), rel=1e-4)
    assert float(jnp.mean(grey(low))) == pytest.approx(float(jnp.mean(grey(IMAGE))), rel=1e-4)
    dark = aug.adjust_gamma(IMAGE, 2.0)
    np.testing.assert_allclose(dark, 255 * (IMAGE / 255) ** 2, rtol=1e-4, atol=1e-3)
    noisy = aug.add_noise(jax.random.PRNGKey(1), jnp.zeros((200, 200, 3)), 7.0)
    assert float(jnp.std(noisy)) == pytest.approx(7.0, rel=0.03)
    flat = jnp.full((16, 16, 3), 100.0)
    np.testing.assert_allclose(aug.jpeg_quantise(flat, 30.0), flat, atol=1.5)  # DC survives


def band_change(before, after, low):
    """Mean relative change of the Fourier amplitudes below (low=True) or above a quarter of
    the highest spatial frequency, over channels."""
    radius = np.asarray(aug.amplitude_noise_scale(*before.shape[:2], 1.0, 0.0, 1.0))
    band = radius < 0.25 if low else radius > 0.5
    a = np.abs(np.fft.fft2(np.asarray(before), axes=(0, 1)))[band]
    b = np.abs(np.fft.fft2(np.asarray(after), axes=(0, 1)))[band]
    return float(np.mean(np.abs(b - a) / (a + 1e-3)))


def test_pasta_perturbs_fine_detail_more_than_coarse_structure():
    scale = np.asarray(aug.amplitude_noise_scale(16, 24, 3.0, 0.25, 2.0))
    assert scale[0, 0] == pytest.approx(0.25)  # DC: only beta
    assert scale.max() == pytest.approx(3.0 ** 2 + 0.25)  # the highest frequency
    np.testing.assert_allclose(  # no noise at all: the frame itself
        aug.perturb_amplitude_spectrum(jax.random.PRNGKey(0), IMAGE, 0.0, 0.0, 2.0), IMAGE, atol=1e-3)
    changes = [(band_change(IMAGE, out, True), band_change(IMAGE, out, False))
               for out in (aug.perturb_amplitude_spectrum(jax.random.PRNGKey(seed), IMAGE)
                           for seed in range(4))]
    for low, high in changes:
        assert high > 3 * low  # proportional: high frequencies move far more


def test_pasta_keeps_the_label_and_follows_its_probability():
    base = no_augmentation()
    never = augment(jax.random.PRNGKey(3), IMAGE, LABEL, base)
    always = augment(jax.random.PRNGKey(3), IMAGE, LABEL,
                     AugmentConfig(**{**base.__dict__, "pasta_prob": 1.0}))
    np.testing.assert_array_equal(always[1], never[1])
    assert float(jnp.mean(jnp.abs(always[0] - never[0]))) > 1.0
    assert float(always[0].min()) >= 0 and float(always[0].max()) <= 255
    half = AugmentConfig(**{**base.__dict__, "pasta_prob": 0.5})
    changed = [float(jnp.max(jnp.abs(augment(jax.random.PRNGKey(s), IMAGE, LABEL, half)[0] - IMAGE)))
               > 1e-2 for s in range(40)]
    assert 10 <= sum(changed) <= 30


STRONG = AugmentConfig(contrast_std=0.3, gamma_std=0.3, noise_std=8.0, jpeg_prob=1.0,
                       scale_min=0.8, scale_max=1.6, hsv_jitter=True, pasta_prob=0.5)


def test_full_augmentation_plain_jit_vmap_agree_and_stay_in_range():
    key = jax.random.PRNGKey(4)
    plain = augment(key, IMAGE, LABEL, STRONG)
    jitted = jax.jit(augment, static_argnames="cfg")(key, IMAGE, LABEL, cfg=STRONG)
    images, labels = augment_batch(jax.random.PRNGKey(4), jnp.stack([IMAGE] * 2),
                                   jnp.stack([LABEL] * 2), STRONG)
    np.testing.assert_allclose(plain[0], jitted[0], atol=1e-3)
    np.testing.assert_array_equal(plain[1], jitted[1])
    first = augment(jax.random.split(jax.random.PRNGKey(4), 2)[0], IMAGE, LABEL, STRONG)
    np.testing.assert_allclose(images[0], first[0], atol=1e-3)
    for image, label in ((plain[0], plain[1]), (images[1], labels[1])):
        assert float(image.min()) >= 0 and float(image.max()) <= 255
        assert set(np.unique(np.asarray(label))) <= {0, 1}
    again = augment(key, IMAGE, LABEL, STRONG)
    np.testing.assert_array_equal(again[0], plain[0])  # deterministic from the key
    assert not np.allclose(augment(jax.random.PRNGKey(5), IMAGE, LABEL, STRONG)[0], plain[0])


def test_off_by_default_and_paper_draws_unchanged():
    key = jax.random.PRNGKey(2)
    out, label = augment(key, IMAGE, LABEL, no_augmentation())
    np.testing.assert_allclose(out, IMAGE, atol=1e-3)
    np.testing.assert_array_equal(label, LABEL)
    # an extra lever changes only its own part: the paper's geometry stays the same
    paper = augment(key, IMAGE, LABEL, AugmentConfig())
    noisy = augment(key, IMAGE, LABEL, AugmentConfig(noise_std=5.0))
    np.testing.assert_array_equal(paper[1], noisy[1])
    assert 0 < float(jnp.mean(jnp.abs(paper[0] - noisy[0]))) < 10


def test_random_scale_crop_magnifies_within_the_frame():
    ramp = jnp.broadcast_to(jnp.arange(24, dtype=jnp.float32)[None, :, None] * 10, (16, 24, 3))
    cfg = AugmentConfig(**{**no_augmentation().__dict__, "scale_min": 2.0, "scale_max": 2.0})
    for seed in range(4):
        out, _ = augment(jax.random.PRNGKey(seed), ramp, LABEL, cfg)
        row = np.asarray(out[8, :, 0])
        assert np.allclose(np.diff(row[2:-2]), 5.0, atol=0.6)  # zoom 2: half the slope
        assert row.min() >= 0 and row.max() <= 230  # a window inside the frame, no reflection


def test_bad_fields_name_themselves():
    with pytest.raises(FsjaxError, match="scale_min"):
        AugmentConfig(scale_min=1.5, scale_max=1.2)
    with pytest.raises(FsjaxError, match="jpeg_prob"):
        AugmentConfig(jpeg_prob=2.0)
    with pytest.raises(FsjaxError, match="pasta_prob"):
        AugmentConfig(pasta_prob=1.5)
    with pytest.raises(FsjaxError, match="jpeg_quality_min"):
        AugmentConfig(jpeg_quality_min=0.0)
