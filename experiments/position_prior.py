"""How far "where free space usually is" gets without looking at the frame: a position-only
baseline for a freespace model's scores.

The prior is the share of free pixels at each position over the labels of ``--prior-data``
(by default rendered synthetic scenes, as a synthetic-only model sees them), resized to each
scored frame and thresholded; the top third is not free, as inference has it. Scored like
``fsjax eval`` (freespace IoU, false free, its bottom third) on ``--data``::

    python experiments/position_prior.py --data "nyu:$HOME/data/nyu?min_floor=0.05&unlabelled=ignore"

Pass the scored set itself as ``--prior-data`` for the oracle prior (the best any fixed mask
of that shape can do there; it has seen the answers).
"""

from __future__ import annotations

import argparse
import json
import sys

import cv2
import numpy as np

from fsjax.data.dataset import FREE, IGNORE
from fsjax.data.spec import load_dataset, load_dataset_by_size
from fsjax.errors import FsjaxError
from fsjax.evaluate import metrics_from_confusion, region_confusion
from fsjax.preprocess import DEFAULT_KEEP, crop_top

DEFAULT_PRIOR = "synthetic:?seed=0&n=128&width=480&height=360"
THRESHOLDS = (0.3, 0.4, 0.5, 0.6, 0.7)


def free_frequency(labels: np.ndarray) -> np.ndarray:
    """``(N, H, W)`` labels -> ``(H, W)`` float32: the share of free among the labelled pixels
    at each position (0 where no frame labels it)."""
    valid = labels != IGNORE
    free = (labels == FREE) & valid
    return (free.sum(0) / np.maximum(valid.sum(0), 1)).astype(np.float32)


def prior_mask(frequency: np.ndarray, height: int, width: int, threshold: float) -> np.ndarray:
    """``(height, width)`` bool: free where the resized ``frequency`` exceeds ``threshold``,
    never in the top part that inference crops away."""
    resized = cv2.resize(frequency, (width, height), interpolation=cv2.INTER_LINEAR)
    mask = resized > threshold
    mask[:crop_top(height, DEFAULT_KEEP)] = False
    return mask


def score(frequency: np.ndarray, datasets, threshold: float) -> dict:
    """``fsjax eval``'s metrics of the prior mask over every frame of ``datasets``."""
    total = 0
    for dataset in datasets:
        height, width = dataset.labels.shape[1:]
        mask = np.broadcast_to(prior_mask(frequency, height, width, threshold), dataset.labels.shape)
        total = total + np.asarray(region_confusion(mask.astype(np.uint8), dataset.labels))
    return metrics_from_confusion(total)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="dataset spec to score on")
    parser.add_argument("--split", default="test")
    parser.add_argument("--prior-data", default=DEFAULT_PRIOR, help=f"labels the prior is "
                        f"counted on (default {DEFAULT_PRIOR})")
    parser.add_argument("--prior-split", default="train")
    parser.add_argument("--thresholds", type=float, nargs="+", default=THRESHOLDS)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    try:
        datasets = load_dataset_by_size(args.data, args.split)  # first: a bad spec fails at once
        frequency = free_frequency(load_dataset(args.prior_data, args.prior_split).labels)
    except FsjaxError as error:
        print(f"position_prior: {error}", file=sys.stderr)
        return 2
    rows = [{"threshold": t, **score(frequency, datasets, t)} for t in args.thresholds]
    if args.json:
        print(json.dumps(rows))
        return 0
    print(f"position-only prior of {args.prior_data} [{args.prior_split}], scored on "
          f"{args.data} [{args.split}]")
    print("| threshold | freespace IoU | false free | false free, bottom third |")
    print("|---:|---:|---:|---:|")
    for row in rows:
        print(f"| {row['threshold']:.2f} | {row['iou_free']:.3f} | {row['false_free']:.3f} | "
              f"{row['false_free_bottom']:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
