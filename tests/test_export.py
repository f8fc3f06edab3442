"""StableHLO and ONNX exports compute what the JAX model computes."""

import json

import jax
import numpy as np
import pytest

from conftest import require_module
from fsjax import cli, export, model
from fsjax.bench import random_inputs
from fsjax.config import ModelConfig
from fsjax.errors import FsjaxError
from helpers import write_checkpoint

CONFIG = ModelConfig(size=32)


@pytest.fixture(scope="module")
def variables():
    """Random weights and batch-norm statistics away from their initial values."""
    initial = model.init_variables(CONFIG, jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    return {"params": jax.tree_util.tree_map(
                lambda x: np.asarray(x + 0.05 * rng.standard_normal(x.shape), np.float32), initial["params"]),
            "batch_stats": jax.tree_util.tree_map(
                lambda x: np.abs(x + 0.2 * rng.standard_normal(x.shape)).astype(np.float32),
                initial["batch_stats"])}


@pytest.fixture(scope="module")
def inputs():
    return random_inputs(CONFIG, 2)


def _expected(config, variables, inputs):
    return np.asarray(jax.jit(model.inference_fn(config, variables))(*inputs))


def test_stablehlo_round_trip(variables, inputs):
    data = export.export_stablehlo(CONFIG, variables, batch=2)
    got = np.asarray(export.load_stablehlo(data)(*inputs))
    expected = _expected(CONFIG, variables, inputs)
    assert got.shape == (2, 32, 32, 2) and np.abs(expected).max() > 0.1
    np.testing.assert_allclose(got, expected, atol=1e-5, rtol=1e-5)


def test_onnx_runtime_equals_jax_with_and_without_the_relu6_rewrite(variables, inputs):
    require_module("jax2onnx", extra="export")
    require_module("onnxruntime", extra="export")
    expected = _expected(CONFIG, variables, inputs)
    for rewrite in (False, True):
        proto = export.export_onnx(CONFIG, variables, batch=2, relu6_as_relu=rewrite)
        ops = {node.op_type for node in proto.graph.node}
        assert {"Conv", "ConvTranspose"} <= ops  # native layers, not the XLA:CPU formulations
        assert ("Clip" in ops) != rewrite  # the rewrite replaces ReLU6's clip by two ReLUs
        got = export.run_onnx(export.onnx_session(proto.SerializeToString()), *inputs)
        np.testing.assert_allclose(got, expected, atol=1e-4 * np.abs(expected).max(), rtol=1e-4)


def test_onnx_export_is_float32_only(variables):
    with pytest.raises(FsjaxError, match="float32"):
        export.export_onnx(ModelConfig(size=32, dtype="bfloat16"), variables)


def test_cli_export_stablehlo_from_a_checkpoint(tmp_path, variables, inputs, capsys):
    write_checkpoint(tmp_path / "run", CONFIG, variables)
    out = tmp_path / "model.stablehlo"
    code = cli.main(["export", "--checkpoint", str(tmp_path / "run"), "--format", "stablehlo",
                     "--out", str(out), "--batch-size", "2"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["inputs"] == {"image": [2, 32, 32, 3], "aux": [2, 16, 16, 3]}
    got = np.asarray(export.load_stablehlo(out.read_bytes())(*inputs))
    np.testing.assert_allclose(got, _expected(CONFIG, variables, inputs), atol=1e-5, rtol=1e-5)


def test_cli_export_reports_user_mistakes(tmp_path, capsys):
    code = cli.main(["export", "--checkpoint", str(tmp_path / "nothing"), "--format", "onnx",
                     "--out", str(tmp_path / "m.onnx")])
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fsjax: error:") and "nothing" in err and len(err.splitlines()) == 1
