"""fsjax.stages: every convolution belongs to one stage, and the stages chained are the network."""

import jax
import numpy as np
import pytest

from fsjax import bench, model, stages
from fsjax.config import ModelConfig
from helpers import SMALL

LIGHT = ModelConfig(size=64, width=0.5, blocks_per_stage=1, decoder="separable",
                    feature_upsample="bilinear")
DEEPLAB = ModelConfig(size=64, aux=False, width=0.5, blocks_per_stage=1, decoder="deeplab")
CONFIGS = {"paper": ModelConfig(), "small": SMALL, "light-decoder": LIGHT,
           "no-aux-no-pyramid": ModelConfig(size=64, aux=False, pyramid=False, width=0.5),
           "deeplab": ModelConfig(size=512, aux=False, decoder="deeplab"), "small-deeplab": DEEPLAB}


@pytest.mark.parametrize("name", CONFIGS)
def test_stage_multiply_adds_sum_to_the_flop_count(name):
    config = CONFIGS[name]
    rows = stages.stage_macs(config)
    layers = model.layer_macs(config)
    owned = [path for r in rows for path in r["layers"]]
    assert 2 * sum(r["macs"] for r in rows) == model.count_flops(config), \
        f"convolutions in no stage: {sorted(set(layers) - set(owned))}"
    assert sorted(owned) == sorted(layers), "each convolution in exactly one stage"
    assert all(r["macs"] > 0 for r in rows if r["stage"] not in ("concatenate", "resize_logits"))


def test_stages_follow_the_config():
    names = [s.name for s in stages.stages(ModelConfig())]
    assert names[:2] == ["backbone/stem", "backbone/block_0"] and names[-1] == "upsample_logits"
    assert sum(n.startswith("backbone/block_") for n in names) == 13
    assert {"pyramid/branch_d4", "pyramid/fuse", "aux_conv", "concatenate"} <= set(names)
    small = [s.name for s in stages.stages(ModelConfig(size=64, aux=False, pyramid=False, blocks_per_stage=1))]
    assert sum(n.startswith("backbone/block_") for n in small) == 5 and "head_block_1" not in small
    assert not any(n.startswith(("pyramid", "aux")) or n == "concatenate" for n in small)
    deeplab = stages.stages(ModelConfig(aux=False, decoder="deeplab"))
    assert sum(s.name.startswith("backbone/block_") for s in deeplab) == 17
    assert [s.output for s in deeplab if s.name == "backbone/block_2"] == [("x", "low")]
    assert [s.name for s in deeplab][-3:] == ["head", "classifier", "resize_logits"]


@pytest.mark.parametrize("config", [SMALL, ModelConfig(size=32, aux=False, pyramid=False, width=0.25,
                                                       blocks_per_stage=1), LIGHT, DEEPLAB],
                         ids=["small", "no-branches", "light-decoder", "deeplab"])
def test_chained_stages_compute_the_network(config):
    # the seeds and batch of time_stages: its compiled stages are the same programs
    variables = model.init_variables(config, jax.random.PRNGKey(0))
    image, aux = bench.random_inputs(config, 1, seed=0)
    runs, chained = stages.chain(config, variables, image, aux)
    logits = jax.jit(model.inference_fn(config, variables))(image, aux)
    assert chained.shape == (1, config.size, config.size, 2)
    np.testing.assert_allclose(np.asarray(chained), np.asarray(logits), atol=1e-5)
    assert [stage.name for stage, _, _ in runs] == [s.name for s in stages.stages(config)]


def test_time_stages_times_every_stage():
    variables = model.init_variables(SMALL, jax.random.PRNGKey(0))
    timed = stages.time_stages(SMALL, variables, repeats=2)
    assert list(timed["seconds"]) == [s.name for s in stages.stages(SMALL)]
    assert all(s > 0 for s in timed["seconds"].values()) and timed["network_s"] > 0
    assert timed["max_abs_diff"] <= 1e-5
