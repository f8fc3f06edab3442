"""Navigation accuracy of the three border methods on synthetic scenes with exact boundaries.

For each border method (vertical, polar, contour) and point budget, the border points of each
frame's freespace mask are projected to the ground and compared with the scene's true boundary
of the drivable floor (fsjax.data.synthetic): coverage (share of the true boundary within 5 cm
of some projected point), error (median and 95th percentile distance of projected points to the
true boundary, cm) and false free points (projected points more than 5 cm past a ledge or
inside a hole). Masks: the true masks, and with ``--checkpoint`` a trained model's.

    python experiments/border_methods.py --quick                 # CI smoke run, seconds
    python experiments/border_methods.py --results               # full run into RESULTS.md
    python experiments/border_methods.py --results --checkpoint runs/synthetic

Prints the markdown table; ``--results`` also writes it between the ``border_methods`` markers
of experiments/RESULTS.md and draws experiments/figures/border_methods.png (OpenCV).
"""

from __future__ import annotations

import argparse
import math
import shlex
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))  # the experiments package, also when loaded by path
from experiments import common  # noqa: E402
from fsjax.argtypes import add_old_spelling, integer_at_least, positive_int  # noqa: E402
from fsjax.border import METHODS  # noqa: E402

RESULTS = HERE / "RESULTS.md"
FIGURE = HERE / "figures" / "border_methods.png"
BEGIN, END = "<!-- border_methods:begin -->", "<!-- border_methods:end -->"
QUICK = dict(scenes=4, width=160, height=120, points=(16, 32))
FULL = dict(scenes=100, width=480, height=360, points=(16, 32, 64, 128))
EXPLAIN_SCENES, EXPLAIN_POINTS = 16, 64  # the --results run's breakdown of the large errors


