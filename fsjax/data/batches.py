"""Training arrays at the model's input size, and endless, resumable random batches.

:func:`prepare` applies the model's input transform once (the same
:func:`fsjax.preprocess.crop_and_resize` that inference runs), so a training step only gathers a
batch. :func:`random_batches` yields
batches in an order that is a pure function of ``(seed, step)``: a run resumed at
``start_step=k`` sees exactly the batches an uninterrupted run would have from step k on.
Augmentation is not applied here; it runs on device inside the train step
(:mod:`fsjax.data.augment`).
"""

from __future__ import annotations

import functools
import queue
import threading
from typing import Any, Iterator, Optional

import jax
import numpy as np

from fsjax import preprocess
from fsjax.data.dataset import Dataset
from fsjax.checks import check_integer
from fsjax.errors import FsjaxError
from fsjax.sharding import process_local_batch

def prepare(dataset: Dataset, size: int, keep: float = preprocess.DEFAULT_KEEP
            ) -> tuple[np.ndarray, np.ndarray]:
    """A dataset at the network's input size (cached per dataset and size).

    Frames go through :func:`fsjax.preprocess.crop_and_resize`, the function inference runs
    on every frame (jitted, once per frame size), so a training example with augmentation off
    is exactly the model input that ``fsjax eval`` and ``fsjax infer`` would give the network.
    Labels: the same crop, then nearest neighbour at pixel centres
    (:func:`fsjax.preprocess.crop_and_resize_labels`), so labels never mix and ``IGNORE``
    stays 255.

    Args:
      dataset: frames ``(N, H, W, 3) uint8`` and labels ``(N, H, W) uint8``.
      size: output height = width ``S``.
      keep: fraction of rows kept from the bottom.

    Returns:
      ``(images (N, S, S, 3) float32 in [0, 255], labels (N, S, S) uint8)``, read-only.
    """
    check_integer(size, "prepare: field 'size'")
    if not 0.0 < keep <= 1.0:
        raise FsjaxError(f"prepare: 'keep' must be a fraction in (0, 1], got {keep!r}")
    return _prepare(dataset, int(size), float(keep))


_PREPARE_CHUNK = 32  # frames per device call: bounded memory, one compile per frame size


@functools.lru_cache(maxsize=4)
def _prepare(dataset: Dataset, size: int, keep: float) -> tuple[np.ndarray, np.ndarray]:
    view = jax.jit(preprocess.crop_and_resize, static_argnums=(1, 2))
    view_labels = jax.jit(preprocess.crop_and_resize_labels, static_argnums=(1, 2))
    images, labels = [], []
    for start in range(0, len(dataset.frames), _PREPARE_CHUNK):
        chunk = slice(start, start + _PREPARE_CHUNK)
        images.append(np.asarray(view(dataset.frames[chunk], size, keep)))
        labels.append(np.asarray(view_labels(dataset.labels[chunk], size, keep)))
    images, labels = np.concatenate(images), np.concatenate(labels)
    images.setflags(write=False)
    labels.setflags(write=False)
    return images, labels


def epoch_permutation(num_examples: int, seed: int, epoch: int) -> np.ndarray:
    """``(num_examples,) int64``: the order of the examples in one epoch."""
    return np.random.default_rng((seed, epoch)).permutation(num_examples)


def batch_indices(num_examples: int, batch_size: int, seed: int, step: int) -> np.ndarray:
    """``(batch_size,) int64``: the examples of the batch at ``step``.

    The batches cut one endless stream: the concatenated epoch permutations. Every example is
    seen once per epoch; a batch may straddle two epochs (or more, if larger than one).
    """
    positions = np.arange(step * batch_size, (step + 1) * batch_size)
    epochs = positions // num_examples
    indices = np.empty(batch_size, np.int64)
    for epoch in np.unique(epochs):
        here = epochs == epoch
        indices[here] = epoch_permutation(num_examples, seed, int(epoch))[
            positions[here] % num_examples]
    return indices


