"""The README's deployment table: per runtime and precision, freespace IoU on CamVid val (and
the drop from JAX float32), network latency at 224 and 512 (batch 1) and whole-pipeline fps
(uint8 480x640 frame -> 3D points), for one checkpoint.

    python experiments/deploy_table.py --checkpoint runs/camvid224 \\
        --data camvid:../shared/data/camvid --export-cache /tmp/fsjax-export

Accuracy: ``fsjax eval``'s own code (:func:`fsjax.evaluate.evaluate`) with the network on each
runtime (:mod:`fsjax.runtime`); int8 is calibrated on ``--calibration-frames`` frames of the
*train* split. Latency: every runtime timed interleaved (:func:`fsjax.bench.bench_deploy_case`,
median of ``--repeats``), with the checkpoint's weights (the network is fully convolutional, so
the 512 figure uses the same weights). Prints a Markdown table, or JSON with ``--json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # fsjax from the checkout

from fsjax import bench, checkpoint, evaluate, runtime  # noqa: E402
from fsjax.argtypes import add_old_spelling, positive_int  # noqa: E402
from fsjax.data.spec import load_dataset  # noqa: E402
from fsjax.model import FreespaceNet  # noqa: E402

PAIRS = (("jax", "float32"), ("jax", "bfloat16")) + bench.DEPLOY


def accuracy(args, config, variables, meta, frames, labels) -> dict:
    """``{(runtime, precision): eval metrics}`` on the given frames."""
    net = FreespaceNet(config)
    results = {}
    for pair in PAIRS:
        predictor = runtime.build_predictor(*pair, config, variables, Path(args.checkpoint),
                                            int(meta.get("step", 0)), args.calibration_spec,
                                            Path(args.export_cache), args.runtime_threads)
        results[pair] = evaluate.evaluate(net, variables, frames, labels, batch_size=args.batch_size,
                                          confusion_fn=evaluate.make_confusion_fn(net, predictor.apply))
        print(f"accuracy {pair}: miou {results[pair]['miou']:.4f}", file=sys.stderr, flush=True)
    return results


def latency(args, config, variables) -> dict:
    """``{(runtime, precision, size): median ms}`` and the pipeline's fps at the model's size."""
    folder = tempfile.mkdtemp(prefix="fsjax-deploy-")
    out = {}
    for size in args.sizes:
        sized = dataclasses.replace(config, size=size, dtype="float32")
        for row in bench.bench_deploy_case(sized, variables, ("float32", "bfloat16"), bench.DEPLOY, (),
                                           args.repeats, folder, args.runtime_threads):
            if "median_ms" in row:
                out[(row["runtime"], row["dtype"], size)] = row["median_ms"]
        print(f"latency {size}: done", file=sys.stderr, flush=True)
    for row in bench.bench_pipelines(dataclasses.replace(config, dtype="float32"), variables,
                                     ("float32", "bfloat16"), bench.DEPLOY, args.repeats, folder, args.runtime_threads):
        if "per_s" in row:
            out[(row["runtime"], row["dtype"], "fps")] = row["per_s"]
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True, help="a `fsjax train --out` folder (read only)")
    parser.add_argument("--data", required=True, help="dataset spec, e.g. camvid:DIR (val split scored)")
    parser.add_argument("--split", default="val")
    parser.add_argument("--export-cache", required=True, help="folder for the ONNX exports")
    parser.add_argument("--calibration-frames", type=int, default=32)
    parser.add_argument("--sizes", type=int, nargs="+", default=[224, 512])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--batch-size", type=int, default=8)
    add_old_spelling(parser, "--threads", parser.add_argument(
        "--runtime-threads", type=positive_int, default=None, metavar="N",
        help="threads of the ONNX runtime (default: all cores)"))
    parser.add_argument("--no-latency", action="store_true")
    parser.add_argument("--no-accuracy", action="store_true", help="latency and fps only")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    args.calibration_spec = args.data  # int8 calibrates on the train split of the same dataset
    config, variables, meta = checkpoint.load_for_inference(Path(args.checkpoint))
    metrics = {}
    if not args.no_accuracy:
        dataset = load_dataset(args.data, args.split)
        metrics = accuracy(args, config, variables, meta, dataset.frames, dataset.labels)
    times = {} if args.no_latency else latency(args, config, variables)
    base = metrics.get(("jax", "float32"), {}).get("iou_free")
    rows = []
    for pair in PAIRS:
        m = metrics.get(pair, {})
        rows.append({"runtime": pair[0], "precision": pair[1], "iou_free": m.get("iou_free"),
                     "miou": m.get("miou"),
                     "iou_free_drop": None if base is None else base - m["iou_free"],
                     **{f"ms_{s}": times.get((*pair, s)) for s in args.sizes},
                     "pipeline_fps": times.get((*pair, "fps"))})
    if args.json:
        print(json.dumps({"checkpoint": args.checkpoint, "step": meta.get("step"), "rows": rows}, indent=2))
        return 0

    def cell(value, spec):
        return "—" if value is None else format(value, spec)

    print(f"| runtime | precision | free IoU | drop | mIoU | "
          + " | ".join(f"ms @ {s}" for s in args.sizes) + " | pipeline fps 480x640 |")
    print("|---|---|---|---|---|" + "---|" * len(args.sizes) + "---|")
    for r in rows:
        print(f"| {r['runtime']} | {r['precision']} | {cell(r['iou_free'], '.4f')} | "
              f"{cell(r['iou_free_drop'], '+.4f')} | {cell(r['miou'], '.4f')} | " + " | ".join(cell(r[f'ms_{s}'], '.1f') for s in args.sizes)
              + f" | {cell(r['pipeline_fps'], '.1f')} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
