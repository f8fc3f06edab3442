"""FreespaceNet: shapes at the paper's sizes, size and FLOPs, gradients, ablation switches."""


import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import SMALL, float64_network, jit_plain
from fsjax import model, ops
from fsjax.config import ModelConfig, from_dict, to_dict
from fsjax.errors import FsjaxError


@pytest.mark.parametrize("size", [224, 512, 768])
def test_output_shapes_at_paper_sizes(size):
    config = ModelConfig(size=size)
    image, aux = model.input_shapes(config, batch=2)
    variables = model.abstract_variables(config)
    logits = jax.eval_shape(model.FreespaceNet(config).apply, variables, image, aux)
    assert logits.shape == (2, size, size, 2)
    assert logits.dtype == jnp.float32


@pytest.mark.parametrize("aux,pyramid", [(True, True), (False, True), (True, False), (False, False)])
def test_ablations_build_and_shrink(aux, pyramid):
    config = ModelConfig(size=224, aux=aux, pyramid=pyramid)
    variables = model.abstract_variables(config)
    image, aux_input = model.input_shapes(config)
    logits = jax.eval_shape(model.FreespaceNet(config).apply, variables, image, aux_input)
    assert logits.shape == (1, 224, 224, 2)
    names = set(variables["params"])
    assert ("aux_conv" in names) == aux
    assert ("pyramid" in names) == pyramid


def test_paper_size_and_flops():
    config = ModelConfig(size=224)
    params = model.count_params(model.abstract_variables(config)["params"])
    flops = model.count_flops(config)
    assert abs(params - 8.26e6) / 8.26e6 < 0.01, params
    assert abs(flops - 8.8e9) / 8.8e9 < 0.02, flops
    # the figures README.md's table prints, to its printed precision
    assert params == 8_258_116
    assert round(flops / 1e9, 2) == 8.76 and round(flops / 2e9, 2) == 4.38
    assert round(model.count_flops(ModelConfig(size=512)) / 1e9, 2) == 45.79
    assert round(model.count_flops(ModelConfig(size=768)) / 1e9, 2) == 103.02
    # FLOPs grow with the pixel count; parameters do not change with the input size
    assert model.count_flops(ModelConfig(size=448)) == pytest.approx(4 * flops, rel=0.01)
    assert model.count_params(model.abstract_variables(ModelConfig(size=512))["params"]) == params


def test_width_rounds_channels_as_keras_mobilenet_v2():
    # Keras MobileNetV2(alpha=0.35): stem 16, block 0 8, block 1 8, the 320-channel layer 112
    assert [model.channels(c, 0.35) for c in (32, 16, 24, 320)] == [16, 8, 8, 112]
    assert [model.channels(c, 0.5) for c in (32, 96, 160)] == [16, 48, 80]
    assert all(model.channels(c) == c for c in (16, 24, 32, 64, 96, 128, 160, 256))


@pytest.mark.parametrize("width, blocks_per_stage", [(0.5, 0), (1.0, 1), (0.25, 1)])
def test_a_smaller_network_keeps_the_shapes_and_costs_less(width, blocks_per_stage):
    paper = ModelConfig(size=224)
    small = ModelConfig(size=224, width=width, blocks_per_stage=blocks_per_stage)
    variables = model.abstract_variables(small)
    image, aux = model.input_shapes(small, batch=2)
    logits = jax.eval_shape(model.FreespaceNet(small).apply, variables, image, aux)
    assert logits.shape == (2, 224, 224, 2)
    blocks = [k for k in variables["params"]["backbone"] if k.startswith("block_")]
    heads = [k for k in variables["params"] if k.startswith("head_block_")]
    assert (len(blocks), len(heads)) == ((5, 1) if blocks_per_stage == 1 else (13, 2))
    assert variables["params"]["decoder_conv"]["kernel"].shape[-1] == model.channels(256, width)
    # the decoder at stride 4 is most of the work: fewer blocks save a little, width most
    assert model.count_flops(small) < (0.6 if width < 1 else 0.99) * model.count_flops(paper)
    assert (model.count_params(variables["params"])
            < model.count_params(model.abstract_variables(paper)["params"]))
    assert not small.is_full_size and paper.is_full_size


