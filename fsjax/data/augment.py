"""Training augmentation: pure, key-driven functions of one frame and its label map.

Everything here composes under ``jit`` and ``vmap`` (``cfg`` is static: a frozen, hashable
dataclass) and runs on device inside the train step::

    images, labels = jax.jit(augment_batch, static_argnames="cfg")(key, images, labels, cfg)

One sample's augmentation (docs/DESIGN.md, "Training"; defaults from the reference code):

1. one random affine map about the image centre - zoom ~N(1, 0.04), horizontal flip with
   p = 0.5, shear ~N(0, 3 deg), rotation ~N(0, 3 deg), shift ~N(0, 0.03) of the size - applied
   to frame (bilinear) and label (nearest) alike by inverse-mapping the output grid, with
   reflected borders (``abc|cba``, SciPy's "reflect", Keras' ``fill_mode="reflect"``);
2. with p = 0.5 a small Gaussian blur, sigma ~U(0, 1), 5 taps;
3. brightness: multiply by ~N(1, 0.12);
4. optionally (off by default) hue and saturation jitter in HSV;
then clip to [0, 255]. Labels keep their values (0, 1, 255 = ignore).

Beyond the paper, all off by default (for scenes the model never saw, where lighting is the main
shift):
random-scale crops (a zoom ~U(scale_min, scale_max) at a uniformly random position, merged
into the affine map), contrast about the frame's mean grey, gamma, Gaussian noise and a
JPEG-like 8x8 DCT quantisation, and PASTA's amplitude-spectrum perturbation (for
synthetic-to-real training). Their random draws come from keys of their own, so with them off the
paper's augmentation is bit for bit what it was.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from jax.scipy import ndimage

from fsjax.errors import FsjaxError


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    """Augmentation strengths; a standard deviation or probability of 0 turns that part off.

    Attributes:
      rotation_std_deg: rotation ~N(0, std) degrees.
      shear_std_deg: horizontal shear angle ~N(0, std) degrees.
      shift_std: translation ~N(0, std) as a fraction of the width / height, per axis.
      zoom_std: zoom ~N(1, std), both axes alike (> 1 magnifies).
      flip_prob: probability of a horizontal flip.
      brightness_std: brightness factor ~N(1, std).
      blur_prob: probability of a Gaussian blur.
      blur_sigma_max: blur sigma ~U(0, max) pixels.
      blur_radius: blur kernel taps either side of the centre (kernel 2r+1 wide).
      hsv_jitter: jitter hue and saturation.
      hue_std_deg: hue shift ~N(0, std) degrees (with ``hsv_jitter``).
      saturation_std: saturation factor ~N(1, std) (with ``hsv_jitter``).
      scale_min, scale_max: random-scale crop: zoom ~U(min, max) (> 1 crops a window of
        1/zoom of the frame at a uniformly random position; < 1 shows more, reflected);
        1, 1 = off.
      contrast_std: contrast factor ~N(1, std) about the frame's mean grey level.
      gamma_std: gamma = exp(N(0, std)): ``255 * (x / 255) ** gamma``.
      noise_std: Gaussian pixel noise with sigma ~U(0, noise_std) grey levels (of 255).
      jpeg_prob: probability of a JPEG-like quantisation (8x8 DCT of YCbCr, the JPEG tables
        at a quality ~U(jpeg_quality_min, 95)).
      jpeg_quality_min: lowest JPEG quality drawn (1-95).
      pasta_prob: probability of PASTA (:func:`perturb_amplitude_spectrum`) right after the
        geometric warp.
      pasta_alpha, pasta_beta, pasta_k: its strength ``(alpha * r) ** k + beta`` at the
        relative spatial frequency r (0 = DC, 1 = the highest); the paper's defaults.
    """

    rotation_std_deg: float = 3.0
    shear_std_deg: float = 3.0
    shift_std: float = 0.03
    zoom_std: float = 0.04
    flip_prob: float = 0.5
    brightness_std: float = 0.12
    blur_prob: float = 0.5
    blur_sigma_max: float = 1.0
    blur_radius: int = 2
    hsv_jitter: bool = False
    hue_std_deg: float = 5.0
    saturation_std: float = 0.1
    scale_min: float = 1.0
    scale_max: float = 1.0
    contrast_std: float = 0.0
    gamma_std: float = 0.0
    noise_std: float = 0.0
    jpeg_prob: float = 0.0
    jpeg_quality_min: float = 30.0
    pasta_prob: float = 0.0
    pasta_alpha: float = 3.0
    pasta_beta: float = 0.25
    pasta_k: float = 2.0

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if field.name == "hsv_jitter":
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or value < 0:
                raise FsjaxError(f"augment config: field '{field.name}' must be a number >= 0, "
                                 f"got {value!r}")
        if not 0 < self.scale_min <= self.scale_max:
            raise FsjaxError(f"augment config: fields 'scale_min' <= 'scale_max' must be positive, "
                             f"got {self.scale_min!r}, {self.scale_max!r}")
        if not 1 <= self.jpeg_quality_min <= 95:
            raise FsjaxError(f"augment config: field 'jpeg_quality_min' must be in [1, 95], "
                             f"got {self.jpeg_quality_min!r}")
        for name in ("flip_prob", "blur_prob", "jpeg_prob", "pasta_prob"):
            if getattr(self, name) > 1:
                raise FsjaxError(f"augment config: field '{name}' is a probability in [0, 1], "
                                 f"got {getattr(self, name)!r}")
        if not isinstance(self.blur_radius, int):
            raise FsjaxError(f"augment config: field 'blur_radius' must be an integer, "
                             f"got {self.blur_radius!r}")


def no_augmentation() -> AugmentConfig:
    """A config that changes nothing: :func:`augment` is then the identity."""
    return AugmentConfig(rotation_std_deg=0.0, shear_std_deg=0.0, shift_std=0.0, zoom_std=0.0,
                         flip_prob=0.0, brightness_std=0.0, blur_prob=0.0, hsv_jitter=False)


# --------------------------------------------------------------------------- geometry

def affine_matrix(height: int, width: int, rotation_deg=0.0, shear_deg=0.0, shift=(0.0, 0.0),
                  zoom=1.0, flip=False) -> jax.Array:
    """``(3, 3) float32``: the map of input to output pixel coordinates ``(x, y, 1)``.

    About the image centre, applied in this order: flip, zoom, shear, rotation, then a shift
    of ``shift = (dx, dy)`` times ``(width, height)``. x is the column, y the row. Arguments
    may be traced scalars; ``flip`` may be a traced bool.
    """
    angle = jnp.deg2rad(jnp.asarray(rotation_deg, jnp.float32))
    shear = jnp.deg2rad(jnp.asarray(shear_deg, jnp.float32))
    zoom = jnp.asarray(zoom, jnp.float32)
    mirror = jnp.where(flip, -1.0, 1.0).astype(jnp.float32)
    cos, sin = jnp.cos(angle), jnp.sin(angle)
    rotate = jnp.array([[cos, -sin], [sin, cos]])
    shear_x = jnp.array([[1.0, jnp.tan(shear)], [0.0, 1.0]])
    linear = rotate @ shear_x @ jnp.diag(jnp.stack([zoom * mirror, zoom]))
    centre = jnp.array([(width - 1) / 2, (height - 1) / 2], jnp.float32)
    offset = jnp.asarray(shift, jnp.float32) * jnp.array([width, height], jnp.float32)
    translation = centre + offset - linear @ centre
    top = jnp.concatenate([linear, translation[:, None]], axis=1)
    return jnp.concatenate([top, jnp.array([[0.0, 0.0, 1.0]])], axis=0)


def _source_coordinates(matrix: jax.Array, height: int, width: int) -> tuple[jax.Array, jax.Array]:
    # Inverse-map the output grid: the input (row, col) that lands on each output pixel.
    linear, translation = matrix[:2, :2], matrix[:2, 2]
    (a, b), (c, d) = linear
    inverse = jnp.array([[d, -b], [-c, a]]) / (a * d - b * c)
    ys, xs = jnp.mgrid[0:height, 0:width].astype(jnp.float32)
    points = jnp.stack([xs - translation[0], ys - translation[1]])
    source_x, source_y = jnp.einsum("ij,jhw->ihw", inverse, points)
    return source_y, source_x


def warp_image(image: jax.Array, matrix: jax.Array) -> jax.Array:
    """Apply ``matrix`` (:func:`affine_matrix`) to an image: bilinear, reflected borders.

    Args:
      image: ``(H, W, C)`` float.
      matrix: ``(3, 3)`` input-to-output pixel map.

    Returns:
      ``(H, W, C)``, same dtype.
    """
    height, width = image.shape[:2]
    rows, cols = _source_coordinates(matrix, height, width)
    sample = lambda channel: ndimage.map_coordinates(channel, [rows, cols], order=1,
                                                     mode="reflect")
    return jax.vmap(sample, in_axes=2, out_axes=2)(image)


def warp_label(label: jax.Array, matrix: jax.Array) -> jax.Array:
    """Apply ``matrix`` to a label map: nearest neighbour, reflected borders.

    Args:
      label: ``(H, W)`` integer (uint8) label values, kept as they are (255 stays 255).
      matrix: ``(3, 3)`` input-to-output pixel map.

    Returns:
      ``(H, W)``, same dtype.
    """
    rows, cols = _source_coordinates(matrix, *label.shape)
    warped = ndimage.map_coordinates(label.astype(jnp.int32), [rows, cols], order=0,
                                     mode="reflect")
    return warped.astype(label.dtype)


# --------------------------------------------------------------------------- photometric

def gaussian_blur(image: jax.Array, sigma, radius: int = 2) -> jax.Array:
    """Separable Gaussian blur with reflected borders; sigma 0 (or tiny) is the identity.

    Args:
      image: ``(H, W, C)`` float.
      sigma: scalar (may be traced), pixels.
      radius: static number of taps either side of the centre.

    Returns:
      ``(H, W, C)``, same dtype.
    """
    taps = jnp.arange(-radius, radius + 1, dtype=jnp.float32)
    sigma = jnp.maximum(jnp.asarray(sigma, jnp.float32), 1e-3)
    kernel = jnp.exp(-0.5 * (taps / sigma) ** 2)
    kernel = (kernel / kernel.sum()).astype(image.dtype)
    height, width = image.shape[:2]
    # "symmetric" padding (abc|cba) matches the reflect border of the warp.
    padded = jnp.pad(image, ((radius, radius), (0, 0), (0, 0)), mode="symmetric")
    image = sum(kernel[i] * padded[i:i + height] for i in range(2 * radius + 1))
    padded = jnp.pad(image, ((0, 0), (radius, radius), (0, 0)), mode="symmetric")
    return sum(kernel[i] * padded[:, i:i + width] for i in range(2 * radius + 1))


def rgb_to_hsv(rgb: jax.Array) -> jax.Array:
    """``(..., 3)`` RGB in [0, 1] -> HSV, hue in [0, 1) (as ``colorsys``)."""
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    value = jnp.max(rgb, axis=-1)
    chroma = value - jnp.min(rgb, axis=-1)
    safe_chroma = jnp.where(chroma > 0, chroma, 1.0)
    saturation = jnp.where(value > 0, chroma / jnp.where(value > 0, value, 1.0), 0.0)
    # The hue's sector from the index of the largest channel (the first on ties, as colorsys),
    # not from `value == r`: a compiler may compute a fused input twice, rounded differently,
    # and an exact equality between the two copies then picks the wrong sector.
    largest = jnp.argmax(rgb, axis=-1)
    hue = jnp.where(largest == 0, (g - b) / safe_chroma,
                    jnp.where(largest == 1, 2.0 + (b - r) / safe_chroma,
                              4.0 + (r - g) / safe_chroma))
    hue = jnp.where(chroma > 0, (hue / 6.0) % 1.0, 0.0)
    return jnp.stack([hue, saturation, value], axis=-1)


def hsv_to_rgb(hsv: jax.Array) -> jax.Array:
    """``(..., 3)`` HSV (hue in [0, 1)) -> RGB in [0, 1]; inverse of :func:`rgb_to_hsv`."""
    hue, saturation, value = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    sector = hue % 1.0 * 6.0
    index = jnp.floor(sector)
    fraction = sector - index
    p = value * (1.0 - saturation)
    q = value * (1.0 - saturation * fraction)
    t = value * (1.0 - saturation * (1.0 - fraction))
    index = index.astype(jnp.int32) % 6
    choices = [jnp.stack(c, axis=-1) for c in
               ((value, t, p), (q, value, p), (p, value, t), (p, q, value), (t, p, value),
                (value, p, q))]
    return jnp.select([(index == i)[..., None] for i in range(6)], choices)


def jitter_hsv(image: jax.Array, hue_shift_deg, saturation_factor) -> jax.Array:
    """Rotate the hue and scale the saturation of ``(H, W, 3)`` float RGB in [0, 255]."""
    hsv = rgb_to_hsv(jnp.clip(image, 0.0, 255.0) / 255.0)
    hue = (hsv[..., 0] + jnp.asarray(hue_shift_deg, jnp.float32) / 360.0) % 1.0
    saturation = jnp.clip(hsv[..., 1] * saturation_factor, 0.0, 1.0)
    return hsv_to_rgb(jnp.stack([hue, saturation, hsv[..., 2]], axis=-1)) * 255.0


def adjust_contrast(image: jax.Array, factor) -> jax.Array:
    """Scale ``(H, W, 3)`` [0, 255] pixels' distance from the frame's mean grey by ``factor``."""
    mean = jnp.mean(image @ jnp.array([0.299, 0.587, 0.114], image.dtype))
    return mean + (image - mean) * factor


def adjust_gamma(image: jax.Array, gamma) -> jax.Array:
    """``255 * (x / 255) ** gamma`` of ``(H, W, 3)`` pixels (clipped to [0, 255] first)."""
    return 255.0 * (jnp.clip(image, 0.0, 255.0) / 255.0) ** gamma


def add_noise(key: jax.Array, image: jax.Array, sigma) -> jax.Array:
    """``image`` plus Gaussian noise of standard deviation ``sigma`` grey levels."""
    return image + sigma * jax.random.normal(key, image.shape, image.dtype)


# JPEG's luminance and chrominance quantisation tables (ITU T.81, Annex K), row-major.
_JPEG_LUMA = [16, 11, 10, 16, 24, 40, 51, 61, 12, 12, 14, 19, 26, 58, 60, 55, 14, 13, 16, 24,
              40, 57, 69, 56, 14, 17, 22, 29, 51, 87, 80, 62, 18, 22, 37, 56, 68, 109, 103, 77,
              24, 35, 55, 64, 81, 104, 113, 92, 49, 64, 78, 87, 103, 121, 120, 101, 72, 92, 95,
              98, 112, 100, 103, 99]
_JPEG_CHROMA = [17, 18, 24, 47] + [99] * 4 + [18, 21, 26, 66] + [99] * 4 + [24, 26, 56] \
    + [99] * 5 + [47, 66] + [99] * 38


def _dct_matrix() -> jax.Array:
    n = jnp.arange(8, dtype=jnp.float32)
    basis = jnp.cos((2 * n[None, :] + 1) * n[:, None] * jnp.pi / 16)
    return basis * jnp.where(n[:, None] == 0, jnp.sqrt(1 / 8), jnp.sqrt(2 / 8))


def jpeg_quantise(image: jax.Array, quality) -> jax.Array:
    """A JPEG-like round trip of ``(H, W, 3)`` [0, 255] RGB: YCbCr, 8x8 DCT per block, rounding
    to the JPEG tables scaled for ``quality`` (1-100, libjpeg's rule), inverse DCT, RGB. No
    chroma subsampling or entropy coding; H and W are padded (reflected) to multiples of 8."""
    height, width = image.shape[:2]
    pad_h, pad_w = -height % 8, -width % 8
    x = jnp.pad(image, ((0, pad_h), (0, pad_w), (0, 0)), mode="symmetric")
    to_ycc = jnp.array([[0.299, 0.587, 0.114], [-0.168736, -0.331264, 0.5],
                        [0.5, -0.418688, -0.081312]], jnp.float32)
    ycc = x @ to_ycc.T - jnp.array([128.0, 0.0, 0.0])
    h, w = x.shape[:2]
    blocks = ycc.reshape(h // 8, 8, w // 8, 8, 3)
    dct = _dct_matrix()
    coefficients = jnp.einsum("ui,aibjc,vj->aubvc", dct, blocks, dct)
    quality = jnp.clip(jnp.asarray(quality, jnp.float32), 1.0, 100.0)
    percent = jnp.where(quality < 50, 5000.0 / quality, 200.0 - 2.0 * quality)
    tables = jnp.stack([jnp.array(_JPEG_LUMA), jnp.array(_JPEG_CHROMA), jnp.array(_JPEG_CHROMA)],
                       axis=-1).astype(jnp.float32).reshape(8, 8, 3)
    step = jnp.clip(jnp.floor((tables * percent + 50.0) / 100.0), 1.0, 255.0)[None, :, None]
    quantised = jnp.round(coefficients / step) * step
    back = jnp.einsum("ui,aubvc,vj->aibjc", dct, quantised, dct).reshape(h, w, 3)
    rgb = (back + jnp.array([128.0, 0.0, 0.0])) @ jnp.linalg.inv(to_ycc).T
    return rgb[:height, :width]


def amplitude_noise_scale(height: int, width: int, alpha, beta, k) -> jax.Array:
    """``(H, W)``: PASTA's noise standard deviation ``(alpha * r) ** k + beta`` per frequency of
    ``jnp.fft.fft2``'s layout, r the frequency's distance from DC over the largest one."""
    fy = jnp.fft.fftfreq(height)[:, None]
    fx = jnp.fft.fftfreq(width)[None, :]
    radius = jnp.sqrt(fy ** 2 + fx ** 2)
    return (alpha * radius / jnp.max(radius)) ** k + beta


def perturb_amplitude_spectrum(key: jax.Array, image: jax.Array, alpha=3.0, beta=0.25,
                               k=2.0) -> jax.Array:
    """PASTA (Chattopadhyay et al., "PASTA: Proportional Amplitude Spectrum Augmentation for
    Synthetic-to-Real Domain Generalization", ICCV 2023): each channel's Fourier amplitudes
    times ``N(1, sigma(f))``, sigma growing with the spatial frequency
    (:func:`amplitude_noise_scale`), phases kept. Rendered frames carry too little and too
    regular fine detail; this varies it, while the phase keeps where the edges are."""
    height, width = image.shape[:2]
    spectrum = jnp.fft.fft2(image, axes=(0, 1))
    scale = amplitude_noise_scale(height, width, alpha, beta, k)[:, :, None]
    factor = 1.0 + scale * jax.random.normal(key, spectrum.shape, jnp.float32)
    return jnp.real(jnp.fft.ifft2(spectrum * factor, axes=(0, 1))).astype(jnp.float32)


def _photometric_extras(key: jax.Array, image: jax.Array, cfg: AugmentConfig) -> jax.Array:
    """The beyond-the-paper photometric ops that are on in ``cfg``, in a fixed order."""
    keys = iter(jax.random.split(key, 8))
    normal = lambda: jax.random.normal(next(keys), (), jnp.float32)
    uniform = lambda: jax.random.uniform(next(keys), (), jnp.float32)
    if cfg.contrast_std > 0:
        image = adjust_contrast(image, jnp.maximum(1.0 + cfg.contrast_std * normal(), 0.0))
    if cfg.gamma_std > 0:
        image = adjust_gamma(image, jnp.exp(cfg.gamma_std * normal()))
    if cfg.noise_std > 0:
        image = add_noise(next(keys), image, cfg.noise_std * uniform())
    if cfg.jpeg_prob > 0:
        apply = uniform() < cfg.jpeg_prob
        quality = cfg.jpeg_quality_min + (95.0 - cfg.jpeg_quality_min) * uniform()
        image = jnp.where(apply, jpeg_quantise(jnp.clip(image, 0.0, 255.0), quality), image)
    return image


def _random_scale(key: jax.Array, cfg: AugmentConfig) -> tuple[jax.Array, jax.Array]:
    """(zoom, shift as a fraction of the size) of a random-scale crop inside the frame."""
    zoom_key, shift_key = jax.random.split(key)
    zoom = jax.random.uniform(zoom_key, (), jnp.float32, cfg.scale_min, cfg.scale_max)
    # a window of 1/zoom of the frame may sit anywhere inside it: shift within +-(zoom - 1)/2
    shift = jnp.abs(zoom - 1.0) / 2 * jax.random.uniform(shift_key, (2,), jnp.float32, -1.0, 1.0)
    return zoom, shift


# --------------------------------------------------------------------------- augmentation

def augment(key: jax.Array, image: jax.Array, label: jax.Array,
            cfg: AugmentConfig = AugmentConfig()) -> tuple[jax.Array, jax.Array]:
    """One random augmentation of a frame and its label map (module docstring).

    Args:
      key: PRNG key.
      image: ``(H, W, 3)`` float32 in [0, 255] (uint8 is accepted and converted).
      label: ``(H, W)`` uint8: 0, 1 or 255 (ignore).
      cfg: static augmentation strengths.

    Returns:
      ``(image (H, W, 3) float32 in [0, 255], label (H, W) uint8)``.
    """
    # One subkey per random draw, so turning one part off leaves the others' draws unchanged.
    keys = iter(jax.random.split(key, 10))
    normal = lambda shape=(): jax.random.normal(next(keys), shape, jnp.float32)
    uniform = lambda: jax.random.uniform(next(keys), (), jnp.float32)
    extra_key = jax.random.fold_in(key, 1)  # the beyond-the-paper draws: their own keys
    image = jnp.asarray(image, jnp.float32)
    height, width = label.shape

    # the draws in the paper augmentation's order (its keys: rotation, shear, shift, zoom, flip)
    rotation = cfg.rotation_std_deg * normal()
    shear = cfg.shear_std_deg * normal()
    shift = cfg.shift_std * normal((2,))
    zoom = 1.0 + cfg.zoom_std * normal()
    if (cfg.scale_min, cfg.scale_max) != (1.0, 1.0):
        scale, crop_shift = _random_scale(jax.random.fold_in(extra_key, 0), cfg)
        zoom, shift = zoom * scale, shift + crop_shift
    matrix = affine_matrix(height, width, rotation_deg=rotation, shear_deg=shear, shift=shift,
                           zoom=zoom, flip=uniform() < cfg.flip_prob)
    image = warp_image(image, matrix)
    label = warp_label(label, matrix)
    if cfg.pasta_prob > 0:
        pasta_key, apply_key = jax.random.split(jax.random.fold_in(extra_key, 2))
        perturbed = perturb_amplitude_spectrum(pasta_key, image, cfg.pasta_alpha, cfg.pasta_beta,
                                               cfg.pasta_k)
        apply = jax.random.uniform(apply_key, ()) < cfg.pasta_prob
        image = jnp.where(apply, jnp.clip(perturbed, 0.0, 255.0), image)

    blur = uniform() < cfg.blur_prob
    sigma = jnp.where(blur, cfg.blur_sigma_max * uniform(), 0.0)
    if cfg.blur_prob > 0 and cfg.blur_sigma_max > 0:
        image = gaussian_blur(image, sigma, cfg.blur_radius)

    brightness = jnp.maximum(1.0 + cfg.brightness_std * normal(), 0.0)
    image = image * brightness

    hue_shift = cfg.hue_std_deg * normal()
    saturation = jnp.maximum(1.0 + cfg.saturation_std * normal(), 0.0)
    if cfg.hsv_jitter:
        image = jitter_hsv(image, hue_shift, saturation)
    image = _photometric_extras(jax.random.fold_in(extra_key, 1), image, cfg)
    return jnp.clip(image, 0.0, 255.0), label


def augment_batch(key: jax.Array, images: jax.Array, labels: jax.Array,
                  cfg: AugmentConfig = AugmentConfig()) -> tuple[jax.Array, jax.Array]:
    """:func:`augment` of every sample, each with its own subkey of ``key``.

    Args:
      key: PRNG key.
      images: ``(B, H, W, 3)`` float32 in [0, 255] (or uint8).
      labels: ``(B, H, W)`` uint8.
      cfg: static augmentation strengths.

    Returns:
      ``(images (B, H, W, 3) float32 in [0, 255], labels (B, H, W) uint8)``.
    """
    keys = jax.random.split(key, images.shape[0])
    return jax.vmap(lambda k, image, label: augment(k, image, label, cfg))(keys, images, labels)
