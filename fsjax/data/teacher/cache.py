"""Teacher labels on disk: one lossless PNG per frame, computed once per frame and labelling.

``$FSJAX_CACHE/teacher/<labelling>/<frame>.png`` (the cache folder of
:mod:`fsjax.data.decode`; ``FSJAX_CACHE=off`` turns it off): ``<labelling>`` hashes the model
file's sha256, the class table, ``min_confidence``, ``unsure``, ``decide`` and ``tta``;
``<frame>`` hashes the frame's decoded pixels, so a frame is found again whatever file or video
it came from. Each file is written as soon as its frame is labelled, so an interrupted run keeps
what it did.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from fsjax.data.decode import cache_dir

VERSION = 1  # bump when the same inputs would give other labels


def labelling_folder(model_sha256: str, table: np.ndarray, min_confidence: float,
                     unsure: str = "ignore", decide: str = "class",
                     tta: str = "none") -> Optional[Path]:
    """The folder of one labelling's entries, or None when the disk cache is off."""
    root = cache_dir()
    if root is None:
        return None
    key = [VERSION, model_sha256, table.tolist(), float(min_confidence)]
    # Options at their first value add nothing, so the keys written before them stay valid.
    key += [unsure] if unsure != "ignore" or decide != "class" or tta != "none" else []
    key += [decide] if decide != "class" or tta != "none" else []
    key += [tta] if tta != "none" else []
    text = json.dumps(key)
    return root / "teacher" / hashlib.sha256(text.encode()).hexdigest()[:32]


def frame_key(frame: np.ndarray) -> str:
    """A frame's key: the sha256 of its shape and pixels."""
    digest = hashlib.sha256(str(frame.shape).encode())
    digest.update(np.ascontiguousarray(frame).data)
    return digest.hexdigest()[:32]


def load(folder: Optional[Path], key: str, size: tuple[int, int]) -> Optional[np.ndarray]:
    """The cached ``(H, W) uint8`` labels of frame ``key``, or None (absent, damaged, or of
    another ``size``)."""
    if folder is None:
        return None
    path = folder / f"{key}.png"
    if not path.is_file():
        return None
    labels = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if labels is None or labels.dtype != np.uint8 or labels.shape != tuple(size):
        return None
    return labels


def save(folder: Optional[Path], key: str, labels: np.ndarray) -> None:
    """Store frame ``key``'s labels (atomically; an unwritable cache only costs time)."""
    if folder is None:
        return
    staging = None
    try:
        folder.mkdir(parents=True, exist_ok=True)
        handle, staging = tempfile.mkstemp(prefix=f".{key}-", suffix=".png", dir=folder)
        os.close(handle)
        if cv2.imwrite(staging, labels):
            os.replace(staging, folder / f"{key}.png")
            staging = None
    except (OSError, cv2.error):
        pass
    finally:
        if staging is not None:
            Path(staging).unlink(missing_ok=True)