def run(scenes: int, seed: int, width: int, height: int, methods, points, checkpoint=None,
        batch: int = 8, progress=None) -> list[dict]:
    """All rows of the experiment (see fsjax.navmetrics.evaluate_border_methods)."""
    from fsjax import navmetrics

    sources = {"true": lambda frames: frames.free}
    if checkpoint:
        sources["model"] = navmetrics.model_mask_fn(checkpoint)
    batches = navmetrics.scene_batches(scenes, seed, width, height, batch)
    if progress:
        batches = progress(batches, -(-scenes // max(1, min(batch, scenes))))
    return navmetrics.evaluate_border_methods(batches, methods, points, sources)


def explain(scenes: int, seed: int, width: int, height: int, methods, n: int = 64,
            batch: int = 8, far_cm: float = 30.0) -> list[dict]:
    """Where the true masks' large errors and false free points come from, per method: how many
    of the points more than ``far_cm`` off (and of the false free ones) lie in the frame's bottom
    row -- there the true boundary is in the blind zone below the frame -- and what the far
    points' pixels show (a synthetic surface, or "free" for the contour method's free pixels)."""
    import jax
    import jax.numpy as jnp

    from fsjax import border, geometry, navmetrics
    from fsjax.data import synthetic

    project = jax.vmap(lambda p, ok, cam: geometry.pixels_to_ground(p, cam, ok, distorted=False))
    names = {getattr(synthetic, k): k.lower() for k in
             ("SKY", "FLOOR", "LOWER_FLOOR", "BOX", "PIT_BOTTOM", "PIT_WALL", "CEILING")}
    counts = {m: {"points": 0, "far": 0, "far_bottom": 0, "false_free": 0, "false_free_bottom": 0,
                  "far_shows": {}} for m in methods}
    for frames, configs, scenes_batch in navmetrics.scene_batches(scenes, seed, width, height, batch):
        cams = synthetic.cameras(configs)
        truth = navmetrics.compact_boundary(*jax.device_get(tuple(frames.boundary)))
        free, surface = np.asarray(frames.free), np.asarray(frames.surface)
        for method in methods:
            found = border.border_points(jnp.asarray(frames.free), method, n)
            projected, ok = project(found.uv, found.valid & found.hit, cams)
            error = np.asarray(jax.vmap(navmetrics.distances_to_boundary)(projected, ok, *truth))
            beyond = np.asarray(navmetrics.beyond_dropoff(
                jax.vmap(synthetic.dropoff_penetration)(projected[..., :2], scenes_batch), ok))
            u, v = np.moveaxis(np.asarray(found.uv).round().astype(int), -1, 0)
            u, v = np.clip(u, 0, width - 1), np.clip(v, 0, height - 1)
            ok, bottom = np.asarray(ok), v == height - 1
            far = ok & np.isfinite(error) & (error > far_cm / 100)
            c = counts[method]
            c["points"] += int(ok.sum())
            c["far"] += int(far.sum())
            c["far_bottom"] += int((far & bottom).sum())
            c["false_free"] += int(beyond.sum())
            c["false_free_bottom"] += int((beyond & bottom).sum())
            for b, i in zip(*np.nonzero(far)):
                shows = ("free" if free[b, v[b, i], u[b, i]]
                         else names.get(int(surface[b, v[b, i], u[b, i]]), "other"))
                c["far_shows"][shows] = c["far_shows"].get(shows, 0) + 1
    return [dict(method=m, **c) for m, c in counts.items()]


def explanation(rows: list[dict], scenes: int, n: int, far_cm: float = 30.0) -> str:
    """The :func:`explain` counts as a paragraph of RESULTS.md."""
    parts = []
    for r in rows:
        shows = ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in
                          sorted(r["far_shows"].items(), key=lambda kv: -kv[1]))
        parts.append(f"{r['method']}: {r['far']} of {r['points']} points more than {far_cm:.0f} cm "
                     f"off, {r['far_bottom']} of them in the bottom row (their pixels show: "
                     f"{shows or 'none'}); {r['false_free']} false free, {r['false_free_bottom']} "
                     "of them in the bottom row")
    return (f"Where the large errors and the true masks' false free points come from (`explain`, "
            f"true masks, the first {scenes} of these scenes, {n} points): " + "; ".join(parts)
            + ". A border point in the frame's bottom row means the camera stands so close to "
            "furniture or a drop-off that its first row already sees a face above the ground or the "
            "floor past the edge: the true boundary lies in the blind zone below the frame, and the "
            "ground-plane projection puts the point behind the furniture or past the edge. No "
            "border method can place a boundary it cannot see; on a robot the costmap keeps the "
            "boundary seen in earlier frames. Away from the bottom row, vertical and polar points "
            "far off are faces above the ground (a table top's edge, a ray meeting a silhouette "
            "above its foot); the contour method's are free pixels at occlusion edges (floor seen "
            "beside or behind an obstacle), which bound the visible free region but not the "
            "drivable one. Contour points are free pixels, so they never land past a drop-off.")


def _number(value: float, digits: int = 1) -> str:
    return "n/a" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


def table(rows: list[dict]) -> str:
    """The rows as a markdown table."""
    lines = ["| masks | method | points/frame | coverage @5 cm | error median (cm) | "
             "error p95 (cm) | false free beyond drop-offs | scored points |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['masks']} | {r['method']} | {r['points_per_frame']} | "
                     f"{_number(100 * r['coverage'])} % | {_number(r['error_median_cm'])} | "
                     f"{_number(r['error_p95_cm'])} | {_number(100 * r['false_free'], 2)} % "
                     f"({r['false_free_points']}) | {r['points']} |")
    return "\n".join(lines)


# --------------------------------------------------------------------------- plot (OpenCV)

COLOURS = {"vertical": (200, 90, 30), "polar": (40, 40, 210), "contour": (40, 160, 40)}  # BGR


def _panel(canvas, origin, size, rows, key, scale, title, budgets):
    import cv2

    x0, y0 = origin
    w, h = size
    values = [scale * r[key] for r in rows if math.isfinite(r[key])]
    top = max(values + [1e-6]) * 1.1
    black, grey = (0, 0, 0), (200, 200, 200)
    cv2.putText(canvas, title, (x0, y0 - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.5, black, 1, cv2.LINE_AA)
    for i in range(5):  # horizontal grid and labels
        y = int(y0 + h - i * h / 4)
        cv2.line(canvas, (x0, y), (x0 + w, y), grey, 1)
        label = f"{top * i / 4:.0f}" if top >= 20 else f"{top * i / 4:.1f}"
        cv2.putText(canvas, label, (x0 - 38, y + 4), cv2.FONT_HERSHEY_SIMPLEX,
                    0.4, black, 1, cv2.LINE_AA)
    cv2.rectangle(canvas, (x0, y0), (x0 + w, y0 + h), black, 1)
    span = max(1e-6, math.log2(budgets[-1]) - math.log2(budgets[0]))

    def xy(n, value):
        fraction = (math.log2(n) - math.log2(budgets[0])) / span if len(budgets) > 1 else 0.5
        return int(x0 + 20 + fraction * (w - 40)), int(y0 + h - value / top * h)

    for n in budgets:
        x, _ = xy(n, 0)
        cv2.putText(canvas, str(n), (x - 8, y0 + h + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.4, black,
                    1, cv2.LINE_AA)
    cv2.putText(canvas, "points per frame", (x0 + w // 2 - 60, y0 + h + 34),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, black, 1, cv2.LINE_AA)
    for (masks, method) in {(r["masks"], r["method"]) for r in rows}:
        series = sorted((r["points_per_frame"], scale * r[key]) for r in rows
                        if r["masks"] == masks and r["method"] == method and math.isfinite(r[key]))
        points = [xy(n, v) for n, v in series]
        for a, b in zip(points, points[1:]):
            if masks == "true":
                cv2.line(canvas, a, b, COLOURS.get(method, black), 2, cv2.LINE_AA)
            else:  # dashed: the model's masks
                for t in np.linspace(0, 1, 9)[::2]:
                    p = (int(a[0] + (b[0] - a[0]) * t), int(a[1] + (b[1] - a[1]) * t))
                    q = (int(a[0] + (b[0] - a[0]) * min(1, t + 0.125)),
                         int(a[1] + (b[1] - a[1]) * min(1, t + 0.125)))
                    cv2.line(canvas, p, q, COLOURS.get(method, black), 2, cv2.LINE_AA)
        for p in points:
            cv2.circle(canvas, p, 4, COLOURS.get(method, black), -1, cv2.LINE_AA)


def plot(rows: list[dict], path: Path) -> None:
    """Coverage, median and 95th-percentile error against the point budget, one line per
    method (solid: true masks, dashed: model masks), drawn with OpenCV."""
    import cv2

    canvas = np.full((400, 1380, 3), 255, np.uint8)
    budgets = sorted({r["points_per_frame"] for r in rows})
    panels = (("coverage", 100.0, "coverage @5 cm (%)"), ("error_median_cm", 1.0, "median error (cm)"),
              ("error_p95_cm", 1.0, "95th percentile error (cm)"))
    for i, (key, scale, title) in enumerate(panels):
        _panel(canvas, (60 + 440 * i, 40), (360, 280), rows, key, scale, title, budgets)
    for i, method in enumerate(METHODS):
        y = 60 + 30 * i
        cv2.line(canvas, (1310, y), (1340, y), COLOURS[method], 2, cv2.LINE_AA)
        cv2.putText(canvas, method, (1310, y + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1,
                    cv2.LINE_AA)
    cv2.putText(canvas, "solid: true masks, dashed: model masks", (60, 385),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), canvas):
        raise OSError(f"{path}: could not write the plot")


# --------------------------------------------------------------------------- RESULTS.md

def section(rows: list[dict], command: str, settings: str, seconds: float, why: str = "") -> str:
    return "\n".join([
        BEGIN,
        "## Navigation accuracy of the border methods (synthetic scenes, exact boundaries)",
        "",
        f"Command: `{command}` ({settings}; {seconds:.0f} s on this machine's CPU).",
        "",
        table(rows),
        "",
        f"![coverage and error per border method]({FIGURE.relative_to(HERE).as_posix()})",
        "",
        "Coverage: share of the visible true boundary of the drivable floor (box footprints, "
        "hole rims, ledge line; sampled every 1 cm) within 5 cm of some projected border point. "
        "Error: distance from each projected point (border points that hit an obstacle and "
        "project within range) to the nearest true boundary segment. False free: projected "
        "points more than 5 cm past a ledge line or inside a hole -- the costmap would clear "
        "floor over the drop. Scenes: the test split of `synthetic:?seed=S` "
        "(fsjax/data/synthetic/); masks at full frame resolution.",
        "",
        why,
        END])


def write_results(text: str, path: Path = RESULTS) -> None:
    """Put ``text`` (with its markers) into ``path``, replacing an earlier section."""
    common.replace_section(text, path, BEGIN, END)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny run for CI: 4 scenes, 160x120")
    parser.add_argument("--scenes", type=int, help="number of scenes (full: 100)")
    parser.add_argument("--seed", type=int, default=0, help="scene seed (test split of it)")
    parser.add_argument("--width", type=int, help="frame width (full: 480)")
    parser.add_argument("--height", type=int, help="frame height (full: 360)")
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS),
                        metavar="METHOD", help=f"border methods (default {' '.join(METHODS)})")
    parser.add_argument("--points", nargs="+", type=integer_at_least(2), metavar="N",
                        help="point budgets (full: 16 32 64 128)")
    parser.add_argument("--checkpoint", help="also score this trained model's masks")
    add_old_spelling(parser, "--batch", parser.add_argument(
        "--batch-size", type=positive_int, default=8, help="frames rendered at once"))
    parser.add_argument("--results", action="store_true",
                        help=f"write the table into {RESULTS.name} and the plot into figures/")
    args = parser.parse_args(argv)
    mode = QUICK if args.quick else FULL
    scenes = args.scenes or mode["scenes"]
    width, height = args.width or mode["width"], args.height or mode["height"]
    points = tuple(args.points) if args.points else mode["points"]
    methods = tuple(args.methods)
    started = time.perf_counter()
    rows = run(scenes, args.seed, width, height, methods, points, args.checkpoint, args.batch_size)
    seconds = time.perf_counter() - started
    print(table(rows))
    if args.results:
        command = "python experiments/border_methods.py " + " ".join(
            shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv))
        length = rows[0]["boundary_samples"] / 100 if rows else 0  # samples are 1 cm apart
        settings = (f"{scenes} scenes, {width}x{height}, seed {args.seed}, about {length:.0f} m of "
                    f"visible true boundary, masks: true"
                    + (f" and model `{args.checkpoint}`" if args.checkpoint else ""))
        why = explanation(explain(min(scenes, EXPLAIN_SCENES), args.seed, width, height, methods,
                                  EXPLAIN_POINTS, batch=args.batch_size), min(scenes, EXPLAIN_SCENES),
                          EXPLAIN_POINTS)
        write_results(section(rows, command.strip(), settings, seconds, why))
        plot(rows, FIGURE)
        print(f"wrote {RESULTS} and {FIGURE}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