class BatchIterator:
    """Endless ``(images (B, S, S, 3), labels (B, S, S) uint8)`` device batches.

    A background thread gathers and ``jax.device_put``s up to ``prefetch`` batches ahead, so
    the device does not wait for the host. ``step`` is the step of the next batch returned.
    Call :meth:`close` (or use it as a context manager) to stop the thread early; it also
    stops when the iterator is garbage-collected.
    """

    def __init__(self, images: np.ndarray, labels: np.ndarray, batch_size: int, seed: int,
                 start_step: int = 0, prefetch: int = 2, sharding: Any = None):
        _check_batches_args(images, labels, batch_size, seed, start_step, prefetch)
        self.step = start_step
        self._make = functools.partial(_device_batch, images, labels, batch_size, seed,
                                       sharding)
        self._queue: Optional[queue.Queue] = None
        self._stop = threading.Event()
        if prefetch > 0:
            self._queue = queue.Queue(maxsize=prefetch)
            # The thread holds the queue and the arrays, never self, so dropping the
            # iterator lets __del__ stop it.
            self._thread = threading.Thread(
                target=_produce, args=(self._make, start_step, self._queue, self._stop),
                daemon=True, name="fsjax-batches")
            self._thread.start()

    def __iter__(self) -> "BatchIterator":
        return self

    def __next__(self) -> tuple[jax.Array, jax.Array]:
        if self._stop.is_set():
            raise StopIteration
        if self._queue is None:
            batch = self._make(self.step)
        else:
            step, batch = self._queue.get()
            if isinstance(batch, BaseException):
                self.close()
                raise batch
            assert step == self.step
        self.step += 1
        return batch

    def close(self) -> None:
        """Stop the prefetch thread; the iterator then stops."""
        self._stop.set()
        if self._queue is not None:
            while True:  # unblock a producer waiting on a full queue
                try:
                    self._queue.get_nowait()
                except queue.Empty:
                    break
            self._thread.join(timeout=10)

    def __enter__(self) -> "BatchIterator":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def __del__(self):
        if hasattr(self, "_stop"):  # absent if __init__ rejected its arguments
            self._stop.set()


def random_batches(images: np.ndarray, labels: np.ndarray, batch_size: int, seed: int,
                   start_step: int = 0, prefetch: int = 2, sharding: Any = None) -> BatchIterator:
    """Endless random batches; the batch at step k depends only on ``(seed, k)``.

    Args:
      images: ``(N, S, S, 3)`` float32 or uint8 (e.g. from :func:`prepare`).
      labels: ``(N, S, S) uint8``.
      batch_size: ``B``; may exceed N (a batch then spans several epochs).
      seed: non-negative integer that fixes the order.
      start_step: step of the first batch (to resume a run).
      prefetch: batches prepared ahead by a background thread; 0 = none, on demand.
      sharding: passed to ``jax.device_put`` (default: the default device).

    Returns:
      A :class:`BatchIterator` of ``(images (B, S, S, 3), labels (B, S, S) uint8)``
      device arrays, images ``[batch_indices(N, B, seed, k)]`` at step k.
    """
    return BatchIterator(images, labels, batch_size, seed, start_step, prefetch, sharding)


def eval_batches(images: np.ndarray, labels: np.ndarray,
                 batch_size: int) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Every example once, in order, in fixed-size batches (one jit compilation).

    Yields:
      ``(images (B, S, S, 3), labels (B, S, S), valid (B,) bool)`` host arrays; the last
      batch is padded with zeros, marked ``valid = False``.
    """
    check_integer(batch_size, "eval_batches: field 'batch_size'")
    for start in range(0, len(images), batch_size):
        count = min(batch_size, len(images) - start)
        valid = np.arange(batch_size) < count
        pad = [(0, batch_size - count)]
        yield (np.pad(images[start:start + count], pad + [(0, 0)] * (images.ndim - 1)),
               np.pad(labels[start:start + count], pad + [(0, 0)] * (labels.ndim - 1)),
               valid)


def _device_batch(images, labels, batch_size, seed, sharding, step):
    indices = batch_indices(len(images), batch_size, seed, step)
    if sharding is not None and not getattr(sharding, "is_fully_addressable", True):
        # Multi-process mesh: every process draws the same indices and gathers only its rows.
        return process_local_batch(sharding, images, labels, indices)
    return jax.device_put((images[indices], labels[indices]), sharding)


def _produce(make, step, out: queue.Queue, stop: threading.Event) -> None:
    try:
        while not stop.is_set():
            _put(out, (step, make(step)), stop)
            step += 1
    except BaseException as error:  # handed to the consumer, raised by __next__
        _put(out, (step, error), stop)


def _put(out: queue.Queue, item, stop: threading.Event) -> None:
    while not stop.is_set():
        try:
            out.put(item, timeout=0.1)
            return
        except queue.Full:
            continue


def _check_batches_args(images, labels, batch_size, seed, start_step, prefetch) -> None:
    if images.ndim != 4 or images.shape[-1] != 3 or labels.shape != images.shape[:3]:
        raise ValueError(f"random_batches: images must be (N, S, S, 3) and labels (N, S, S), "
                         f"got {images.shape} and {labels.shape}")
    if len(images) == 0:
        raise FsjaxError("random_batches: the dataset is empty")
    for name, value, minimum in (("batch_size", batch_size, 1), ("seed", seed, 0),
                                 ("start_step", start_step, 0), ("prefetch", prefetch, 0)):
        check_integer(value, f"random_batches: field '{name}'", minimum)
