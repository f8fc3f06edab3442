"""CamVid in the SegNet layout: ``train/``, ``trainannot/``, ``val/``, ``valannot/``, ``test/``,
``testannot/``; annotations are single-channel PNGs of class indices 0-11 (11 = void).
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import cv2
import numpy as np

from fsjax.data.dataset import FREE, IGNORE, SPLITS, Dataset
from fsjax.data.decode import decode_pairs
from fsjax.data.files import pair_by_stem, raise_if_problems, relative_to
from fsjax.errors import FsjaxError

CLASSES = ("Sky", "Building", "Pole", "Road", "Pavement", "Tree", "SignSymbol", "Fence", "Car",
           "Pedestrian", "Bicyclist", "Unlabelled")
ROAD, PAVEMENT, VOID = 3, 4, 11


def load_camvid(root: str | Path, split: str = "train",
                free_classes: Sequence[int] = (ROAD,)) -> Dataset:
    """Load one split of a SegNet-layout CamVid folder as a :class:`Dataset`.

    Args:
      root: the folder holding ``<split>/`` and ``<split>annot/``.
      split: "train", "val" or "test".
      free_classes: class indices that count as free space (default Road; a sidewalk robot
        would add Pavement, 4). Void (11) becomes ``IGNORE``, every other class 0.

    Raises:
      FsjaxError: for a bad split or class, or listing every problem in the files (missing
        split folder, frame without annotation and the reverse, unreadable file, annotation
        that is not single-channel 8-bit or has values above 11, sizes that differ).
    """
    if split not in SPLITS:
        raise FsjaxError(f"camvid: unknown split {split!r}; expected one of {', '.join(SPLITS)}")
    free_classes = tuple(free_classes)
    for value in free_classes:
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) \
                or not 0 <= value < VOID:
            raise FsjaxError(f"camvid: free class {value!r} is not a class index 0-10 "
                             f"({', '.join(f'{i}={c}' for i, c in enumerate(CLASSES[:VOID]))})")
    root = Path(root).expanduser().resolve()
    where = f"camvid dataset {root}"
    if not root.is_dir():
        raise_if_problems(where, ["missing folder" if not root.exists() else "not a folder"])
    show = relative_to(root)
    problems: list[str] = []
    pairs = pair_by_stem(root / split, root / f"{split}annot", show, problems)
    decoded = decode_pairs(pairs, read_class_mask, show, problems,
                           description=f"camvid {split}")
    raise_if_problems(where, problems)
    frames, classes = decoded
    # cv2.LUT: a 256-entry table lookup, a few times faster than numpy's fancy indexing.
    labels = cv2.LUT(classes.reshape(-1, classes.shape[-1]),
                     class_to_label(free_classes)).reshape(classes.shape)
    labels.setflags(write=False)
    free = ",".join(str(c) for c in free_classes)
    return Dataset(frames, labels, tuple(p.name for p in pairs),
                   f"camvid:{root}?free={free} [{split}]")


def class_to_label(free_classes: Sequence[int]) -> np.ndarray:
    """``(256,) uint8`` lookup table: free classes -> 1, void -> 255, other classes -> 0."""
    table = np.zeros(256, np.uint8)
    table[list(free_classes)] = FREE
    table[VOID] = IGNORE
    return table


def read_class_mask(raw: np.ndarray) -> tuple[Optional[np.ndarray], Optional[str]]:
    """A raw decoded annotation as ``(H, W) uint8`` class indices, or ``(None, problem)``."""
    if raw.ndim != 2 or raw.dtype != np.uint8:
        return None, (f"annotation of shape {raw.shape} and type {raw.dtype}; expected a "
                      f"single-channel 8-bit PNG of class indices 0-{VOID}")
    if raw.max() > VOID:
        values = np.unique(raw)
        bad = ", ".join(str(v) for v in values[values > VOID][:8])
        return None, f"unexpected class values {bad} (CamVid classes are 0-{VOID})"
    return raw, None
