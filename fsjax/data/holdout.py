"""Leave-out splits: validate on whole groups of frames (sequences) the model never trains on.

Frames are grouped by the start of their names (CamVid: ``0016E5_07959`` is sequence
``0016E5``). With held-out prefixes P, the *train* split is the train frames whose names start
with none of P, and the *val* split is every frame (of train and val) whose name starts with
one of P. There is no test split: a leave-out estimate must not look at a test set.
"""

from __future__ import annotations

import re
from typing import Sequence

import numpy as np

from fsjax.data.dataset import Dataset
from fsjax.errors import FsjaxError


def parse_prefixes(scheme: str, text: str) -> tuple[str, ...]:
    """``"0016E5,0001TP"`` -> ``("0016E5", "0001TP")``; an empty part is an error."""
    prefixes = tuple(part.strip() for part in text.split(","))
    if not all(prefixes):
        raise FsjaxError(f"{scheme}: option 'holdout={text}' must be comma-separated name "
                         f"prefixes, e.g. holdout=0016E5")
    return prefixes


def groups(names: Sequence[str]) -> list[str]:
    """The distinct name starts before the first ``_``/``-`` (how the error lists groups)."""
    return sorted({re.split(r"[_\-]", name, maxsplit=1)[0] for name in names})


def held(names: Sequence[str], prefixes: Sequence[str]) -> np.ndarray:
    """``(N,) bool``: which names start with one of ``prefixes``."""
    return np.array([name.startswith(tuple(prefixes)) for name in names], bool)


def subset(dataset: Dataset, mask: np.ndarray, source: str) -> Dataset:
    index = np.flatnonzero(mask)
    return Dataset(dataset.frames[index], dataset.labels[index],
                   tuple(dataset.names[i] for i in index), source)


def concatenate(datasets: Sequence[Dataset], source: str) -> Dataset:
    sizes = {d.frame_size for d in datasets if len(d)}
    if len(sizes) > 1:
        raise FsjaxError(f"{source}: the held-out frames come in several sizes "
                         f"({', '.join(f'{w}x{h}' for h, w in sorted(sizes))}); one size is needed")
    kept = [d for d in datasets if len(d)] or list(datasets[:1])
    return Dataset(np.concatenate([d.frames for d in kept]), np.concatenate([d.labels for d in kept]),
                   sum((d.names for d in kept), ()), source)


def leave_out(scheme: str, prefixes: Sequence[str], split: str, train: Dataset,
              val: Dataset | None = None) -> Dataset:
    """The leave-out ``split`` ("train" or "val") of a train (and val) split.

    Args:
      scheme: the spec's kind ("camvid", "folder"), for messages.
      prefixes: held-out name prefixes.
      split: "train" -> ``train`` without the held-out frames; "val" -> the held-out frames
        of ``train`` and ``val`` together.
      train, val: the dataset's own splits (``val`` None or the same object: train only).

    Raises:
      FsjaxError: naming the option, for split "test", a prefix no frame has, or a split that
        would be empty.
    """
    option = f"holdout={','.join(prefixes)}"
    if split == "test":
        raise FsjaxError(f"{scheme}: option '{option}' gives train and val splits only (the "
                         f"held-out frames are the val split; a test split is never read)")
    sources = [train] if val is None or val is train else [train, val]
    names = sum((d.names for d in sources), ())
    for prefix in prefixes:
        if not held(names, [prefix]).any():
            raise FsjaxError(f"{scheme}: option '{option}': no frame name starts with "
                             f"{prefix!r}; the name groups are {', '.join(groups(names))}")
    source = f"{train.source.rsplit(' [', 1)[0]}&{option} [{split}]"
    if split == "train":
        result = subset(train, ~held(train.names, prefixes), source)
    else:
        result = concatenate([subset(d, held(d.names, prefixes), source) for d in sources], source)
    if not len(result):
        raise FsjaxError(f"{scheme}: option '{option}' leaves no {split} frames")
    return result
