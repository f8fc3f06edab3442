"""The views of a frame whose labels' probabilities the teacher averages (option ``tta``).

* ``none``: the frame, squashed to the graph's square input.
* ``flip``: the frame and its mirror image (its probabilities mirrored back), averaged.
* ``squares``: ``flip``, averaged with ``flip`` of the frame's two end squares (the H×H squares
  at the left and right edges of a wide frame, the top and bottom of a tall one; averaged where
  they overlap). The graph sees a square without the squash and at a finer scale (a 640×480
  frame is shrunk 1.25× across to a 512² input; its 480² squares are enlarged 1.07×).
  Six passes of the network a wide or tall frame, two a square one.

Each returns ``(H, W, 2) float32`` p(``OBSTACLE``), p(``FREE``) at the frame's size
(:func:`~fsjax.data.teacher.classes.label_probabilities`).
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from fsjax.data.teacher.classes import label_probabilities

TTA_MODES = ("none", "flip", "squares")


def frame_probabilities(teacher, frame: np.ndarray, table: np.ndarray,
                        logits: Optional[np.ndarray] = None) -> np.ndarray:
    """One pass: ``frame`` squashed to the graph's input (``logits``: that pass's, if run)."""
    if logits is None:
        _, logits = teacher.predict(np.ascontiguousarray(frame))
    return teacher.to_frame(label_probabilities(logits, table), frame.shape[:2])


def mirrored_probabilities(teacher, frame: np.ndarray, table: np.ndarray,
                           logits: Optional[np.ndarray] = None) -> np.ndarray:
    """``frame`` and its mirror image, averaged (``tta=flip``)."""
    mirror = frame_probabilities(teacher, frame[:, ::-1], table)
    return (frame_probabilities(teacher, frame, table, logits) + mirror[:, ::-1]) / 2


def end_squares(frame_size: tuple[int, int]) -> list[tuple[slice, slice]]:
    """The (rows, columns) of a frame's end squares: one square for a square frame."""
    height, width = frame_size
    side, length = min(height, width), max(height, width)
    spans = [slice(start, start + side) for start in sorted({0, length - side})]
    whole = slice(0, side)
    return [(whole, span) if width >= height else (span, whole) for span in spans]


def squares_probabilities(teacher, frame: np.ndarray, table: np.ndarray,
                          logits: Optional[np.ndarray] = None) -> np.ndarray:
    """``tta=squares`` (module docstring)."""
    whole = mirrored_probabilities(teacher, frame, table, logits)
    squares = end_squares(frame.shape[:2])
    if len(squares) == 1:  # a square frame is its own end square
        return whole
    total = np.zeros((*frame.shape[:2], 2), np.float32)
    count = np.zeros((*frame.shape[:2], 1), np.float32)
    for rows, columns in squares:
        total[rows, columns] += mirrored_probabilities(teacher, frame[rows, columns], table)
        count[rows, columns] += 1
    return (whole + total / count) / 2


VIEWS = {"none": frame_probabilities, "flip": mirrored_probabilities,
         "squares": squares_probabilities}


def view_probabilities(teacher, frame: np.ndarray, table: np.ndarray, tta: str,
                       logits: Optional[np.ndarray] = None) -> np.ndarray:
    """The labels' probabilities of ``frame`` under option ``tta`` (one of :data:`TTA_MODES`)."""
    return VIEWS[tta](teacher, frame, table, logits)
