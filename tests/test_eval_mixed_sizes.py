"""`fsjax eval --data folder:DIR` on frames of mixed sizes: each frame scored at its own size."""

import json

import cv2
import numpy as np

from fsjax import evaluate
from fsjax.cli import main
from fsjax.model import FreespaceNet
from helpers import write_checkpoint
from test_pipeline import MODEL, wired_variables

# (height, width, first flat row): textured above, flat (called free by the wired net) below.
FRAMES = {"a": (48, 64, 30), "b": (60, 90, 20), "c": (48, 64, 40)}


def write_mixed_folder(root):
    rng = np.random.default_rng(0)
    for sub in ("images", "masks"):
        (root / sub).mkdir(parents=True)
    for name, (height, width, flat) in FRAMES.items():
        frame = np.full((height, width, 3), 120, np.uint8)
        frame[:flat] = rng.integers(0, 255, (flat, width, 3))
        mask = np.zeros((height, width), np.uint8)
        mask[flat + 4:] = 255                      # the truth disagrees with the net near the edge
        cv2.imwrite(str(root / "images" / f"{name}.png"), frame)
        cv2.imwrite(str(root / "masks" / f"{name}.png"), mask)


def test_eval_scores_each_frame_at_its_native_size(tmp_path, capsys, monkeypatch):
    data, run = tmp_path / "data", tmp_path / "run"
    write_mixed_folder(data)
    variables = wired_variables()
    write_checkpoint(run, MODEL, variables)
    # One jitted function for the CLI and the expected figures: two compiles (one per size).
    confusion = evaluate.make_confusion_fn(FreespaceNet(MODEL))
    monkeypatch.setattr(evaluate, "make_confusion_fn", lambda model, *rest, **options: confusion)
    rc = main(["eval", "--checkpoint", str(run), "--data", f"folder:{data}", "--json",
               "--batch-size", "1"])
    assert rc == 0
    result = json.loads(capsys.readouterr().out)
    # Expected: every frame alone, at its own size, confusion counts summed.
    total = np.zeros((2, 2, 2), np.int64)  # whole frame, bottom third (region_confusion)
    for name in FRAMES:
        frame = cv2.imread(str(data / "images" / f"{name}.png"))[None, ..., ::-1]
        label = (cv2.imread(str(data / "masks" / f"{name}.png"), cv2.IMREAD_GRAYSCALE) > 0)[None]
        total += np.asarray(confusion(variables, np.ascontiguousarray(frame), label.astype(np.uint8)))
    assert total[0].sum() == sum(h * w for h, w, _ in FRAMES.values())
    expected = evaluate.metrics_from_confusion(total)
    assert result["n_images"] == 3
    assert 0.0 < expected["iou_free"] < 1.0
    for key, value in expected.items():
        assert abs(result[key] - value) < 1e-9, key
