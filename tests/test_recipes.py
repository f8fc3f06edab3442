"""fsjax.recipes: the named presets, and flags overriding them."""

import argparse
import dataclasses

import pytest

from fsjax import recipes
from fsjax.config import ModelConfig, TrainConfig
from fsjax.data.augment import AugmentConfig
from fsjax.errors import FsjaxError

BUDGET = TrainConfig(epochs=12, samples_per_epoch=368, batch_size=8, seed=3)


def parsed(*flags):
    parser = argparse.ArgumentParser()
    recipes.add_recipe_arguments(parser)
    return parser.parse_args(list(flags))


def test_paper_is_the_paper_recipe_and_keeps_the_budget():
    train, augment = recipes.configs_from_args(parsed("--recipe", "paper"), BUDGET)
    assert train == BUDGET                            # every recipe field at its paper value
    assert augment == AugmentConfig()


def test_robust_sets_every_recipe_field_it_names():
    train, augment = recipes.configs_from_args(parsed("--recipe", "robust"), BUDGET)
    assert (train.loss, train.ema, train.bn_init, train.warmup_steps, train.precise_bn) == \
        ("ce_lovasz", 0.99, "data", 20, 16)
    assert (train.epochs, train.samples_per_epoch, train.batch_size, train.seed) == (12, 368, 8, 3)
    assert augment.hsv_jitter and augment.scale_max == 1.5 and augment.jpeg_prob == 0.3
    assert set(recipes.RECIPES["robust"].train) <= set(recipes.RECIPE_FIELDS)


def test_flags_override_the_preset():
    train, augment = recipes.configs_from_args(
        parsed("--recipe", "robust", "--ema", "0", "--precise-bn", "0", "--aug-scale-max", "1.2"), BUDGET)
    assert (train.ema, train.precise_bn, train.loss) == (0.0, 0, "ce_lovasz")
    assert (augment.scale_min, augment.scale_max) == (1.0, 1.2)
    train, augment = recipes.configs_from_args(parsed("--recipe", "paper", "--aug-hue", "5"), BUDGET)
    assert augment == dataclasses.replace(AugmentConfig(), hsv_jitter=True, hue_std_deg=5.0)


def test_the_default_is_robust():
    # robust beat paper on a CamVid sequence neither saw, by more than the seed spread
    # (experiments/RESULTS.md, section recipe_levers); paper stays one flag away.
    assert recipes.configs_from_args(parsed(), BUDGET) == \
        recipes.configs_from_args(parsed("--recipe", "robust"), BUDGET)
    assert recipes.configs_from_args(parsed(), BUDGET) != \
        recipes.configs_from_args(parsed("--recipe", "paper"), BUDGET)


def test_unknown_recipe_and_field_are_errors():
    with pytest.raises(FsjaxError, match="^recipe must be one of paper, robust"):
        recipes.configs("fast", BUDGET)
    with pytest.raises(FsjaxError, match="unknown field"):
        recipes.configs("paper", BUDGET, momentum=0.9)


def test_the_recipe_picks_the_decoder_fsjax_train_builds():
    from fsjax import cli
    from fsjax.config import ModelConfig

    parser = cli.build_parser()
    built = lambda *flags: cli._model_config_from_args(  # noqa: E731
        args := parser.parse_args(["train", "--data", "x", "--out", "y", *flags]), args.size,
        args.recipe)
    # robust: the cheaper decoder, as good on an unseen CamVid sequence (RESULTS
    # recipe_levers_decoder); paper: the paper's network
    assert (built().decoder, built().feature_upsample) == ("separable", "bilinear")
    assert built("--recipe", "paper") == ModelConfig()
    assert built("--decoder", "paper").decoder == "paper"
    assert built("--decoder", "paper").feature_upsample == "bilinear"
    assert built("--recipe", "paper", "--feature-upsample", "bilinear") == \
        ModelConfig(feature_upsample="bilinear")
    assert set(recipes.RECIPES["robust"].model) <= set(recipes.MODEL_FIELDS)
    # fsjax info (no recipe) describes the paper's network unless told otherwise
    info = parser.parse_args(["info"])
    assert cli._model_config_from_args(info, 224) == ModelConfig()


def test_a_run_continued_keeps_its_decoder_unless_told_otherwise(tmp_path):
    import jax

    from fsjax import cli, model
    from helpers import SMALL, write_checkpoint

    paper = write_checkpoint(tmp_path / "paper", SMALL, model.init_variables(SMALL, jax.random.PRNGKey(0)))
    parser = cli.build_parser()
    built = lambda *flags: cli._train_model_config(  # noqa: E731
        parser.parse_args(["train", "--data", "x", "--size", "32", "--width", "0.25",
                           "--blocks-per-stage", "1", *flags]))
    # a checkpoint trained before the default recipe built the cheaper decoder stays usable
    assert built("--out", str(tmp_path / "new"), "--init", str(paper)) == SMALL
    assert built("--out", str(paper), "--resume") == SMALL
    assert built("--out", str(paper), "--resume", "--decoder", "separable").decoder == "separable"
    # a new run: the recipe's
    fresh = built("--out", str(tmp_path / "new"))
    assert (fresh.decoder, fresh.feature_upsample) == ("separable", "bilinear")
    assert built("--out", str(tmp_path / "new"), "--resume") == fresh  # nothing to resume yet


def test_the_deeplab_network_is_built_without_aux_and_kept_on_init(tmp_path):
    import jax

    from fsjax import cli, model
    from helpers import write_checkpoint

    parser = cli.build_parser()
    built = lambda *flags: cli._train_model_config(  # noqa: E731
        parser.parse_args(["train", "--data", "x", "--size", "32", "--width", "0.25",
                           "--blocks-per-stage", "1", *flags]))
    fresh = built("--out", str(tmp_path / "new"), "--decoder", "deeplab")
    assert (fresh.decoder, fresh.aux) == ("deeplab", False)
    run = write_checkpoint(tmp_path / "deeplab", fresh, model.init_variables(fresh, jax.random.PRNGKey(0)))
    assert built("--out", str(tmp_path / "next"), "--init", str(run)) == fresh
    with pytest.raises(FsjaxError, match="field 'aux'"):
        ModelConfig(decoder="deeplab")
