"""fsjax.checks: one rule for whole and positive numbers, and the same words wherever it is
applied (configs, loaders, dataset options, flags)."""

import numpy as np
import pytest

from fsjax import checks, cli
from fsjax.config import CameraConfig, ModelConfig, TrainConfig
from fsjax.data.spec import load_dataset
from fsjax.errors import FsjaxError


def test_check_integer_takes_whole_numbers_of_at_least_the_minimum():
    assert checks.check_integer(3, "x") == 3
    assert type(checks.check_integer(np.int64(3), "x")) is int
    assert checks.check_integer(0, "x", minimum=0) == 0
    for bad in (0, -1, 2.0, True, "3", None):
        with pytest.raises(FsjaxError, match=r"^x must be a positive integer, got "):
            checks.check_integer(bad, "x")
    with pytest.raises(FsjaxError, match=r"^x must be an integer >= 2, got 1$"):
        checks.check_integer(1, "x", minimum=2)
    assert checks.parse_integer(" 7", "x") == 7
    with pytest.raises(FsjaxError, match=r"^x must be a positive integer, got '7.5'$"):
        checks.parse_integer("7.5", "x")


def test_check_positive_takes_finite_numbers_above_zero():
    assert checks.check_positive(2, "x") == 2.0 and checks.parse_positive("0.5", "x") == 0.5
    for bad in (0, -1.0, float("inf"), float("nan"), True, "1"):
        with pytest.raises(FsjaxError, match=r"^x must be a positive number, got "):
            checks.check_positive(bad, "x")


@pytest.mark.parametrize("make, message", [
    (lambda: TrainConfig(batch_size=0), "train config: field 'batch_size' must be a positive integer, got 0"),
    (lambda: TrainConfig(epochs=2.5), "train config: field 'epochs' must be a positive integer, got 2.5"),
    (lambda: TrainConfig(eval_every=-1), "train config: field 'eval_every' must be an integer >= 0, got -1"),
    (lambda: ModelConfig(size=16), "model config: field 'size' must be an integer >= 32, got 16"),
    (lambda: CameraConfig(width=0), "camera config: field 'width' (pixels) must be a positive integer, got 0"),
    (lambda: load_dataset("synthetic:?n=0"), "synthetic: option 'n' must be a positive integer, got '0'"),
    (lambda: load_dataset("synthetic:?seed=x"), "synthetic: option 'seed' must be an integer >= 0, got 'x'"),
])
def test_every_layer_states_the_rule_in_the_same_words(make, message):
    with pytest.raises(FsjaxError) as error:
        make()
    assert str(error.value) == message


def test_flags_state_the_rule_in_the_same_words(capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.build_parser().parse_args(["train", "--data", "d", "--out", "o", "--epochs", "0"])
    assert exit_.value.code == 2
    assert "argument --epochs: must be a positive integer, got '0'" in capsys.readouterr().err
