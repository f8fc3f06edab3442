"""The paper's two runtime tables, measured on this machine: FreespaceNet inference at batch 1.

Table 1: 224 x 224 on each platform (the paper: Jetson TX2 CPU / GPU / TensorRT, GTX 1080Ti);
table 2: 512 and 768. Here each size runs in float32 and bfloat16 (bfloat16 compute, float32
parameters: this port's counterpart of the paper's FP16). Every figure is the median of
``--repeats`` timed runs after a compile call and ``--warmup`` more untimed runs
(fsjax.bench.time_fn; the jitted network with its weights frozen in, fsjax.model.inference_fn,
as `fsjax bench` and `fsjax infer` run it; random inputs, block_until_ready).

    python experiments/runtime.py --quick          # CI smoke run: sizes 32, 64
    python experiments/runtime.py --results        # full run (224, 512, 768) into RESULTS.md

Prints both tables; ``--results [PATH]`` also writes them between the ``runtime`` markers of
RESULTS.md (default experiments/RESULTS.md).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))  # the experiments package, also when loaded by path
from experiments import common  # noqa: E402
from fsjax.argtypes import model_size  # noqa: E402
from fsjax.config import DTYPES  # noqa: E402

NAME = "runtime"
QUICK = dict(sizes=(32, 64), repeats=2, warmup=1)
FULL = dict(sizes=(224, 512, 768), repeats=10, warmup=3)
# The paper's figures, ms per 224 x 224 frame (docs/DESIGN.md, "Runtime"): (platform, FP32, FP16).
PAPER_224 = (("Jetson TX2 CPU", 277, None), ("Jetson TX2 GPU", 63, 57),
             ("Jetson TX2 TensorRT", 24, 18), ("GTX 1080Ti", 8, None))
# ms at 224 / 512 / 768: (platform, precision, {size: ms}).
PAPER_LARGE = (("GTX 1080Ti", "FP32", {224: 8, 512: 21, 768: 38}),
               ("Jetson TX2 TensorRT", "FP16", {224: 18, 512: 77, 768: 170}))


def measure(sizes, dtypes=DTYPES, repeats: int = 10, warmup: int = 3, on_row=None) -> list[dict]:
    """One row per size x dtype: ``size, dtype, median_ms, min_ms, compile_s, runs, per_s``."""
    import jax

    from fsjax import bench, model
    from fsjax.config import ModelConfig

    rows = []
    for size in sizes:
        variables = model.init_variables(ModelConfig(size=size), jax.random.PRNGKey(0))
        for dtype in dtypes:
            config = ModelConfig(size=size, dtype=dtype)
            forward = jax.jit(model.inference_fn(config, variables))
            image, aux = bench.random_inputs(config, 1)
            timing = bench.time_fn(lambda: forward(image, aux), repeats, warmup)
            row = {"size": size, "dtype": dtype, "median_ms": 1e3 * timing.median_s,
                   "min_ms": 1e3 * timing.min_s, "compile_s": timing.compile_s,
                   "runs": timing.runs, "per_s": 1 / timing.median_s}
            rows.append(row)
            if on_row:
                on_row(row)
    return rows


def _ms(value) -> str:
    if value is None:
        return "–"
    return str(value) if isinstance(value, int) else f"{value:.0f}" if value >= 10 else f"{value:.1f}"


def _ours(rows, size, dtype):
    return next((r["median_ms"] for r in rows if r["size"] == size and r["dtype"] == dtype), None)


def table_224(rows: list[dict], here: str, size: int = 224) -> str:
    """Table 1: ms per frame: the paper's platforms at 224, then this machine at ``size``."""
    lines = ["| platform | FP32 ms | FP16 / bfloat16 ms | FP32 frames/s |", "|---|---:|---:|---:|"]
    for name, fp32, fp16 in PAPER_224:
        lines.append(f"| {name} (paper) | {_ms(fp32)} | {_ms(fp16)} | {1000 / fp32:.0f} |")
    fp32, bf16 = _ours(rows, size, "float32"), _ours(rows, size, "bfloat16")
    lines.append(f"| **{here}** (fsjax, {size}) | {_ms(fp32)} | {_ms(bf16)} | "
                 f"{1000 / fp32:.1f} |" if fp32 else f"| {here} | – | – | – |")
    return "\n".join(lines)


