"""Training levers: weight EMA (exact resume), warm-up, Lovasz loss, bn_init="data",
precise BN."""

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsjax import checkpoint, train
from fsjax.config import TrainConfig
from fsjax.data.batches import random_batches
from fsjax.errors import FsjaxError
from fsjax.model import BN_EPSILON, FreespaceNet, MobileNetV2Features, init_variables
from helpers import SMALL, jitted_apply, tiny_dataset
from test_train import run_fit

SIZE = SMALL.size


def max_gap(a, b) -> float:
    return max(float(np.max(np.abs(np.asarray(x) - np.asarray(y))))
               for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True))


def leaves_close(a, b, atol=1e-6):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=atol, rtol=0)


def test_ema_resumes_exactly_and_is_what_inference_loads(tmp_path):
    images, labels = tiny_dataset()
    config = TrainConfig(epochs=4, samples_per_epoch=8, batch_size=4, learning_rate=1e-3,
                         eval_every=0, ema=0.9)
    whole = run_fit(tmp_path / "whole", images, labels, config)
    run_fit(tmp_path / "split", images, labels, config, stop_at_step=4)
    resumed = run_fit(tmp_path / "split", images, labels, config, resume=True)
    assert int(resumed.state.step) == 8
    leaves_close(whole.state.params, resumed.state.params)
    leaves_close(whole.state.ema, resumed.state.ema)
    leaves_close(whole.state.opt_state, resumed.state.opt_state)
    _, variables, meta = checkpoint.load_for_inference(tmp_path / "whole")
    assert meta["weights"] == "ema"
    leaves_close(variables, whole.state.ema)
    _, raw, meta = checkpoint.load_for_inference(tmp_path / "whole", ema=False)
    assert meta["weights"] == "trained"
    leaves_close(raw["params"], whole.state.params)
    assert max_gap(variables["params"], raw["params"]) > 1e-5  # the EMA is not the last step's weights


def test_ema_follows_its_recursion():
    images, labels = tiny_dataset()
    # augmentation on, as in the resume test above: the EMA's recursion does not depend on the
    # frames, and the two tests then run one compiled train step
    config = TrainConfig(epochs=2, samples_per_epoch=8, batch_size=4, ema=0.99)
    model_config = SMALL
    state = train.create_train_state(model_config, config)
    assert state.ema is not None and state.ema["params"] is not None
    expected = jax.tree_util.tree_map(np.asarray, train.eval_variables(state))
    step = train.make_train_step(model_config, config)
    batches = random_batches(images, labels, 4, 0, prefetch=0)
    for k in range(3):
        state, _ = step(state, *next(batches))
        decay = min(0.99, (1 + k) / (10 + k))
        current = {"params": state.params, "batch_stats": state.batch_stats}
        expected = jax.tree_util.tree_map(lambda e, v: decay * e + (1 - decay) * np.asarray(v),
                                          expected, current)
    leaves_close(state.ema, expected, atol=1e-6)
    assert float(train.ema_decay(0.99, 0)) == pytest.approx(0.1)
    assert float(train.ema_decay(0.99, 10_000)) == pytest.approx(0.99)
    with pytest.raises(FsjaxError, match="field 'ema' must be in"):
        TrainConfig(ema=1.0)


def test_warmup_multiplies_the_poly_schedule():
    plain = train.poly_schedule(TrainConfig(epochs=10, samples_per_epoch=160, batch_size=16))
    warm = train.poly_schedule(TrainConfig(epochs=10, samples_per_epoch=160, batch_size=16,
                                           warmup_steps=20))
    for step in (0, 5, 19, 20, 55):
        factor = min(1.0, (step + 1) / 20)
        assert float(warm(step)) == pytest.approx(float(plain(step)) * factor, rel=1e-6)


def jaccard_loss_of_mistakes(free, mistakes):
    """1 - IoU_free of the prediction that the mistake set implies (the set function)."""
    predicted = free ^ mistakes
    union = np.sum(free | predicted)
    return 1.0 - np.sum(free & predicted) / union if union else 0.0


def brute_force_lovasz(free, errors):
    """Lovasz extension as an integral over thresholds: sum of Delta({e >= t}) dt."""
    levels = np.concatenate([[0.0], np.unique(errors)])
    return sum((hi - lo) * jaccard_loss_of_mistakes(free, errors >= hi)
               for lo, hi in zip(levels[:-1], levels[1:]))


