"""experiments/few_shot.py --quick: both starts train on N frames, the table has every row."""

import json

from helpers import load_experiment


def load():
    return load_experiment("few_shot")


def test_n_is_added_to_the_spec():
    few_shot = load()
    assert few_shot.with_n("nyu:/d?min_floor=0.05", 5) == "nyu:/d?min_floor=0.05&n=5"
    assert few_shot.with_n("nyu:/d", 20) == "nyu:/d?n=20"


def test_init_is_required_outside_quick(capsys):
    assert load().main(["--nyu", "/nonexistent"]) == 2
    assert "--init" in capsys.readouterr().err


def test_quick_run_trains_both_starts_and_resumes(tmp_path):
    few_shot = load()
    results, runs = tmp_path / "RESULTS.md", tmp_path / "runs"
    assert few_shot.main(["--quick", "--runs", str(runs), "--results", str(results)]) == 0
    text = results.read_text()
    assert "<!-- few_shot:begin -->" in text and "| synthetic only | 0 |" in text
    assert "| random init + real | 2 |" in text and "| synthetic + real | 2 |" in text
    scores = json.loads((runs / "scores.json").read_text())
    assert len(scores) == 3 and all(0 <= s["iou_free"] <= 1 for s in scores.values())
    trained = sorted(p.parent.name + "/" + p.name for p in (runs / "1x4b2s32" / "seed0").glob("*/*"))
    assert trained == ["random_init/n2", "synthetic/n2"]
    # the synthetic start really starts from the checkpoint, the other from scratch
    from fsjax import checkpoint

    meta = {start: checkpoint.load_for_inference(runs / "1x4b2s32" / "seed0" / start / "n2")[2]
            for start in ("synthetic", "random_init")}
    assert meta["synthetic"]["init"] == str(runs / "quick_init") and meta["random_init"]["init"] is None
    stamp = (runs / "scores.json").stat().st_mtime_ns
    assert few_shot.main(["--quick", "--runs", str(runs), "--results", str(results)]) == 0
    assert (runs / "scores.json").stat().st_mtime_ns == stamp  # cached: nothing retrained


def test_another_test_set_is_scored_without_retraining(tmp_path):
    """--test-data scores the same runs on another set: new cache entries, no new training."""
    few_shot = load()
    results, runs = tmp_path / "RESULTS.md", tmp_path / "runs"
    assert few_shot.main(["--quick", "--runs", str(runs), "--results", str(results)]) == 0
    trained = sorted((runs / "1x4b2s32").rglob("*"))
    stamps = {p: p.stat().st_mtime_ns for p in trained if p.is_file()}
    other = "synthetic:?seed=9&width=64&height=48&n=4"
    argv = ["--quick", "--runs", str(runs), "--results", str(results), "--test-data", other]
    assert few_shot.main(argv) == 0
    scores = json.loads((runs / "scores.json").read_text())
    assert len(scores) == 6 and sum(key.endswith(other) for key in scores) == 3
    assert f"test split of `{other}`" in results.read_text()
    assert {p: p.stat().st_mtime_ns for p in trained if p.is_file()} == stamps
