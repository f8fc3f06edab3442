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