def table_sizes(rows: list[dict], here: str) -> str:
    """Table 2: ms per frame at every measured size (the paper's 512 / 768 rows beside)."""
    sizes = sorted({r["size"] for r in rows} | {512, 768})
    lines = ["| platform | precision | " + " | ".join(f"{s} ms" for s in sizes) + " |",
             "|---|---|" + "---:|" * len(sizes)]
    for name, precision, values in PAPER_LARGE:
        lines.append(f"| {name} (paper) | {precision} | "
                     + " | ".join(_ms(values.get(s)) for s in sizes) + " |")
    for dtype in DTYPES:
        if any(r["dtype"] == dtype for r in rows):
            lines.append(f"| **{here}** (fsjax) | {dtype} | "
                         + " | ".join(_ms(_ours(rows, s, dtype)) for s in sizes) + " |")
    return "\n".join(lines)


def section(rows, here, settings, argv, seconds) -> str:
    first = 224 if 224 in settings["sizes"] else min(settings["sizes"])
    return "\n".join([
        "## Runtime: batch-1 inference against the paper's platforms",
        "",
        common.provenance("runtime.py", argv) + f" Total {seconds:.0f} s.",
        "",
        f"Median of {settings['repeats']} timed runs after a compile call and "
        f"{settings['warmup'] - 1} more warm-up runs; random inputs, the jitted network with its "
        f"weights frozen in (`fsjax.model.inference_fn`; network only: no preprocessing, border or "
        f"projection). "
        f"bfloat16 rows multiply in bfloat16 (float32 parameters, sums and batch norm), the "
        f"nearest this port has to the paper's FP16; its speed depends on bfloat16 matrix units "
        f"(this CPU has AMX; without them it is emulated and slower than float32).",
        "",
        f"Table 1, {first} x {first} (the paper's platforms at 224):",
        "",
        table_224(rows, here, first),
        "",
        "Table 2, larger inputs:",
        "",
        table_sizes(rows, here),
        "",
        "Real time in the paper's sense is at least 15 frames/s on an input of at least "
        "200 x 200.",
    ])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="CI smoke run: sizes 32 and 64, 2 runs")
    parser.add_argument("--sizes", nargs="+", type=model_size, help="sizes (full: 224 512 768)")
    parser.add_argument("--dtypes", nargs="+", choices=DTYPES, default=list(DTYPES),
                        help=f"compute dtypes (default {' '.join(DTYPES)})")
    parser.add_argument("--repeats", type=int, help="timed runs per figure (full: 10)")
    parser.add_argument("--warmup", type=int, help="untimed runs incl. the compile call (full: 3)")
    parser.add_argument("--results", nargs="?", const=common.RESULTS, type=Path,
                        help="write the section into this RESULTS.md (default experiments/RESULTS.md)")
    parser.add_argument("--json", type=Path, help="also write the rows as JSON here")
    args = parser.parse_args(argv)
    mode = QUICK if args.quick else FULL
    sizes = tuple(args.sizes) if args.sizes else mode["sizes"]
    dtypes = tuple(args.dtypes)
    settings = {"sizes": sizes, "repeats": args.repeats or mode["repeats"],
                "warmup": args.warmup or mode["warmup"]}
    if settings["repeats"] < 1:
        parser.error("--repeats: at least 1")
    from fsjax.errors import FsjaxError

    started = time.perf_counter()
    try:
        rows = measure(sizes, dtypes, settings["repeats"], settings["warmup"],
                       on_row=lambda r: print(json.dumps(r), file=sys.stderr))
    except FsjaxError as error:
        print(f"runtime: {error}", file=sys.stderr)
        return 2
    seconds = time.perf_counter() - started
    here = "this machine: " + _short_machine()
    first = 224 if 224 in sizes else min(sizes)
    print(table_224(rows, here, first))
    print()
    print(table_sizes(rows, here))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    if args.results:
        common.write_section(args.results, NAME, section(rows, here, settings, argv, seconds))
        print(f"wrote {args.results}", file=sys.stderr)
    return 0


def _short_machine() -> str:
    import os

    import jax

    device = jax.devices()[0]
    if device.platform != "cpu":
        return device.device_kind
    return f"CPU, {os.cpu_count()} cores"


if __name__ == "__main__":
    sys.exit(main())
