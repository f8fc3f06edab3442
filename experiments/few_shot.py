"""Few-shot on real frames: a synthetic-trained start vs ImageNet alone, N real frames each.

For each N and each start: ``fsjax train`` on N frames of a real set's train split (``n=N``:
spread over its scenes) at one budget, without validation during training, from either the
ImageNet backbone (``--pretrained``) or a checkpoint trained on synthetic scenes (``--init``);
then the final weights (the EMA where the recipe keeps one) scored on the real set's test split.
The synthetic checkpoint itself (N = 0) is scored too. Runs resume: a finished run is only
re-scored from the cache, an unfinished one continues with ``--resume``.

    python experiments/few_shot.py --init /work/runs/syn/after --nyu $HOME/data/nyu \
        --test-data "nyu:$HOME/data/nyu?min_floor=0.05&unlabelled=ignore"
    python experiments/few_shot.py --init runs/synthetic --nyu $HOME/data/nyu --frames 5 20 100 \
        --epochs 4 --samples-per-epoch 200
    python experiments/few_shot.py --quick            # smoke run on tiny synthetic data
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
import recipe_levers  # noqa: E402

METRICS = ("iou_free", "miou", "false_free", "false_free_bottom")


def parse_args(argv):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--init", help="checkpoint trained on synthetic scenes (required unless --quick)")
    parser.add_argument("--nyu", default=str(Path.home() / "data" / "nyu"), help="NYU Depth V2 folder")
    parser.add_argument("--data", help="real set's spec without n= (default: nyu:NYU?min_floor=0.05)")
    parser.add_argument("--test-data", help="spec scored on its test split (default: --data; e.g. "
                        "nyu:NYU?min_floor=0.05&unlabelled=ignore, which only a test split takes)")
    parser.add_argument("--frames", type=int, nargs="+", default=[5, 20, 100], help="N real train frames")
    parser.add_argument("--pretrained", default=str(common.PRETRAINED), help="ImageNet .tflite")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--epochs", type=int, default=4)
    parser.add_argument("--samples-per-epoch", type=int, default=200)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--runs", default=str(common.HERE / "runs" / "few_shot"),
                        help="folder of the training runs (resumable)")
    parser.add_argument("--results", default=str(common.RESULTS), help="RESULTS.md to write into")
    parser.add_argument("--section", default="few_shot", help="the RESULTS.md section written")
    parser.add_argument("--quick", action="store_true", help="tiny synthetic smoke run (a test runs it)")
    return parser.parse_args(argv)


def quick_setup(args) -> tuple[str, str, str]:
    """Tiny stand-ins: synthetic scenes as the "real" set and a 1-step synthetic checkpoint."""
    from fsjax import checkpoint
    from fsjax.cli import main

    runs = Path(args.runs)
    args.frames, args.epochs, args.samples_per_epoch, args.batch_size, args.size = [2], 1, 4, 2, 32
    args.pretrained, args.model_flags = "", common.QUICK_MODEL_FLAGS
    spec = "synthetic:?seed=5&width=64&height=48"  # n= is added per run
    init = runs / "quick_init"
    if checkpoint.latest_step(init / checkpoint.LAST) is None:
        argv = ["train", "--data", "synthetic:?seed=6&n=4&width=64&height=48", "--out", str(init),
                "--epochs", "1", "--samples-per-epoch", "2", "--batch-size", "2", "--size", "32",
                *common.QUICK_MODEL_FLAGS, "--eval-every", "0"]
        if main(argv) != 0:
            raise SystemExit("few_shot: the quick synthetic checkpoint failed to train")
    return spec, with_n(spec, 4), str(init)


def with_n(spec: str, n: int) -> str:
    return f"{spec}{'&' if '?' in spec else '?'}n={n}"


def table(rows: list) -> str:
    lines = ["| start | real train frames | freespace IoU (%) | mIoU (%) | false free (%) | "
             "false free, bottom third (%) |", "|---|---:|---:|---:|---:|---:|"]
    for row in rows:
        cells = " | ".join(f"{100 * row[key]:.1f}" for key in METRICS)
        lines.append(f"| {row['start']} | {row['frames']} | {cells} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    args = parse_args(argv)
    from fsjax.data.spec import load_dataset
    from fsjax.errors import FsjaxError

    if args.quick:
        spec, test_spec, init = quick_setup(args)
        test_spec, test_split = args.test_data or test_spec, "test"
    else:
        if not args.init:
            print("few_shot: --init CHECKPOINT (a model trained on synthetic scenes) is required",
                  file=sys.stderr)
            return 2
        spec = args.data or f"nyu:{args.nyu}?min_floor=0.05"
        test_spec, test_split, init = args.test_data or spec, "test", args.init
    try:
        test = load_dataset(test_spec, test_split)
    except FsjaxError as error:
        print(f"few_shot: {error}", file=sys.stderr)
        return 2
    runs = Path(args.runs)
    cache = runs / "scores.json"
    scores = json.loads(cache.read_text()) if cache.exists() else {}
    budget = f"{args.epochs}x{args.samples_per_epoch}b{args.batch_size}s{args.size}"

    def scored(key: str, run: Path) -> dict:
        if key not in scores:
            scores[key] = recipe_levers.score(run, test, "none")
            runs.mkdir(parents=True, exist_ok=True)
            cache.write_text(json.dumps(scores, indent=2))  # after each run: resumable
        return scores[key]

    rows = [dict(scored(f"{init}|0|{test_spec}", Path(init)), start="synthetic only", frames=0)]
    starts = {"ImageNet" if args.pretrained else "random init": [], "synthetic": ["--init", init]}
    for n in args.frames:
        for start, flags in starts.items():
            run = runs / budget / f"seed{args.seed}" / start.lower().replace(" ", "_") / f"n{n}"
            # the scored set is in the key: the same run scored another way is another entry
            key = (f"{spec}|{n}|{budget}|{args.seed}|{start}|{init if flags else args.pretrained}"
                   f"|{test_spec}")
            if key not in scores:  # train_run returns at once for a finished run
                run_args = copy.copy(args)
                if flags:
                    run_args.pretrained = ""  # --init brings the backbone with it
                recipe_levers.train_run(with_n(spec, n), run, flags, args.seed, run_args)
            rows.append(dict(scored(key, run), start=f"{start} + real", frames=n))
    text = table(rows)
    print(text)
    body = "\n".join([
        # the scored set in the heading: one section per protocol (--section), told apart
        f"## Few-shot on real frames: synthetic start vs ImageNet start, scored on "
        f"`{test_spec}`", "",
        f"Each row but the first trains on N frames of `{spec}` (its train split, spread over its "
        f"scenes) at {args.epochs} epochs x {args.samples_per_epoch} frames, batch "
        f"{args.batch_size}, size {args.size}, seed {args.seed}, the default (robust) recipe, no "
        f"validation during training, starting from the ImageNet backbone or from `{init}` (trained "
        f"on synthetic scenes only); scored on the {test_split} split of `{test_spec}` ({len(test)} "
        "frames, native resolution), final weights. The first row is the synthetic checkpoint "
        "itself.", "",
        text, "", common.provenance("few_shot.py", argv)])
    common.write_section(Path(args.results), args.section, body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
