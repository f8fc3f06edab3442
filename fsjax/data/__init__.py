"""Datasets, augmentation and batching.

* :func:`load_dataset` (``folder:PATH``, ``camvid:PATH[?free=3,4]``) -> :class:`Dataset`:
  frames ``(N, H, W, 3) uint8`` and labels ``(N, H, W) uint8`` (0 obstacle, 1 free,
  255 ignore), decoded once and cached (:mod:`fsjax.data.decode`).
* :func:`prepare` -> arrays at the model's input size; :func:`random_batches` -> endless,
  resumable, prefetched device batches.
* :func:`augment_batch` -> on-device random augmentation inside the train step.
"""

from fsjax.data.augment import AugmentConfig, augment, augment_batch, no_augmentation
from fsjax.data.batches import eval_batches, prepare, random_batches
from fsjax.data.dataset import FREE, IGNORE, OBSTACLE, SPLITS, Dataset
from fsjax.data.spec import load_dataset

__all__ = ["AugmentConfig", "Dataset", "FREE", "IGNORE", "OBSTACLE", "SPLITS", "augment",
           "augment_batch", "eval_batches", "load_dataset", "no_augmentation", "prepare",
           "random_batches"]
