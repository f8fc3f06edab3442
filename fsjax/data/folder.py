"""A dataset folder of your own: ``images/`` and ``masks/`` with matching file stems.

Layout: ``ROOT/images/NAME.png`` (any common image format) and ``ROOT/masks/NAME.png``, a
single-channel binary mask, 0 = obstacle and non-zero = free space. Splits: if
``ROOT/<split>/`` exists (``ROOT/train/images``, ``ROOT/val/masks``, ...) it is used;
otherwise every split reads ``ROOT`` itself, so train and val are the same frames.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from fsjax.data.dataset import Dataset
from fsjax.data.decode import decode_pairs, decode_pairs_by_size
from fsjax.data.files import pair_by_stem, raise_if_problems, relative_to


def load_folder(root: str | Path, split: str = "train") -> Dataset:
    """Load ``ROOT/images`` + ``ROOT/masks`` (or ``ROOT/<split>/...``) as a :class:`Dataset`.

    Labels: mask 0 -> 0 (obstacle), non-zero -> 1 (free); folder masks have no ignore value.

    Raises:
      FsjaxError: listing every problem found (missing folder, no images, frame without
        mask or mask without frame, unreadable file, colour or non-binary mask, frame or
        mask of another size).
    """
    root, base, where, show, pairs, problems = _folder_pairs(root, split)
    decoded = decode_pairs(pairs, read_binary_mask, show, problems, description=str(base))
    raise_if_problems(where, problems)
    frames, labels = decoded
    return Dataset(frames, labels, tuple(p.name for p in pairs), f"folder:{root} [{split}]")


def load_folder_by_size(root: str | Path, split: str = "train") -> list[Dataset]:
    """:func:`load_folder` for a folder whose frames may differ in size: one :class:`Dataset`
    per frame size (for evaluation, each frame at its own resolution)."""
    root, base, where, show, pairs, problems = _folder_pairs(root, split)
    groups = decode_pairs_by_size(pairs, read_binary_mask, show, problems, description=str(base))
    raise_if_problems(where, problems)
    for _, arrays in groups:
        for array in arrays:
            array.setflags(write=False)
    return [Dataset(frames, labels, tuple(pairs[i].name for i in indices),
                    f"folder:{root} [{split}, {frames.shape[2]}x{frames.shape[1]}]")
            for indices, (frames, labels) in groups]


def _folder_pairs(root, split):
    """The resolved root, split folder, error prefix, path formatter, pairs and problems."""
    root = Path(root).expanduser().resolve()
    where = f"folder dataset {root}"
    show = relative_to(root)
    problems: list[str] = []
    if not root.is_dir():
        raise_if_problems(where, ["missing folder" if not root.exists() else "not a folder"])
    base = root / split if (root / split).is_dir() else root
    if base is root and not (root / "images").exists():
        splits = sorted(p.name for p in root.iterdir()
                        if p.is_dir() and (p / "images").is_dir())
        if splits:
            raise_if_problems(where, [f"no '{split}' split: found split folders "
                                      f"{', '.join(splits)} but no {split}/"])
    pairs = pair_by_stem(base / "images", base / "masks", show, problems)
    return root, base, where, show, pairs, problems


def read_binary_mask(raw: np.ndarray) -> tuple[Optional[np.ndarray], Optional[str]]:
    """A raw decoded mask as ``(H, W) uint8`` labels 0/1, or ``(None, problem)``.

    Accepts 8- or 16-bit greyscale, or colour/alpha images whose colour channels are equal.
    More than two distinct values is an error: a JPEG-compressed mask, say, whose stray
    values would silently turn obstacle pixels into free space.
    """
    if raw.ndim == 3 and raw.shape[2] in (3, 4):
        colour = raw[..., :3]
        if not (np.array_equal(colour[..., 0], colour[..., 1])
                and np.array_equal(colour[..., 0], colour[..., 2])):
            return None, ("colour mask; expected a single-channel mask "
                          "(0 = obstacle, non-zero = free)")
        raw = colour[..., 0]
    if raw.ndim != 2 or raw.dtype not in (np.uint8, np.uint16):
        return None, (f"mask of shape {raw.shape} and type {raw.dtype}; expected a "
                      f"single-channel 8- or 16-bit image")
    values = np.unique(raw)
    if values.size > 2:
        shown = ", ".join(str(v) for v in values[:8]) + (", ..." if values.size > 8 else "")
        return None, (f"mask has {values.size} distinct values ({shown}); expected a binary "
                      f"mask: 0 = obstacle, one non-zero value = free (a JPEG mask?)")
    return (raw != 0).astype(np.uint8), None
