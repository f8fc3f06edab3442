"""The decoder options' cost and accuracy side by side: the Pareto table of ModelConfig's
``decoder`` x ``feature_upsample``.

For each option: parameters, multiply-adds per frame, and the JAX float32 network time at
``--size`` (batch 1, each network jitted once, timed in interleaved rounds so a busy moment
hits every option alike; median). Accuracy comes from ``recipe_levers.py``'s score cache
(``--scores``): the freespace IoU on the held-out CamVid sequence of each option's lever,
over the seeds it holds; an option without scores there shows "-".

    python experiments/recipe_levers.py --levers robust robust_light --seeds 0 1
    python experiments/decoder_options.py --scores experiments/runs/recipe_levers/scores.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

# option name -> (ModelConfig fields, its lever in recipe_levers.py)
OPTIONS = {
    "paper": ({}, "robust"),
    "separable decoder": ({"decoder": "separable"}, None),
    "bilinear upsampling": ({"feature_upsample": "bilinear"}, None),
    "light (both)": ({"decoder": "separable", "feature_upsample": "bilinear"}, "robust_light"),
}


def parse_args(argv):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--repeats", type=int, default=30, help="timed rounds (default 30)")
    parser.add_argument("--scores", default=str(common.HERE / "runs" / "recipe_levers" / "scores.json"),
                        help="recipe_levers.py's score cache")
    parser.add_argument("--results", default=str(common.RESULTS), help="RESULTS.md to write into")
    parser.add_argument("--section", default="decoder_options")
    parser.add_argument("--quick", action="store_true", help="tiny smoke run (a test runs it)")
    return parser.parse_args(argv)


def network_times(configs: dict, repeats: int) -> dict:
    """Median seconds per option of its jitted network on one random frame."""
    import jax

    from fsjax import bench, model

    runs = {}
    for name, config in configs.items():
        fn = jax.jit(model.inference_fn(config, model.init_variables(config, jax.random.PRNGKey(0))))
        inputs = [x for x in bench.random_inputs(config, 1) if x is not None]
        jax.block_until_ready(fn(*inputs))  # compile
        runs[name] = (fn, inputs)
    seconds = {name: [] for name in configs}
    for _ in range(repeats):
        for name, (fn, inputs) in runs.items():
            tic = time.perf_counter()
            jax.block_until_ready(fn(*inputs))
            seconds[name].append(time.perf_counter() - tic)
    return {name: statistics.median(values) for name, values in seconds.items()}


def lever_scores(path: Path, lever: str | None) -> list[float]:
    """Freespace IoU of each seed of ``lever`` in the score cache (keys ``spec|budget|lever|seed``)."""
    if lever is None or not path.exists():
        return []
    scores = json.loads(path.read_text())
    return [entry["iou_free"] for key, entry in scores.items() if key.split("|")[2:3] == [lever]]


def table(rows: list[dict]) -> str:
    paper = rows[0]
    lines = ["| option | decoder | feature upsample | parameters | multiply-adds | JAX float32 ms | "
             "speed vs paper | freespace IoU, unseen sequence (%) |",
             "|---|---|---|---:|---:|---:|---:|---|"]
    for r in rows:
        ious = [100 * x for x in r["iou"]]
        iou = "-" if not ious else (f"{statistics.mean(ious):.1f}"
                                    + (f" ± {statistics.stdev(ious):.1f}" if len(ious) > 1 else "")
                                    + f" ({len(ious)} seed{'s' * (len(ious) > 1)})")
        lines.append(f"| {r['option']} | {r['decoder']} | {r['feature_upsample']} | "
                     f"{r['parameters'] / 1e6:.2f} M | {r['macs'] / 1e6:,.1f} M | {r['ms']:.1f} | "
                     f"{paper['ms'] / r['ms']:.2f}x | {iou} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    args = parse_args(argv)
    from fsjax import model
    from fsjax.config import ModelConfig
    from fsjax.errors import FsjaxError

    base = ({"width": 0.25, "blocks_per_stage": 1} if args.quick else {})
    size, repeats = (32, 2) if args.quick else (args.size, args.repeats)
    try:
        configs = {name: ModelConfig(size=size, **base, **fields)
                   for name, (fields, _) in OPTIONS.items()}
    except FsjaxError as error:
        print(f"decoder_options: {error}", file=sys.stderr)
        return 2
    seconds = network_times(configs, repeats)
    rows = []
    for name, config in configs.items():
        rows.append({"option": name, "decoder": config.decoder,
                     "feature_upsample": config.feature_upsample,
                     "parameters": model.count_params(model.abstract_variables(config)["params"]),
                     "macs": model.count_flops(config) // 2, "ms": 1e3 * seconds[name],
                     "iou": lever_scores(Path(args.scores), OPTIONS[name][1])})
    text = table(rows)
    print(text)
    body = "\n".join([
        f"## The decoder options: `{args.section}`", "",
        f"ModelConfig's `decoder` x `feature_upsample` at {size}x{size}"
        + (" (width 0.25, one block per stage: the smoke run)" if args.quick else "")
        + f": cost from shapes, the network's JAX float32 time (batch 1, random weights, median of "
        f"{repeats} interleaved rounds), and the freespace IoU of the option's `recipe_levers.py` "
        f"lever on the CamVid sequence its training never saw (`{Path(args.scores).name}`; '-': "
        f"not trained).", "", text, "", common.provenance("decoder_options.py", argv)])
    common.write_section(Path(args.results), args.section, body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
