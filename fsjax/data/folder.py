"""A dataset folder of your own: ``images/`` and ``masks/`` with matching file stems.

Layout: ``ROOT/images/NAME.png`` (any common image format) and ``ROOT/masks/NAME.png``, a
single-channel binary mask, 0 = obstacle and non-zero = free space. Splits: if
``ROOT/<split>/`` exists (``ROOT/train/images``, ``ROOT/val/masks``, ...) it is used;
otherwise every split reads ``ROOT`` itself, so train and val are the same frames.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Optional

import numpy as np

from fsjax.data.dataset import Dataset, resized
from fsjax.data.decode import decode_pairs, decode_pairs_by_size
from fsjax.data.files import pair_by_stem, raise_if_problems, relative_to


def load_folder(root: str | Path, split: str = "train") -> Dataset:
    """Load ``ROOT/images`` + ``ROOT/masks`` (or ``ROOT/<split>/...``) as a :class:`Dataset`.

    Labels: mask 0 -> 0 (obstacle), non-zero -> 1 (free); folder masks have no ignore value.

    Frames of several sizes (users' own photos) are resized to the most common size (frames
    by area, masks by nearest neighbour), with a note on stderr: the network squashes the same
    bottom crop of every frame to its square input whatever the frame's size, so this changes
    what it sees only by one resampling. To score each frame at its own size, use
    :func:`load_folder_by_size`.

    Raises:
      FsjaxError: listing every problem found (missing folder, no images, frame without
        mask or mask without frame, unreadable file, colour or non-binary mask, mask of
        another size than its frame).
    """
    root, base, where, show, pairs, problems = _folder_pairs(root, split)
    decoded = decode_pairs(pairs, read_binary_mask, show, problems, description=str(base))
    if decoded is None and pairs:
        # Refused: frames of several sizes (or real problems, which this raises with).
        return _resized_to_common_size(load_folder_by_size(root, split), pairs, root, split)
    raise_if_problems(where, problems)
    frames, labels = decoded
    return Dataset(frames, labels, tuple(p.name for p in pairs), f"folder:{root} [{split}]")


def _resized_to_common_size(groups: list[Dataset], pairs, root: Path, split: str) -> Dataset:
    """One :class:`Dataset` of the per-size ``groups``, in file order, every frame at the
    size most frames have."""
    if len(groups) == 1:
        return dataclasses.replace(groups[0], source=f"folder:{root} [{split}]")
    common = max(groups, key=lambda group: len(group.names))
    height, width = common.frame_size
    by_name = {}
    for group in groups:
        group = resized(group, height, width)
        by_name.update({name: (frame, label)
                        for frame, label, name in zip(group.frames, group.labels, group.names)})
    names = tuple(pair.name for pair in pairs)
    frames = np.stack([by_name[name][0] for name in names])
    labels = np.stack([by_name[name][1] for name in names])
    for array in (frames, labels):
        array.setflags(write=False)
    n_resized = len(names) - len(common.names)
    print(f"folder dataset {root} [{split}]: frames of {len(groups)} sizes; {n_resized} of "
          f"{len(names)} resized to {width}x{height}, the size most of them have", file=sys.stderr)
    return Dataset(frames, labels, names, f"folder:{root} [{split}, {n_resized} frames resized "
                                          f"to {width}x{height}]")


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
