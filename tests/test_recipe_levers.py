"""experiments/recipe_levers.py --quick: trains, scores the held-out group, writes its table."""

import json

from helpers import load_experiment


def load():
    return load_experiment("recipe_levers")


def test_lever_table_mean_spread_and_difference():
    levers = load()
    rows = [dict(lever=lever, seed=s, iou_free=value + 0.02 * s, miou=0.5, false_free=0.1,
                 false_free_bottom=0.2) for lever, value in (("paper", 0.80), ("ema_0.99", 0.85))
            for s in (0, 1)]
    table = levers.summary_table(rows)
    assert "| paper | 2 | 81.0 ± 1.4 |" in table and "| +0.0 |" in table
    assert "| ema_0.99 | 2 | 86.0 ± 1.4 | 50.0 ± 0.0 | 10.0 ± 0.0 | 20.0 ± 0.0 | +5.0 |" in table


def test_quick_run_trains_scores_and_resumes(tmp_path, capsys):
    levers = load()
    results, runs = tmp_path / "RESULTS.md", tmp_path / "runs"
    assert levers.main(["--quick", "--levers", "paper", "tta_flip", "--runs", str(runs),
                        "--results", str(results)]) == 0
    text = results.read_text()
    assert "<!-- recipe_levers:begin -->" in text and "| paper | 1 |" in text and "| tta_flip | 1 |" in text
    scores = json.loads((runs / "scores.json").read_text())
    assert len(scores) == 2 and all(0 <= s["false_free_bottom"] <= 1 for s in scores.values())
    # tta_flip re-scores the paper run: one training folder
    assert [p.name for p in (runs / "1x4b2s32").iterdir()] == ["paper"]
    assert levers.main(["--quick", "--levers", "paper", "--runs", str(runs),
                        "--results", str(results)]) == 0  # cached: nothing retrained
