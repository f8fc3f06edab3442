"""experiments/ (ablation, runtime, figures, stage_times, position_prior, sim_to_real_figure,
common): the --quick runs, their tables, pictures and RESULTS.md sections (written into tmp_path,
never into the repository's)."""

import dataclasses
import json
import math

import cv2
import numpy as np
import pytest

from fsjax.data.dataset import Dataset

from helpers import load_experiment as load
from helpers import random_variables, write_checkpoint


@pytest.fixture(scope="module")
def common():
    return load("common")


def test_sections_replace_only_their_own_part(common, tmp_path):
    results = tmp_path / "RESULTS.md"
    results.write_text("# results\n\nkept text\n")
    common.write_section(results, "alpha", "first")
    common.write_section(results, "beta", "other")
    common.write_section(results, "alpha", "second")
    text = results.read_text()
    assert text.startswith("# results") and "kept text" in text and "other" in text
    assert text.count("<!-- alpha:begin -->") == 1 and "second" in text and "first" not in text
    assert text.index("alpha:begin") < text.index("beta:begin")  # replaced in place
    line = common.provenance("x.py", ["--quick", "a b"])
    assert "`python experiments/x.py --quick 'a b'`" in line and "Commit: `" in line and "UTC" in line
    assert common.relative_link(tmp_path / "figs" / "a.png", results) == "figs/a.png"


def test_ablation_tables_mean_and_spread():
    ablation = load("ablation")
    rows = [{"variant": v, "seed": s, "steps": 3, "train_s": 1.0, "camvid_miou": 0.5 + 0.2 * s,
             "camvid_iou_free": 0.4, "synthetic_miou": 0.3, "synthetic_iou_free": 0.2}
            for v, _, _ in ablation.VARIANTS for s in (0, 1)]
    costs = {v: {"params": 8.26e6, "flops": 8.8e9, "latency_ms": 12.0} for v, _, _ in ablation.VARIANTS}
    table = ablation.summary_table(rows, costs)
    full = next(line for line in table.splitlines() if line.startswith("| full |"))
    # mean of 50 % and 70 %, sample standard deviation 14.1 %
    assert "| 60.0 ± 14.1 | 40.0 ± 0.0 |" in full and "| 8.26 | 8.80 | 12.0 |" in full
    assert len(ablation.seed_table(rows).splitlines()) == 2 + 8


