"""Rendered splits as a :class:`~fsjax.data.Dataset` (the ``synthetic`` spec) or a folder."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
from tqdm import tqdm

from fsjax.config import to_dict
from fsjax.data.dataset import Dataset, SPLITS
from fsjax.data.synthetic.photos import FLOOR_SHARE
from fsjax.data.synthetic.rendering import render_batch
from fsjax.data.synthetic.sampling import sample_scene
from fsjax.errors import FsjaxError


def split_seed(seed: int, split: str, index: int) -> tuple[int, int, int]:
    """The scene seed of frame ``index`` of ``split``: distinct for every (seed, split, index),
    so the train, val and test splits never share a scene."""
    return (int(seed), SPLITS.index(split), int(index))


DEFAULT_SIZES = {"train": 64, "val": 16, "test": 16}


@functools.lru_cache(maxsize=4)
def load_synthetic(split: str = "train", seed: int = 0, n: int | None = None, width: int = 480,
                   height: int = 360, motion_blur: bool = False, fixed_camera: bool = False,
                   batch: int = 8, photos: str | None = None,
                   photo_floor: float = FLOOR_SHARE) -> Dataset:
    """A :class:`~fsjax.data.Dataset` of ``n`` rendered frames (default DEFAULT_SIZES[split])
    with 0/1 labels (no ignore), some JPEG-compressed (:func:`jpeg_artefacts`); with ``photos``
    (a folder of images) scenes wear their patches (:mod:`fsjax.data.synthetic.photos`), their
    floors with probability ``photo_floor``; cached,
    arrays read-only."""
    if split not in SPLITS:
        raise FsjaxError(f"synthetic: split {split!r} is not one of {', '.join(SPLITS)}")
    n = DEFAULT_SIZES[split] if n is None else n
    seeds = [split_seed(seed, split, i) for i in range(n)]
    images, labels = [], []
    # a bar on a terminal, as decoding shows one: a large split renders for minutes
    with tqdm(total=n, desc=f"rendering synthetic {split} scenes", unit="frame", disable=None,
              leave=False) as bar:
        for start in range(0, n, batch):
            chunk = seeds[start:start + batch]
            frames, _, _ = render_batch(chunk, width, height, motion_blur, boundary=False,
                                        fixed_camera=fixed_camera, photos=photos,
                                        photo_floor=photo_floor)
            images.append(np.asarray(frames.rgb))
            labels.append(np.asarray(frames.free))
            bar.update(len(chunk))
    frames_np, labels_np = np.concatenate(images), np.concatenate(labels)
    frames_np = np.stack([jpeg_artefacts(frame, key) for frame, key in zip(frames_np, seeds)])
    frames_np.setflags(write=False)
    labels_np.setflags(write=False)
    names = tuple(f"synthetic_{seed}_{split}_{i:05d}" for i in range(n))
    source = f"synthetic:?seed={seed}&n={n}&width={width}&height={height}"
    if photos:
        source += f"&photos={photos}"
        source += "" if photo_floor == FLOOR_SHARE else f"&photo_floor={photo_floor:g}"
    source += f" ({split})"
    return Dataset(frames_np, labels_np, names, source)


JPEG_SHARE = 0.6           # share of frames passed through JPEG compression
JPEG_QUALITY = (35, 95)    # its quality range


def jpeg_artefacts(rgb: np.ndarray, key) -> np.ndarray:
    """The camera's JPEG compression, on the host (OpenCV): for JPEG_SHARE of the frames, at a
    quality drawn from JPEG_QUALITY; deterministic from the frame's seed ``key``."""
    import cv2

    rng = np.random.default_rng((*np.atleast_1d(key), 7))
    if rng.random() >= JPEG_SHARE:
        return rgb
    quality = int(rng.integers(JPEG_QUALITY[0], JPEG_QUALITY[1] + 1))
    ok, data = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
    return cv2.imdecode(data, cv2.IMREAD_COLOR)[..., ::-1] if ok else rgb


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
