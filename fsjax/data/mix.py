"""``mix:SPEC|SPEC[|...]``: several datasets trained as one, e.g. teacher-labelled frames of a
robot's rooms beside the synthetic scenes (whose exact labels are the only drop-off labels) and
a few hand-labelled frames.

Every part gives the same split, and the mixed set holds all their frames, in the order of the
parts, each resized to the size most of the frames have (:func:`fsjax.data.dataset.resized`).
A part's frame names are prefixed with its position (``0/``, ``1/``, ...), so they stay apart.
A part that should weigh more is listed more than once.
"""

from __future__ import annotations

from collections import Counter
from typing import Callable

import numpy as np

from fsjax.data.dataset import Dataset, resized
from fsjax.errors import FsjaxError

SEPARATOR = "|"


def parts(location: str) -> list[str]:
    """The specs a ``mix:`` location lists (at least two, none empty)."""
    specs = [part.strip() for part in location.split(SEPARATOR)]
    if len(specs) < 2 or not all(specs):
        raise FsjaxError(f"mix: needs two or more specs joined by '{SEPARATOR}', e.g. "
                         f"mix:synthetic:?n=64{SEPARATOR}folder:mydata; got {location!r}")
    return specs


def common_size(datasets: list[Dataset]) -> tuple[int, int]:
    """``(H, W)`` that most frames of ``datasets`` have (the first part's on a tie)."""
    counts = Counter()
    for dataset in datasets:
        counts[dataset.frame_size] += len(dataset)
    most = max(counts.values())
    return next(d.frame_size for d in datasets if counts[d.frame_size] == most)


def load_mix(location: str, split: str, load: Callable[[str, str], Dataset]) -> Dataset:
    """One split of every part (``load(spec, split)``), concatenated at the common size."""
    datasets = [load(spec, split) for spec in parts(location)]
    height, width = common_size(datasets)
    datasets = [resized(dataset, height, width) for dataset in datasets]
    frames = np.concatenate([d.frames for d in datasets])
    labels = np.concatenate([d.labels for d in datasets])
    for array in (frames, labels):
        array.setflags(write=False)
    names = tuple(f"{k}/{name}" for k, d in enumerate(datasets) for name in d.names)
    return Dataset(frames, labels, names,
                   "mix:" + SEPARATOR.join(d.source for d in datasets) + f" at {width}x{height}")
