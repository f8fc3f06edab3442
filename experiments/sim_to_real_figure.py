"""A picture of where models go right and wrong on real frames: a few test frames of a labelled
spec (e.g. NYU Depth V2), each beside every model's freespace, coloured by its errors.

    python experiments/sim_to_real_figure.py --data "nyu:$HOME/data/nyu?min_floor=0.05&unlabelled=ignore" \\
        --model "synthetic only=runs/synthetic" --model "synthetic + 20 NYU frames=RUN" \\
        --out docs/sim_to_real_nyu.jpg

Colours: green = free and truly free, red = called free over an obstacle (false free: what a
robot would drive into), blue = truly free but called an obstacle (missed free); unlabelled
pixels are left uncoloured. Each tile names the model and its freespace IoU on that frame.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
import figures  # noqa: E402  (its label and grid: the README's other pictures)

CORRECT_FREE = (40, 200, 60)     # RGB
FALSE_FREE = (230, 30, 30)
MISSED_FREE = (40, 90, 230)
TINT = 0.5                       # share of the colour in a tinted pixel


def error_overlay(frame: np.ndarray, free: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """``frame (H, W, 3) uint8`` tinted by the errors of ``free (H, W) bool`` against
    ``labels (H, W)`` (0 obstacle, 1 free, 255 unlabelled: left as it is)."""
    out = frame.astype(np.float32)
    for where, colour in ((free & (labels == 1), CORRECT_FREE),
                          (free & (labels == 0), FALSE_FREE),
                          (~free & (labels == 1), MISSED_FREE)):
        out[where] = (1 - TINT) * out[where] + TINT * np.float32(colour)
    return out.round().astype(np.uint8)


def frame_iou(free: np.ndarray, labels: np.ndarray) -> float:
    """Freespace IoU of one frame over its labelled pixels (1.0 when neither has free)."""
    truth, valid = labels == 1, labels != 255
    union = ((free | truth) & valid).sum()
    return float((free & truth & valid).sum() / union) if union else 1.0


def spread(count: int, total: int) -> list[int]:
    """``count`` indices evenly spread over ``range(total)``."""
    return sorted({int(i) for i in np.linspace(0, total - 1, min(count, total))})


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="labelled dataset spec")
    parser.add_argument("--split", default="test")
    parser.add_argument("--model", action="append", required=True, metavar="NAME=CHECKPOINT",
                        help="a model to draw (repeat for several)")
    parser.add_argument("--frames", type=int, default=4, help="frames drawn, evenly spread")
    parser.add_argument("--tile-width", type=int, default=320)
    parser.add_argument("--out", type=Path, required=True, help="picture to write (.png, .jpg)")
    args = parser.parse_args(argv)

    import cv2

    from fsjax import load_predictor
    from fsjax.data.spec import load_dataset
    from fsjax.errors import FsjaxError

    try:
        models = common.named_checkpoints(args.model)
    except ValueError as error:
        print(f"sim_to_real_figure: {error}", file=sys.stderr)
        return 2
    try:
        data = load_dataset(args.data, args.split)
        predictors = [(name, load_predictor(path)) for name, path in models]
    except FsjaxError as error:
        print(f"sim_to_real_figure: {error}", file=sys.stderr)
        return 2
    picked = spread(args.frames, len(data.frames))
    frames, labels = data.frames[picked], data.labels[picked]
    predicted = [(name, np.asarray(predict(frames)) == 1) for name, predict in predictors]
    tiles = []
    for k, (frame, truth) in enumerate(zip(frames, labels)):
        tiles.append(figures.label(figures.outline(frame, truth), f"{data.names[picked[k]]}: truth"))
        for name, free in predicted:
            iou = frame_iou(free[k], truth)
            tiles.append(figures.label(error_overlay(frame, free[k], truth), f"{name}: IoU {iou:.2f}"))
    picture = figures.grid(tiles, 1 + len(predicted), args.tile_width)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), picture[..., ::-1])
    print(f"wrote {args.out} ({len(picked)} frames x {len(predicted)} models)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
