"""A teacher for unlabelled frames: a public scene-parsing network labels them free, obstacle or
ignored, so fsjax trains on a robot's own video without a drawn mask.

The spec (``teacher`` in :mod:`fsjax.data.spec`)::

    teacher:FRAMES?model=PATH.tflite[&free=floor,rug&ignore=NAMES&min_confidence=0.6&unsure=ignore&decide=class&tta=none&val=0.1]

* ``FRAMES``: a folder of images (sorted by name), a video file, or another dataset spec
  (``camvid:DIR``, ``nyu:DIR``, ``folder:DIR``, ``synthetic:?...``), whose frames are used and
  labels dropped. It is a spec when it starts with a scheme's name and ``:``, else a path.
  The teacher's options follow the *last* ``?``, so a wrapped spec keeps its own options
  before them: ``teacher:nyu:DIR?n=50?model=M.tflite`` (a wrapped spec with options and no
  teacher options ends in ``?``).
* ``model``: a TensorFlow Lite scene-parsing graph ending in ``ARG_MAX`` (e.g. the DeepLabV3+
  MobileNetV2 ADE20K files of MLPerf Mobile, :mod:`fsjax.data.teacher.network`).
* ``free`` / ``ignore``: classes by name (case-insensitive) or index, comma-separated; every
  class named in neither is an obstacle. Default ``free=floor,rug``
  (:data:`~fsjax.data.teacher.classes.DEFAULT_FREE` says why), nothing ignored.
* ``labels=FILE``: the class names, one a line (``NAME`` or ``INDEX NAME``); default the 32
  classes of the ADE20K files (:data:`~fsjax.data.teacher.classes.ADE20K_32`).
* ``min_confidence``: a pixel whose label's probability (the softmax summed over the classes
  of that label) is below this is ignored; default 0.6; 0 keeps every label.
* ``decide``: how a pixel's label is chosen: ``class`` (the default), the label of the graph's
  own most probable class (its ``ARG_MAX``); ``label``, the label whose classes together are
  most probable (softmax summed over the classes of each label). They differ where, say,
  ``floor`` is the top class at 40 % but the obstacle classes sum to 60 %: ``label`` calls it
  obstacle. It needs a file that keeps its logits.
* ``tta``: ``none`` (the default), ``flip`` or ``squares``: the labels' probabilities of several
  views of the frame averaged before the decision: its mirror image, and with ``squares`` its
  two end squares at a finer scale too (:mod:`fsjax.data.teacher.views`); a frame and its
  mirror get mirrored labels. Two and six passes of the network a frame. It needs
  ``decide=label``.
* ``unsure``: what such a pixel becomes: ``ignore`` (the default: the student learns nothing
  there) or ``obstacle`` (free only where the teacher is sure: the safe side for a robot).
* Splits: a wrapped spec's own. A folder or video has none: *train* is its frames but the
  last ``val`` share (default 0.1), *val* those last frames (a block at the end, not every
  k-th frame: neighbouring video frames are near copies), and there is no *test* split (the
  teacher's labels are no ground truth: score on frames a person labelled).

Labels are fsjax's: 1 free, 0 obstacle, 255 ignored (:mod:`fsjax.data.dataset`), at the frame's
resolution. They are computed once per frame, model file and labelling and kept on disk
(:mod:`fsjax.data.teacher.cache`); labelling shows a progress bar.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
from tqdm import tqdm

from fsjax.data.dataset import IGNORE, OBSTACLE, SPLITS, Dataset
from fsjax.data.teacher import cache, network, views
from fsjax.data.teacher.classes import (ADE20K_32, DECISIONS, DEFAULT_DECIDE, DEFAULT_FREE,
                                        DEFAULT_IGNORE, DEFAULT_MIN_CONFIDENCE, class_table,
                                        read_class_names, teacher_labels)
from fsjax.errors import FsjaxError

DEFAULT_VAL = 0.1
UNSURE = {"ignore": IGNORE, "obstacle": OBSTACLE}  # option 'unsure': the label it gives


def load_teacher(frames: str, split: str, model: str, free: Sequence[str] = DEFAULT_FREE,
                 ignore: Sequence[str] = DEFAULT_IGNORE, min_confidence: Optional[float] = None,
                 val: Optional[float] = None, labels: Optional[str] = None,
                 unsure: str = "ignore", decide: str = DEFAULT_DECIDE,
                 tta: str = "none") -> Dataset:
    """One split of ``frames`` labelled by the teacher ``model`` (module docstring).

    Args:
      frames: a folder of images, a video file, or a dataset spec.
      split: "train", "val" or "test".
      model: the ``.tflite`` file.
      free, ignore: class names or indices.
      min_confidence: 0..1; None: :data:`DEFAULT_MIN_CONFIDENCE` (0 for a file without logits).
      val: 0..1, the val share of a folder or video; None: :data:`DEFAULT_VAL`.
      labels: a class-name file; None: :data:`ADE20K_32`.
      unsure: ``ignore`` or ``obstacle``, the label of a pixel below ``min_confidence``.
      decide: ``class`` or ``label`` (module docstring).
      tta: ``none``, ``flip`` or ``squares`` (module docstring).

    Raises:
      FsjaxError: one line naming the option and the problem (model file, class, share,
        frames).
    """
    if split not in SPLITS:
        raise FsjaxError(f"teacher: split {split!r} is not one of {', '.join(SPLITS)}")
    model_file = network.read_model(model)
    names = read_class_names(labels) if labels else ADE20K_32
    if len(names) != model_file.graph.classes:
        raise FsjaxError(f"teacher: option 'model': {model!r} has {model_file.graph.classes} "
                         f"classes but the class list ({labels or 'ADE20K, built in'}) has "
                         f"{len(names)}; give labels=FILE with its class names")
    table = class_table(names, free, ignore)
    if unsure not in UNSURE:
        raise FsjaxError(f"teacher: option 'unsure' must be one of {', '.join(UNSURE)}, got "
                         f"{unsure!r}")
    if decide not in DECISIONS:
        raise FsjaxError(f"teacher: option 'decide' must be one of {', '.join(DECISIONS)}, got "
                         f"{decide!r}")
    if tta not in views.TTA_MODES:
        raise FsjaxError(f"teacher: option 'tta' must be one of {', '.join(views.TTA_MODES)}, "
                         f"got {tta!r}")
    if tta != "none" and decide != "label":
        raise FsjaxError(f"teacher: option 'tta={tta}' averages the labels' probabilities and "
                         f"needs decide=label")
    if decide == "label" and model_file.graph.logits is None:
        raise FsjaxError(f"teacher: option 'decide=label': {model!r} keeps no logits to read "
                         f"the labels' probabilities from; use decide=class")
    if min_confidence is None:
        min_confidence = DEFAULT_MIN_CONFIDENCE if model_file.graph.logits is not None else 0.0
    elif min_confidence > 0 and model_file.graph.logits is None:
        raise FsjaxError(f"teacher: option 'min_confidence': {model!r} keeps no logits to "
                         f"read a confidence from; set min_confidence=0")
    images, frame_names = split_frames(frames, split, val)
    label_maps = label_frames(images, model_file, table, min_confidence, unsure, decide, tta)
    options = f"model={model_file.path}&free={','.join(free)}"
    options += f"&ignore={','.join(ignore)}" if ignore else ""
    options += f"&min_confidence={min_confidence:g}"
    options += f"&unsure={unsure}" if unsure != "ignore" else ""
    options += f"&decide={decide}" if decide != DEFAULT_DECIDE else ""
    options += f"&tta={tta}" if tta != "none" else ""
    return Dataset(images, label_maps, frame_names, f"teacher:{frames}?{options} [{split}]")


def label_frames(frames: np.ndarray, model: network.ModelFile, table: np.ndarray,
                 min_confidence: float, unsure: str = "ignore",
                 decide: str = DEFAULT_DECIDE, tta: str = "none") -> np.ndarray:
    """``(N, H, W) uint8`` teacher labels of ``(N, H, W, 3) uint8`` frames, read-only: from the
    disk cache, the rest labelled now (the interpreter is only built when one is missing)."""
    folder = cache.labelling_folder(model.sha256, table, min_confidence, unsure, decide, tta)
    keys = [cache.frame_key(frame) for frame in frames]
    size = frames.shape[1:3]
    out = np.empty(frames.shape[:3], np.uint8)
    missing = []
    for i, key in enumerate(keys):
        cached = cache.load(folder, key, size)
        if cached is None:
            missing.append(i)
        else:
            out[i] = cached
    if missing:
        teacher = network.open_teacher(model)
        for i in tqdm(missing, desc="teacher labelling", unit="frame", disable=None,
                      leave=False):
            out[i] = label_frame(teacher, frames[i], table, min_confidence, unsure, decide, tta)
            cache.save(folder, keys[i], out[i])
    out.setflags(write=False)
    return out


def label_frame(teacher: network.Teacher, frame: np.ndarray, table: np.ndarray,
                min_confidence: float, unsure: str = "ignore",
                decide: str = DEFAULT_DECIDE, tta: str = "none") -> np.ndarray:
    """``(H, W) uint8`` labels of one ``(H, W, 3) uint8`` frame."""
    classes, logits = teacher.predict(frame)
    probabilities = None
    if logits is not None and (min_confidence > 0 or decide == "label"):
        probabilities = views.view_probabilities(teacher, frame, table, tta, logits)
    return teacher_labels(classes if decide == "class" else None, probabilities, table,
                          min_confidence, UNSURE[unsure])


def split_frames(frames: str, split: str, val: Optional[float]) -> tuple[np.ndarray, tuple]:
    """The frames (``(N, H, W, 3) uint8``) and names of ``split`` of a frame source."""
    from fsjax.data.spec import SCHEMES, load_dataset

    scheme = frames.partition(":")[0]
    if scheme == "teacher":
        raise FsjaxError("teacher: frames: a teacher spec cannot take its frames from another "
                         "teacher spec")
    if scheme in SCHEMES:
        if val is not None:
            raise FsjaxError(f"teacher: option 'val' is for a folder or a video; {frames!r} "
                             f"has its own splits")
        try:
            dataset = load_dataset(frames, split)
        except FsjaxError as error:
            raise FsjaxError(f"teacher: frames: {error}") from None
        if not len(dataset):
            raise FsjaxError(f"teacher: frames: {frames!r} holds no {split} frames")
        return dataset.frames, dataset.names
    return _path_split(frames, split, DEFAULT_VAL if val is None else val)


def _path_split(path: str, split: str, val: float) -> tuple[np.ndarray, tuple]:
    from fsjax import frames as frame_sources
    from fsjax.data.spec import SCHEMES

    where = Path(path).expanduser()
    if not path or not where.exists():
        raise FsjaxError(f"teacher: frames {path!r}: no such folder or video, nor a dataset "
                         f"spec ({', '.join(f'{name}:' for name in SCHEMES)}...)")
    if split == "test":
        raise FsjaxError(f"teacher: frames {path!r}: a folder or video has no test split (the "
                         f"teacher's labels are no ground truth: score on labelled frames)")
    try:
        _, decoded = frame_sources.open_frames(str(where))
        loaded = list(decoded)
    except FsjaxError as error:
        raise FsjaxError(f"teacher: frames: {error}") from None
    if not loaded:
        raise FsjaxError(f"teacher: frames: {path!r} holds no frames")
    count = len(loaded)
    held = math.floor(val * count + 1e-9)
    chosen = loaded[count - held:] if split == "val" else loaded[:count - held]
    if not chosen:
        raise FsjaxError(f"teacher: option 'val={val:g}': the {split} split of {path!r}'s "
                         f"{count} frame{'s' if count > 1 else ''} is empty")
    images = np.stack([frame.image for frame in chosen])
    images.setflags(write=False)
    return images, tuple(frame.name for frame in chosen)
