"""The recipe lever table: each recipe lever alone, scored on a sequence the model never saw.

For each lever and seed: ``fsjax train`` on the leave-out spec (``camvid:PATH?holdout=SEQ``: the
train frames of the other sequences) at one budget, without validation during training (so no
checkpoint is chosen by the held-out frames), then the final weights (the EMA where the lever
keeps one) scored on every frame of the held-out sequence: freespace IoU, mIoU and the
false-free rates. Runs resume: a finished run is only re-scored, an unfinished one continues
with ``--resume``. CamVid's test split is never read (the holdout spec has none).

    python experiments/recipe_levers.py --seeds 0 1            # README budget: 12 x 368, batch 8
    python experiments/recipe_levers.py --levers paper ema --seeds 0 1 2
    python experiments/recipe_levers.py --quick                # smoke run on tiny synthetic data
    # a small real indoor set: 50 NYUv2 train frames, scored on NYUv2's official test split
    python experiments/recipe_levers.py --levers paper robust --seeds 0 \
        --data "nyu:$HOME/data/nyu?min_floor=0.05&n=50" --val-data "nyu:$HOME/data/nyu?min_floor=0.05" \
        --epochs 6 --samples-per-epoch 200 --section recipe_levers_nyu
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import sys
from pathlib import Path
from typing import NamedTuple

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402


class Lever(NamedTuple):
    flags: list                   # extra `fsjax train` flags
    tta: str = "none"             # test-time augmentation when scoring
    source: str | None = None     # the lever whose run it re-scores (None: its own run)
    ema: bool = True              # score the weight EMA where the run kept one


LEVERS = {
    "paper": Lever(["--recipe", "paper"]),
    "tta_flip": Lever([], "flip", "paper"),
    "photometric": Lever(["--aug-contrast", "0.2", "--aug-gamma", "0.25", "--aug-hue", "5",
                          "--aug-saturation", "0.1", "--aug-noise", "6", "--aug-jpeg", "0.3"]),
    "multiscale": Lever(["--aug-scale-max", "1.5"]),
    "ema_0.99": Lever(["--ema", "0.99"]),
    "bn_init_data": Lever(["--bn-init", "data", "--warmup-steps", "20"]),
    "precise_bn": Lever(["--precise-bn", "16"]),
    "softmax_ce": Lever(["--loss", "softmax_ce"]),
    "ce_lovasz": Lever(["--loss", "ce_lovasz"]),
    # the robust recipe on the paper's network
    "robust": Lever(["--recipe", "robust", "--decoder", "paper", "--feature-upsample", "transposed"]),
    # the robust recipe on its own, cheaper decoder (a depthwise-separable decoder conv, fixed
    # bilinear upsampling of the pyramid's features): a quarter of the multiply-adds at 224
    "robust_light": Lever(["--recipe", "robust", "--decoder", "separable",
                           "--feature-upsample", "bilinear"]),
    "robust_tta": Lever([], "flip", "robust"),
    # robust's last-step weights and running BN statistics: what its EMA + precise BN add
    "robust_last": Lever([], "none", "robust", ema=False),
}
QUICK_LEVERS = ("paper", "tta_flip", "robust")
METRICS = ("iou_free", "miou", "false_free", "false_free_bottom")


def parse_args(argv):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--camvid", default=str(common.CAMVID), help="SegNet-layout CamVid folder")
    parser.add_argument("--holdout", default="0016E5", help="held-out sequence prefix(es)")
    parser.add_argument("--data", help="a dataset spec with ?holdout= instead of --camvid/--holdout")
    parser.add_argument("--val-data", help="score on this spec's val split instead of --data's "
                                           "(e.g. a real set whose train frames are not --data's)")
    parser.add_argument("--section", default="recipe_levers",
                        help="the RESULTS.md section the table is written into")
    parser.add_argument("--pretrained", default=str(common.PRETRAINED), help="ImageNet .tflite ('' = none)")
    parser.add_argument("--levers", nargs="+", choices=tuple(LEVERS), help="default: all")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--epochs", type=int, default=12)
    parser.add_argument("--samples-per-epoch", type=int, default=368)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--runs", default=str(common.HERE / "runs" / "recipe_levers"),
                        help="folder of the training runs (resumable)")
    parser.add_argument("--results", default=str(common.RESULTS), help="RESULTS.md to write into")
    parser.add_argument("--quick", action="store_true", help="tiny synthetic smoke run (a test runs it)")
    return parser.parse_args(argv)


def quick_dataset(root: Path) -> str:
    """A tiny folder dataset of synthetic scenes in two name groups, ``a_*`` and ``b_*``."""
    import cv2

    from fsjax.data.spec import load_dataset

    if not (root / "images").is_dir():
        scenes = load_dataset("synthetic:?seed=3&n=8&width=64&height=48", "train")
        (root / "images").mkdir(parents=True)
        (root / "masks").mkdir()
        for i, (frame, label) in enumerate(zip(scenes.frames, scenes.labels)):
            name = f"{'ab'[i % 2]}_{i}"
            cv2.imwrite(str(root / "images" / f"{name}.png"), frame[..., ::-1])
            cv2.imwrite(str(root / "masks" / f"{name}.png"), (label == 1).astype("uint8") * 255)
    return f"folder:{root}?holdout=b"


def train_run(spec: str, out: Path, lever_flags: list, seed: int, args) -> None:
    """``fsjax train`` into ``out`` unless it already finished there (resumed if begun)."""
    from fsjax import checkpoint
    from fsjax.cli import main
    from fsjax.config import TrainConfig

    total = TrainConfig(epochs=args.epochs, samples_per_epoch=args.samples_per_epoch,
                        batch_size=args.batch_size).total_steps
    done = checkpoint.latest_step(out / checkpoint.LAST)
    if done == total:
        return
    argv = ["train", "--data", spec, "--out", str(out), "--epochs", str(args.epochs),
            "--samples-per-epoch", str(args.samples_per_epoch), "--batch-size", str(args.batch_size),
            "--size", str(args.size), *getattr(args, "model_flags", []), "--seed", str(seed),
            "--eval-every", "0", *lever_flags]
    if args.pretrained:
        argv += ["--pretrained", args.pretrained]
    if done is not None:
        argv.append("--resume")
    if main(argv) != 0:
        raise SystemExit(f"recipe_levers: training {out} failed")


def score(out: Path, val, tta: str, ema: bool = True) -> dict:
    from fsjax import checkpoint, evaluate
    from fsjax.model import FreespaceNet

    config, variables, meta = checkpoint.load_for_inference(out, ema=ema)
    metrics = evaluate.evaluate(FreespaceNet(config), variables, val.frames, val.labels, tta=tta)
    return dict(metrics, weights=meta["weights"])


def summary_table(rows: list) -> str:
    """Mean ± sample std over seeds per lever, and the difference from the paper recipe."""
    by_lever: dict = {}
    for row in rows:
        by_lever.setdefault(row["lever"], []).append(row)
    paper = by_lever.get("paper")
    base = statistics.mean(r["iou_free"] for r in paper) if paper else None
    lines = ["| lever | seeds | freespace IoU on the unseen frames (%) | mIoU (%) | false free (%) | "
             "false free, bottom third (%) | Δ IoU vs paper (points) |",
             "|---|---|---|---|---|---|---|"]
    for lever, group in by_lever.items():
        cells = []
        for key in METRICS:
            values = [100 * r[key] for r in group]
            spread = f" ± {statistics.stdev(values):.1f}" if len(values) > 1 else ""  # one seed: no spread
            cells.append(f"{statistics.mean(values):.1f}{spread}")
        mean = statistics.mean(r["iou_free"] for r in group)
        delta = f"{100 * (mean - base):+.1f}" if base is not None else "–"
        lines.append(f"| {lever} | {len(group)} | {' | '.join(cells)} | {delta} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    args = parse_args(argv)
    from fsjax.data.spec import load_dataset
    from fsjax.errors import FsjaxError

    runs = Path(args.runs)
    levers = list(args.levers or (QUICK_LEVERS if args.quick else LEVERS))
    if args.quick:
        args.epochs, args.samples_per_epoch, args.batch_size, args.size = 1, 4, 2, 32
        args.seeds, args.pretrained = args.seeds[:1], ""
        args.model_flags = common.QUICK_MODEL_FLAGS
        spec = quick_dataset(runs / "quick_data")
    else:
        spec = args.data or f"camvid:{args.camvid}?holdout={args.holdout}"
    val_spec = args.val_data or spec
    try:
        val = load_dataset(val_spec, "val")
    except FsjaxError as error:
        print(f"recipe_levers: {error}", file=sys.stderr)
        return 2
    cache = runs / "scores.json"
    scores = json.loads(cache.read_text()) if cache.exists() else {}
    budget = f"{args.epochs}x{args.samples_per_epoch}b{args.batch_size}s{args.size}"
    # runs on another --data than the default get a folder of their own
    data_folder = re.sub(r"[^\w.=-]+", "_", spec)[-80:] if args.data else ""
    rows = []
    for lever in levers:
        flags, tta, source, ema = LEVERS[lever]
        for seed in args.seeds:
            run = runs / budget / data_folder / (source or lever) / f"seed{seed}"
            key = f"{spec}|{budget}|{lever}|{seed}" + (f"|{val_spec}" if args.val_data else "")
            if key not in scores:
                train_run(spec, run, LEVERS[source].flags if source else flags, seed, args)
                scores[key] = score(run, val, tta, ema)
                runs.mkdir(parents=True, exist_ok=True)
                cache.write_text(json.dumps(scores, indent=2))  # after each run: resumable
            rows.append(dict(scores[key], lever=lever, seed=seed))
    table = summary_table(rows)
    print(table)
    scored_on = (f"`{val_spec}` (its val split, {len(val)} frames)" if args.val_data
                 else f"every frame of the held-out group ({len(val)} frames)")
    body = "\n".join([
        f"## Recipe levers on frames the model never saw: `{args.section}`", "",
        f"Each lever alone, trained on `{spec}` (its train split) at "
        f"{args.epochs} epochs x {args.samples_per_epoch} frames, batch {args.batch_size}, "
        f"size {args.size}, {'no' if not args.pretrained else 'ImageNet'} backbone; scored on "
        f"{scored_on}, final weights (EMA where kept), "
        f"no validation during training. Mean ± sample standard deviation over seeds "
        f"{', '.join(map(str, args.seeds))}.", "", table, "",
        common.provenance("recipe_levers.py", argv)])
    common.write_section(Path(args.results), args.section, body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
