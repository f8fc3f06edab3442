"""Freespace metrics: confusion matrix, per-class IoU, mIoU (the paper's metric), accuracy,
precision and recall, the safety-weighted false-free rates — and the jitted evaluation of a
model on whole frames.

False-free rate: obstacle pixels predicted free / obstacle pixels, over the whole frame
(``false_free``) and over its bottom third (``false_free_bottom``, rows from ``H - H // 3``:
the ground closest to the robot, where a false free means driving into something).

Class 0 is obstacle / not free, class 1 is free space; label 255 is ignored (void).
Predictions are scored at the label's native resolution: the model's SxS output is mapped
back through the resize and the bottom-2/3 crop, and the top third counts as not free.
"""

from __future__ import annotations

import functools
from typing import Callable, Iterable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from fsjax import tta as tta_lib
from fsjax.data.dataset import IGNORE
from fsjax.model import FreespaceNet
from fsjax.preprocess import logits_to_frame  # noqa: F401  (the inverse of the crop; re-exported)

METRIC_NAMES = ("miou", "iou_free", "iou_obstacle", "pixel_acc", "precision_free", "recall_free")
SAFETY_NAMES = ("false_free", "false_free_bottom")  # error rates: 0 is perfect


def confusion_matrix(prediction: jax.Array, label: jax.Array) -> jax.Array:
    """``(…, H, W)`` predictions in {0,1} and labels in {0,1,255} -> ``(2, 2)`` int32 counts.

    ``matrix[t, p]`` counts pixels of true class ``t`` predicted as ``p``; ignored labels
    are not counted.
    """
    label = label.astype(jnp.int32)
    prediction = prediction.astype(jnp.int32)
    valid = label != IGNORE
    index = jnp.where(valid, 2 * label + prediction, 4)
    counts = jnp.bincount(index.reshape(-1), length=5)
    return counts[:4].reshape(2, 2).astype(jnp.int32)


def region_confusion(prediction: jax.Array, label: jax.Array) -> jax.Array:
    """``(2, 2, 2)`` int32: the :func:`confusion_matrix` of the whole ``(…, H, W)`` frame, and
    of its bottom third (rows ``H - H // 3`` on)."""
    bottom = label.shape[-2] - label.shape[-2] // 3
    return jnp.stack([confusion_matrix(prediction, label),
                      confusion_matrix(prediction[..., bottom:, :], label[..., bottom:, :])])


def metrics_from_confusion(matrix) -> dict:
    """Metrics from a ``(2, 2)`` confusion matrix, as Python floats; from a ``(2, 2, 2)``
    :func:`region_confusion` also ``false_free_bottom``.

    IoU of a class with no true and no predicted pixels is 1.0 (nothing to get wrong);
    precision/recall with an empty denominator likewise; a false-free rate with no obstacle
    pixels is 0.0.
    """
    m = np.asarray(matrix, np.float64)
    if m.ndim == 3:
        result = metrics_from_confusion(m[0])
        result["false_free_bottom"] = _false_free(m[1])
        return result
    tn, fp, fn, tp = m[0, 0], m[0, 1], m[1, 0], m[1, 1]

    def ratio(num, den):
        return float(num / den) if den > 0 else 1.0

    iou_free = ratio(tp, tp + fp + fn)
    iou_obstacle = ratio(tn, tn + fn + fp)
    return {"miou": (iou_free + iou_obstacle) / 2, "iou_free": iou_free, "iou_obstacle": iou_obstacle,
            "pixel_acc": ratio(tn + tp, m.sum()), "precision_free": ratio(tp, tp + fp),
            "recall_free": ratio(tp, tp + fn), "false_free": _false_free(m)}


def _false_free(m: np.ndarray) -> float:
    obstacle = m[0, 0] + m[0, 1]
    return float(m[0, 1] / obstacle) if obstacle > 0 else 0.0


def make_predict_fn(model: FreespaceNet, network: Callable | None = None,
                    tta: str = "none") -> Callable:
    """Jitted ``(variables, frames (B,H,W,3) uint8) -> (B,H,W) uint8`` freespace maps.

    ``network`` ``(variables, image, aux) -> logits`` runs the network elsewhere (a
    :class:`fsjax.runtime.Predictor`'s ``apply``); default ``model.apply``. ``tta="flip"``
    averages with the mirrored frame (:mod:`fsjax.tta`)."""
    tta_lib.check_tta(tta)

    @jax.jit
    def predict(variables, frames):
        logits = tta_lib.frame_logits(model, variables, frames, tta, network=network)
        return logits_to_frame(logits, frames.shape[1:3], model.config.keep)

    return predict


