"""Named training recipes and the command-line flags that pick and adjust them.

A recipe fixes the fields of :class:`~fsjax.config.TrainConfig` that decide *how* to train
(loss, weight EMA, batch-norm start, warm-up) and the :class:`~fsjax.data.augment.AugmentConfig`;
the budget (epochs, samples, batch, learning rate, seed) stays with the train command's flags.
Flags given beside ``--recipe`` override the preset's fields.

* ``paper`` - exactly the paper's recipe as fsjax trained it before recipes existed (BCE, the
  paper's augmentation, no EMA, folded batch norm as loaded, no warm-up): its ablations stay
  reproducible.
* ``robust`` - the default, for scenes the model never saw: the paper's augmentation plus
  photometric jitter (contrast, gamma, hue/saturation, noise, JPEG) and random-scale crops,
  weight EMA 0.99, bn_init="data", a 20-step warm-up, softmax CE + Lovasz and precise batch
  norm (16 batches) after the last step. Measured (experiments/RESULTS.md, section
  recipe_levers): on a CamVid sequence neither saw, 0.950 +- 0.001 freespace IoU against
  ``paper``'s 0.925 +- 0.005 (seeds 0 and 1; its worse seed 2.0 points above paper's better
  one); +10.0 points on NYU's test rooms after 50 training frames (seed 0).
  ``experiments/recipe_levers.py`` measures each of its levers alone. It also builds the
  cheaper decoder (ModelConfig ``decoder="separable"``, ``feature_upsample="bilinear"``):
  0.949 +- 0.001 on that sequence with a quarter of the multiply-adds (section
  recipe_levers_decoder).

A recipe sets the decoder of the network ``fsjax train`` builds (``Recipe.model``); the
``--decoder`` and ``--feature-upsample`` flags override it. ``paper`` builds the paper's network.

:class:`~fsjax.config.TrainConfig`'s own defaults stay the paper's; the default recipe is
``fsjax train``'s (``DEFAULT_RECIPE``).
"""

from __future__ import annotations

import argparse
import dataclasses

from fsjax.config import BN_INITS, LOSSES, TrainConfig
from fsjax.data.augment import AugmentConfig
from fsjax.errors import FsjaxError
from fsjax.tta import TTA_MODES

# The TrainConfig fields a recipe sets (the rest are the budget, from the train flags).
RECIPE_FIELDS = ("loss", "ema", "bn_init", "warmup_steps", "precise_bn")


@dataclasses.dataclass(frozen=True)
class Recipe:
    train: dict
    augment: AugmentConfig
    model: dict = dataclasses.field(default_factory=dict)  # ModelConfig fields (the decoder)


RECIPES = {
    "paper": Recipe(train={}, augment=AugmentConfig()),
    "robust": Recipe(
        train={"loss": "ce_lovasz", "ema": 0.99, "bn_init": "data", "warmup_steps": 20,
               "precise_bn": 16},
        augment=AugmentConfig(hsv_jitter=True, contrast_std=0.2, gamma_std=0.25, noise_std=6.0,
                              jpeg_prob=0.3, scale_min=1.0, scale_max=1.5),
        model={"decoder": "separable", "feature_upsample": "bilinear"}),
}
# The ModelConfig fields a recipe may set; flags given beside --recipe override them.
MODEL_FIELDS = ("decoder", "feature_upsample")
DEFAULT_RECIPE = "robust"

# Flag -> AugmentConfig field, for the augmentation strengths a user may override.
AUGMENT_FLAGS = {"aug_contrast": "contrast_std", "aug_gamma": "gamma_std",
                 "aug_noise": "noise_std", "aug_jpeg": "jpeg_prob", "aug_scale_max": "scale_max",
                 "aug_hue": "hue_std_deg", "aug_saturation": "saturation_std",
                 "aug_pasta": "pasta_prob"}


