"""Training: loss decreases, the poly schedule, exact resume, the loss masks void."""

import dataclasses
import json

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsjax import checkpoint, train
from fsjax.cli import main
from fsjax.config import TrainConfig, to_dict
from fsjax.data.augment import AugmentConfig
from fsjax.data.batches import random_batches
from fsjax.errors import FsjaxError
from helpers import SMALL, SMALL_FLAGS, jitted_apply, tiny_dataset



def run_fit(out, images, labels, train_config, stop_at_step=None, resume=False):
    return train.fit(SMALL, train_config, images, labels, out,
                     batches=lambda start: random_batches(images, labels, train_config.batch_size,
                                                          train_config.seed, start_step=start),
                     resume=resume, stop_at_step=stop_at_step)


def test_poly_schedule_equals_the_formula():
    config = TrainConfig(epochs=1000, samples_per_epoch=200, batch_size=16)
    schedule = train.poly_schedule(config)
    spe = config.steps_per_epoch
    assert spe == 12
    for epoch in (0, 1, 10, 500, 999):
        expected = 0.0006 * ((1000 - epoch) / 1000) ** 0.9
        for step in (epoch * spe, epoch * spe + spe - 1):
            assert float(schedule(step)) == pytest.approx(expected, rel=1e-6)
    assert float(schedule(1000 * spe)) == 0.0


def test_loss_ignores_void_and_bce_matches_keras_definition():
    logits = jnp.array([[[[2.0, -1.0], [0.5, 0.5], [9.0, -9.0]]]])
    labels = jnp.array([[[0, 1, 255]]], jnp.uint8)
    p = np.asarray(jax.nn.softmax(logits[0, 0, :2]))
    y = np.array([[1, 0], [0, 1]], np.float64)
    expected = np.mean(-np.mean(y * np.log(p) + (1 - y) * np.log(1 - p), axis=-1))
    assert float(train.segmentation_loss(logits, labels, "bce")) == pytest.approx(expected, rel=1e-5)
    ce = np.mean(-np.log(np.take_along_axis(p, np.array([[0], [1]]), axis=1)))
    assert float(train.segmentation_loss(logits, labels, "softmax_ce")) == pytest.approx(ce, rel=1e-5)
    # the void pixel's huge logit makes no difference
    changed = logits.at[0, 0, 2].set(jnp.array([-50.0, 50.0]))
    assert float(train.segmentation_loss(changed, labels)) == pytest.approx(expected, rel=1e-5)


def test_a_few_steps_lower_the_loss(tmp_path):
    images, labels = tiny_dataset()
    config = TrainConfig(epochs=10, samples_per_epoch=12, batch_size=4, learning_rate=1e-3,
                         augment=False, checkpoint_every=1000)
    state = train.create_train_state(SMALL, config)
    step = train.make_train_step(SMALL, config)
    # float32 frames, as the session's tiny run trains on: the same compiled step serves both
    batches = random_batches(images.astype(np.float32), labels, 4, 0, prefetch=0)
    losses = []
    for _ in range(15):
        state, metrics = step(state, *next(batches))
        losses.append(float(metrics["loss"]))
    assert np.mean(losses[-3:]) < 0.7 * np.mean(losses[:3]), losses


def _saved_run(out, train_config, **meta):
    meta = {"model_config": to_dict(SMALL), "train_config": to_dict(train_config),
            "augment_config": to_dict(AugmentConfig()), **meta}
    checkpoint.save(checkpoint.manager(out / checkpoint.LAST, keep=1), 3,
                    {"x": np.zeros(2, np.float32)}, meta)


def test_resume_lists_every_differing_model_train_and_augment_field(tmp_path):
    config = TrainConfig(epochs=2, samples_per_epoch=4, batch_size=2, eval_every=0)
    _saved_run(tmp_path, config)
    model = dataclasses.replace(SMALL, aux=False)
    other = dataclasses.replace(config, learning_rate=1e-3, keep=7)  # keep may change
    augment = AugmentConfig(flip_prob=0.0)
    images, labels = np.zeros((2, 32, 32, 3), np.uint8), np.zeros((2, 32, 32), np.uint8)
    expected = ["model field 'aux': checkpoint True, requested False",
                "train field 'learning_rate': checkpoint 0.0006, requested 0.001",
                "augment field 'flip_prob': checkpoint 0.5, requested 0.0"]
    for resume in (lambda: checkpoint.check_resume(tmp_path / checkpoint.LAST, model, other,
                                                   augment),
                   lambda: train.fit(model, other, images, labels, tmp_path, resume=True,
                                     augment_config=augment)):
        with pytest.raises(FsjaxError, match="cannot resume") as error:
            resume()
        listed = str(error.value).split("configuration: ")[1].split("; resume with")[0]
        assert listed.split("; ") == expected
    assert checkpoint.check_resume(tmp_path / checkpoint.LAST, SMALL,
                                   dataclasses.replace(config, keep=7), AugmentConfig()) == 3