def make_confusion_fn(model: FreespaceNet, network: Callable | None = None,
                      tta: str = "none") -> Callable:
    """Jitted ``(variables, frames uint8 (B,H,W,3), labels uint8 (B,H,W)) -> (2,2,2)``
    :func:`region_confusion` counts (``network``, ``tta``: as :func:`make_predict_fn`).
    Without a ``network`` the function is kept per (model, tta) and reused: traced once."""
    if network is None:
        return _own_network_confusion_fn(model, tta)
    return _confusion_fn(model, network, tta)


@functools.lru_cache(maxsize=8)
def _own_network_confusion_fn(model: FreespaceNet, tta: str) -> Callable:
    return _confusion_fn(model, None, tta)


def _confusion_fn(model: FreespaceNet, network: Callable | None, tta: str) -> Callable:
    predict = make_predict_fn(model, network, tta)

    @jax.jit
    def confusion(variables, frames, labels):
        return region_confusion(predict(variables, frames), labels)

    return confusion


def evaluate(model: FreespaceNet, variables, frames: np.ndarray, labels: np.ndarray,
             batch_size: int = 8, progress: Callable[[Iterable], Iterable] | None = None,
             confusion_fn: Callable | None = None, tta: str = "none") -> dict:
    """Metrics of ``model`` on whole frames ``(N,H,W,3) uint8`` with labels ``(N,H,W)`` uint8.

    The last partial batch is padded with ignored labels so only one shape is compiled.
    Returns the :data:`METRIC_NAMES` metrics, the :data:`SAFETY_NAMES` rates and ``n_images``.
    ``tta`` is used when no ``confusion_fn`` is given.
    """
    confusion_fn = confusion_fn or make_confusion_fn(model, tta=tta)
    result = metrics_from_confusion(
        _confusion_total(confusion_fn, variables, frames, labels, batch_size, progress))
    result["n_images"] = int(len(frames))
    return result


def evaluate_by_size(model: FreespaceNet, variables, datasets: Sequence, batch_size: int = 8,
                     progress: Callable[[Iterable], Iterable] | None = None,
                     confusion_fn: Callable | None = None, tta: str = "none") -> dict:
    """:func:`evaluate` over datasets of different frame sizes (``load_dataset_by_size``):
    each frame is scored at its own native resolution and the confusion counts are summed."""
    confusion_fn = confusion_fn or make_confusion_fn(model, tta=tta)
    total = sum(_confusion_total(confusion_fn, variables, d.frames, d.labels, batch_size, progress)
                for d in datasets)
    result = metrics_from_confusion(total)
    result["n_images"] = int(sum(len(d.frames) for d in datasets))
    return result


def _confusion_total(confusion_fn, variables, frames, labels, batch_size, progress) -> np.ndarray:
    total = np.zeros((2, 2, 2), np.int64)
    starts = range(0, len(frames), batch_size)
    for start in (progress(starts) if progress else starts):
        batch_frames = frames[start:start + batch_size]
        batch_labels = labels[start:start + batch_size]
        missing = batch_size - len(batch_frames)
        if missing:
            batch_frames = np.concatenate([batch_frames, np.zeros((missing,) + frames.shape[1:], frames.dtype)])
            batch_labels = np.concatenate(
                [batch_labels, np.full((missing,) + labels.shape[1:], IGNORE, labels.dtype)])
        total += np.asarray(confusion_fn(variables, batch_frames, batch_labels), np.int64)
    return total


def evaluate_checkpoint(folder, data: str, split: str = "val", runtime_options=None, *,
                        batch_size: int = 8, tta: str = "none", ema: bool = True,
                        progress: bool = False) -> dict:
    """What ``fsjax eval`` prints: a training run's checkpoint scored on a dataset split, every
    frame at its own native resolution (mixed sizes allowed).

    ``runtime_options``: a :class:`fsjax.runtime.RuntimeOptions` (None: JAX at the
    checkpoint's dtype); ``ema``: the weight average when
    the checkpoint kept one. The result adds ``runtime`` and ``precision``.
    """
    import sys
    from pathlib import Path

    from fsjax import checkpoint, runtime
    from fsjax.data.spec import load_dataset_by_size

    model_config, variables, meta = checkpoint.load_for_inference(Path(folder), ema=ema)
    datasets = load_dataset_by_size(data, split)
    predictor = runtime.predictor_for(
        runtime_options or runtime.RuntimeOptions(), model_config, variables, meta, folder,
        log=lambda line: print(f"fsjax: {line}", file=sys.stderr))
    bar = None
    if progress:
        from tqdm import tqdm
        bar = lambda batches: tqdm(batches, desc="eval", file=sys.stderr)  # noqa: E731
    net = FreespaceNet(model_config)
    metrics = evaluate_by_size(net, variables, datasets, batch_size=batch_size, progress=bar,
                               confusion_fn=make_confusion_fn(net, predictor.apply, tta))
    metrics.update(runtime=predictor.runtime, precision=predictor.precision)
    return metrics