def test_pretrained_weights_refuse_a_smaller_network(tmp_path, capsys):
    from fsjax.cli import main

    weights = tmp_path / "weights.tflite"
    weights.write_bytes(b"not read: the architecture is refused first")
    rc = main(["train", "--data", "synthetic:?n=2", "--out", str(tmp_path / "run"), "--width", "0.5",
               "--pretrained", str(weights)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "full-size network only" in err[0] and "width 0.5" in err[0]


def test_gradients_reach_every_parameter():
    config = ModelConfig(size=64)
    variables = model.init_variables(config, jax.random.PRNGKey(0))
    key_image, key_mask = jax.random.split(jax.random.PRNGKey(1))
    image = jax.random.uniform(key_image, (2, 64, 64, 3), minval=-1, maxval=1)
    aux = jax.random.uniform(key_mask, (2, 32, 32, 3), minval=-1, maxval=1)
    target = (jnp.arange(64)[None, :, None] > 32).astype(jnp.int32) * jnp.ones((2, 64, 64), jnp.int32)

    def loss(params):
        logits, _ = model.FreespaceNet(config).apply(
            {"params": params, "batch_stats": variables["batch_stats"]}, image, aux, train=True,
            mutable=["batch_stats"])
        logp = jax.nn.log_softmax(logits)
        return -jnp.mean(jnp.take_along_axis(logp, target[..., None], axis=-1))

    grads = jax.jit(jax.grad(loss))(variables["params"])
    flat = jax.tree_util.tree_flatten_with_path(grads)[0]
    dead = [jax.tree_util.keystr(path) for path, g in flat if not np.any(np.asarray(g) != 0)]
    assert not dead, f"no gradient reaches: {dead}"
    assert all(np.all(np.isfinite(np.asarray(g))) for _, g in flat)


def test_initialisation_is_flaxs_at_the_configs_own_size():
    # init_variables initialises at the smallest size, for any config size: its values must be
    # Flax's own initialisation on an input of the config's size, bit for bit
    config = dataclasses.replace(SMALL, size=64)
    image, aux = model.input_shapes(config, 2)
    own = jax.jit(lambda key: model.FreespaceNet(config).init(
        key, jnp.zeros(image.shape), None if aux is None else jnp.zeros(aux.shape)))(jax.random.PRNGKey(7))
    ours = model.init_variables(config, jax.random.PRNGKey(7))
    assert jax.tree_util.tree_structure(ours) == jax.tree_util.tree_structure(own)
    for (path, got), want in zip(jax.tree_util.tree_leaves_with_path(ours), jax.tree_util.tree_leaves(own)):
        np.testing.assert_array_equal(got, want, err_msg=jax.tree_util.keystr(path))


def test_fast_kernels_and_relu6_rewrite_do_not_change_the_function():
    base = ModelConfig(size=32)
    variables = model.init_variables(base, jax.random.PRNGKey(0))
    image = jax.random.uniform(jax.random.PRNGKey(2), (1, 32, 32, 3), minval=-1, maxval=1)
    aux = jax.random.uniform(jax.random.PRNGKey(3), (1, 16, 16, 3), minval=-1, maxval=1)

    def apply(config, kernels="fast"):  # jitted: one compile per variant, not per operation
        jit = jit_plain if kernels == "xla" else jax.jit
        return jit(model.FreespaceNet(config, kernels).apply)(variables, image, aux)

    reference = apply(base, kernels="xla")
    for config in (base, ModelConfig(size=32, relu6_as_relu=True)):
        np.testing.assert_allclose(apply(config), reference, atol=1e-4, rtol=1e-4)
    bf16 = apply(ModelConfig(size=32, dtype="bfloat16"))
    assert bf16.dtype == jnp.float32
    np.testing.assert_allclose(bf16, reference, atol=0.15 * float(jnp.max(jnp.abs(reference))) + 0.1)


def test_transposed_convs_start_as_bilinear_upsampling():
    kernel = model.bilinear_kernel(8, 2, 2)
    assert kernel.shape == (8, 8, 2, 2)
    np.testing.assert_array_equal(kernel[:, :, 0, 1], 0)
    # the initializer computes the same values in the program, also for in != out channels
    for shape in ((8, 8, 2, 2), (8, 8, 3, 5), (8, 8, 5, 3)):
        np.testing.assert_array_equal(jax.jit(model.bilinear_init, static_argnums=1)(None, shape),
                                      model.bilinear_kernel(*shape[1:]))
    # a constant map stays constant away from the border after 4x bilinear upsampling
    x = jnp.ones((1, 6, 6, 2))
    up = model.Upsample4(2)
    variables = jax.jit(up.init)(jax.random.PRNGKey(0), x)
    apply = jax.jit(up.apply)
    y = apply(variables, x)
    assert y.shape == (1, 24, 24, 2)
    np.testing.assert_allclose(y[0, 4:-4, 4:-4], 1.0, atol=1e-6)
    # a ramp stays a ramp (linear interpolation), slope divided by the factor
    ramp = jnp.broadcast_to(jnp.arange(6, dtype=jnp.float32)[None, None, :, None], (1, 6, 6, 2))
    row = apply(variables, ramp)[0, 12, 4:-4, 0]
    np.testing.assert_allclose(np.diff(row), 0.25, atol=1e-5)


def test_freespace_map_and_probabilities():
    logits = jnp.array([[[[2.0, 1.0], [0.0, 3.0]]]])
    np.testing.assert_array_equal(model.freespace_map(logits), [[[0, 1]]])
    probs = model.probabilities(logits)
    np.testing.assert_allclose(probs.sum(-1), 1.0, atol=1e-6)
    assert float(probs[0, 0, 1, 1]) > 0.9


def test_config_validation_and_round_trip():
    config = ModelConfig(size=512, aux=False, dtype="bfloat16")
    assert from_dict(ModelConfig, to_dict(config)) == config
    with pytest.raises(FsjaxError, match="size"):
        ModelConfig(size=100)
    with pytest.raises(FsjaxError, match="dtype"):
        ModelConfig(dtype="float16")
    small = ModelConfig(size=64, width=0.5, blocks_per_stage=1)
    assert from_dict(ModelConfig, to_dict(small)) == small
    assert from_dict(ModelConfig, {"size": 64}) == ModelConfig(size=64)  # older checkpoints
    with pytest.raises(FsjaxError, match="field 'width'"):
        ModelConfig(width=0)
    with pytest.raises(FsjaxError, match="field 'blocks_per_stage'"):
        ModelConfig(blocks_per_stage=-1)
    with pytest.raises(FsjaxError, match="colour"):
        from_dict(ModelConfig, {"colour": 1})
    with pytest.raises(FsjaxError, match="aux"):
        from_dict(ModelConfig, {"aux": "yes"})
    light = ModelConfig(decoder="separable", feature_upsample="bilinear")
    assert from_dict(ModelConfig, to_dict(light)) == light and not light.is_paper_decoder
    assert ModelConfig().is_paper_decoder
    with pytest.raises(FsjaxError, match="field 'decoder' must be one of paper, separable"):
        ModelConfig(decoder="dense")
    with pytest.raises(FsjaxError, match="field 'feature_upsample'"):
        from_dict(ModelConfig, {"feature_upsample": "nearest"})


@pytest.mark.parametrize("decoder,upsample", [("separable", "transposed"), ("paper", "bilinear"),
                                              ("separable", "bilinear")])
def test_cheaper_decoders_keep_the_shapes_and_cost_less(decoder, upsample):
    paper = ModelConfig(size=224)
    light = ModelConfig(size=224, decoder=decoder, feature_upsample=upsample)
    variables = model.abstract_variables(light)
    image, aux = model.input_shapes(light, batch=2)
    assert jax.eval_shape(model.FreespaceNet(light).apply, variables, image, aux).shape == \
        (2, 224, 224, 2)
    params, macs, paper_macs = variables["params"], model.layer_macs(light), model.layer_macs(paper)
    if decoder == "separable":
        assert params["decoder_depthwise"]["kernel"].shape == (3, 3, 1, 384)
        assert params["decoder_conv"]["kernel"].shape == (1, 1, 384, 256)
        decoder_macs = macs["decoder_depthwise"] + macs["decoder_conv"]
        # 9 * 384 + 384 * 256 per pixel against 9 * 384 * 256
        assert decoder_macs / paper_macs["decoder_conv"] == pytest.approx((9 + 256) / (9 * 256))
    else:
        assert params["decoder_conv"]["kernel"].shape == (3, 3, 384, 256)
    # bilinear upsampling has no parameters and costs two small matrix products
    assert ("upsample_features" in params) == (upsample == "transposed")
    if upsample == "bilinear":
        assert macs["upsample_features"] < paper_macs["upsample_features"] / 50
    assert model.count_flops(light) < model.count_flops(paper)
    assert model.count_params(params) < model.count_params(model.abstract_variables(paper)["params"])


def test_bilinear_feature_upsampling_is_the_learned_one_at_its_initialisation():
    x = jax.random.normal(jax.random.PRNGKey(3), (1, 5, 6, 8))
    learned = model.Upsample4(8, model.select_kernels("xla"))
    y = learned.apply(learned.init(jax.random.PRNGKey(0), x), x)
    np.testing.assert_allclose(model.BilinearUpsample4().apply({}, x), y, atol=1e-5)


def test_kernels_are_chosen_by_backend_and_overridable(monkeypatch):
    monkeypatch.delenv("FSJAX_KERNELS", raising=False)
    assert model.select_kernels() is model.FAST_KERNELS  # these tests run on the CPU
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert model.select_kernels() is model.XLA_KERNELS
    assert model.select_kernels("fast") is model.FAST_KERNELS
    monkeypatch.setenv("FSJAX_KERNELS", "fast")
    assert model.select_kernels() is model.FAST_KERNELS
    monkeypatch.setenv("FSJAX_KERNELS", "cudnn")
    with pytest.raises(FsjaxError, match="FSJAX_KERNELS"):
        model.select_kernels()
    # the choice is not part of the model's configuration (nor of its checkpoints)
    assert "fast_ops" not in to_dict(ModelConfig())
    assert from_dict(ModelConfig, {"size": 64, "fast_ops": False}) == ModelConfig(size=64)


def test_cli_kernels_flag_sets_the_choice(monkeypatch):
    from fsjax import cli
    monkeypatch.setenv("FSJAX_KERNELS", "auto")  # restored after the test, whatever main sets
    seen = {}
    parser = cli.build_parser()
    args = parser.parse_args(["--kernels", "xla", "info", "--size", "32"])
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    monkeypatch.setattr(parser, "parse_args", lambda argv=None: args)
    args.run = lambda a: seen.setdefault("kernels", model.select_kernels()) and 0
    cli.main([])
    assert seen["kernels"] is model.XLA_KERNELS


def _net(config: ModelConfig, fast: bool) -> model.FreespaceNet:
    """The network with fsjax.ops' fast forms or the plain (XLA) ones: the one line that picks."""
    return model.FreespaceNet(config, kernels="fast" if fast else "xla")


def _loss_and_logits(config, kernels, params, variables, image, aux, target):
    """The network's cross-entropy in train mode (batch norm on batch statistics), and its
    logits, in the dtype of ``image``."""
    logits, _ = _net(config, kernels).apply({"params": params, "batch_stats": variables["batch_stats"]},
                                            image, aux, train=True, mutable=["batch_stats"])
    logp = jax.nn.log_softmax(logits)
    return -jnp.mean(jnp.take_along_axis(logp, target[..., None], axis=-1)), logits


def _loss_and_grads(config, kernels, variables, image, aux, target):
    """Jitted (loss, logits), gradients of :func:`_loss_and_logits`."""
    loss = lambda params: _loss_and_logits(config, kernels, params, variables, image, aux, target)  # noqa: E731
    return jax.jit(jax.value_and_grad(loss, has_aux=True))(variables["params"])


def _loss_and_values(config, kernels, variables, image, aux, target):
    """Jitted (loss, logits) of :func:`_loss_and_logits`: the forward pass alone."""
    loss = lambda params: _loss_and_logits(config, kernels, params, variables, image, aux, target)  # noqa: E731
    return (jax.jit if kernels else jit_plain)(loss)(variables["params"])


def test_fast_forms_equal_plain_network_values_and_gradients(monkeypatch):
    """Size 64, batch 2: every fast form runs inside the network (the decoder's 3x3 conv sees
    2 x 16 tiles, Winograd's threshold lowered to that: the plain float64 gradient, XLA's own
    transposed convolution compiled as the test session compiles, ran 29 CPU-s at batch 4),
    and the fast network equals the plain one: values in float32, gradients in float64.

    Why float64 for the gradients: in float32 this network's gradients at initialisation hinge
    on which side of ReLU6's kinks a few activations fall, and which form rounds one across a
    kink depends on the CPU. Measured on an AMD EPYC: the fast forms' head_conv activations were
    4.9e-5 from float64's (XLA's own 5.1e-5), yet one fell on the other side of 0, moving six
    gradient leaves 0.3 % (XLA's own 1e-5), while on the Intel Xeons before it none did. In
    float64 no activation crosses a kink, so an error in a fast form's value or hand-written
    gradient (``_winograd_bwd``, ``_pointwise_bwd``, ...) shows at its own size. Measured:
    3e-13 at most (1.6e-13 at batch 4); broken on purpose at batch 4, ``_pointwise_bwd``'s
    kernel gradient scaled by 1 + 1e-6 failed at 1e-6, ``conv_as_matmuls`` accumulating in
    float32 at 9.8e-8. The float32 accuracy of each form's gradient is tests/test_ops.py's."""
    config, batch = ModelConfig(size=64), 2
    monkeypatch.setattr(ops, "_WINOGRAD_MIN_TILES", batch * 16)
    variables = model.init_variables(config, jax.random.PRNGKey(0))
    image = jax.random.uniform(jax.random.PRNGKey(2), (batch, 64, 64, 3), minval=-1, maxval=1)
    aux = jax.random.uniform(jax.random.PRNGKey(3), (batch, 32, 32, 3), minval=-1, maxval=1)
    rows, cols = jnp.arange(64)[:, None], jnp.arange(64)[None, :]
    target = jnp.broadcast_to((rows >= 24 + cols // 8).astype(jnp.int32), (batch, 64, 64))  # floor below a slanted edge
    forms = ("conv3x3_winograd", "_conv_transpose_overlap_add", "conv_as_matmuls",
             "_depthwise_stride1", "_pointwise")

    def run_counted(fn, *args):  # fn(*args), checking that it traced every fast form
        calls = set()
        with monkeypatch.context() as patch:
            for name in forms:
                def counted(*a, _name=name, _fn=getattr(ops, name)):
                    calls.add(_name)
                    return _fn(*a)
                patch.setattr(ops, name, counted)
            result = fn(*args)
        assert calls == set(forms), calls
        return result

    fast_loss, fast_logits = run_counted(_loss_and_values, config, True, variables, image, aux, target)
    plain_loss, plain_logits = _loss_and_values(config, False, variables, image, aux, target)
    scale = float(jnp.max(jnp.abs(plain_logits)))
    np.testing.assert_allclose(fast_logits, plain_logits, atol=1e-4 * scale)
    assert float(fast_loss) == pytest.approx(float(plain_loss), rel=1e-5)

    with float64_network():
        as64 = lambda tree: jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), tree)
        args64 = (as64(variables), as64(image), as64(aux), target)
        _, fast_grads = run_counted(_loss_and_grads, config, True, *args64)
        _, plain_grads = _loss_and_grads(config, False, *args64)
    exact = dict(jax.tree_util.tree_flatten_with_path(plain_grads)[0])
    largest = max(float(np.abs(leaf).max()) for leaf in exact.values())
    errors = {}
    for path, fast_leaf in jax.tree_util.tree_flatten_with_path(fast_grads)[0]:
        assert fast_leaf.dtype == np.float64, path
        exact_leaf = np.asarray(exact[path])
        if np.abs(exact_leaf).max() < 1e-9 * largest:
            # analytically zero: a batch norm's bias whose output only reaches 1x1 conv + batch norm
            assert jax.tree_util.keystr(path).endswith("['project']['bn']['bias']"), path
            continue
        errors[jax.tree_util.keystr(path)] = float(
            np.linalg.norm(np.asarray(fast_leaf) - exact_leaf) / np.linalg.norm(exact_leaf))
    worst = max(errors, key=errors.get)
    print(f"worst fast leaf in float64 {worst}: {errors[worst]:.2g} from XLA's own")
    for path, error in errors.items():
        assert error < 1e-8, f"{path}: the fast forms' float64 gradient is {error:.2g} from XLA's own"
