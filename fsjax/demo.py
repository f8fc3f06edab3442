"""``fsjax demo``: the whole system on synthetic scenes, no download — train, score, navigate,
and the shipped indoor model on the same scenes.

Each stage is a library call (:func:`fsjax.train.train_and_evaluate`, :func:`fsjax.evaluate.evaluate`,
:func:`fsjax.infer.run`), so the demo is also a worked example of the Python API.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import sys
import time
from pathlib import Path

from fsjax.errors import FsjaxError

# Each preset keeps its stage inside the time the README promises on 2 CPU cores
# (quick <= 2 min, full <= 10 min).
PRESETS = {
    "quick": {"size": 64, "width": 192, "height": 144, "train": 48, "test": 8, "epochs": 6,
              "batch": 8},
    "full": {"size": 128, "width": 320, "height": 240, "train": 384, "test": 32, "epochs": 8,
             "batch": 8},
}
PRETRAINED_NAME = "mobilenet_v2_1.0_224_quant.tflite"
SHIPPED = "indoor"  # the shipped model the demo also shows (fsjax.models)
PRETRAINED_URL = ("https://github.com/google-coral/test_data/raw/master/"
                  "mobilenet_v2_1.0_224_quant.tflite")


def find_asset(name: str, explicit: str | Path | None = None, flag: str = "--pretrained") -> Path | None:
    """The file ``name``: ``explicit`` (given with ``flag``), else ``$FSJAX_ASSETS/<name>``,
    ``./<name>``, ``~/.cache/fsjax/<name>``; None when there is none. Nothing outside those is
    searched."""
    if explicit:
        if not Path(explicit).is_file():
            raise FsjaxError(f"{explicit}: {flag} file not found")
        return Path(explicit)
    assets = os.environ.get("FSJAX_ASSETS")
    candidates = [Path(assets) / name if assets else None, Path(name), Path.home() / ".cache" / "fsjax" / name]
    return next((c for c in candidates if c is not None and c.is_file()), None)


def find_pretrained(explicit: str | Path | None = None) -> Path | None:
    """The ImageNet TFLite file (:func:`find_asset` of :data:`PRETRAINED_NAME`, ``--pretrained``)."""
    return find_asset(PRETRAINED_NAME, explicit, "--pretrained")


def run(out: str | Path, quick: bool = False, seed: int = 0,
        pretrained: str | Path | None = None) -> dict:
    """Train on rendered scenes, score on held-out ones, run the navigation pipeline.

    Returns the summary (also written to ``OUT/summary.json``): where every output is, the
    held-out mIoU and freespace IoU, the wall time.
    """
    from fsjax import checkpoint, evaluate, infer, train, visualize
    from fsjax.config import ModelConfig, TrainConfig
    from fsjax.data import synthetic
    from fsjax.data.spec import load_dataset
    from fsjax.model import FreespaceNet
    from fsjax.outputs import BAG_NAME, SHEET_NAME

    preset = PRESETS["quick" if quick else "full"]
    out = Path(out)
    run_dir, navigation = out / "model", out / "navigation"
    for stale in (run_dir, navigation):  # a demo always starts over
        shutil.rmtree(stale, ignore_errors=True)
    started = time.perf_counter()
    weights = find_pretrained(pretrained)
    print(f"fsjax demo ({'quick' if quick else 'full'}): {preset['train']} training scenes "
          f"{preset['width']}x{preset['height']}, model {preset['size']}x{preset['size']}, backbone "
          + (f"ImageNet from {weights}" if weights else "from scratch"), file=sys.stderr)
    if weights is None:
        print(f"fsjax demo: no {PRETRAINED_NAME} in $FSJAX_ASSETS, ./ or ~/.cache/fsjax/: the "
              f"backbone trains from scratch (weaker). Get it with\n  curl -LO {PRETRAINED_URL}\n"
              f"and run the demo again in that folder (or pass --pretrained FILE)", file=sys.stderr)

    scenes = f"synthetic:?seed={seed}&width={preset['width']}&height={preset['height']}"
    print("\n== train", file=sys.stderr)
    recipe = TrainConfig(epochs=preset["epochs"], samples_per_epoch=preset["train"],
                         batch_size=preset["batch"], seed=seed, eval_every=0,
                         precise_bn=min(16, preset["train"] // preset["batch"]),
                         # the robust recipe's loss and batch-norm start (its EMA and warm-up need
                         # more steps than the quick preset's 36): measured on the room scenes,
                         # --quick scores mIoU 0.827 with them, 0.710 with the paper's BCE
                         loss="ce_lovasz", bn_init="data",
                         learning_rate=TrainConfig().learning_rate if weights else 1e-3)
    # one checkpoint, after the last step: a demo always starts over, so earlier ones are unused
    recipe = dataclasses.replace(recipe, checkpoint_every=recipe.total_steps)
    train.train_and_evaluate(
        f"{scenes}&n={preset['train']}", run_dir, ModelConfig(size=preset["size"]), recipe,
        val_data=f"{scenes}&n={preset['test']}", pretrained=weights)

    # Held-out scenes (the test split: seeds no training scene uses), scored like CamVid.
    print("\n== evaluate", file=sys.stderr)
    held_out = load_dataset(f"{scenes}&n={preset['test']}&fixed_camera=1", "test")
    model_config, variables, _ = checkpoint.load_for_inference(run_dir)
    metrics = evaluate.evaluate(FreespaceNet(model_config), variables, held_out.frames,
                                held_out.labels)
    frames_dir = synthetic.write_folder(out / "scenes", split="test", seed=seed,
                                        n=preset["test"], width=preset["width"],
                                        height=preset["height"], fixed_camera=True)
    print("\n== navigate", file=sys.stderr)
    navigated = infer.run(infer.InferOptions(checkpoint=str(run_dir), input=str(frames_dir / "images"),
                                             out=str(navigation), pcd=True, bag=True))
    visualize.write_png(out / "inputs.png", visualize.input_panels(held_out.frames[0], labels=True))
    indoor = shipped_model_on(held_out, frames_dir / "images", out / SHIPPED)
    summary = {"out": str(out), "wall_s": round(time.perf_counter() - started, 1),
               "held_out_scenes": metrics["n_images"], "miou": metrics["miou"],
               "iou_free": metrics["iou_free"], "pretrained": str(weights) if weights else None,
               "checkpoint": str(run_dir), "contact_sheet": str(navigation / SHEET_NAME),
               "overlays": str(navigation / "overlays"),
               "pcd": str(navigation / "pcd"), "bag": str(navigation / BAG_NAME),
               "birdseye": str(navigation / "birdseye.png"), "inputs": str(out / "inputs.png"),
               "scenes": str(frames_dir), "navigation": navigated["line"], SHIPPED: indoor}
    checkpoint.write_json(out / "summary.json", summary)
    return summary


def shipped_model_on(held_out, images: Path, out: Path, name: str = SHIPPED) -> dict | None:
    """Shipped model ``name`` (trained on real rooms, not on these) scored on the demo's
    held-out scenes and run through the navigation pipeline on them (its contact sheet in
    ``out``); None when the package ships no model of that name or a folder of that name in
    the working directory stands for it."""
    from fsjax import checkpoint, evaluate, infer, models
    from fsjax.model import FreespaceNet
    from fsjax.outputs import SHEET_NAME

    if models.shipped(name) is None:
        return None
    print(f"\n== the shipped {name!r} model on the same scenes", file=sys.stderr)
    model_config, variables, _ = checkpoint.load_for_inference(name)
    metrics = evaluate.evaluate(FreespaceNet(model_config), variables, held_out.frames,
                                held_out.labels)
    shutil.rmtree(out, ignore_errors=True)
    infer.run(infer.InferOptions(checkpoint=name, input=str(images), out=str(out)))
    return {"name": name, "miou": metrics["miou"], "iou_free": metrics["iou_free"],
            "contact_sheet": str(out / SHEET_NAME)}


def summary_lines(summary: dict) -> list[str]:
    """The demo's closing report, one line per output."""
    lines = [f"\nfsjax demo finished in {summary['wall_s']:.0f} s",
             f"  held-out synthetic scenes: {summary['held_out_scenes']}, mIoU "
             f"{summary['miou']:.3f}, freespace IoU {summary['iou_free']:.3f}",
             f"  navigation: {summary['navigation'].removeprefix('fsjax infer: ')}"]
    keys = ("contact_sheet", "checkpoint", "scenes", "overlays", "birdseye", "pcd", "bag", "inputs")
    lines += [f"  {key.replace('_', ' '):<13} {summary[key]}" for key in keys]
    shipped = summary.get(SHIPPED)
    if shipped:
        lines += [f"  the shipped {shipped['name']!r} model (trained on real rooms) on the same scenes: "
                  f"mIoU {shipped['miou']:.3f}, freespace IoU {shipped['iou_free']:.3f}; "
                  f"contact sheet {shipped['contact_sheet']}",
                  f"  on your own frames: fsjax infer --checkpoint {shipped['name']} --input DIR --out out/"]
    lines.append(f"  {'summary':<13} {Path(summary['out']) / 'summary.json'}")
    return lines
