"""The paper's qualitative figures, as PNGs: network inputs, border methods, the bird's-eye
pointcloud, and appendix-style grids of frames with freespace overlays.

* ``inputs.png`` -- a CamVid val frame and its auxiliary inputs: RGB | Sobel X | Sobel Y | Laplacian.
* ``border_methods_frame.png`` -- one synthetic drop-off scene's true mask, border points of the
  vertical, polar and contour methods (red: the border met an obstacle, yellow: no return).
* ``pointcloud.png`` -- that scene's polar border points projected to the ground, bird's-eye
  (red), beside the true boundary of the drivable floor (grey).
* ``grid_camvid.png``, ``grid_synthetic.png`` -- frames with the freespace tinted green; with a
  model, the true free region's outline is drawn in magenta.

Grid masks: a trained model's (``--checkpoint DIR``) or, without one, the ground truth; the
border and pointcloud figures always use the true mask (they show the methods, not the model).

    python experiments/figures.py --quick --out /tmp/figs      # CI smoke run
    python experiments/figures.py --results                    # PNGs into experiments/figures/
    python experiments/figures.py --results --checkpoint runs/camvid224
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))  # the experiments package, also when loaded by path
from experiments import common  # noqa: E402

NAME = "figures"
QUICK = dict(size=64, width=160, height=120, camvid=2, synthetic=2, points=24, tile=160)
FULL = dict(size=224, width=480, height=360, camvid=8, synthetic=8, points=64, tile=320)
METHODS = ("vertical", "polar", "contour")
OUTLINE = (255, 0, 255)  # RGB magenta: the true free region's outline


# --------------------------------------------------------------------------- data and masks

def camvid_frames(camvid: Path, count: int):
    """``count`` CamVid val frames spread evenly over the split: (names, frames, labels)."""
    from fsjax.data.spec import load_dataset

    data = load_dataset(f"camvid:{camvid}", "val")
    picks = np.unique(np.linspace(0, len(data) - 1, count).round().astype(int))
    return [data.names[i] for i in picks], data.frames[picks], data.labels[picks]


def dropoff_seeds(count: int, seed: int = 0, limit: int = 400) -> list:
    """Seeds of the first ``count`` synthetic test scenes with a ledge, stairs or a hole,
    alternating ledge/stairs first so both kinds show."""
    from fsjax.data import synthetic

    found = {"ledge": [], "stairs": [], "hole": []}
    for i in range(limit):
        key = synthetic.split_seed(seed, "test", i)
        scene, _ = synthetic.sample_scene(key)  # the geometry does not depend on the frame size
        if scene.drop_valid:
            found["ledge" if int(scene.drop_steps) == 1 else "stairs"].append(key)
        elif np.any(scene.hole_valid):
            found["hole"].append(key)
    ordered = [k for group in zip(found["ledge"], found["stairs"], found["hole"]) for k in group]
    if len(ordered) < count:
        raise RuntimeError(f"only {len(ordered)} drop-off scenes among the first {limit} seeds")
    return ordered[:count]


def synthetic_frames(seeds, width: int, height: int):
    """Rendered frames (default camera) and the camera config."""
    from fsjax.data import synthetic

    frames, configs, scenes = synthetic.render_batch(seeds, width, height, fixed_camera=True)
    return frames, configs[0], scenes


def true_masks(labels, size: int) -> np.ndarray:
    """``(N, H, W)`` labels -> ``(N, S, S) bool`` model-frame maps (void counts as not free)."""
    from fsjax import preprocess

    return np.asarray(preprocess.resize_mask(preprocess.crop_bottom_mask(np.asarray(labels)), size)) == 1


def model_mask_fn(checkpoint: Path):
    """(size, ``frames (N,H,W,3) uint8 -> (N,S,S) bool``) from a trained checkpoint."""
    import jax

    from fsjax import checkpoint as checkpoint_lib
    from fsjax import preprocess
    from fsjax.model import FreespaceNet, freespace_map

    config, variables, meta = checkpoint_lib.load_for_inference(Path(checkpoint))
    if config.keep != preprocess.DEFAULT_KEEP:  # the grids and overlays are drawn on that crop
        raise SystemExit(f"figures: {checkpoint} sees {config.keep:g} of the rows; the figures "
                         f"are drawn for models of the paper's 2/3 crop")
    model = FreespaceNet(config)

    @jax.jit
    def predict(frames):
        image, aux = preprocess.preprocess(frames, config.size)
        return freespace_map(model.apply(variables, image, aux if config.aux else None)) != 0

    def masks(frames):
        return np.concatenate([np.asarray(predict(frames[i:i + 4])) for i in range(0, len(frames), 4)])

    return config.size, masks, meta


# --------------------------------------------------------------------------- drawing

def label(image: np.ndarray, text: str, bottom: bool = False) -> np.ndarray:
    """``image`` with ``text`` in its top-left (or bottom-left) corner, white on a dark band."""
    out = image.copy()
    scale = max(0.4, image.shape[0] / 500)
    (w, h), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    top = image.shape[0] - h - 10 if bottom else 0
    cv2.rectangle(out, (0, top), (w + 10, top + h + 10), (0, 0, 0), -1)
    cv2.putText(out, text, (5, top + h + 5), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1,
                cv2.LINE_AA)
    return out


def outline(image: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Draw the outline of the true free region (labels == 1) on ``image``."""
    contours, _ = cv2.findContours((labels == 1).astype(np.uint8), cv2.RETR_LIST,
                                   cv2.CHAIN_APPROX_NONE)
    out = image.copy()
    cv2.drawContours(out, contours, -1, OUTLINE, max(1, image.shape[0] // 240), cv2.LINE_AA)
    return out


def grid(tiles: list[np.ndarray], columns: int, tile_width: int) -> np.ndarray:
    """Tiles resized to ``tile_width`` wide, ``columns`` per row, white 4 px gaps."""
    height = round(tiles[0].shape[0] * tile_width / tiles[0].shape[1])
    tiles = [cv2.resize(t, (tile_width, height), interpolation=cv2.INTER_AREA) for t in tiles]
    rows = []
    for start in range(0, len(tiles), columns):
        row = tiles[start:start + columns]
        row += [np.full_like(tiles[0], 255)] * (columns - len(row))
        rows.append(np.concatenate(sum([[t, np.full((height, 4, 3), 255, np.uint8)] for t in row], [])[:-1], axis=1))
    gap = np.full((4, rows[0].shape[1], 3), 255, np.uint8)
    return np.concatenate(sum([[r, gap] for r in rows], [])[:-1], axis=0)


def overlay_tiles(frames, free, labels, names, with_outline: bool) -> list[np.ndarray]:
    from fsjax import visualize

    tiles = []
    for frame, mask, truth, name in zip(frames, free, labels, names):
        tile = visualize.overlay(frame, mask, size=mask.shape[0])
        tiles.append(label(outline(tile, truth) if with_outline else tile, name))
    return tiles


def border_figure(frame, free, n_points: int) -> np.ndarray:
    """The three border methods' points on one frame, side by side."""
    from fsjax import border, visualize

    panels = []
    for method in METHODS:
        found = border.border_points(free, method, n_points)
        panels.append(label(visualize.overlay(frame, free, np.asarray(found.uv), np.asarray(found.valid),
                                              np.asarray(found.hit), size=free.shape[0]), method))
    return np.concatenate(panels, axis=1)


def pointcloud_figure(frame, free, camera, boundary_points, boundary_valid, n_points: int) -> np.ndarray:
    """Polar border points on the frame | the same points on the ground, bird's-eye, with the
    true boundary of the drivable floor in grey."""
    from fsjax import border, geometry, visualize

    size = free.shape[0]
    found = border.border_points(free, "polar", n_points)
    points, valid = geometry.model_pixels_to_ground(found.uv, found.valid, camera, size)
    plot = visualize.BirdsEye.for_camera(camera, size, size_px=frame.shape[0])
    plot.add(np.asarray(boundary_points), np.asarray(boundary_valid), color=(150, 150, 150))
    plot.count = 0  # the count printed is the border points', not the boundary samples'
    plot.add(np.asarray(points), np.asarray(valid) & np.asarray(found.hit))
    left = label(visualize.overlay(frame, free, np.asarray(found.uv), np.asarray(found.valid),
                                   np.asarray(found.hit), size=size), "polar border points")
    return np.concatenate([left, label(plot.image(), "bird's-eye (grey: true boundary)", bottom=True)], axis=1)


# --------------------------------------------------------------------------- the run

def make_figures(settings: dict, out: Path, camvid: Path | None, checkpoint: Path | None) -> dict:
    """Write every PNG into ``out``; returns ``{file name: caption}`` and the mask source."""
    from fsjax import border, visualize
    from fsjax.data import synthetic

    out.mkdir(parents=True, exist_ok=True)
    size, model_masks, meta = settings["size"], None, None
    if checkpoint:
        size, model_masks, meta = model_mask_fn(checkpoint)

    def masks(frames, labels):
        return model_masks(np.asarray(frames)) if model_masks else true_masks(labels, size)

    written = {}
    seeds = dropoff_seeds(settings["synthetic"])
    frames, camera, _ = synthetic_frames(seeds, settings["width"], settings["height"])
    rgb, labels = np.asarray(frames.rgb), np.asarray(frames.free)
    free = masks(rgb, labels)
    names = [f"scene {'-'.join(str(p) for p in s)}" for s in seeds]
    if camvid is not None:
        c_names, c_frames, c_labels = camvid_frames(camvid, settings["camvid"])
        visualize.write_png(out / "inputs.png", visualize.input_panels(c_frames[0], labels=True))
        written["inputs.png"] = f"The network's inputs for CamVid val frame {c_names[0]}: RGB and the " \
                                "auxiliary |Sobel X|, |Sobel Y|, |Laplacian| (at frame resolution)."
        c_free = masks(c_frames, c_labels)
        visualize.write_png(out / "grid_camvid.png", grid(
            overlay_tiles(c_frames, c_free, c_labels, c_names, model_masks is not None), 4, settings["tile"]))
        written["grid_camvid.png"] = f"{len(c_names)} CamVid val frames, freespace (Road) tinted green."
    else:
        visualize.write_png(out / "inputs.png", visualize.input_panels(rgb[0], labels=True))
        written["inputs.png"] = "The network's inputs for a synthetic scene (no CamVid given)."
    # The method figures show exact geometry: the true mask of a scene whose drop-off (lower floor
    # or pit) is in view, the one where most polar rays meet a border.
    exact_all = true_masks(labels, size)
    hits = np.asarray(border.border_points(exact_all, "polar", settings["points"]).hit).sum(axis=1)
    surface = np.asarray(frames.surface)[:, settings["height"] // 3:]
    drop_seen = np.isin(surface, (synthetic.LOWER_FLOOR, synthetic.PIT_BOTTOM, synthetic.PIT_WALL)).mean(axis=(1, 2))
    k = int(np.argmax(hits + 10_000 * (drop_seen > 0.02)))
    exact = exact_all[k]
    visualize.write_png(out / "border_methods_frame.png", border_figure(rgb[k], exact, settings["points"]))
    written["border_methods_frame.png"] = (f"Border points of the three methods ({settings['points']} "
                                           f"per frame) on the true mask of synthetic {names[k]} (red: the point met an obstacle "
                                           f"or drop-off, yellow: no return / frame edge).")
    boundary = frames.boundary
    visualize.write_png(out / "pointcloud.png", pointcloud_figure(
        rgb[k], exact, camera, boundary.points[k], boundary.valid[k], settings["points"]))
    written["pointcloud.png"] = (f"{names[k]}: the polar border points of its true mask projected onto "
                                 "the ground (red: points that met an obstacle or drop-off) and the true "
                                 "boundary of the drivable floor (grey).")
    visualize.write_png(out / "grid_synthetic.png", grid(
        overlay_tiles(rgb, free, labels, names, model_masks is not None), 4, settings["tile"]))
    written["grid_synthetic.png"] = (f"{len(seeds)} synthetic test scenes with ledges, downward stairs and "
                                     f"holes (`synthetic:?seed=0`, default camera), freespace tinted green"
                                     + (" (the model's prediction: zero-shot unless it was trained on "
                                        "synthetic scenes)." if model_masks else "."))
    source = (f"model `{checkpoint}` (step {meta.get('step')}, input {size}; magenta: true free outline)"
              if model_masks else f"ground truth (no --checkpoint), model frame {size} x {size}")
    return {"figures": written, "masks": source}


def section(result: dict, out: Path, results: Path, argv, seconds: float) -> str:
    lines = ["## Qualitative figures", "", common.provenance("figures.py", argv) + f" {seconds:.0f} s.",
             "", f"Grid masks: {result['masks']}.", ""]
    for name, caption in result["figures"].items():
        lines += [f"![{name}]({common.relative_link(out / name, results)})", "", caption, ""]
    lines.append("Paper counterparts: the input figure (RGB, Sobel X, Sobel Y, Laplacian), the "
                 "three border methods, the pointcloud in the costmap, and the appendix's frames "
                 "with freespace overlays (its own indoor robot data; here CamVid and synthetic "
                 "indoor scenes).")
    return "\n".join(lines)


def main(argv=None) -> int:
    from fsjax.errors import FsjaxError

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="CI smoke run: small frames, 2 of each")
    parser.add_argument("--camvid", type=Path, default=common.CAMVID,
                        help="CamVid folder (default ../shared/data/camvid); without it the "
                             "CamVid figures are left out")
    parser.add_argument("--checkpoint", type=Path, help="trained model for the masks (default: ground truth)")
    parser.add_argument("--out", type=Path, default=common.FIGURES, help="PNG folder (default experiments/figures)")
    parser.add_argument("--results", nargs="?", const=common.RESULTS, type=Path,
                        help="write the section into this RESULTS.md (default experiments/RESULTS.md)")
    args = parser.parse_args(argv)
    settings = QUICK if args.quick else FULL
    camvid = args.camvid if args.camvid.is_dir() else None
    if camvid is None:
        print(f"figures: {args.camvid}: no CamVid there, leaving out the CamVid figures", file=sys.stderr)
    started = time.perf_counter()
    try:
        result = make_figures(settings, args.out, camvid, args.checkpoint)
    except FsjaxError as error:
        print(f"figures: {error}", file=sys.stderr)
        return 2
    seconds = time.perf_counter() - started
    for name in result["figures"]:
        print(args.out / name)
    if args.results:
        common.write_section(args.results, NAME, section(result, args.out, args.results, argv, seconds))
        print(f"wrote {args.results}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
