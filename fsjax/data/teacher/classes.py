"""The teacher's classes as free space, obstacle or ignored, and the labels that follow.

Pure functions of arrays: a class table (class index -> label), the probability of each label
from the logits, and a frame's labels from its class map or from those probabilities.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from fsjax.data.dataset import FREE, IGNORE, OBSTACLE
from fsjax.errors import FsjaxError

# The classes of the MLPerf Mobile DeepLabV3+ ADE20K files: 0 "other" (the rest of ADE20K's
# 150), then ADE20K's first 31 (../shared/assets/ade20k_32_labels.txt).
ADE20K_32 = ("other", "wall", "building", "sky", "floor", "tree", "ceiling", "road", "bed",
             "windowpane", "grass", "cabinet", "sidewalk", "person", "earth", "door", "table",
             "mountain", "plant", "curtain", "chair", "car", "water", "painting", "sofa",
             "shelf", "house", "sea", "mirror", "rug", "field", "armchair")
# An indoor robot's floor: a rug lies flat on it and wheels roll over it (road and sidewalk
# are for outdoor robots to name; NYU's reader, by contrast, counts floor mats as obstacles).
DEFAULT_FREE = ("floor", "rug")
DEFAULT_IGNORE = ()
DEFAULT_MIN_CONFIDENCE = 0.6
# How a pixel's label is chosen: "class", the label of the graph's most probable class (its
# ArgMax); "label", the label whose classes together are most probable (the better two-way
# decision where no single obstacle class wins but obstacles together do; needs the logits).
DECISIONS = ("class", "label")
DEFAULT_DECIDE = "class"


def read_class_names(path: str | Path, field: str = "teacher: option 'labels'") -> tuple[str, ...]:
    """A class-name file: one class a line, in index order, as ``NAME`` or ``INDEX NAME``."""
    path = Path(path).expanduser()
    try:
        lines = [line.strip() for line in path.read_text().splitlines() if line.strip()]
    except (OSError, UnicodeDecodeError) as error:
        raise FsjaxError(f"{field}: cannot read {str(path)!r} "
                         f"({getattr(error, 'strerror', None) or error})") from None
    names = []
    for number, line in enumerate(lines):
        index, _, name = line.partition(" ")
        if index.isdigit() and name:
            if int(index) != number:
                raise FsjaxError(f"{field}: {str(path)!r} line {number + 1} gives index "
                                 f"{index}, expected {number} (one class a line, in order)")
            line = name.strip()
        names.append(line)
    if not names:
        raise FsjaxError(f"{field}: {str(path)!r} lists no classes")
    return tuple(names)


def class_index(name: str, names: Sequence[str], field: str) -> int:
    """The index of class ``name`` (case-insensitive) or of a class given by its index."""
    text = name.strip()
    if text.isdigit() and int(text) < len(names):
        return int(text)
    lowered = [n.lower() for n in names]
    if text.lower() in lowered:
        return lowered.index(text.lower())
    raise FsjaxError(f"{field}: unknown class {text!r}; the teacher's classes are "
                     f"{', '.join(f'{i} {n}' for i, n in enumerate(names))}")


def class_table(names: Sequence[str], free: Sequence[str], ignore: Sequence[str] = (),
                scheme: str = "teacher") -> np.ndarray:
    """``(C,) uint8``: ``FREE`` for the classes named in ``free``, ``IGNORE`` for ``ignore``,
    ``OBSTACLE`` for every other class. Names or indices; FsjaxError for an unknown class, an
    empty ``free`` or a class in both."""
    if not free:
        raise FsjaxError(f"{scheme}: option 'free' names no class; name at least one, "
                         f"e.g. free=floor")
    table = np.full(len(names), OBSTACLE, np.uint8)
    free_index = {class_index(n, names, f"{scheme}: option 'free'") for n in free}
    ignore_index = {class_index(n, names, f"{scheme}: option 'ignore'") for n in ignore}
    both = sorted(free_index & ignore_index)
    if both:
        raise FsjaxError(f"{scheme}: class {names[both[0]]!r} is in both 'free' and 'ignore'")
    table[sorted(free_index)] = FREE
    table[sorted(ignore_index)] = IGNORE
    return table


def label_probabilities(logits: np.ndarray, table: np.ndarray) -> np.ndarray:
    """The probability of each label: the softmax over classes, summed over the classes
    ``table`` maps to it.

    Args:
      logits: ``(..., C) float32``.
      table: ``(C,) uint8`` (:func:`class_table`).

    Returns:
      ``(..., 2) float32``: p(``OBSTACLE``), p(``FREE``) (the rest is p(``IGNORE``)).
    """
    shifted = np.exp(logits - logits.max(axis=-1, keepdims=True))
    groups = np.stack([table == OBSTACLE, table == FREE], axis=-1).astype(np.float32)
    return (shifted @ groups) / shifted.sum(axis=-1, keepdims=True)


def most_probable_labels(probabilities: np.ndarray) -> np.ndarray:
    """Each pixel's most probable label (``decide=label``).

    Args:
      probabilities: ``(H, W, 2) float32`` p(``OBSTACLE``), p(``FREE``)
        (:func:`label_probabilities`); the rest is p(``IGNORE``).

    Returns:
      ``(H, W) uint8``: ``OBSTACLE``, ``FREE`` or ``IGNORE``, the first of the largest.
    """
    ignored = 1.0 - probabilities.sum(axis=-1, keepdims=True)
    choice = np.concatenate([probabilities, ignored], axis=-1).argmax(axis=-1)
    return np.array([OBSTACLE, FREE, IGNORE], np.uint8)[choice]


def teacher_labels(classes: np.ndarray | None, probabilities: np.ndarray | None,
                   table: np.ndarray, min_confidence: float, unsure: int = IGNORE) -> np.ndarray:
    """A frame's labels: each pixel's class through ``table``, ``unsure`` (``IGNORE``, or
    ``OBSTACLE``: free only where the teacher is sure) where the label's own probability is
    below ``min_confidence``.

    Args:
      classes: ``(H, W)`` integer class map, or None: each pixel's most probable label
        (:func:`most_probable_labels`) instead of its class's.
      probabilities: ``(H, W, 2) float32`` p(``OBSTACLE``), p(``FREE``)
        (:func:`label_probabilities`), or None: no pixel is ignored for its confidence.
      table: ``(C,) uint8`` (:func:`class_table`).
      min_confidence: 0..1; 0 keeps every label.
      unsure: the label of an unsure pixel, ``IGNORE`` or ``OBSTACLE``.

    Returns:
      ``(H, W) uint8``: ``OBSTACLE``, ``FREE`` or ``IGNORE``.
    """
    labels = table[classes] if classes is not None else most_probable_labels(probabilities)
    if probabilities is None or min_confidence <= 0:
        return labels
    confidence = np.where(labels == FREE, probabilities[..., 1], probabilities[..., 0])
    unsure_pixels = (labels != IGNORE) & (confidence < min_confidence)
    return np.where(unsure_pixels, np.uint8(unsure), labels)