def test_lovasz_equals_a_brute_force_lovasz_extension():
    rng = np.random.default_rng(0)
    for trial in range(5):
        labels = rng.choice(np.array([0, 1, 255], np.uint8), (1, 2, 4), p=[0.4, 0.4, 0.2])
        logits = rng.normal(0, 2, (1, 2, 4, 2)).astype(np.float32)
        got = float(train.segmentation_loss(jnp.asarray(logits), jnp.asarray(labels), "lovasz"))
        p_free = np.asarray(jax.nn.softmax(logits, -1))[..., 1].reshape(-1).astype(np.float64)
        flat, valid = labels.reshape(-1), labels.reshape(-1) != 255
        free = flat[valid] == 1
        expected = brute_force_lovasz(free, np.abs(free - p_free[valid]))
        assert got == pytest.approx(expected, abs=1e-5), trial
    # at a hard prediction it is 1 - IoU_free, and void pixels weigh nothing
    labels = jnp.array([[[1, 1, 0, 0, 255, 1]]], jnp.uint8)
    logits = jnp.array([[[[-20, 20], [20, -20], [20, -20], [-20, 20], [-20, 20], [-20, 20]]]],
                       jnp.float32)
    assert float(train.lovasz_free(logits, labels)) == pytest.approx(1 - 2 / 4, abs=1e-6)
    both = float(train.segmentation_loss(logits, labels, "ce_lovasz"))
    assert both == pytest.approx(0.5 + float(train.segmentation_loss(logits, labels, "softmax_ce")))
    assert np.isfinite(jax.jit(jax.grad(lambda x: train.lovasz_free(x, labels)))(logits)).all()


def folded(variables, seed=0):
    """``variables`` with every backbone batch norm as a folded TFLite conv loads it: mean 0,
    var 1 - eps, scale 1, bias = the folded conv's bias (random here)."""
    rng = np.random.default_rng(seed)
    params = jax.tree_util.tree_map(np.array, variables["params"])
    stats = jax.tree_util.tree_map(np.array, variables["batch_stats"])
    for path, leaf in jax.tree_util.tree_flatten_with_path(params["backbone"])[0]:
        names = [k.key for k in path]
        if names[-2] == "bn" and names[-1] == "scale":
            p, s = params["backbone"], stats["backbone"]
            for name in names[:-1]:
                p, s = p[name], s[name]
            p["bias"] = rng.normal(0, 0.5, p["bias"].shape).astype(np.float32)
            s["mean"][:] = 0.0
            s["var"][:] = 1.0 - BN_EPSILON
    return {"params": params, "batch_stats": stats}


def backbone_output(config, variables, images, train_mode):
    image, _ = train.model_inputs(jnp.asarray(images, jnp.float32), config)
    backbone = {"params": variables["params"]["backbone"],
                "batch_stats": variables["batch_stats"]["backbone"]}
    net = MobileNetV2Features(config=config)
    if train_mode:
        return jitted_apply(net, train=True, mutable=["batch_stats"])(backbone, image)[0]
    return jitted_apply(net)(backbone, image)


def test_data_bn_init_makes_train_mode_reproduce_the_folded_backbone():
    config = dataclasses.replace(SMALL, size=64)
    variables = folded(init_variables(config, jax.random.PRNGKey(0)))
    images = np.random.default_rng(1).integers(0, 255, (4, 64, 64, 3)).astype(np.float32)
    target = backbone_output(config, variables, images, train_mode=False)
    identity = backbone_output(config, variables, images, train_mode=True)
    initialised = train.data_bn_init(config, variables, [images])
    got = backbone_output(config, initialised, images, train_mode=True)
    scale = float(jnp.max(jnp.abs(target)))
    assert float(jnp.max(jnp.abs(got - target))) < 1e-3 * scale
    assert float(jnp.max(jnp.abs(identity - target))) > 0.1 * scale  # the problem it fixes
    # eval mode is unchanged, and only the backbone's layers moved
    apply = jitted_apply(FreespaceNet(config))
    image, aux = train.model_inputs(jnp.asarray(images), config)
    np.testing.assert_allclose(apply(initialised, image, aux), apply(variables, image, aux),
                               atol=1e-3 * float(jnp.max(jnp.abs(apply(variables, image, aux)))))
    leaves_close(initialised["params"]["head_conv"], variables["params"]["head_conv"], atol=0)


def test_fit_with_bn_init_data_and_warmup_trains(tmp_path):
    images, labels = tiny_dataset()
    config = TrainConfig(epochs=2, samples_per_epoch=8, batch_size=4, eval_every=0,
                         bn_init="data", warmup_steps=2)
    result = run_fit(tmp_path / "run", images, labels, config)
    assert int(result.state.step) == 4
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(result.state.params))