def configs(recipe: str, base: TrainConfig, **overrides) -> tuple[TrainConfig, AugmentConfig]:
    """``base`` (the budget) with recipe ``recipe``'s fields, then ``overrides`` applied.

    ``overrides`` are TrainConfig fields (``ema=0.999``) or AugmentConfig fields
    (``contrast_std=0.3``); None values are skipped. Setting a hue or saturation strength
    turns ``hsv_jitter`` on.
    """
    if recipe not in RECIPES:
        raise FsjaxError(f"recipe must be one of {', '.join(RECIPES)}, got {recipe!r}")
    preset = RECIPES[recipe]
    overrides = {k: v for k, v in overrides.items() if v is not None}
    train_fields = {f.name for f in dataclasses.fields(TrainConfig)}
    augment_fields = {f.name for f in dataclasses.fields(AugmentConfig)}
    unknown = sorted(set(overrides) - train_fields - augment_fields)
    if unknown:
        raise FsjaxError(f"recipe: unknown field(s) {', '.join(unknown)}")
    train = dataclasses.replace(base, **{**preset.train, **{k: v for k, v in overrides.items()
                                                            if k in train_fields}})
    augment_values = {k: v for k, v in overrides.items() if k in augment_fields}
    if {"hue_std_deg", "saturation_std"} & set(augment_values):
        augment_values.setdefault("hsv_jitter", True)
    if "scale_max" in augment_values and "scale_min" not in augment_values:
        augment_values["scale_min"] = min(preset.augment.scale_min, augment_values["scale_max"])
    return train, dataclasses.replace(preset.augment, **augment_values)


def model_fields(recipe: str | None, **overrides) -> dict:
    """The ModelConfig fields of ``recipe`` (None: no recipe, ModelConfig's own defaults) with
    ``overrides`` (None values skipped) applied: the decoder a training run builds."""
    preset = {} if recipe is None else dict(RECIPES[recipe].model)
    return {**preset, **{k: v for k, v in overrides.items() if v is not None}}


def add_recipe_arguments(parser: argparse.ArgumentParser) -> None:
    """``fsjax train``'s recipe flags: --recipe and the fields it presets."""
    group = parser.add_argument_group("recipe (flags override the preset's fields)")
    group.add_argument("--recipe", choices=tuple(RECIPES), default=DEFAULT_RECIPE,
                       help=f"named preset (default {DEFAULT_RECIPE}; 'paper' is the paper's recipe)")
    group.add_argument("--loss", choices=LOSSES, help="loss (paper: bce)")
    group.add_argument("--ema", type=float, help="weight EMA decay, 0 = off (0.99 ~ last 100 steps)")
    group.add_argument("--bn-init", choices=BN_INITS,
                       help="batch norm at the start: identity (as loaded) or data (re-estimated)")
    group.add_argument("--warmup-steps", type=int, help="linear learning-rate warm-up steps")
    group.add_argument("--precise-bn", type=int, metavar="BATCHES",
                       help="after the last step, batch-norm statistics re-measured on this many "
                            "unaugmented training batches with the final weights (0 = off)")
    group.add_argument("--freeze-backbone", action="store_true", default=None,
                       help="keep the ImageNet backbone as loaded (eval mode, no gradient): "
                            "only the head and decoder learn (needs --pretrained or --init)")
    for flag, field in AUGMENT_FLAGS.items():
        group.add_argument("--" + flag.replace("_", "-"), type=float, metavar="X",
                           help=f"augmentation: AugmentConfig.{field}")


def configs_from_args(args: argparse.Namespace, base: TrainConfig) -> tuple[TrainConfig, AugmentConfig]:
    """The recipe flags of :func:`add_recipe_arguments` applied to ``base``."""
    overrides = {"loss": args.loss, "ema": args.ema, "bn_init": args.bn_init,
                 "warmup_steps": args.warmup_steps, "precise_bn": args.precise_bn,
                 "freeze_backbone": args.freeze_backbone}
    overrides.update({field: getattr(args, flag) for flag, field in AUGMENT_FLAGS.items()})
    return configs(args.recipe, base, **overrides)


def add_inference_arguments(parser: argparse.ArgumentParser) -> None:
    """``fsjax eval`` / ``infer`` flags: test-time augmentation and the EMA choice."""
    parser.add_argument("--tta", choices=TTA_MODES, default="none",
                        help="test-time augmentation: flip = average with the mirrored frame "
                             "(2x the network's cost; default none)")
    parser.add_argument("--trained-weights", action="store_true",
                        help="use the last step's weights even when the run kept a weight EMA")
