"""The in-memory dataset every reader returns: frames plus binary freespace labels."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

OBSTACLE = 0  # not free: obstacles, drop-offs, anything the robot must not drive onto
FREE = 1
IGNORE = 255  # void / unlabelled pixels: left out of the loss and the metrics
SPLITS = ("train", "val", "test")


@dataclasses.dataclass(frozen=True, eq=False)
class Dataset:
    """Decoded frames and their labels, all of one size.

    Compared and hashed by identity (the arrays are large). The readers return read-only
    arrays, since they share them through their decode cache.

    Attributes:
      frames: ``(N, H, W, 3) uint8`` RGB.
      labels: ``(N, H, W) uint8``: ``OBSTACLE`` (0), ``FREE`` (1) or ``IGNORE`` (255).
      names: ``N`` frame names (file stems), in the order of ``frames``.
      source: where the data came from (the dataset spec and split), for logs and checkpoints.
    """

    frames: np.ndarray
    labels: np.ndarray
    names: tuple[str, ...]
    source: str

    def __post_init__(self):
        frames, labels = self.frames, self.labels
        if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
            raise ValueError(f"Dataset.frames must be (N, H, W, 3) uint8, got "
                             f"{frames.shape} {frames.dtype}")
        if labels.shape != frames.shape[:3] or labels.dtype != np.uint8:
            raise ValueError(f"Dataset.labels must be {frames.shape[:3]} uint8, got "
                             f"{labels.shape} {labels.dtype}")
        if len(self.names) != frames.shape[0]:
            raise ValueError(f"Dataset.names has {len(self.names)} entries for "
                             f"{frames.shape[0]} frames")
        object.__setattr__(self, "names", tuple(self.names))

    def __len__(self) -> int:
        return self.frames.shape[0]

    @property
    def frame_size(self) -> tuple[int, int]:
        """``(H, W)`` of every frame."""
        return self.frames.shape[1], self.frames.shape[2]


def resized(dataset: Dataset, height: int, width: int) -> Dataset:
    """``dataset`` with every frame at ``height`` x ``width``: frames by area averaging, labels
    by nearest neighbour (a label is never blended into a value it does not have). The same
    dataset when it is that size already."""
    if dataset.frame_size == (height, width):
        return dataset
    frames = np.stack([cv2.resize(f, (width, height), interpolation=cv2.INTER_AREA)
                       for f in dataset.frames])
    labels = np.stack([cv2.resize(l, (width, height), interpolation=cv2.INTER_NEAREST)
                       for l in dataset.labels])
    for array in (frames, labels):
        array.setflags(write=False)
    return dataclasses.replace(dataset, frames=frames, labels=labels)
