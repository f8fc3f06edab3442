"""How often the teacher calls floor beyond a drop-off free: the ``teacher:`` spec's labels of
the synthetic scenes against their exact masks, where the floor past a ledge, down a stair or in
a hole is not free though it looks like floor::

    python experiments/teacher_dropoffs.py --data "synthetic:?seed=0&n=32" \\
        --model ../shared/assets/deeplabv3_mnv2_ade20k_int8.tflite

Prints, for each ``min_confidence`` (and each ``--decide`` rule and ``--tta`` mode of the
spec): the share of pixels the teacher labels (the rest it
ignores), its freespace IoU and false-free rate (obstacle pixels labelled free) on those, and
the false-free rate on drop-off pixels: those whose first hit is a lower tread or a pit's
bottom (a ledge's or stair's lower floor, a hole; :mod:`fsjax.data.synthetic`), and a pit's
inner walls.

``--checkpoint RUN`` (repeatable) scores trained models the same way, beside the teacher:
a model trained on teacher labels must not inherit the teacher's blindness to drop-offs. Any
other labelled spec (e.g. ``nyu:DIR?min_floor=0.05&unlabelled=ignore --split test``) scores
the teacher and the models on real frames, without the drop-off column (only the renderer
knows which pixels see past a drop-off).

The measurement and its reading: experiments/RESULTS.md, section ``teacher_dropoffs``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import SHARED  # noqa: E402

from fsjax.data.dataset import FREE, IGNORE  # noqa: E402
from fsjax.data.spec import load_dataset  # noqa: E402
from fsjax.data.teacher.views import TTA_MODES  # noqa: E402
from fsjax.evaluate import confusion_matrix, metrics_from_confusion  # noqa: E402

DEFAULT_MODEL = SHARED / "assets" / "deeplabv3_mnv2_ade20k_int8.tflite"


def dropoff_pixels(spec: str, split: str, count: int) -> np.ndarray:
    """``(N, H, W) bool``: the pixels of the spec's scenes that see past a drop-off."""
    from fsjax.data.synthetic import LOWER_FLOOR, PIT_BOTTOM, PIT_WALL, render_batch, split_seed
    from fsjax.data.spec import _parse_options

    options = _parse_options(spec, spec.partition("?")[2])
    seed = int(options.get("seed", 0))
    width, height = int(options.get("width", 480)), int(options.get("height", 360))
    surfaces = []
    for start in range(0, count, 8):  # the batches load_synthetic renders
        seeds = [split_seed(seed, split, i) for i in range(start, min(start + 8, count))]
        frames, _, _ = render_batch(seeds, width, height, boundary=False,
                                    fixed_camera=options.get("fixed_camera") == "1")
        surfaces.append(np.asarray(frames.surface))
    surface = np.concatenate(surfaces)
    return np.isin(surface, (LOWER_FLOOR, PIT_BOTTOM, PIT_WALL))


def scores(truth: np.ndarray, teacher: np.ndarray, dropoff: np.ndarray) -> dict:
    """The teacher's labels against the true ones (module docstring)."""
    kept = teacher != IGNORE
    matrix = confusion_matrix(np.where(kept, teacher, 0), np.where(kept, truth, IGNORE))
    metrics = metrics_from_confusion(matrix)
    on_drop = dropoff & kept
    return {"labelled": float(kept.mean()), "iou_free": metrics["iou_free"],
            "false_free": metrics["false_free"],
            "false_free_dropoff": float((teacher[on_drop] == FREE).mean()) if on_drop.any() else 0.0,
            "dropoff_pixels": int(dropoff.sum()), "dropoff_labelled": int(on_drop.sum())}


def dropoff_text(result: dict) -> str:
    """The drop-off part of a printed line ('' where the frames have no drop-off map)."""
    if not result["dropoff_pixels"]:
        return ""
    return (f"  false free on drop-offs {result['false_free_dropoff']:.3f} "
            f"({result['dropoff_labelled']} of {result['dropoff_pixels']} drop-off pixels labelled)")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default="synthetic:?seed=0&n=32",
                        help="a synthetic spec (with drop-off pixels), or any labelled spec")
    parser.add_argument("--split", default="test")
    parser.add_argument("--model", default=str(DEFAULT_MODEL))
    parser.add_argument("--free", default="floor,rug")
    parser.add_argument("--min-confidence", type=float, nargs="*", default=[0.0, 0.6, 0.9],
                        help="teacher labellings to score (none: models only)")
    parser.add_argument("--decide", nargs="+", default=["class"], choices=("class", "label"),
                        help="the teacher's decision rules to score (the spec's 'decide')")
    parser.add_argument("--tta", nargs="+", default=["none"], choices=TTA_MODES,
                        help="the teacher's test-time augmentations to score (the spec's 'tta'; "
                             "flip and squares need --decide label)")
    parser.add_argument("--checkpoint", action="append", default=[],
                        help="a trained run (or checkpoint) to score too; repeatable")
    args = parser.parse_args(argv)

    truth = load_dataset(args.data, args.split)
    if args.data.startswith("synthetic"):
        dropoff = dropoff_pixels(args.data, args.split, len(truth))
    else:
        dropoff = np.zeros(truth.labels.shape, bool)
    print(f"{args.data} [{args.split}]: {len(truth)} frames; drop-off pixels "
          f"{dropoff.mean():.2%}, in {int(dropoff.any(axis=(1, 2)).sum())} frames; "
          f"teacher {Path(args.model).name}, free={args.free}")
    labellings = [(d, t, a) for d in args.decide for t in args.min_confidence for a in args.tta
                  if a == "none" or d == "label"]
    for decide, threshold, tta in labellings:
        teacher = load_dataset(f"teacher:{args.data}?model={args.model}&free={args.free}"
                               f"&min_confidence={threshold:g}&decide={decide}&tta={tta}",
                               args.split)
        assert teacher.names == truth.names
        result = scores(truth.labels, teacher.labels, dropoff)
        print(f"decide={decide} tta={tta} min_confidence={threshold:g}: labelled "
              f"{result['labelled']:.3f}  IoU free {result['iou_free']:.3f}  false free "
              f"{result['false_free']:.3f}{dropoff_text(result)}")
    if args.checkpoint:
        from fsjax.api import load_predictor
    for checkpoint in args.checkpoint:
        predict = load_predictor(checkpoint)
        prediction = np.concatenate([np.asarray(predict(truth.frames[i:i + 8]))
                                     for i in range(0, len(truth), 8)])
        result = scores(truth.labels, prediction, dropoff)
        print(f"model {checkpoint}: IoU free {result['iou_free']:.3f}  false free "
              f"{result['false_free']:.3f}{dropoff_text(result)}")


if __name__ == "__main__":
    main()
