"""Photo textures (``synthetic:?photos=DIR``): patches of real photographs worn by the floor and
by walls and furniture, so that a rendered room's surfaces carry real-world texture statistics
(domain randomisation with real images as textures: Tremblay et al., "Training Deep Networks
with Synthetic Data: Bridging the Reality Gap by Domain Randomization", CVPR-W 2018).

Appearance only: a patch never changes a label, so what is free stays decided by the geometry.
Host side: :func:`load_bank` reads the folder once, :func:`draw_patches` cuts a scene's patches
(deterministic from its generator). Device side: :func:`photo_texel` looks one up.
"""

from __future__ import annotations

import functools
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from fsjax.errors import FsjaxError

PHOTO_TEXELS = 128       # a patch is PHOTO_TEXELS x PHOTO_TEXELS
PHOTO_METRES = 1.0       # ... and covers this many metres of a surface (mirrored repeats)
PHOTOS_PER_SCENE = 2     # patch 0 may cover the floor, patch 1 walls and furniture
FLOOR_SHARE = 0.5        # share of scenes whose floor wears patch 0
BOX_SHARE = 0.5          # share of a scene's boxes (windows never) that wear patch 1
_BANK_SIDE = 360         # photos are read with their shorter side at most this many pixels
_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")


@functools.lru_cache(maxsize=2)
def load_bank(folder: str) -> tuple[np.ndarray, ...]:
    """Every image in ``folder`` (not its subfolders) as ``(H, W, 3) uint8`` RGB."""
    import cv2

    root = Path(folder)
    if not root.is_dir():
        raise FsjaxError(f"synthetic: photos={folder}: no such folder")
    files = sorted(p for p in root.iterdir() if p.suffix.lower() in _SUFFIXES)
    if not files:
        raise FsjaxError(f"synthetic: photos={folder}: no {'/'.join(_SUFFIXES)} images there")
    bank = []
    for path in files:
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise FsjaxError(f"{path}: cannot be read as an image")
        scale = _BANK_SIDE / min(image.shape[:2])
        if scale < 1:
            image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        bank.append(np.ascontiguousarray(image[..., ::-1]))
    return tuple(bank)


def draw_patches(bank, rng: np.random.Generator) -> np.ndarray:
    """PHOTOS_PER_SCENE square patches, each a random crop (a quarter to three quarters of the
    shorter side) of a random photo, ``(P, PHOTO_TEXELS, PHOTO_TEXELS, 3) float32`` in [0, 1]."""
    import cv2

    patches = []
    for _ in range(PHOTOS_PER_SCENE):
        image = bank[int(rng.integers(len(bank)))]
        height, width = image.shape[:2]
        side = max(8, int(rng.uniform(0.25, 0.75) * min(height, width)))
        top, left = int(rng.integers(height - side + 1)), int(rng.integers(width - side + 1))
        crop = image[top:top + side, left:left + side]
        patches.append(cv2.resize(crop, (PHOTO_TEXELS, PHOTO_TEXELS), interpolation=cv2.INTER_AREA))
    return np.stack(patches).astype(np.float32) / 255.0


def _mirror_repeat(x):
    """Surface coordinate (in patch sides) -> [0, 1], the patch mirrored at every repeat so that
    its edges meet without a seam."""
    f = x - 2.0 * jnp.floor(x / 2.0)
    return jnp.where(f > 1.0, 2.0 - f, f)


def photo_texel(photos, index, u, v):
    """RGB of patch ``index`` of ``photos (P, S, S, 3)`` at surface coordinates ``u, v``
    (metres), nearest texel."""
    size = photos.shape[1]
    col = jnp.clip((_mirror_repeat(u / PHOTO_METRES) * size).astype(jnp.int32), 0, size - 1)
    row = jnp.clip((_mirror_repeat(v / PHOTO_METRES) * size).astype(jnp.int32), 0, size - 1)
    return jnp.asarray(photos)[index, row, col]
