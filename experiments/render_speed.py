"""Frames/s of the synthetic renderer: this checkout against another (the renderer before a
change), each in its own process, alternated in blocks so both see the same machine.

    git worktree add /tmp/fsjax-before 5ff0860      # the flat-box renderer (before the room renderer)
    python experiments/render_speed.py --before /tmp/fsjax-before --rounds 4
    python experiments/render_speed.py --before /tmp/fsjax-before --photos ../shared/data/camvid/train

Each process renders ``--batch-size`` frames per call (as the ``synthetic:`` dataset does: no
boundary), first once to compile (reported apart), then ``--rounds / 2`` timed calls per block.
Prints a table (frames/s, compile seconds) and the after/before speed ratio; ``--json`` for
the raw figures. ``--photos DIR`` adds a third row: this checkout with its scenes dressed in
DIR's photographs (``synthetic:?photos=DIR``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parents[1]

_WORKER = """
import json, sys, time
import numpy as np
from fsjax.data.synthetic import render_batch
width, height, batch, rounds, first = map(int, sys.argv[1:6])
photos = sys.argv[6] or None
def seconds(start):
    seeds = [(0, 0, start + i) for i in range(batch)]
    t = time.perf_counter()
    frames, _, _ = render_batch(seeds, width, height, boundary=False, **({"photos": photos} if photos else {}))
    np.asarray(frames.rgb)
    return time.perf_counter() - t
compile_s = seconds(10_000)
times = [seconds(first + r * batch) for r in range(rounds)]
print(json.dumps({"compile_s": compile_s, "times": times}))
"""


def _run(checkout: Path, width: int, height: int, batch: int, rounds: int, first: int,
         photos: str = "") -> dict:
    env = dict(os.environ, PYTHONPATH=str(checkout))
    out = subprocess.run([sys.executable, "-c", _WORKER, str(width), str(height), str(batch),
                          str(rounds), str(first), photos], env=env, capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(f"render_speed: {checkout}: the renderer failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    from fsjax.argtypes import add_old_spelling, positive_int

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", required=True, help="a checkout of the renderer to compare")
    parser.add_argument("--rounds", type=int, default=4, help="timed batches per renderer")
    parser.add_argument("--width", type=int, default=480)
    parser.add_argument("--height", type=int, default=360)
    add_old_spelling(parser, "--batch", parser.add_argument("--batch-size", type=positive_int, default=8))
    parser.add_argument("--photos", help="also time this checkout with synthetic:?photos=DIR")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    before = Path(args.before)
    if not (before / "fsjax" / "data" / "synthetic").is_dir():
        print(f"render_speed: --before {before}: not an fsjax checkout", file=sys.stderr)
        raise SystemExit(2)
    sides = {"before": (before, ""), "after": (HERE, "")}
    if args.photos:
        if not Path(args.photos).is_dir():
            print(f"render_speed: --photos {args.photos}: no such folder", file=sys.stderr)
            raise SystemExit(2)
        sides["after + photos"] = (HERE, str(Path(args.photos).resolve()))
    results = {name: {"compile_s": [], "times": []} for name in sides}
    per_block = max(1, args.rounds // 2)
    for block in range(2):
        for name, (checkout, photos) in sides.items():
            got = _run(checkout, args.width, args.height, args.batch_size, per_block,
                       first=block * per_block * args.batch_size, photos=photos)
            results[name]["compile_s"].append(got["compile_s"])
            results[name]["times"].append(got["times"])
    summary = {}
    for name, r in results.items():
        times = np.concatenate(r["times"])
        summary[name] = {"frames_per_s": args.batch_size / float(np.median(times)),
                         "seconds_per_batch": [round(float(t), 2) for t in times],
                         "compile_s": [round(float(t), 1) for t in r["compile_s"]]}
    ratio = summary["after"]["frames_per_s"] / summary["before"]["frames_per_s"]
    if args.json:
        print(json.dumps({"width": args.width, "height": args.height, "batch": args.batch_size,
                          **summary, "after_over_before": ratio}, indent=1))
        return
    print(f"{args.width}x{args.height}, batch {args.batch_size}, no boundary")
    print("| renderer | frames/s | seconds per batch | compile s (per process) |")
    print("|---|---:|---|---|")
    for name, s in summary.items():
        print(f"| {name} | {s['frames_per_s']:.2f} | {s['seconds_per_batch']} | {s['compile_s']} |")
    print(f"after/before speed: {ratio:.2f}x")


if __name__ == "__main__":
    main()
