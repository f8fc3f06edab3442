"""Operating curves: freespace IoU and false free of each checkpoint when a pixel is called free
only above a probability threshold (0.5 is what ``fsjax eval`` and inference do).

Two models at different points of the free/obstacle trade-off are compared fairly here: at the
same false-free rate, the one with the higher IoU ranks pixels better. Scored like ``fsjax
eval`` (whole frames at native size, the top third never free)::

    python experiments/free_threshold.py --data "nyu:$HOME/data/nyu?min_floor=0.05&unlabelled=ignore" \\
        --model "default=runs/synthetic" --model "box photos=RUN"

A threshold read off the scored frames themselves is an upper bound on them, not a result:
choose one on a validation set (e.g. ``--split train`` of the same spec).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from fsjax import checkpoint as checkpoint_lib
from fsjax import preprocess, tta
from fsjax.data.dataset import IGNORE
from fsjax.evaluate import metrics_from_confusion, region_confusion
from fsjax.model import FreespaceNet

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

THRESHOLDS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)


def free_margin(model, variables, frames):
    """``(B, H, W)`` float32: logit(free) - logit(obstacle) at frame resolution, -inf above the
    crop (what :func:`fsjax.preprocess.logits_to_frame` thresholds at 0)."""
    logits = tta.frame_logits(model, variables, frames)
    height, width = frames.shape[1:3]
    top = preprocess.crop_top(height, model.config.keep)
    margin = jax.image.resize(logits[..., 1] - logits[..., 0],
                              (logits.shape[0], height - top, width), method="linear")
    return jnp.pad(margin, ((0, 0), (top, 0), (0, 0)), constant_values=-jnp.inf)


def make_confusions_fn(model, thresholds):
    """Jitted ``(variables, frames, labels) -> (T, 2, 2, 2)`` :func:`region_confusion` counts,
    one per threshold: free where p(free) > t, i.e. where the logit margin exceeds
    log(t / (1 - t))."""
    cuts = [math.log(t / (1 - t)) for t in thresholds]

    @jax.jit
    def confusions(variables, frames, labels):
        margin = free_margin(model, variables, frames)
        return jnp.stack([region_confusion((margin > cut).astype(jnp.uint8), labels)
                          for cut in cuts])

    return confusions


def curve(checkpoint: str, datasets, thresholds=THRESHOLDS, batch_size: int = 8) -> list[dict]:
    """``fsjax eval``'s metrics of ``checkpoint`` on ``datasets`` at each threshold."""
    config, variables, _ = checkpoint_lib.load_for_inference(checkpoint)
    confusions = make_confusions_fn(FreespaceNet(config), thresholds)
    total = np.zeros((len(thresholds), 2, 2, 2), np.int64)
    for data in datasets:
        for start in range(0, len(data.frames), batch_size):
            frames = data.frames[start:start + batch_size]
            labels = data.labels[start:start + batch_size]
            missing = batch_size - len(frames)  # pad the last batch: one compiled shape
            if missing:
                frames = np.concatenate([frames, np.zeros((missing,) + frames.shape[1:], frames.dtype)])
                labels = np.concatenate([labels, np.full((missing,) + labels.shape[1:], IGNORE,
                                                         labels.dtype)])
            total += np.asarray(confusions(variables, frames, labels))
    return [dict(metrics_from_confusion(m), threshold=t) for t, m in zip(thresholds, total)]


def table(curves: dict[str, list[dict]]) -> str:
    names = list(curves)
    head = "| p(free) above | " + " | ".join(f"{n}: IoU / false free" for n in names) + " |"
    lines = [head, "|---:|" + "---|" * len(names)]
    for k, t in enumerate(curves[names[0]]):
        cells = [f"{curves[n][k]['iou_free']:.3f} / {curves[n][k]['false_free']:.3f}" for n in names]
        lines.append(f"| {t['threshold']:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="labelled dataset spec")
    parser.add_argument("--split", default="test")
    parser.add_argument("--model", action="append", required=True, metavar="NAME=CHECKPOINT",
                        help="a model to score (repeat for several)")
    parser.add_argument("--thresholds", type=float, nargs="+", default=list(THRESHOLDS))
    parser.add_argument("--json", action="store_true", help="print the curves as JSON too")
    args = parser.parse_args(argv)

    from fsjax.data.spec import load_dataset_by_size
    from fsjax.errors import FsjaxError

    bad = [t for t in args.thresholds if not 0 < t < 1]
    if bad:
        print(f"free_threshold: --thresholds {bad[0]:g}: must lie strictly between 0 and 1",
              file=sys.stderr)
        return 2
    try:
        models = common.named_checkpoints(args.model)
    except ValueError as error:
        print(f"free_threshold: {error}", file=sys.stderr)
        return 2
    try:
        datasets = load_dataset_by_size(args.data, args.split)
        curves = {name: curve(path, datasets, args.thresholds) for name, path in models}
    except FsjaxError as error:
        print(f"free_threshold: {error}", file=sys.stderr)
        return 2
    print(table(curves))
    if args.json:
        print(json.dumps(curves, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
