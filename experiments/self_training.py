"""Self-training on unlabelled real frames: a synthetic-trained model labels a robot's own frames
where it is confident (free above --free-above, obstacle below --obstacle-below, the rest
ignored), and is fine-tuned on those pseudo-labels mixed with the synthetic scenes (exact labels,
and the only drop-off labels there are). No human label is used; a classic of unsupervised
domain adaptation (self-training with confidence thresholds: Zou et al., "Unsupervised Domain
Adaptation for Semantic Segmentation via Class-Balanced Self-Training", ECCV 2018)::

    python experiments/self_training.py --init runs/synthetic --unlabelled "nyu:$HOME/data/nyu" \\
        --score "nyu:$HOME/data/nyu?min_floor=0.05&unlabelled=ignore" --out runs/self_training

Only the frames of --unlabelled's train split are read (NYU: its 795 official train frames,
none of the test split's scenes); --score's test split scores the start and the result.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import free_threshold  # noqa: E402  (free_margin: the logit margin at frame resolution)

from fsjax.data.dataset import FREE, IGNORE, OBSTACLE, Dataset  # noqa: E402

SCHEME = "self_training"   # the dataset scheme the mixed set is registered under


def pseudo_labels(checkpoint: str, frames: np.ndarray, free_above: float, obstacle_below: float,
                  batch_size: int = 8) -> np.ndarray:
    """``(N, H, W) uint8`` labels of ``frames`` from ``checkpoint``'s confidence: FREE where
    p(free) > free_above, OBSTACLE where p(free) < obstacle_below, IGNORE between (and above
    the crop, which the network never sees)."""
    import jax
    import jax.numpy as jnp

    from fsjax import checkpoint as checkpoint_lib
    from fsjax.model import FreespaceNet

    config, variables, _ = checkpoint_lib.load_for_inference(checkpoint)
    model = FreespaceNet(config)
    high, low = (float(np.log(p / (1 - p))) for p in (free_above, obstacle_below))

    @jax.jit  # the weights as an argument: as constants they would be compiled into the program
    def label(variables, batch):
        margin = free_threshold.free_margin(model, variables, batch)
        return jnp.where(margin > high, FREE,
                         jnp.where((margin < low) & jnp.isfinite(margin), OBSTACLE, IGNORE)
                         ).astype(jnp.uint8)

    out = []
    for start in range(0, len(frames), batch_size):
        batch = frames[start:start + batch_size]
        missing = batch_size - len(batch)  # one compiled shape
        padded = np.concatenate([batch, np.zeros((missing,) + batch.shape[1:], batch.dtype)])
        out.append(np.asarray(label(variables, padded))[:len(batch)])
    return np.concatenate(out)


def resized(frames: np.ndarray, labels: np.ndarray, height: int, width: int):
    """Frames (area) and labels (nearest) at ``height x width``, to join another set."""
    if frames.shape[1:3] == (height, width):
        return frames, labels
    size = (width, height)
    return (np.stack([cv2.resize(f, size, interpolation=cv2.INTER_AREA) for f in frames]),
            np.stack([cv2.resize(m, size, interpolation=cv2.INTER_NEAREST) for m in labels]))


def agreement(pseudo: np.ndarray, truth: np.ndarray) -> dict:
    """How right the pseudo-labels are where they say something (a diagnostic only: the
    unlabelled set's own labels are never trained on)."""
    said = pseudo != IGNORE
    known = said & (truth != IGNORE)
    def precision(kind):  # share of the pixels labelled ``kind`` whose truth is ``kind``
        called = known & (pseudo == kind)
        return float((truth[called] == kind).mean()) if called.any() else 1.0

    return {"labelled_share": float(said.mean()), "free_share": float((pseudo == FREE).mean()),
            "free_precision": precision(FREE), "obstacle_precision": precision(OBSTACLE)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--init", required=True, help="synthetic-trained checkpoint")
    parser.add_argument("--unlabelled", required=True,
                        help="spec of the real frames (train split; their labels unused)")
    parser.add_argument("--synthetic", default="synthetic:?seed=0&n=368&width=480&height=360",
                        help="labelled synthetic scenes mixed in (train split)")
    parser.add_argument("--score", help="spec scored on its test split, before and after")
    parser.add_argument("--out", type=Path, required=True, help="the fine-tuning run's folder")
    parser.add_argument("--free-above", type=float, default=0.9)
    parser.add_argument("--obstacle-below", type=float, default=0.1)
    parser.add_argument("--epochs", type=int, default=4)
    parser.add_argument("--samples-per-epoch", type=int, default=200)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    from fsjax import checkpoint
    from fsjax.cli import main as fsjax_main
    from fsjax.data import spec as spec_lib
    from fsjax.errors import FsjaxError
    from fsjax.evaluate import evaluate_checkpoint

    if not 0 < args.obstacle_below <= args.free_above < 1:
        print("self_training: need 0 < --obstacle-below <= --free-above < 1", file=sys.stderr)
        return 2
    try:
        real = spec_lib.load_dataset(args.unlabelled, "train")
        synthetic = spec_lib.load_dataset(args.synthetic, "train")
        pseudo = pseudo_labels(args.init, real.frames, args.free_above, args.obstacle_below,
                               args.batch_size)
    except FsjaxError as error:
        print(f"self_training: {error}", file=sys.stderr)
        return 2
    print("pseudo-labels:", json.dumps(agreement(pseudo, real.labels)), file=sys.stderr)
    frames, labels = resized(real.frames, pseudo, *synthetic.frames.shape[1:3])
    mixed = Dataset(np.concatenate([synthetic.frames, frames]),
                    np.concatenate([synthetic.labels, labels]), synthetic.names + real.names,
                    f"{args.synthetic} + pseudo-labelled {args.unlabelled} (train)")
    # `fsjax train` itself, on the mixed set registered as a dataset scheme
    spec_lib.SCHEMES[SCHEME] = spec_lib.Scheme(lambda location, options, split: mixed, f"{SCHEME}:")
    argv = ["train", "--data", f"{SCHEME}:", "--init", str(args.init), "--out", str(args.out),
            "--epochs", str(args.epochs), "--samples-per-epoch", str(args.samples_per_epoch),
            "--batch-size", str(args.batch_size), "--seed", str(args.seed), "--eval-every", "0"]
    code = fsjax_main(argv + (["--resume"] if (args.out / checkpoint.LAST).is_dir() else []))
    if code != 0 or not args.score:
        return code
    try:
        scores = {name: evaluate_checkpoint(run, args.score, "test")
                  for name, run in (("start", args.init), ("self-trained", args.out))}
    except FsjaxError as error:
        print(f"self_training: --score: {error}", file=sys.stderr)
        return 2
    print(json.dumps(scores, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
