"""Ablation of the atrous pyramid and the auxiliary edge input (the paper's Section IV claim).

Four variants -- full, no aux, no pyramid, neither -- are each trained with the same budget and
recipe (fsjax.train.fit: Adam, the paper's BCE loss, poly decay, augmentation, ImageNet backbone
from the TFLite file) once per seed, then scored on the CamVid val split (mIoU, freespace IoU)
and, zero-shot, on synthetic indoor scenes with drop-offs (fsjax.data.synthetic, test split).
Parameters, FLOPs of a 224 x 224 frame (fsjax.model.count_flops, as the paper counts them)
and batch-1 latency at the training size (fsjax.bench) are listed per variant.

    python experiments/ablation.py --quick                       # CI smoke run
    python experiments/ablation.py --results                     # full run into RESULTS.md
    python experiments/ablation.py --results --epochs 8 --seeds 0,1,2

Full-mode defaults: size 224, 4 epochs x 368 samples, batch 8 (184 steps per run), seeds 0 and
1: about 60 minutes on 2 quiet CPU cores. Prints the tables; ``--results [PATH]`` also writes
them between the ``ablation`` markers of RESULTS.md (default experiments/RESULTS.md).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))  # the experiments package, also when loaded by path
from experiments import common  # noqa: E402
from fsjax.argtypes import non_negative_int  # noqa: E402

NAME = "ablation"
VARIANTS = (("full", True, True), ("no aux", False, True), ("no pyramid", True, False),
            ("neither", False, False))  # (name, aux, pyramid)
# The smoke run trains the small network (width 0.25, one block per stage; its backbone is
# random, the ImageNet file holding the full-width one): every code path at a fraction of the
# compile time.
QUICK = dict(size=32, epochs=1, samples_per_epoch=2, batch_size=2, seeds=(0,), train_frames=4,
             val_frames=2, synthetic_n=2, repeats=2, width=0.25, blocks_per_stage=1)
FULL = dict(size=224, epochs=4, samples_per_epoch=368, batch_size=8, seeds=(0, 1),
            train_frames=0, val_frames=0, synthetic_n=32, repeats=10, width=1.0, blocks_per_stage=0)
METRICS = (("camvid", "miou"), ("camvid", "iou_free"), ("synthetic", "miou"),
           ("synthetic", "iou_free"))


def subset(dataset, n: int):
    """The first ``n`` frames of a Dataset (all when n is 0)."""
    from fsjax.data.dataset import Dataset

    if not n or n >= len(dataset):
        return dataset
    return Dataset(dataset.frames[:n], dataset.labels[:n], dataset.names[:n],
                   dataset.source + f" (first {n})")


def load_data(camvid: Path, synthetic_spec: str, train_frames: int, val_frames: int):
    """(CamVid train, CamVid val, synthetic test) Datasets; FsjaxError when CamVid is missing."""
    from fsjax.data.spec import load_dataset
    from fsjax.errors import FsjaxError

    if not Path(camvid).is_dir():
        raise FsjaxError(f"{camvid}: CamVid not found (SegNet layout: train/, trainannot/, val/, "
                         f"valannot/); pass --camvid DIR")
    train = subset(load_dataset(f"camvid:{camvid}", "train"), train_frames)
    val = subset(load_dataset(f"camvid:{camvid}", "val"), val_frames)
    return train, val, load_dataset(synthetic_spec, "test")


def train_variant(model_config, train_config, train_set, pretrained, description=""):
    """Train one variant with fsjax.train.fit (checkpoints into a temporary folder) and return
    its ``{'params', 'batch_stats'}``."""
    import jax

    from fsjax import model, train
    from fsjax.data.batches import prepare, random_batches
    from fsjax import pretrained as pretrained_lib

    images, labels = prepare(train_set, model_config.size, model_config.keep)
    initial = model.init_variables(model_config, jax.random.PRNGKey(train_config.seed))
    if pretrained:
        initial = pretrained_lib.load_into(initial, pretrained)
    bar = common.progress(train_config.total_steps, description)

    def on_step(step, values):
        bar.update(1)
        bar.set_postfix(loss=f"{values['loss']:.3f}")

    def batches(start):
        return random_batches(images, labels, train_config.batch_size, train_config.seed, start)

    try:
        with tempfile.TemporaryDirectory(prefix="fsjax-ablation-") as out:
            result = train.fit(model_config, train_config, images, labels, Path(out),
                               batches=batches, initial_variables=initial, on_step=on_step)
    finally:
        bar.close()
    return {"params": result.state.params, "batch_stats": result.state.batch_stats}


def score(model_config, variables, datasets: dict) -> dict:
    """``{name: evaluate() metrics}`` for each dataset (one jitted confusion function)."""
    from fsjax import evaluate
    from fsjax.model import FreespaceNet

    model = FreespaceNet(model_config)
    confusion = evaluate.make_confusion_fn(model)
    return {name: evaluate.evaluate(model, variables, data.frames, data.labels, batch_size=8,
                                    confusion_fn=confusion)
            for name, data in datasets.items()}


def cost(model_config, variables, repeats: int) -> dict:
    """Parameters, FLOPs of one 224 x 224 frame, and batch-1 latency at the config's size
    (median, fsjax.bench)."""
    import dataclasses

    from fsjax import bench, model

    timing = bench.bench_inference(model_config, variables, 1, repeats)
    return {"params": model.count_params(variables["params"]),
            "flops": model.count_flops(dataclasses.replace(model_config, size=224)),
            "latency_ms": timing["median_ms"]}


def run(settings: dict, datasets: tuple, pretrained, variants=VARIANTS, log=None) -> tuple[list, dict]:
    """Train and score every variant x seed. Returns (per-seed rows, {variant: cost})."""
    from fsjax.config import ModelConfig, TrainConfig

    train_set, val_set, synthetic = datasets
    rows, costs = [], {}
    for name, aux, pyramid in variants:
        model_config = ModelConfig(size=settings["size"], width=settings["width"],
                                   blocks_per_stage=settings["blocks_per_stage"], aux=aux, pyramid=pyramid)
        for seed in settings["seeds"]:
            # one checkpoint, at the end (the run is thrown away afterwards); no val during it
            train_config = TrainConfig(
                epochs=settings["epochs"], samples_per_epoch=settings["samples_per_epoch"],
                batch_size=settings["batch_size"], seed=seed, eval_every=0, keep=1,
                checkpoint_every=total_steps(settings))
            started = time.perf_counter()
            variables = train_variant(model_config, train_config, train_set, pretrained,
                                      f"{name} seed {seed}")
            train_s = time.perf_counter() - started
            scores = score(model_config, variables, {"camvid": val_set, "synthetic": synthetic})
            row = {"variant": name, "aux": aux, "pyramid": pyramid, "seed": seed,
                   "steps": train_config.total_steps, "train_s": train_s}
            row.update({f"{data}_{key}": scores[data][key] for data, key in METRICS})
            rows.append(row)
            if log:
                log(row)
            if name not in costs:
                costs[name] = cost(model_config, variables, settings["repeats"])
    return rows, costs


def total_steps(settings: dict) -> int:
    """Optimizer steps of one run (as TrainConfig counts them)."""
    return settings["epochs"] * max(1, settings["samples_per_epoch"] // settings["batch_size"])


def _mean_spread(values: list[float]) -> str:
    mean = 100 * statistics.fmean(values)
    if len(values) < 2:
        return f"{mean:.1f}"
    return f"{mean:.1f} ± {100 * statistics.stdev(values):.1f}"


def summary_table(rows: list[dict], costs: dict) -> str:
    """Mean ± sample standard deviation over seeds per variant, with its cost."""
    lines = ["| variant | aux | pyramid | seeds | CamVid val mIoU % | CamVid free IoU % | "
             "synthetic mIoU % (zero-shot) | synthetic free IoU % | params (M) | GFLOPs (224) | "
             "latency ms (batch 1) |",
             "|---|:-:|:-:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, aux, pyramid in VARIANTS:
        mine = [r for r in rows if r["variant"] == name]
        if not mine:
            continue
        c = costs[name]
        cells = [_mean_spread([r[f"{d}_{k}"] for r in mine]) for d, k in METRICS]
        lines.append(f"| {name} | {'yes' if aux else 'no'} | {'yes' if pyramid else 'no'} | "
                     f"{len(mine)} | {' | '.join(cells)} | {c['params'] / 1e6:.2f} | "
                     f"{c['flops'] / 1e9:.2f} | {c['latency_ms']:.1f} |")
    return "\n".join(lines)


def seed_table(rows: list[dict]) -> str:
    lines = ["| variant | seed | steps | CamVid val mIoU % | CamVid free IoU % | synthetic mIoU % | "
             "synthetic free IoU % | training s |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        cells = " | ".join(f"{100 * r[f'{d}_{k}']:.1f}" for d, k in METRICS)
        lines.append(f"| {r['variant']} | {r['seed']} | {r['steps']} | {cells} | {r['train_s']:.0f} |")
    return "\n".join(lines)


def section(rows, costs, settings, datasets, pretrained, argv, seconds) -> str:
    train_set, val_set, synthetic = datasets
    full = next((c for n, c in costs.items() if n == "full"), None)
    paper_size = (f"{full['params'] / 1e6:.2f} M parameters, {full['flops'] / 1e9:.2f} GFLOPs at "
                  f"224" if full else "not run")
    steps = total_steps(settings)
    network = ("" if settings["width"] == 1.0 and not settings["blocks_per_stage"] else
               f"the small network (width {settings['width']}, {settings['blocks_per_stage']} "
               f"block(s) per stage), ")
    return "\n".join([
        "## Ablation: atrous pyramid and auxiliary edge input",
        "",
        common.provenance("ablation.py", argv) + f" Total {seconds / 60:.1f} min.",
        "",
        f"Budget, the same for every variant and seed: size {settings['size']}, {network}"
        f"{settings['epochs']} epochs x {settings['samples_per_epoch']} samples, batch "
        f"{settings['batch_size']} ({steps} steps), Adam 6e-4 with poly decay, BCE loss, "
        f"augmentation on; backbone from `{Path(pretrained).name if pretrained else 'none (random)'}`; "
        f"seeds {', '.join(str(s) for s in settings['seeds'])} (seed drives initialisation of "
        f"the non-backbone layers, batch order and augmentation). Training: "
        f"{len(train_set)} CamVid train frames (free = Road). Scores at the label's resolution: "
        f"{len(val_set)} CamVid val frames; {len(synthetic)} synthetic test scenes "
        f"(`{synthetic.source}`), zero-shot (the models never saw an indoor scene). "
        f"Latency: batch 1 at size {settings['size']}, float32, median of {settings['repeats']} "
        f"runs after a compile call, on the trained seed-{settings['seeds'][0]} variables.",
        "",
        "Mean ± sample standard deviation over seeds:",
        "",
        summary_table(rows, costs),
        "",
        "Per seed:",
        "",
        seed_table(rows),
        "",
        "Paper (Singhani 2019): full model 94.9 % mIoU on its own indoor data (not public); "
        "removing the pyramid or the auxiliary input lowers accuracy (no per-variant numbers "
        f"given); about 8.26 M parameters and 8.8 GFLOPs at 224. Here: full model {paper_size}.",
    ])


def parse_args(argv):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="CI smoke run: the small network (width 0.25, one block per stage, "
                             "random backbone) at size 32, 1 step, 4 train / 2 val frames, seed 0")
    parser.add_argument("--camvid", type=Path, default=common.CAMVID,
                        help="CamVid folder, SegNet layout (default ../shared/data/camvid)")
    parser.add_argument("--pretrained",
                        help="MobileNetV2 .tflite for the backbone (default: ../shared/assets/"
                             "mobilenet_v2_1.0_224_quant.tflite when present)")
    parser.add_argument("--no-pretrained", action="store_true", help="random backbone")
    parser.add_argument("--synthetic", help="synthetic test scenes spec (default "
                        "synthetic:?seed=0&n=N&width=480&height=360, N=32; quick 2)")
    parser.add_argument("--size", type=int, help="input size (full: 224)")
    parser.add_argument("--epochs", type=int, help="epochs per run (full: 4)")
    parser.add_argument("--samples-per-epoch", type=int, help="samples per epoch (full: 368)")
    parser.add_argument("--batch-size", type=int, help="batch (full: 8)")
    parser.add_argument("--seeds", nargs="+", type=non_negative_int, help="seeds (full: 0 1)")
    parser.add_argument("--variants", nargs="+", choices=[v[0] for v in VARIANTS],
                        metavar="VARIANT", help="a subset of: "
                        + " ".join(v[0] for v in VARIANTS) + " (default all)")
    parser.add_argument("--train-frames", type=int, help="use the first N train frames (0: all)")
    parser.add_argument("--val-frames", type=int, help="use the first N val frames (0: all)")
    parser.add_argument("--repeats", type=int, help="latency runs (full: 10)")
    parser.add_argument("--results", nargs="?", const=common.RESULTS, type=Path,
                        help="write the section into this RESULTS.md (default experiments/RESULTS.md)")
    parser.add_argument("--json", type=Path, help="also write rows and costs as JSON here")
    args = parser.parse_args(argv)
    mode = QUICK if args.quick else FULL
    settings = {key: value if getattr(args, key, None) is None else getattr(args, key)
                for key, value in mode.items()}
    settings["seeds"] = tuple(settings["seeds"])
    variants = tuple(v for v in VARIANTS if args.variants is None or v[0] in args.variants)
    synthetic = args.synthetic or (f"synthetic:?seed=0&n={settings['synthetic_n']}"
                                   f"&width=480&height=360")
    if args.quick and args.pretrained:
        parser.error("--pretrained: --quick trains the small network, which has no pretrained backbone")
    default = str(common.PRETRAINED) if common.PRETRAINED.is_file() else None
    pretrained = None if args.no_pretrained or args.quick else args.pretrained or default
    return args, settings, variants, synthetic, pretrained


def main(argv=None) -> int:
    from fsjax.errors import FsjaxError

    args, settings, variants, synthetic, pretrained = parse_args(argv)
    started = time.perf_counter()
    try:
        if pretrained and not Path(pretrained).is_file():
            raise FsjaxError(f"{pretrained}: --pretrained file not found")
        datasets = load_data(args.camvid, synthetic, settings["train_frames"], settings["val_frames"])
        rows, costs = run(settings, datasets, pretrained, variants,
                          log=lambda r: print(json.dumps(r), file=sys.stderr))
    except FsjaxError as error:
        print(f"ablation: {error}", file=sys.stderr)
        return 2
    seconds = time.perf_counter() - started
    print(summary_table(rows, costs))
    print()
    print(seed_table(rows))
    if args.json:
        args.json.write_text(json.dumps({"settings": settings, "rows": rows, "costs": costs},
                                        indent=1, default=str))
    if args.results:
        common.write_section(args.results, NAME, section(rows, costs, settings, datasets,
                                                         pretrained, argv, seconds))
        print(f"wrote {args.results}", file=sys.stderr)
    return 0 if all(math.isfinite(r["camvid_miou"]) for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
