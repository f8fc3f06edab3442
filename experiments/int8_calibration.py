"""int8 calibration levers: how the calibration method and frame count move the drop.

For each calibration method (ONNX Runtime's MinMax and Percentile; its Entropy is left out, see
:data:`fsjax.export.CALIBRATION_METHODS`) and number of
calibration frames (evenly spread over the dataset's *train* split), the checkpoint's float32
ONNX export is quantized (:func:`fsjax.export.quantize_onnx`) and scored on the val split with
``fsjax eval``'s own code, the network on ONNX Runtime; beside it, the float32 export on the same
runtime. Prints a Markdown table; ``--results`` writes it into experiments/RESULTS.md.

    python experiments/int8_calibration.py --checkpoint runs/camvid224 \\
        --data camvid:../shared/data/camvid --export-cache /tmp/fsjax-export
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
from fsjax.argtypes import add_old_spelling, positive_int  # noqa: E402

METRICS = ("iou_free", "miou", "false_free")


def parse_args(argv):
    from fsjax.export import CALIBRATION_METHODS

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True, help="a `fsjax train --out` folder (read only)")
    parser.add_argument("--data", required=True, help="dataset spec (calibrated on train, scored on --split)")
    parser.add_argument("--split", default="val")
    parser.add_argument("--export-cache", required=True, help="folder for the ONNX files")
    parser.add_argument("--methods", nargs="+", default=list(CALIBRATION_METHODS),
                        choices=CALIBRATION_METHODS)
    parser.add_argument("--frames", type=int, nargs="+", default=[32], help="calibration frame counts")
    add_old_spelling(parser, "--threads", parser.add_argument(
        "--runtime-threads", type=positive_int, default=None, metavar="N",
        help="threads of the ONNX runtime (default: all cores)"))
    parser.add_argument("--results", action="store_true", help="write the table into RESULTS.md")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    from fsjax import checkpoint, evaluate, export, runtime
    from fsjax.data.spec import load_dataset
    from fsjax.errors import FsjaxError
    from fsjax.model import FreespaceNet

    try:
        config, variables, meta = checkpoint.load_for_inference(Path(args.checkpoint))
        scored = load_dataset(args.data, args.split)
    except FsjaxError as error:
        print(f"int8_calibration: {error}", file=sys.stderr)
        return 2
    net = FreespaceNet(config)
    cache = Path(args.export_cache)
    step = int(meta.get("step", 0))
    float_path = runtime.cached_export(Path(args.checkpoint), config, variables, step, "float32",
                                       cache_dir=cache)

    def score(path: Path) -> dict:
        predictor = runtime.onnx_predictor(path, config, "onnxruntime", "int8" if "int8" in path.name
                                           else "float32", args.runtime_threads)
        return evaluate.evaluate(net, variables, scored.frames, scored.labels,
                                 confusion_fn=evaluate.make_confusion_fn(net, predictor.apply))

    rows = [dict(score(float_path), graph="float32", method="—", frames=0, seconds=0.0)]
    print(f"float32: iou_free {rows[0]['iou_free']:.4f}", file=sys.stderr, flush=True)
    for count in args.frames:
        frames = export.calibration_frames(args.data, count)
        for method in args.methods:
            path = cache / f"{float_path.stem}-int8-{method}-{len(frames)}.onnx"
            started = time.perf_counter()
            if not path.exists():
                export.write(path, export.quantize_onnx(float_path.read_bytes(), config, frames, method))
            seconds = time.perf_counter() - started
            rows.append(dict(score(path), graph="int8", method=method, frames=len(frames),
                             seconds=seconds))
            print(f"int8 {method} {len(frames)}: iou_free {rows[-1]['iou_free']:.4f}",
                  file=sys.stderr, flush=True)
    base = rows[0]["iou_free"]
    lines = ["| graph | calibration | frames | freespace IoU | drop (points) | mIoU | false free | "
             "calibration s |", "|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['graph']} | {r['method']} | {r['frames'] or '—'} | {r['iou_free']:.4f} | "
                     f"{100 * (base - r['iou_free']):.2f} | {r['miou']:.4f} | {r['false_free']:.4f} | "
                     f"{r['seconds']:.0f} |")
    table = "\n".join(lines)
    print(table)
    if args.results:
        body = "\n".join([
            "## int8 calibration levers", "",
            f"`{args.checkpoint}` (step {step}) quantized by ONNX Runtime's static QDQ quantization "
            f"(int8 weights per channel, uint8 activations) with each calibration method on frames "
            f"of `{args.data}`'s train split, scored on its {args.split} split ({len(scored)} "
            "frames) on ONNX Runtime; drop: float32 export's freespace IoU minus int8's. What moves is "
            "the drop, not generalization: CamVid val shares its sequence with train frames.", "",
            table, "", common.provenance("int8_calibration.py", argv)])
        common.write_section(common.RESULTS, "int8_calibration", body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