def test_resume_of_a_run_that_stored_no_augment_config(tmp_path):
    config = TrainConfig(epochs=2)
    _saved_run(tmp_path, config, augment_config=None)
    assert checkpoint.check_resume(tmp_path / checkpoint.LAST, SMALL, config,
                                   AugmentConfig(flip_prob=0.0)) == 3


def test_resume_continues_exactly(tmp_path):
    images, labels = tiny_dataset()
    config = TrainConfig(epochs=4, samples_per_epoch=8, batch_size=4, learning_rate=1e-3,
                         checkpoint_every=0, eval_every=0)  # augmentation on: its keys must resume too
    whole = run_fit(tmp_path / "whole", images, labels, config)
    assert int(whole.state.step) == config.total_steps == 8
    run_fit(tmp_path / "split", images, labels, config, stop_at_step=4)
    resumed = run_fit(tmp_path / "split", images, labels, config, resume=True)
    assert int(resumed.state.step) == 8
    for a, b in zip(jax.tree_util.tree_leaves(whole.state.params),
                    jax.tree_util.tree_leaves(resumed.state.params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6, rtol=0)
    for a, b in zip(jax.tree_util.tree_leaves(whole.state.opt_state),
                    jax.tree_util.tree_leaves(resumed.state.opt_state)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6, rtol=0)


def write_folder_dataset(root, n=6, height=48, width=64):
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    rng = np.random.default_rng(3)
    for i in range(n):
        frame = rng.integers(0, 90, (height, width, 3)).astype(np.uint8)
        mask = np.zeros((height, width), np.uint8)
        row = int(rng.integers(height // 2, height - 4))
        frame[row:] = rng.integers(160, 255, (height - row, width, 3))
        mask[row:] = 255
        cv2.imwrite(str(root / "images" / f"f{i}.png"), frame)
        cv2.imwrite(str(root / "masks" / f"f{i}.png"), mask)


def test_cli_train_then_eval_json(tmp_path, capsys):
    data = tmp_path / "data"
    write_folder_dataset(data)
    out = tmp_path / "run"
    rc = main(["train", "--data", f"folder:{data}", "--out", str(out), "--epochs", "2",
               "--samples-per-epoch", "4", "--batch-size", "2", *SMALL_FLAGS])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["steps"] == 4
    assert (out / checkpoint.BEST).is_dir() and (out / "metrics.jsonl").is_file()
    assert list((out / "tensorboard").iterdir())
    rc = main(["eval", "--checkpoint", str(out), "--data", f"folder:{data}", "--json"])
    assert rc == 0
    result = json.loads(capsys.readouterr().out)
    assert set(result) == {"miou", "iou_free", "iou_obstacle", "pixel_acc", "precision_free",
                           "recall_free", "false_free", "false_free_bottom", "n_images",
                           "runtime", "precision"}
    assert result["n_images"] == 6
    assert (result["runtime"], result["precision"]) == ("jax", "float32")
    assert all(0.0 <= result[k] <= 1.0 for k in result
               if k not in ("n_images", "runtime", "precision"))
    # a second, non-resume run into the same folder refuses instead of mixing runs
    rc = main(["train", "--data", f"folder:{data}", "--out", str(out), "--epochs", "2",
               "--samples-per-epoch", "4", "--batch-size", "2", *SMALL_FLAGS])
    assert rc == 2
    assert "--resume" in capsys.readouterr().err


# bfloat16 training (`--dtype bfloat16`) follows the float32 trajectory: 8 steps on one fixed
# batch from the same init, the loss per step within BF16_LOSS_GAP x the starting loss of
# float32's, and it falls as float32's does. The gap is absolute: the loss falls ~25x in 8 steps,
# and near the end a relative gap measures bfloat16's 3 significant digits, not divergence
# (measured: at most 0.025 x the starting loss, at step 4 of 8).
BF16_LOSS_GAP = 0.05
BF16_STEPS = 8


def test_bfloat16_training_follows_the_float32_trajectory():
    images, labels = tiny_dataset(n=8)
    train_config = TrainConfig(batch_size=8, augment=False, learning_rate=6e-4)
    losses = {}
    for dtype in ("float32", "bfloat16"):
        config = dataclasses.replace(SMALL, dtype=dtype)
        state = train.create_train_state(config, train_config)  # same seed: same init
        step = train.make_train_step(config, train_config)
        losses[dtype] = []
        for _ in range(BF16_STEPS):
            state, metrics = step(state, images, labels)
            losses[dtype].append(float(metrics["loss"]))
    f32, bf16 = np.asarray(losses["float32"]), np.asarray(losses["bfloat16"])
    print("float32", np.round(f32, 4), "bfloat16", np.round(bf16, 4))
    assert np.all(np.isfinite(bf16))
    np.testing.assert_allclose(bf16, f32, rtol=0, atol=BF16_LOSS_GAP * f32[0])
    assert bf16[-1] < 0.7 * bf16[0] and f32[-1] < 0.7 * f32[0]


def test_fit_from_python_logs_and_stops_on_a_nan_gradient(tmp_path):
    """The library's fit, without the CLI: metrics.jsonl and TensorBoard by default, metrics
    fetched every log_every steps, and a NaN stops the run before it is checkpointed."""
    from fsjax.errors import FsjaxError

    images, labels = tiny_dataset()
    config = TrainConfig(epochs=1, samples_per_epoch=24, batch_size=4, augment=False,
                         checkpoint_every=2)
    poisoned = images.astype(np.float32)
    seen = []

    def batches(start):  # steps 1-3 clean, then a frame of NaNs: the gradient becomes NaN
        for step in range(start, 100):
            frames = poisoned[:4].copy()
            if step >= 3:
                frames[0, 0, 0, 0] = np.nan
            yield jnp.asarray(frames), jnp.asarray(labels[:4])

    with pytest.raises(FsjaxError, match=r"step 4: the (loss|gradient) became nan"):
        train.fit(SMALL, config, images, labels, tmp_path, batches=batches,
                  log_every=2, progress=False, on_step=lambda step, values: seen.append(step))
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [1, 2, 3] and seen == [1, 2, 3]
    assert all(np.isfinite(r["loss"]) and np.isfinite(r["grad_norm"]) for r in records)
    assert any((tmp_path / "tensorboard").iterdir())
    assert checkpoint.manager(tmp_path / checkpoint.LAST, keep=5).latest_step() == 2


def test_precise_batch_stats_make_eval_mode_compute_train_mode_on_those_frames():
    """After precise BN on one batch, eval mode (running statistics) on that batch computes
    what train mode (its batch statistics) computes; the training-time running averages do not."""
    from fsjax import model

    images, _ = tiny_dataset(n=4)
    config = SMALL
    variables = model.init_variables(config, jax.random.PRNGKey(1))
    net = model.FreespaceNet(config)
    image, aux = train.model_inputs(jnp.asarray(images, jnp.float32), config)
    train_mode, _ = jitted_apply(net, train=True, mutable=["batch_stats"])(variables, image, aux)
    eval_mode = jitted_apply(net)
    scale = float(jnp.max(jnp.abs(train_mode)))
    assert float(jnp.max(jnp.abs(eval_mode(variables, image, aux) - train_mode))) > 0.1 * scale
    precise = train.precise_batch_stats(config, variables, [images])
    np.testing.assert_allclose(eval_mode(precise, image, aux), train_mode, atol=1e-3 * scale)
    # the weights are untouched, every layer's statistics replaced
    assert jax.tree_util.tree_all(jax.tree_util.tree_map(
        lambda a, b: bool(np.array_equal(a, b)), precise["params"], variables["params"]))
    changed = jax.tree_util.tree_map(lambda a, b: not np.allclose(a, b), precise["batch_stats"],
                                     variables["batch_stats"])
    assert all(jax.tree_util.tree_leaves(changed))