@pytest.mark.parametrize("ema", [0.0, 0.9])
def test_fit_with_precise_bn_saves_the_statistics_of_its_final_weights(tmp_path, ema):
    """precise_bn: the checkpoint inference loads holds precise_batch_stats of the weights it
    holds (the EMA when kept), measured on the first unaugmented training batches."""
    images, labels = tiny_dataset()
    # the train step of the resume tests above (same schedule, augmentation and EMA): one compile
    config = TrainConfig(epochs=4, samples_per_epoch=8, batch_size=4, learning_rate=1e-3,
                         eval_every=0, ema=ema, precise_bn=2)
    result = run_fit(tmp_path / "run", images, labels, config)
    model_config, variables, _ = checkpoint.load_for_inference(tmp_path / "run")
    first = [batch for batch, _ in itertools.islice(
        random_batches(images, labels, config.batch_size, config.seed), 2)]
    expected = train.precise_batch_stats(model_config, variables, first)
    leaves_close(variables["batch_stats"], expected["batch_stats"], atol=1e-5)
    trained = result.state.ema if ema else result.state
    running = trained["batch_stats"] if ema else trained.batch_stats
    assert max_gap(running, variables["batch_stats"]) < 1e-5


@pytest.mark.parametrize("ema", [0.0, 0.9])
def test_freeze_backbone_keeps_the_backbone_as_loaded_and_trains_the_rest(tmp_path, ema):
    """freeze_backbone: after training (precise BN included) the backbone's weights and
    batch-norm statistics are the initial ones, in the trained state and in what inference
    loads; the head's moved."""
    images, labels = tiny_dataset()
    config = TrainConfig(epochs=2, samples_per_epoch=8, batch_size=4, learning_rate=1e-3,
                         eval_every=0, ema=ema, precise_bn=2, freeze_backbone=True)
    initial = jax.tree_util.tree_map(np.asarray, init_variables(SMALL,
                                                                jax.random.PRNGKey(config.seed)))
    result = run_fit(tmp_path / "run", images, labels, config)
    _, loaded, _ = checkpoint.load_for_inference(tmp_path / "run")
    for variables in ({"params": result.state.params, "batch_stats": result.state.batch_stats},
                      loaded):
        for collection in ("params", "batch_stats"):
            # the EMA of an unchanging weight may round by an ulp per step
            assert max_gap(variables[collection]["backbone"], initial[collection]["backbone"]) < 1e-6
            assert max_gap(variables[collection]["head_conv"], initial[collection]["head_conv"]) > 1e-4
    assert max_gap(result.state.params["decoder_conv"], initial["params"]["decoder_conv"]) > 1e-4


def test_freeze_backbone_runs_the_backbone_in_eval_mode_without_gradient():
    config = SMALL
    variables = init_variables(config, jax.random.PRNGKey(0))
    images = np.random.default_rng(1).integers(0, 255, (2, SIZE, SIZE, 3)).astype(np.float32)
    image, aux = train.model_inputs(jnp.asarray(images), config)
    net = FreespaceNet(config)

    def loss(params, freeze):
        logits, _ = net.apply({"params": params, "batch_stats": variables["batch_stats"]}, image, aux,
                              train=True, freeze_backbone=freeze, mutable=["batch_stats"])
        return jnp.mean(logits ** 2)

    gradient = jax.jit(jax.grad(loss), static_argnums=1)
    frozen = gradient(variables["params"], True)
    free = gradient(variables["params"], False)
    assert all(float(jnp.max(jnp.abs(g))) == 0.0 for g in jax.tree_util.tree_leaves(frozen["backbone"]))
    assert max(float(jnp.max(jnp.abs(g))) for g in jax.tree_util.tree_leaves(free["backbone"])) > 0
    assert float(jnp.max(jnp.abs(frozen["head_conv"]["conv"]["kernel"]))) > 0
    _, updates = jitted_apply(net, train=True, freeze_backbone=True, mutable=["batch_stats"])(
        variables, image, aux)
    assert max_gap(updates["batch_stats"]["backbone"], variables["batch_stats"]["backbone"]) == 0.0
    assert max_gap(updates["batch_stats"]["head_conv"], variables["batch_stats"]["head_conv"]) > 0


def test_freeze_backbone_is_a_train_flag():
    from fsjax import recipes
    import argparse

    parser = argparse.ArgumentParser()
    recipes.add_recipe_arguments(parser)
    train_config, _ = recipes.configs_from_args(parser.parse_args(["--freeze-backbone"]), TrainConfig())
    assert train_config.freeze_backbone is True
    train_config, _ = recipes.configs_from_args(parser.parse_args([]), TrainConfig())
    assert train_config.freeze_backbone is False
    with pytest.raises(FsjaxError, match="freeze_backbone"):
        TrainConfig(freeze_backbone="yes")