def test_ablation_quick_trains_and_scores(camvid_dir, tmp_path, capsys):
    ablation = load("ablation")
    from fsjax import model
    from fsjax.config import ModelConfig

    results, out = tmp_path / "RESULTS.md", tmp_path / "ablation.json"
    assert ablation.main(["--quick", "--variants", "neither", "--camvid", str(camvid_dir),
                          "--results", str(results), "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    (row,) = data["rows"]
    assert row["variant"] == "neither" and row["steps"] == 1 and row["seed"] == 0
    for key in ("camvid_miou", "camvid_iou_free", "synthetic_miou", "synthetic_iou_free"):
        assert 0.0 <= row[key] <= 1.0
    cost = data["costs"]["neither"]
    quick = ModelConfig(size=32, width=0.25, blocks_per_stage=1, aux=False, pyramid=False)
    assert cost["params"] == model.count_params(model.abstract_variables(quick)["params"])
    assert cost["latency_ms"] > 0
    assert cost["flops"] == model.count_flops(dataclasses.replace(quick, size=224))
    text = results.read_text()
    assert "<!-- ablation:begin -->" in text and "| neither | no | no | 1 |" in text
    assert "ablation.py --quick" in text and "94.9 %" in text
    assert "| neither | no | no |" in capsys.readouterr().out


def test_ablation_missing_camvid_is_a_clear_error(tmp_path, capsys):
    ablation = load("ablation")
    assert ablation.main(["--quick", "--camvid", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err
    assert "nowhere" in err and "--camvid" in err

    with pytest.raises(SystemExit) as exited:  # the small network has no pretrained backbone
        ablation.main(["--quick", "--pretrained", str(tmp_path / "any.tflite")])
    assert exited.value.code == 2 and "--pretrained" in capsys.readouterr().err


def test_runtime_quick_tables(tmp_path, capsys):
    runtime = load("runtime")
    results, out = tmp_path / "RESULTS.md", tmp_path / "runtime.json"
    # float32 only: the bfloat16 compile is the slow part, and the same code path
    assert runtime.main(["--quick", "--sizes", "32", "--dtypes", "float32", "--results",
                         str(results), "--json", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert [(r["size"], r["dtype"]) for r in rows] == [(32, "float32")]
    assert all(math.isfinite(r["median_ms"]) and 0 < r["min_ms"] <= r["median_ms"] for r in rows)
    text = results.read_text()
    assert "<!-- runtime:begin -->" in text and "| Jetson TX2 CPU (paper) | 277 |" in text
    assert "| GTX 1080Ti (paper) | FP32 | – | 21 | 38 |" in text  # the 32 column has no paper figure
    printed = capsys.readouterr().out
    assert "(fsjax, 32)" in printed and "(fsjax) | float32 |" in printed


def test_stage_times_chain_reproduces_the_network(capsys):
    from fsjax import stages
    from fsjax.config import ModelConfig

    stage_times = load("stage_times")
    assert stage_times.main(["--size", "32", "--repeats", "2", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["max_abs_diff"] <= 1e-4  # the stages, chained, are the network
    assert [r["stage"] for r in result["layers"]] == [s.name for s in stages.stages(ModelConfig(size=32))]
    assert all(r["ms"] > 0 for r in result["layers"]) and result["network_ms"] > 0
    assert stage_times.main(["--size", "32", "--repeats", "1"]) == 0
    assert "| pyramid/branch_d4 |" in capsys.readouterr().out
    assert stage_times.main(["--size", "33"]) == 2
    assert "size" in capsys.readouterr().err


def test_figures_quick_writes_pngs(camvid_dir, tmp_path):
    figures = load("figures")
    out, results = tmp_path / "figs", tmp_path / "RESULTS.md"
    assert figures.main(["--quick", "--camvid", str(camvid_dir), "--out", str(out),
                         "--results", str(results)]) == 0
    names = ("inputs.png", "grid_camvid.png", "border_methods_frame.png", "pointcloud.png",
             "grid_synthetic.png")
    q = figures.QUICK
    images = {name: cv2.imread(str(out / name)) for name in names}
    assert all(image is not None and image.std() > 5 for image in images.values())
    assert images["inputs.png"].shape == (360, 4 * 480, 3)  # a CamVid frame and 3 gradient panels
    assert images["border_methods_frame.png"].shape == (q["height"], 3 * q["width"], 3)
    assert images["pointcloud.png"].shape == (q["height"], q["width"] + q["height"], 3)
    text = results.read_text()
    assert all(f"![{name}](figs/{name})" in text for name in names)
    assert "ground truth" in text


def test_dropoff_seeds_have_dropoffs():
    figures = load("figures")
    from fsjax.data import synthetic

    seeds = figures.dropoff_seeds(3)
    assert len(set(seeds)) == 3
    for seed in seeds:
        scene, _ = synthetic.sample_scene(seed)
        assert bool(scene.drop_valid) or bool(scene.hole_valid.any())


def test_position_prior_scores_a_fixed_mask_like_fsjax_eval(tmp_path, capsys):
    prior = load("position_prior")
    labels = np.zeros((3, 12, 8), np.uint8)
    labels[:, 8:] = 1                                   # free: the bottom third
    labels[0, 8:, :2] = 255                             # unlabelled in one frame
    frequency = prior.free_frequency(labels)
    assert frequency[8:].min() == 1.0 and frequency[:8].max() == 0.0
    mask = prior.prior_mask(frequency, 24, 16, 0.5)     # resized to another frame size
    assert mask[17:].all() and not mask[:15].any()
    everywhere = prior.prior_mask(np.ones((12, 8), np.float32), 24, 16, 0.5)
    assert not everywhere[:8].any() and everywhere[8:].all()  # the cropped top third: never free
    frame_labels = np.zeros((2, 24, 16), np.uint8)
    frame_labels[:, 16:] = 1
    half = Dataset(np.zeros((2, 24, 16, 3), np.uint8), frame_labels, ("a", "b"), "t")
    exact = prior.score(frequency, [half], 0.5)
    assert exact["iou_free"] > 0.85 and exact["false_free"] < 0.05
    frame_labels = frame_labels.copy()
    frame_labels[1] = 0                                  # the second frame: no floor at all
    wrong = prior.score(frequency, [Dataset(half.frames, frame_labels, ("a", "b"), "t")], 0.5)
    assert wrong["iou_free"] < 0.6 * exact["iou_free"] and wrong["false_free_bottom"] > 0.4
    assert prior.main(["--data", f"folder:{tmp_path}/missing"]) == 2
    assert "position_prior:" in capsys.readouterr().err


def test_sim_to_real_figure_colours_each_kind_of_error(tmp_path, capsys):
    figure = load("sim_to_real_figure")
    frame = np.full((2, 4, 3), 100, np.uint8)
    labels = np.array([[1, 1, 0, 0], [255, 255, 1, 0]], np.uint8)
    free = np.array([[1, 0, 1, 0], [1, 0, 0, 0]], bool)
    out = figure.error_overlay(frame, free, labels).astype(int)
    red, green, blue = out[0, 2], out[0, 0], out[0, 1]         # false free, correct, missed
    assert red[0] > 150 > red[1] and green[1] > 130 > green[0] and blue[2] > 150 > blue[0]
    np.testing.assert_array_equal(out[1, :2], frame[1, :2])    # unlabelled: untouched
    np.testing.assert_array_equal(out[0, 3], frame[0, 3])      # a true obstacle called one
    assert figure.frame_iou(free, labels) == pytest.approx(1 / 4)   # 1 hit; 1 false, 2 missed
    assert figure.spread(3, 10) == [0, 4, 9] and figure.spread(5, 2) == [0, 1]
    assert figure.main(["--data", "synthetic:?n=2", "--model", "no-path", "--out",
                        str(tmp_path / "x.png")]) == 2
    assert figure.main(["--data", "synthetic:?n=2", "--model", f"a={tmp_path}/none", "--out",
                        str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "NAME=CHECKPOINT" in err[0] and "none" in err[1]


@pytest.fixture(scope="module")
def random_run(tmp_path_factory):
    """A `fsjax train --out` folder with random weights of the small network (logits not
    saturated)."""
    from helpers import SMALL

    return write_checkpoint(tmp_path_factory.mktemp("run"), SMALL, random_variables(SMALL))


def test_free_threshold_curve_meets_fsjax_eval_at_one_half(random_run, capsys):
    from fsjax import evaluate
    from fsjax.data.spec import load_dataset_by_size

    run = random_run
    spec = "synthetic:?n=5&width=64&height=48"
    thresholds = (0.05, 0.5, 0.95)
    script = load("free_threshold")
    rows = script.curve(str(run), load_dataset_by_size(spec, "test"), thresholds, batch_size=2)
    plain = evaluate.evaluate_checkpoint(run, spec, "test")
    for name in ("iou_free", "false_free", "false_free_bottom", "recall_free"):
        assert rows[1][name] == pytest.approx(plain[name]), name
    recall = [r["recall_free"] for r in rows]
    false_free = [r["false_free"] for r in rows]
    assert recall[0] >= recall[1] >= recall[2] and false_free[0] >= false_free[1] >= false_free[2]
    assert recall[0] > recall[2]                       # the threshold moves the operating point
    assert script.main(["--data", spec, "--model", f"a={run}", "--thresholds", "0.5", "1"]) == 2
    assert script.main(["--data", spec, "--model", "a"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "--thresholds 1" in err[0] and "NAME=CHECKPOINT" in err[1]


def test_self_training_labels_only_where_the_model_is_sure(random_run, capsys):
    from fsjax import load_predictor, preprocess
    from fsjax.data.dataset import FREE, IGNORE, OBSTACLE
    from fsjax.data.spec import load_dataset

    script = load("self_training")
    frames = load_dataset("synthetic:?n=3&width=64&height=48", "test").frames
    halves = script.pseudo_labels(str(random_run), frames, 0.5, 0.5, batch_size=2)
    predicted = np.asarray(load_predictor(random_run)(frames))
    top = preprocess.crop_top(48, preprocess.DEFAULT_KEEP)   # rows the network never sees
    assert (halves[:, :top] == IGNORE).all()
    np.testing.assert_array_equal(halves[:, top:] == FREE, predicted[:, top:] == 1)
    sure = script.pseudo_labels(str(random_run), frames, 0.6, 0.4, batch_size=2)
    assert (sure != IGNORE).sum() < (halves != IGNORE).sum()      # fewer pixels, the same calls
    np.testing.assert_array_equal(sure[sure != IGNORE], halves[sure != IGNORE])
    truth = np.where(halves == IGNORE, OBSTACLE, halves).astype(np.uint8)
    truth[:, -1] = IGNORE
    checked = script.agreement(halves, truth)
    assert checked["free_precision"] == 1.0 and checked["obstacle_precision"] == 1.0
    small, small_labels = script.resized(frames, halves, 24, 32)
    assert small.shape == (3, 24, 32, 3) and set(np.unique(small_labels)) <= {FREE, OBSTACLE, IGNORE}
    assert script.main(["--init", str(random_run), "--unlabelled", "synthetic:?n=2", "--out",
                        str(random_run / "x"), "--free-above", "0.3", "--obstacle-below", "0.6"]) == 2
    assert script.main(["--init", str(random_run), "--unlabelled", "folder:/no/such", "--out",
                        str(random_run / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "--obstacle-below" in err[0] and "/no/such" in err[1]  # a dataset's lines: its problems


def test_decoder_options_table_reads_the_lever_scores(tmp_path, capsys):
    decoder_options = load("decoder_options")
    scores = tmp_path / "scores.json"
    scores.write_text(json.dumps({"camvid:x?holdout=A|1x4b2s32|robust_light|0": {"iou_free": 0.9},
                                  "camvid:x?holdout=A|1x4b2s32|robust_light|1": {"iou_free": 0.8},
                                  "camvid:x?holdout=A|1x4b2s32|robust|0": {"iou_free": 0.95}}))
    results = tmp_path / "RESULTS.md"
    assert decoder_options.main(["--quick", "--scores", str(scores), "--results", str(results)]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| ")][1:]
    assert [row.split(" | ")[0] for row in rows] == \
        ["| paper", "| separable decoder", "| bilinear upsampling", "| light (both)"]
    assert rows[0].endswith("| 1.00x | 95.0 (1 seed) |") and rows[1].endswith("| - |")
    assert rows[3].endswith("| 85.0 ± 7.1 (2 seeds) |")
    macs = [float(row.split(" | ")[4].rstrip(" M").replace(",", "")) for row in rows]
    assert macs[3] < min(macs[1], macs[2]) <= max(macs[1], macs[2]) < macs[0]
    assert "<!-- decoder_options:begin -->" in results.read_text()


def test_teacher_dropoffs_scores_a_model_as_fsjax_eval_does(random_run, capsys):
    from fsjax import evaluate

    spec = "synthetic:?n=3&width=64&height=48"
    script = load("teacher_dropoffs")
    script.main(["--data", spec, "--min-confidence", "--checkpoint", str(random_run)])
    line = capsys.readouterr().out.strip().splitlines()[-1]
    plain = evaluate.evaluate_checkpoint(random_run, spec, "test")
    assert line.startswith(f"model {random_run}: IoU free {plain['iou_free']:.3f}  "
                           f"false free {plain['false_free']:.3f}  false free on drop-offs"), line


def test_average_weights_writes_the_mean_of_the_runs(tmp_path, capsys):
    from fsjax.checkpoint import load_for_inference
    from fsjax.config import ModelConfig

    average = load("average_weights")
    config = ModelConfig(size=32, width=0.25, blocks_per_stage=1, aux=False, pyramid=False)
    trees = [random_variables(config, seed=s, stats_noise=0.1) for s in (0, 1)]
    runs = [write_checkpoint(tmp_path / f"run{s}", config, v) for s, v in enumerate(trees)]
    assert average.main([str(tmp_path / "mean"), *map(str, runs)]) == 0
    saved_config, saved, _ = load_for_inference(tmp_path / "mean")
    assert saved_config == config
    import jax
    for got, a, b in zip(*(jax.tree_util.tree_leaves(t) for t in (saved, *trees))):
        np.testing.assert_allclose(got, (np.asarray(a) + np.asarray(b)) / 2, rtol=1e-6, atol=1e-7)
    other = write_checkpoint(tmp_path / "wide", dataclasses.replace(config, width=0.5),
                             random_variables(dataclasses.replace(config, width=0.5)))
    with pytest.raises(SystemExit) as exit_info:
        average.main([str(tmp_path / "refused"), str(runs[0]), str(other)])
    assert exit_info.value.code == 2 and "model config differs" in capsys.readouterr().err
    assert not (tmp_path / "refused").exists()
