"""experiments/border_methods.py: the --quick run, its table, RESULTS.md section and plot."""

import math

import cv2
import pytest

from helpers import load_experiment


@pytest.fixture(scope="module")
def script():
    return load_experiment("border_methods")


def test_quick_run_prints_a_table_with_sane_numbers(script, capsys):
    assert script.main(["--quick", "--scenes", "2", "--points", "16"]) == 0
    out = capsys.readouterr().out
    lines = [line for line in out.splitlines() if line.startswith("| true")]
    assert len(lines) == 3 and {line.split("|")[2].strip() for line in lines} == set(script.METHODS)
    # Four scenes: in the room scenes a polar ray often meets a wall or furniture face above its
    # foot (projected metres behind it), so two scenes' median is one frame's luck (measured:
    # 51 cm over 2 scenes, 7.4 cm over 4; vertical 38.6 / 3.0 cm).
    rows = script.run(4, 0, 160, 120, ("polar",), (16,))
    (row,) = rows
    assert 0 < row["coverage"] <= 1 and row["points"] > 0
    # With true masks, border points land near the true boundary: the median error is a few
    # pixel footprints, not metres.
    assert math.isfinite(row["error_median_cm"]) and row["error_median_cm"] < 20


def test_explain_counts_where_the_far_points_are(script):
    rows = script.explain(3, 0, 160, 120, script.METHODS, n=16)
    assert [r["method"] for r in rows] == list(script.METHODS)
    for r in rows:
        assert 0 <= r["far_bottom"] <= r["far"] <= r["points"] and r["points"] > 0
        assert 0 <= r["false_free_bottom"] <= r["false_free"] <= r["points"]
        assert sum(r["far_shows"].values()) == r["far"]
    contour = rows[-1]
    # true masks: contour points are free pixels on the upper floor, never past a drop-off
    assert contour["false_free"] == 0 and set(contour["far_shows"]) <= {"free"}
    text = script.explanation(rows, 3, 16)
    assert f"contour: {contour['far']} of {contour['points']} points" in text


def test_results_section_and_plot(script, tmp_path):
    rows = [{"masks": masks, "method": method, "points_per_frame": n, "coverage": 0.1 * i,
             "error_median_cm": 2.0 + i, "error_p95_cm": 9.0, "false_free": 0.01,
             "false_free_points": 1, "points": 100, "boundary_samples": 1000}
            for masks in ("true", "model") for i, method in enumerate(script.METHODS)
            for n in (16, 32)]
    results = tmp_path / "RESULTS.md"
    results.write_text("# results\n\nother section\n")
    script.write_results(script.section(rows, "python experiments/border_methods.py", "x", 1.0), results)
    script.write_results(script.section(rows[:2], "python experiments/border_methods.py", "y", 1.0), results)
    text = results.read_text()
    assert text.startswith("# results") and "other section" in text
    assert text.count(script.BEGIN) == 1 and "(y;" in text and "| model | vertical | 16 |" not in text
    figure = tmp_path / "plot.png"
    script.plot(rows, figure)
    image = cv2.imread(str(figure))
    assert image is not None and image.shape == (400, 1380, 3) and image.min() < 100


def test_cli_eval_nav_json_and_flag_errors(capsys):
    import json

    from fsjax.cli import main

    assert main(["eval-nav", "--scenes", "1", "--width", "96", "--height", "72", "--points", "8",
                 "--methods", "vertical", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    (row,) = result["rows"]
    assert row["masks"] == "true" and row["method"] == "vertical" and row["points_per_frame"] == 8
    for bad in (["--methods", "radial"], ["--points", "1"]):
        with pytest.raises(SystemExit) as exit_:
            main(["eval-nav", *bad])
        assert exit_.value.code == 2 and bad[0] in capsys.readouterr().err
