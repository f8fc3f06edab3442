"""Metrics on hand-made masks equal hand-computed values; mapping back to the frame."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsjax import evaluate


def test_confusion_and_metrics_on_a_hand_made_mask():
    label = np.array([[1, 1, 0, 0],
                      [1, 1, 0, 255]], np.uint8)
    pred = np.array([[1, 0, 0, 1],
                     [1, 1, 0, 1]], np.uint8)
    matrix = np.asarray(evaluate.confusion_matrix(pred, label))
    # true free: 4 pixels, 3 predicted free; true obstacle: 3 pixels (one void ignored), 1 predicted free
    np.testing.assert_array_equal(matrix, [[2, 1], [1, 3]])
    m = evaluate.metrics_from_confusion(matrix)
    assert m["iou_free"] == pytest.approx(3 / 5)
    assert m["iou_obstacle"] == pytest.approx(2 / 4)
    assert m["miou"] == pytest.approx((3 / 5 + 2 / 4) / 2)
    assert m["pixel_acc"] == pytest.approx(5 / 7)
    assert m["precision_free"] == pytest.approx(3 / 4)
    assert m["recall_free"] == pytest.approx(3 / 4)


def test_perfect_prediction_scores_one():
    rng = np.random.default_rng(0)
    label = rng.integers(0, 2, (3, 8, 8)).astype(np.uint8)
    m = evaluate.metrics_from_confusion(evaluate.confusion_matrix(label, label))
    assert all(m[name] == 1.0 for name in evaluate.METRIC_NAMES)


def test_confusion_is_jittable_and_batched():
    rng = np.random.default_rng(1)
    label = rng.choice(np.array([0, 1, 255], np.uint8), (4, 16, 16))
    pred = rng.integers(0, 2, (4, 16, 16)).astype(np.uint8)
    whole = jax.jit(evaluate.confusion_matrix)(pred, label)
    parts = sum(np.asarray(evaluate.confusion_matrix(pred[i], label[i])) for i in range(4))
    np.testing.assert_array_equal(whole, parts)
    assert int(np.asarray(whole).sum()) == int(np.sum(label != 255))


def test_logits_map_back_to_the_bottom_two_thirds_of_the_frame():
    # free (channel 1 high) in the left half of the model frame
    logits = jnp.zeros((1, 32, 32, 2)).at[:, :, :16, 1].set(5.0).at[:, :, 16:, 0].set(5.0)
    free = np.asarray(evaluate.logits_to_frame(logits, (360, 480)))
    assert free.shape == (1, 360, 480)
    assert not free[0, :120].any(), "the top third is never free"
    assert free[0, 120:, :236].all() and not free[0, 120:, 244:].any()


def test_false_free_rates_on_a_constructed_case():
    # 6 rows: the bottom third is rows 4-5. Obstacle pixels: 12 in rows 0-3 (2 predicted free),
    # 6 in rows 4-5 (3 predicted free); a void pixel predicted free counts nowhere.
    label = np.ones((6, 4), np.uint8)
    label[0:3] = 0
    label[4, :] = 0
    label[5, :2] = 0
    label[5, 3] = 255
    pred = np.ones((6, 4), np.uint8)
    pred[0:3] = 0
    pred[0, :2] = 1                    # 2 false free above the bottom third
    pred[4, :2] = 0                    # of row 4's 4 obstacles, 2 false free
    pred[5, 0] = 0                     # of row 5's 2 obstacles, 1 false free
    counts = np.asarray(evaluate.region_confusion(pred, label))
    np.testing.assert_array_equal(counts[1], [[3, 3], [0, 1]])
    m = evaluate.metrics_from_confusion(counts)
    assert m["false_free"] == pytest.approx((2 + 3) / (12 + 6))
    assert m["false_free_bottom"] == pytest.approx(3 / 6)
    assert m["iou_free"] == pytest.approx(5 / (5 + 5))  # the (2,2,2) form keeps the old metrics
    assert evaluate.metrics_from_confusion(np.zeros((2, 2, 2)))["false_free_bottom"] == 0.0


def test_eval_json_prints_the_false_free_rates(tmp_path, capsys, tiny_run):
    import json

    from fsjax.cli import main
    from test_holdout import write_folder

    write_folder(tmp_path / "data", ["a_1", "a_2"], size=(48, 64))
    for tta in ("none", "flip"):
        assert main(["eval", "--checkpoint", str(tiny_run.folder), "--data",
                     f"folder:{tmp_path / 'data'}", "--json", "--tta", tta]) == 0
        printed = json.loads(capsys.readouterr().out)
        assert 0 <= printed["false_free"] <= 1 and 0 <= printed["false_free_bottom"] <= 1


def test_flip_tta_averages_the_mirrored_frame():
    from fsjax import tta
    from fsjax.model import FreespaceNet, init_variables
    from helpers import SMALL as config

    model = FreespaceNet(config)
    variables = init_variables(config, jax.random.PRNGKey(3))
    # jitted (op by op, each of the network's operations would compile on its own), with the
    # weights an argument (as constants, XLA would fold them at compile time)
    jitted = jax.jit(lambda v, frames, mode: tta.frame_logits(model, v, frames, mode), static_argnums=2)
    frame_logits = lambda frames, mode: jitted(variables, frames, mode)  # noqa: E731
    frames = jnp.asarray(np.random.default_rng(0).integers(0, 255, (2, 24, 40, 3)), jnp.uint8)
    plain = frame_logits(frames, "none")
    mirror = frame_logits(frames[:, :, ::-1], "none")
    flipped = np.exp(np.asarray(frame_logits(frames, "flip")))
    expected = (jax.nn.softmax(plain, -1) + jax.nn.softmax(mirror[:, :, ::-1], -1)) / 2
    np.testing.assert_allclose(flipped, expected, atol=1e-6)
    assert not np.allclose(flipped, jax.nn.softmax(plain, -1), atol=1e-3)  # the mirror counts
    # a flip-averaged prediction is mirror-symmetric: the mirrored frame gives the mirrored map
    again = np.exp(np.asarray(frame_logits(frames[:, :, ::-1], "flip")))
    np.testing.assert_allclose(again[:, :, ::-1], flipped, atol=1e-5)