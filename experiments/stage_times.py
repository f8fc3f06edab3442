"""Where FreespaceNet's inference time goes: each stage of the network jitted on its own.

The stages and their timing are fsjax.stages' (``fsjax info --layers --time`` prints the same
figures): every stage (stem, each backbone and head block, each pyramid branch, upsampling,
aux convolutions, concatenation, decoder conv, classifier, final upsampling) runs with its
weights frozen in, on the previous stage's real output, and all of them and the whole network
are timed interleaved (fsjax.bench.time_fns, median of ``--repeats``). Chaining the stages
reproduces the network's output (checked here before printing, and by tests/test_stages.py).
This script prints the figures as a Markdown table.

    python experiments/stage_times.py                      # 224, float32
    python experiments/stage_times.py --size 512 --dtype bfloat16 --json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))  # fsjax from the checkout, also when loaded by path

from fsjax import info  # noqa: E402
from fsjax.config import ModelConfig  # noqa: E402
from fsjax.errors import FsjaxError  # noqa: E402


def measure(config: ModelConfig, repeats: int, seed: int = 0) -> dict:
    """``fsjax info --layers --time`` for ``config``: the model's row of :func:`fsjax.info.report`
    (each stage's multiply-adds and median ms, the whole network's, the chained stages' largest
    difference from the network)."""
    return info.report([config], layers=True, repeats=repeats, seed=seed)["models"][0]


def format_table(result: dict) -> str:
    c = result["config"]
    lines = [f"FreespaceNet {c['size']}x{c['size']} {c['dtype']}, batch 1, median of "
             f"{result['repeats']} interleaved runs", "", "| stage | M multiply-adds | ms | share |",
             "|---|---|---|---|"]
    lines += [f"| {r['stage']} | {r['macs'] / 1e6:.1f} | {r['ms']:.2f} | {100 * r['ms_share']:.0f} % |"
              for r in result["layers"]]
    lines += [f"| sum of stages | {sum(r['macs'] for r in result['layers']) / 1e6:.1f} | "
              f"{result['stages_ms']:.2f} | |", f"| whole network | | {result['network_ms']:.2f} | |"]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=224, help="input size, a multiple of 16 (default 224)")
    parser.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32")
    parser.add_argument("--repeats", type=int, default=20, help="timed rounds (default 20)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        print("stage_times: --repeats must be at least 1", file=sys.stderr)
        return 2
    try:
        config = ModelConfig(size=args.size, dtype=args.dtype)
    except FsjaxError as error:
        print(f"stage_times: {error}", file=sys.stderr)
        return 2
    result = measure(config, args.repeats)
    if result["max_abs_diff"] > (5e-2 if args.dtype == "bfloat16" else 1e-4):
        print(f"stage_times: the chained stages differ from the network by {result['max_abs_diff']:.3g}",
              file=sys.stderr)
        return 1
    print(json.dumps(result) if args.json else format_table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
