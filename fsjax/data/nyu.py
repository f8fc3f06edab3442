"""NYU Depth V2's 1449 labelled frames (Silberman et al., ECCV 2012: real Kinect photos of
homes, offices and kitchens; research use), a real indoor check for freespace.

Layout (what ``markshih91/refinenet_pytorch``'s ``data/`` folder holds, plus the official
split file ``splits.mat`` of ``h-0-0/nyuv2-meta-data``)::

    ROOT/nyu_images/N.jpg      RGB, 640x480, N = 0..1448
    ROOT/nyu_labels40/N.png    40-class labels, 0-based (0 wall, 1 floor, ..., 19 floor mat)
    ROOT/splits.mat            trainNdxs (795) and testNdxs (654), 1-based frame numbers
    ROOT/nyu_test_labels40/new_nyu_class40_NNNN.png   optional: the test frames' labels of
                               h-0-0/nyuv2-meta-data (NNNN = N + 1; 1-based, 0 = unlabelled,
                               mirrored left-right), for ``unlabelled="ignore"``

Getting it (about 70 MB; keep it outside the repository)::

    git clone --depth 1 https://github.com/markshih91/refinenet_pytorch /tmp/refinenet
    mkdir -p ~/data/nyu && mv /tmp/refinenet/data/nyu_images /tmp/refinenet/data/nyu_labels40 ~/data/nyu/
    curl -L -o ~/data/nyu/splits.mat https://github.com/h-0-0/nyuv2-meta-data/raw/HEAD/splits.mat
    mkdir -p ~/data/nyu/nyu_test_labels40 && curl -L https://github.com/h-0-0/nyuv2-meta-data/raw/HEAD/test_labels_40/nyuv2_test_class40.tgz | tar xz -C ~/data/nyu/nyu_test_labels40
    fsjax eval --checkpoint RUN --data "nyu:$HOME/data/nyu?min_floor=0.05&unlabelled=ignore" --split test

Free space is the floor class (plus floor mats with ``floor_mat=True``); every other class is
an obstacle. The ``nyu_labels40`` maps fold NYU's unlabelled pixels (17 % of the test frames'
pixels) into "otherprop" (39), so by default they count as obstacles. With
``unlabelled="ignore"`` the test split reads h-0-0's test labels instead, which keep
0 = unlabelled, and those pixels become ``IGNORE`` (left out of the metrics, as NYU's
benchmarks score); they are checked to agree with ``nyu_labels40`` on every labelled pixel.
h-0-0 has no such maps of the train frames. NYU has no validation split: "val" reads the
test frames.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from fsjax.data.dataset import FREE, IGNORE, OBSTACLE, SPLITS, Dataset
from fsjax.data.decode import decode_pairs
from fsjax.data.files import Pair, pair_by_stem, raise_if_problems, relative_to
from fsjax.checks import check_integer
from fsjax.errors import FsjaxError

FLOOR, FLOOR_MAT = 1, 19
CLASSES = 40
UNLABELLED = 255  # the class value read_unlabelled_class_map gives NYU's unlabelled pixels
UNLABELLED_CHOICES = ("obstacle", "ignore")
TEST_LABELS = "nyu_test_labels40"


def load_nyu(root: str | Path, split: str = "test", floor_mat: bool = False,
             min_floor: float = 0.0, n: Optional[int] = None,
             unlabelled: str = "obstacle") -> Dataset:
    """One official split of NYU Depth V2's labelled frames as a :class:`Dataset`.

    Args:
      root: the folder of the module docstring's layout.
      split: "train" (795 frames), "test" (654) or "val" (the test frames).
      floor_mat: floor mats are free too.
      min_floor: keep only frames whose free share is at least this (0..1), e.g. 0.05 to
        leave out frames that show hardly any floor.
      n: keep ``n`` of the frames left, evenly spaced in frame order (frames are numbered
        scene by scene, so this spreads a small set over the split's scenes); None = all.
      unlabelled: "obstacle" (what ``nyu_labels40`` says) or "ignore" (test and val only:
        read ``ROOT/nyu_test_labels40``, module docstring).

    Raises:
      FsjaxError: bad split or option, or listing every problem with the files.
    """
    if split not in SPLITS:
        raise FsjaxError(f"nyu: unknown split {split!r}; expected one of {', '.join(SPLITS)}")
    if not 0.0 <= min_floor < 1.0:
        raise FsjaxError(f"nyu: option 'min_floor={min_floor}' must be in [0, 1)")
    if n is not None:
        check_integer(n, "nyu: option 'n'")
    if unlabelled not in UNLABELLED_CHOICES:
        raise FsjaxError(f"nyu: option 'unlabelled={unlabelled}' must be one of "
                         f"{', '.join(UNLABELLED_CHOICES)}")
    if unlabelled == "ignore" and split == "train":
        raise FsjaxError("nyu: option 'unlabelled=ignore' is for the test split only (h-0-0's "
                         "labels that keep NYU's unlabelled pixels cover the test frames)")
    root = Path(root).expanduser().resolve()
    where = f"nyu dataset {root}"
    if not root.is_dir():
        raise_if_problems(where, ["missing folder" if not root.exists() else "not a folder"])
    wanted = set(_split_frames(root, "train" if split == "train" else "test"))
    show = relative_to(root)
    problems: list[str] = []
    pairs = [p for p in pair_by_stem(root / "nyu_images", root / "nyu_labels40", show, problems)
             if p.name.isdigit() and int(p.name) in wanted]
    pairs.sort(key=lambda p: int(p.name))
    if not problems and len(pairs) != len(wanted):
        problems.append(f"{len(wanted) - len(pairs)} of the {len(wanted)} {split} frames of "
                        f"splits.mat are missing from nyu_images/ and nyu_labels40/")
    decoded = decode_pairs(pairs, read_class_map, show, problems, description=f"nyu {split}")
    raise_if_problems(where, problems)
    frames, classes = decoded
    if unlabelled == "ignore":
        classes = _with_unlabelled(root, pairs, classes, show, where)
    table = np.full(256, OBSTACLE, np.uint8)
    table[[FLOOR, FLOOR_MAT] if floor_mat else [FLOOR]] = FREE
    table[UNLABELLED] = IGNORE
    labels = table[classes]
    keep = (labels == FREE).mean(axis=(1, 2)) >= min_floor
    if n is not None:
        kept = np.flatnonzero(keep)
        if n > len(kept):
            raise FsjaxError(f"nyu: option 'n={n}': the {split} split has {len(kept)} frames "
                             f"with min_floor={min_floor:g}")
        keep[:] = False
        keep[kept[np.linspace(0, len(kept) - 1, n).round().astype(int)]] = True
    frames, labels = frames[keep], np.ascontiguousarray(labels[keep])
    for array in (frames, labels):
        array.setflags(write=False)
    names = tuple(p.name for p, k in zip(pairs, keep) if k)
    options = f"?floor_mat={int(floor_mat)}&min_floor={min_floor:g}" + (f"&n={n}" if n else "")
    options += "&unlabelled=ignore" if unlabelled == "ignore" else ""
    return Dataset(frames, labels, names, f"nyu:{root}{options} [{split}]")


def _with_unlabelled(root: Path, pairs: list[Pair], classes: np.ndarray, show, where: str
                     ) -> np.ndarray:
    """``classes`` of the test frames ``pairs`` with NYU's unlabelled pixels as ``UNLABELLED``,
    from ``ROOT/nyu_test_labels40``; every problem (missing file, labels that disagree) raised,
    prefixed with ``where``."""
    folder = root / TEST_LABELS
    if not folder.is_dir():
        raise FsjaxError(f"{folder}: missing; option 'unlabelled=ignore' reads h-0-0's test "
                         f"labels there (fsjax.data.nyu's docstring says how to get them)")
    labelled = [Pair(p.name, p.frame, folder / f"new_nyu_class40_{int(p.name) + 1:04d}.png")
                for p in pairs]
    problems = [f"{show(p.mask)}: missing" for p in labelled if not p.mask.is_file()]
    raise_if_problems(where, problems)
    decoded = decode_pairs(labelled, read_unlabelled_class_map, show, problems,
                           description="nyu unlabelled")
    raise_if_problems(where, problems)
    with_unlabelled = decoded[1]
    known = with_unlabelled != UNLABELLED
    disagree = np.flatnonzero(np.any(known & (with_unlabelled != classes), axis=(1, 2)))
    raise_if_problems(where, [
        f"{show(labelled[i].mask)}: labelled pixels disagree with {show(pairs[i].mask)}"
        for i in disagree])
    return with_unlabelled


def _split_frames(root: Path, split: str) -> list[int]:
    """0-based frame numbers of the official ``split`` ("train" or "test")."""
    path = root / "splits.mat"
    if not path.is_file():
        raise FsjaxError(f"{path}: missing (the official split file, from "
                         f"github.com/h-0-0/nyuv2-meta-data)")
    import scipy.io

    try:
        numbers = scipy.io.loadmat(str(path))[f"{split}Ndxs"]
    except (ValueError, KeyError, OSError) as error:
        raise FsjaxError(f"{path}: not NYU's splits.mat ({error})") from None
    return [int(n) - 1 for n in np.asarray(numbers).ravel()]


def read_class_map(raw: np.ndarray) -> tuple[Optional[np.ndarray], Optional[str]]:
    """A raw decoded label map as ``(H, W) uint8`` 0-based class indices, or ``(None, problem)``."""
    if raw.ndim != 2 or raw.dtype != np.uint8:
        return None, (f"label map of shape {raw.shape} and type {raw.dtype}; expected a "
                      f"single-channel 8-bit PNG of classes 0-{CLASSES - 1}")
    if raw.max() >= CLASSES:
        return None, f"class value {int(raw.max())} above {CLASSES - 1} (NYU40, 0-based)"
    return raw, None


def read_unlabelled_class_map(raw: np.ndarray) -> tuple[Optional[np.ndarray], Optional[str]]:
    """One of h-0-0's test label maps (1-based, 0 = unlabelled, mirrored left-right) as
    ``(H, W) uint8`` 0-based classes in the frame's orientation, unlabelled = ``UNLABELLED``."""
    if raw.ndim != 2 or raw.dtype != np.uint8:
        return None, (f"label map of shape {raw.shape} and type {raw.dtype}; expected a "
                      f"single-channel 8-bit PNG of classes 0-{CLASSES} (0 = unlabelled)")
    if raw.max() > CLASSES:
        return None, f"class value {int(raw.max())} above {CLASSES} (NYU40, 1-based)"
    mirrored = np.ascontiguousarray(raw[:, ::-1])
    return np.where(mirrored == 0, UNLABELLED, mirrored - 1).astype(np.uint8), None
