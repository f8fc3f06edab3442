"""Tests for fsjax.pretrained: TFLite MobileNetV2 weights onto the Flax model.

The proof that the mapping is right: the Flax MobileNetV2 classifier with the imported
weights classifies cat.bmp like the TFLite interpreter running the same file does, and every
layer FreespaceNet takes from a file (ImageNet or DeepLab) computes what the graph's own
intermediate activations say, to within the graph's quantization.
"""

import functools
import struct
from pathlib import Path

import cv2
import flax.linen as nn
import jax
import numpy as np
import pytest
import tflite
from flax import traverse_util

from fsjax import model, ops, pretrained
from fsjax.config import ModelConfig
from fsjax.errors import FsjaxError

QUANT = "mobilenet_v2_1.0_224_quant.tflite"
PTQ = "tf2_mobilenet_v2_1.0_224_ptq.tflite"
ADE_UINT8 = "deeplabv3_mnv2_ade20k_uint8.tflite"
ADE_INT8 = "deeplabv3_mnv2_ade20k_int8.tflite"
EGYPTIAN_CAT = 286  # line 287 of imagenet_labels.txt ("background" is index 0)


@functools.lru_cache(maxsize=None)
def _classifier_apply(num_classes: int):
    """One jitted classifier per class count, shared by the two files' tests."""
    return jax.jit(model.MobileNetV2Classifier(num_classes, ModelConfig(size=224)).apply)


def _cat_image(assets: Path, size: int = 224) -> np.ndarray:
    """cat.bmp as the networks expect it: ``(size, size, 3)`` float32 RGB in [-1, 1].

    Resized straight to size x size (no crop) with area interpolation: an antialiased
    downscale, like the PIL resize of the Coral classification example the image is from.
    """
    bgr = cv2.imread(str(assets / "cat.bmp"))
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    rgb = cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA)
    return rgb.astype(np.float32) / 127.5 - 1.0


def _invoked(path: Path, image: np.ndarray):
    """A TFLite interpreter that has run ``path`` on a [-1, 1] image, every tensor kept.

    The image is quantized per the input tensor's (scale, zero point), as the graph expects.
    """
    from ai_edge_litert.interpreter import Interpreter, OpResolverType

    # Without the XNNPACK delegate every intermediate tensor is kept and readable.
    interpreter = Interpreter(model_path=str(path), experimental_preserve_all_tensors=True,
                              experimental_op_resolver_type=OpResolverType.BUILTIN_WITHOUT_DEFAULT_DELEGATES)
    interpreter.allocate_tensors()
    (inp,) = interpreter.get_input_details()
    scale, zero_point = inp["quantization"]
    info = np.iinfo(inp["dtype"])
    quantized = np.clip(np.round(image / scale + zero_point), info.min, info.max).astype(inp["dtype"])
    interpreter.set_tensor(inp["index"], quantized[None])
    interpreter.invoke()
    return interpreter


def _tflite_logits(path: Path, image: np.ndarray) -> np.ndarray:
    """The TFLite graph's pre-softmax logits ``(classes,)``, dequantized, for a [-1, 1] image.

    The graph ends in SOFTMAX with a uint8 output quantized in steps of 1/256, so most
    probabilities read 0; the softmax's input (the quantized logits) is the fair comparison.
    """
    interpreter = _invoked(path, image)

    flatbuffer = tflite.Model.GetRootAs(path.read_bytes(), 0)
    graph = flatbuffer.Subgraphs(0)
    softmax_inputs = []
    for k in range(graph.OperatorsLength()):
        op = graph.Operators(k)
        code = flatbuffer.OperatorCodes(op.OpcodeIndex())
        if max(code.BuiltinCode(), code.DeprecatedBuiltinCode()) == tflite.BuiltinOperator.SOFTMAX:
            softmax_inputs.append(int(op.Inputs(0)))
    assert len(softmax_inputs) == 1, f"{path.name}: expected one SOFTMAX op"
    (details,) = [t for t in interpreter.get_tensor_details() if t["index"] == softmax_inputs[0]]
    t_scale, t_zero = details["quantization"]
    values = interpreter.get_tensor(details["index"]).reshape(-1).astype(np.float64)
    return (values - t_zero) * t_scale if t_scale else values


README_CORRELATION = {QUANT: 0.9988, PTQ: 0.9960}


@pytest.mark.parametrize("filename", [QUANT, PTQ])
def test_classifier_with_imported_weights_matches_tflite(assets_dir, filename):
    path = assets_dir / filename
    labels = (assets_dir / "imagenet_labels.txt").read_text().splitlines()
    variables = pretrained.classifier_variables(path)
    num_classes = variables["params"]["logits"]["bias"].shape[0]
    assert num_classes == len(labels) == 1001  # both files keep "background" at index 0

    classifier = model.MobileNetV2Classifier(num_classes, ModelConfig(size=224))
    expected = jax.eval_shape(classifier.init, jax.random.PRNGKey(0),
                              jax.ShapeDtypeStruct((1, 224, 224, 3), np.float32))
    assert (jax.tree_util.tree_structure(variables) == jax.tree_util.tree_structure(expected))
    assert ([v.shape for v in jax.tree_util.tree_leaves(variables)]
            == [v.shape for v in jax.tree_util.tree_leaves(expected)])

    image = _cat_image(assets_dir)
    logits = np.asarray(_classifier_apply(num_classes)(variables, image[None]))[0]
    reference = _tflite_logits(path, image)

    assert reference.shape == logits.shape == (num_classes,)
    assert int(np.argmax(reference)) == EGYPTIAN_CAT  # the reference itself sees the cat
    assert int(np.argmax(logits)) == EGYPTIAN_CAT
    assert labels[int(np.argmax(logits))] == "Egyptian cat"
    # README.md prints these correlations (4 decimals)
    assert round(float(np.corrcoef(logits, reference)[0, 1]), 4) == README_CORRELATION[filename]


def test_load_tflite_weights_follows_the_architecture(assets_dir):
    convs = pretrained.load_tflite_weights(assets_dir / QUANT)
    names = [c.name for c in convs]
    # stem + 16 blocks of 3 + block 0's 2 + head_conv + logits
    assert len(convs) == 1 + 2 + 16 * 3 + 1 + 1
    assert names[:4] == ["backbone/stem", "backbone/block_0/depthwise", "backbone/block_0/project",
                         "backbone/block_1/expand"]
    assert names[-2:] == ["head_conv", "logits"]
    for conv in convs:
        assert conv.kernel.dtype == conv.bias.dtype == np.float32
        assert conv.kernel.shape[-1] == conv.bias.shape[0]
        assert np.all(np.isfinite(conv.kernel)) and np.all(np.isfinite(conv.bias))
        assert conv.activation == ("none" if conv.name.endswith("project") or conv.name == "logits"
                                   else "relu6")
        if conv.depthwise:
            assert conv.kernel.shape[2] == 1


def test_backbone_variables_fit_the_feature_extractor(assets_dir):
    variables = pretrained.backbone_variables(assets_dir / PTQ, num_blocks=13)
    features = model.MobileNetV2Features(13, ModelConfig(size=64))
    expected = jax.eval_shape(features.init, jax.random.PRNGKey(0),
                              jax.ShapeDtypeStruct((1, 64, 64, 3), np.float32))
    flat, want = traverse_util.flatten_dict(variables), traverse_util.flatten_dict(expected)
    assert set(flat) == set(want)
    for key, leaf in want.items():
        assert flat[key].shape == leaf.shape, key
    # Folded batch norm: identity plus the file's bias.
    assert np.all(flat[("params", "stem", "bn", "scale")] == 1.0)
    assert np.all(flat[("batch_stats", "stem", "bn", "mean")] == 0.0)
    np.testing.assert_allclose(flat[("batch_stats", "stem", "bn", "var")] + model.BN_EPSILON, 1.0,
                               rtol=1e-6)


@pytest.fixture(scope="module")
def freespace_variables():
    """FreespaceNet variables at size 64: its exact tree and shapes, filled with random values.

    (Shapes come from ``jax.eval_shape``; compiling the real initialiser would take far longer
    on a small CPU and load_into does not care how the values were drawn.)
    """
    rng = np.random.default_rng(0)
    abstract = model.abstract_variables(ModelConfig(size=64))
    return jax.tree_util.tree_map(
        lambda s: jax.numpy.asarray(rng.standard_normal(s.shape).astype(s.dtype)), abstract)


def test_load_into_replaces_exactly_the_backbone(assets_dir, freespace_variables):
    path = assets_dir / QUANT
    before = traverse_util.flatten_dict(freespace_variables)
    snapshot = {k: np.array(v) for k, v in before.items()}
    loaded = pretrained.load_into(freespace_variables, path)
    after = traverse_util.flatten_dict(loaded)
    imported = traverse_util.flatten_dict(pretrained.backbone_variables(path, num_blocks=13))

    assert set(after) == set(before)
    untouched = traverse_util.flatten_dict(freespace_variables)
    assert all(untouched[k] is before[k] for k in before)  # the input dict is not modified
    changed = set()
    for key, old in before.items():
        new = after[key]
        assert new.shape == old.shape and new.dtype == old.dtype, key
        assert isinstance(new, jax.Array), key
        if key[1] == "backbone":
            np.testing.assert_array_equal(np.asarray(new), imported[(key[0],) + key[2:]])
        else:
            np.testing.assert_array_equal(np.asarray(new), snapshot[key])
        if not np.array_equal(np.asarray(new), snapshot[key]):
            changed.add(key)
    backbone = {k for k in before if k[1] == "backbone"}
    assert changed == backbone  # random values before, the file's after: every one differs
    assert len({k for k in backbone if k[-1] == "kernel"}) == 1 + 13 * 3 - 1


def test_load_into_rejects_a_backbone_of_another_shape(assets_dir, freespace_variables):
    variables = jax.tree_util.tree_map(lambda x: x, freespace_variables)
    variables["params"]["backbone"]["block_2"]["project"]["conv"]["kernel"] = np.zeros(
        (1, 1, 144, 25), np.float32)
    with pytest.raises(FsjaxError, match=rf"{QUANT}.*block_2/project/conv/kernel"):
        pretrained.load_into(variables, assets_dir / QUANT)
    with pytest.raises(FsjaxError, match=rf"{QUANT}.*backbone"):
        pretrained.load_into({"params": {}, "batch_stats": {}}, assets_dir / QUANT)


def _one_line_error_naming(path: Path, call=pretrained.load_tflite_weights) -> str:
    with pytest.raises(FsjaxError) as info:
        call(path)
    message = str(info.value)
    assert path.name in message and "\n" not in message
    return message


@pytest.mark.parametrize("kind", ["random", "random_with_identifier", "text", "empty", "missing"])
def test_bad_files_raise_fsjax_error_naming_the_file(tmp_path, kind):
    path = tmp_path / f"bad_{kind}.tflite"
    if kind == "random":
        path.write_bytes(np.random.default_rng(0).bytes(4096))
    elif kind == "random_with_identifier":  # passes the identifier check, then bad offsets
        data = bytearray(np.random.default_rng(1).bytes(4096))
        data[4:8] = b"TFL3"
        path.write_bytes(bytes(data))
    elif kind == "text":
        path.write_text("mobilenet weights would be here\n" * 20)
    elif kind == "empty":
        path.write_bytes(b"")
    message = _one_line_error_naming(path, pretrained.backbone_variables)
    if kind in ("random", "text", "empty"):
        assert "not a TensorFlow Lite file" in message


@pytest.mark.parametrize("fraction", [0.5, 0.99])
def test_truncated_file_raises(assets_dir, tmp_path, fraction):
    data = (assets_dir / QUANT).read_bytes()
    path = tmp_path / "truncated.tflite"
    path.write_bytes(data[:int(len(data) * fraction)])
    assert "truncated" in _one_line_error_naming(path)


def _stem_stride_offset(data: bytes) -> int:
    """Byte offset of the stem CONV_2D's stride_w field in a TFLite flatbuffer."""
    graph = tflite.Model.GetRootAs(data, 0).Subgraphs(0)
    table = graph.Operators(0).BuiltinOptions()
    options = tflite.Conv2DOptions()
    options.Init(table.Bytes, table.Pos)
    assert options.StrideW() == 2
    return options._tab.Pos + options._tab.Offset(6)  # vtable slot 6 = stride_w


def test_wrong_architecture_raises_naming_the_layer(assets_dir, tmp_path):
    data = bytearray((assets_dir / QUANT).read_bytes())
    struct.pack_into("<i", data, _stem_stride_offset(bytes(data)), 1)  # stem stride 2 -> 1
    path = tmp_path / "stride1_stem.tflite"
    path.write_bytes(bytes(data))
    message = _one_line_error_naming(path)
    assert "backbone/stem" in message and "stride 2x1" in message


def test_missing_blocks_raise(assets_dir):
    with pytest.raises(FsjaxError, match="num_blocks"):
        pretrained.backbone_variables(assets_dir / QUANT, num_blocks=18)


def test_dequantize_per_tensor_and_per_channel():
    rng = np.random.default_rng(0)
    values = rng.integers(-128, 128, size=(4, 3, 3, 5)).astype(np.int8)
    scale = rng.uniform(0.01, 0.1, size=5)
    zero_point = rng.integers(-3, 4, size=5)
    per_channel = pretrained.dequantize(values, scale, zero_point, axis=3)
    for c in range(5):
        np.testing.assert_allclose(per_channel[..., c],
                                   (values[..., c].astype(np.float64) - zero_point[c]) * scale[c],
                                   rtol=1e-6)
    per_tensor = pretrained.dequantize(values, scale[:1], zero_point[:1])
    np.testing.assert_allclose(per_tensor, (values.astype(np.float64) - zero_point[0]) * scale[0],
                               rtol=1e-6)
    assert per_channel.dtype == per_tensor.dtype == np.float32


# ---- DeepLabV3+ (ADE20K) files, and every file against its graph's own activations ----


@pytest.mark.parametrize("filename", [ADE_UINT8, ADE_INT8])
def test_deeplab_files_are_read_with_their_atrous_layout(assets_dir, filename):
    convs = pretrained.load_tflite_weights(assets_dir / filename)
    stride_dilation = {c.name: (c.stride, c.dilation) for c in convs}
    assert len(convs) == 1 + 2 + 16 * 3  # stem + 17 blocks; no 1280 conv, the head is not read
    assert convs[-1].name == "backbone/block_16/project" and convs[-1].kernel.shape == (1, 1, 960, 320)
    assert stride_dilation["backbone/block_13/depthwise"] == (1, 1)  # ImageNet's has stride 2
    for i in (14, 15, 16):
        assert stride_dilation[f"backbone/block_{i}/depthwise"] == (1, 2)
    for conv in convs:
        assert conv.activation == ("none" if conv.name.endswith("project") else "relu6"), conv.name

    names = [c.name for c in pretrained.freespace_layers(assets_dir / filename)]
    assert names[-4:] == ["backbone/block_12/project", "head_block_0/expand", "head_block_0/depthwise",
                          "head_block_0/project"]
    imagenet = pretrained.freespace_layers(assets_dir / QUANT)
    assert imagenet[-1].name == "backbone/block_12/project"


def test_load_into_takes_the_deeplab_backbone_and_head_block_0(assets_dir, freespace_variables):
    before = {k: np.array(v) for k, v in traverse_util.flatten_dict(freespace_variables).items()}
    after = traverse_util.flatten_dict(pretrained.load_into(freespace_variables, assets_dir / ADE_INT8))
    changed = {k for k in before if not np.array_equal(np.asarray(after[k]), before[k])}
    assert changed == {k for k in before if k[1] in ("backbone", "head_block_0")}
    assert after[("params", "head_block_0", "project", "conv", "kernel")].shape == (1, 1, 576, 160)


def test_deeplab_blocks_that_compute_otherwise_are_refused(assets_dir):
    path = assets_dir / ADE_UINT8
    with pytest.raises(FsjaxError, match=rf"{ADE_UINT8}: backbone/block_13/depthwise .*stride 1.*"
                                         rf"a 14-block backbone needs .*stride 2"):
        pretrained.backbone_variables(path, num_blocks=14)
    with pytest.raises(FsjaxError, match=rf"{ADE_UINT8}: .*the classifier needs"):
        pretrained.classifier_variables(path)


def _depthwise_dilation_offsets(data: bytes, operator: int) -> list[int]:
    """Byte offsets of a DEPTHWISE_CONV_2D's dilation_w/h_factor fields in a TFLite flatbuffer."""
    graph = tflite.Model.GetRootAs(data, 0).Subgraphs(0)
    table = graph.Operators(operator).BuiltinOptions()
    options = tflite.DepthwiseConv2DOptions()
    options.Init(table.Bytes, table.Pos)
    assert options.DilationWFactor() == options.DilationHFactor() == 2
    return [options._tab.Pos + options._tab.Offset(slot) for slot in (14, 16)]  # vtable slots 5, 6


def test_a_file_of_neither_layout_raises_naming_the_file_and_layer(assets_dir, tmp_path):
    data = bytearray((assets_dir / ADE_UINT8).read_bytes())
    (conv,) = [c for c in pretrained.load_tflite_weights(assets_dir / ADE_UINT8)
               if c.name == "backbone/block_14/depthwise"]
    for offset in _depthwise_dilation_offsets(bytes(data), conv.operator):
        struct.pack_into("<i", data, offset, 3)
    path = tmp_path / "dilation3.tflite"
    path.write_bytes(bytes(data))
    message = _one_line_error_naming(path)
    assert "backbone/block_14/depthwise" in message and "dilation 3x3" in message
    assert "not a known MobileNetV2 layout" in message


class _GraphActivations:
    """A TFLite graph's own tensors after one run: dequantized values, steps, ranges, ops."""

    def __init__(self, path: Path, image: np.ndarray):
        self.interpreter = _invoked(path, image)
        self.details = {d["index"]: d for d in self.interpreter.get_tensor_details()}
        flatbuffer = tflite.Model.GetRootAs(path.read_bytes(), 0)
        self.graph = flatbuffer.Subgraphs(0)
        self.adds = {}  # {input tensors} -> output tensor of each ADD
        for k in range(self.graph.OperatorsLength()):
            op = self.graph.Operators(k)
            code = flatbuffer.OperatorCodes(op.OpcodeIndex())
            if max(code.BuiltinCode(), code.DeprecatedBuiltinCode()) == tflite.BuiltinOperator.ADD:
                self.adds[frozenset(int(t) for t in op.InputsAsNumpy())] = int(op.Outputs(0))

    def io(self, operator: int) -> tuple[int, int]:
        op = self.graph.Operators(operator)
        return int(op.Inputs(0)), int(op.Outputs(0))

    def value(self, tensor: int) -> np.ndarray:
        scale, zero_point = self.details[tensor]["quantization"]
        return ((self.interpreter.get_tensor(tensor).astype(np.float64) - zero_point) * scale
                ).astype(np.float32)

    def step_and_range(self, tensor: int) -> tuple[float, float, float]:
        scale, zero_point = self.details[tensor]["quantization"]
        info = np.iinfo(self.details[tensor]["dtype"])
        return scale, (info.min - zero_point) * scale, (info.max - zero_point) * scale


class _Stop(Exception):
    """Raised at the first FreespaceNet module past the parts a file initialises."""


@functools.lru_cache(maxsize=None)
def _teacher_forced(config: ModelConfig, parts: tuple[str, ...]):
    """Jitted ``(variables, inputs) -> outputs`` of FreespaceNet's ``parts``, each ConvBN and
    InvertedResidual named in ``inputs`` fed that input instead of its predecessor's output
    (the graph's own), so each layer is checked alone. XLA's kernels: the fast ones are proven
    equal to them in test_ops."""
    net = model.FreespaceNet(config, kernels="xla")

    def forward(variables, inputs):
        outputs = {}

        def interceptor(next_fun, args, kwargs, context):
            where = context.module.scope.path
            if context.method_name != "__call__" or not where:
                return next_fun(*args, **kwargs)
            if where[0] not in parts:
                raise _Stop
            name = "/".join(where)
            if name in inputs and isinstance(context.module, (model.ConvBN, model.InvertedResidual)):
                result = next_fun(inputs[name], *args[1:], **kwargs)
                outputs[name] = result[0] if isinstance(result, tuple) else result  # a tapped block
                return result
            return next_fun(*args, **kwargs)

        try:
            with nn.intercept_methods(interceptor):
                net.apply(variables, inputs["backbone/stem"], None)
        except _Stop:
            pass
        return outputs

    return jax.jit(forward)


def _activation_errors(assets: Path, variables, filename: str, size: int,
                       config: ModelConfig | None = None) -> dict:
    """``{fsjax layer or block: (max abs error, tolerance)}`` of a file's layers in FreespaceNet
    (``config``: default the paper's network at ``size``; decoder "deeplab" takes every layer
    of a DeepLab file but its 32-class logits).

    Tolerances, from the graph's scales: an integer conv's accumulator is exact on the same
    dequantized inputs and weights; requantizing it (a fixed-point multiply, then a rounding
    shift) rounds twice, by under one output step in all. A block with a residual adds to
    that the ADD's own requantization (one step of its output). fsjax's float outputs are
    clipped to the output tensor's range first, where the integer graph saturates.
    """
    path = assets / filename
    graph = _GraphActivations(path, _cat_image(assets, size))
    config = config or ModelConfig(size=size)
    layers = ([c for c in pretrained.deeplab_layers(path) if c.name != "scene_logits"]
              if config.decoder == "deeplab" else pretrained.freespace_layers(path))
    inputs, expected = {}, {}
    for conv in layers:
        source, output = graph.io(conv.operator)
        inputs[conv.name] = graph.value(source)
        expected[conv.name] = output, graph.step_and_range(output)[0]
    blocks = {}
    for conv in layers:  # a block's input is its first conv's, its output its project's
        block = conv.name.rsplit("/", 1)[0]
        if "block_" in block:
            blocks.setdefault(block, [graph.io(conv.operator)[0], None])[1] = graph.io(conv.operator)[1]
    for block, (source, project) in blocks.items():
        inputs[block] = graph.value(source)
        add = graph.adds.get(frozenset((source, project)))
        expected[block] = ((add, graph.step_and_range(project)[0] + graph.step_and_range(add)[0])
                           if add is not None else (project, graph.step_and_range(project)[0]))
    parts = tuple(sorted({name.split("/")[0] for name in inputs}))
    outputs = _teacher_forced(config, parts)(pretrained.load_into(variables, path), inputs)
    assert set(outputs) == set(expected)  # every layer taken from the file was run and checked
    errors = {}
    for name, (tensor, tolerance) in expected.items():
        _, low, high = graph.step_and_range(tensor)
        error = np.max(np.abs(np.clip(np.asarray(outputs[name]), low, high) - graph.value(tensor)))
        errors[name] = float(error), float(tolerance)
    return errors


@pytest.mark.parametrize("filename, size", [(QUANT, 224), (PTQ, 224), (ADE_UINT8, 512), (ADE_INT8, 512)])
def test_imported_layers_match_the_graphs_own_activations(assets_dir, freespace_variables, filename, size):
    errors = _activation_errors(assets_dir, freespace_variables, filename, size)
    over = sorted(((e / t, n, e, t) for n, (e, t) in errors.items() if e > t), reverse=True)
    assert not over, (f"{filename}: {len(over)} of {len(errors)} layers off the graph's activations "
                      f"by more than their quantization allows: "
                      + ", ".join(f"{n} {e:.4f} > {t:.4f}" for _, n, e, t in over[:4]))


@pytest.fixture(scope="module")
def deeplab_variables():
    """Random variables of FreespaceNet with decoder "deeplab" at the ADE20K files' 512."""
    return model.init_variables(DEEPLAB_512, jax.random.PRNGKey(0))


DEEPLAB_512 = ModelConfig(size=512, aux=False, decoder="deeplab")


@pytest.mark.parametrize("filename", [ADE_UINT8, ADE_INT8])
def test_the_deeplab_network_takes_every_layer_of_the_graph(assets_dir, deeplab_variables, filename):
    errors = _activation_errors(assets_dir, deeplab_variables, filename, 512, DEEPLAB_512)
    assert {name.split("/")[0] for name in errors} == {"backbone", "head"}
    assert sum(name.startswith("head/") for name in errors) == 8
    over = sorted(((e / t, n, e, t) for n, (e, t) in errors.items() if e > t), reverse=True)
    assert not over, (f"{filename}: {len(over)} of {len(errors)} layers off the graph's activations "
                      f"by more than their quantization allows: "
                      + ", ".join(f"{n} {e:.4f} > {t:.4f}" for _, n, e, t in over[:4]))


def test_the_deeplab_network_parses_the_scene_as_the_graph_does(assets_dir, deeplab_variables):
    """End to end: the imported network's features, through the file's own 32-class logits and
    the graph's resize, pick the class the graph's ArgMax picks (cat.bmp: 94 % of the pixels;
    the rest are near-ties the int8 graph's rounding decides)."""
    path = assets_dir / ADE_INT8
    image = _cat_image(assets_dir, 512)
    graph = _GraphActivations(path, image)
    (output,) = graph.interpreter.get_output_details()
    parsed = graph.interpreter.get_tensor(output["index"])[0]
    variables = pretrained.load_into(deeplab_variables, path)
    net = model.FreespaceNet(DEEPLAB_512, kernels="xla")
    _, state = jax.jit(lambda v, x: net.apply(v, x, capture_intermediates=True,
                                              mutable=["intermediates"]))(variables, image[None])
    features = np.asarray(state["intermediates"]["head"]["__call__"][0])
    (logits,) = [c for c in pretrained.deeplab_layers(path) if c.name == "scene_logits"]
    scores = np.einsum("bhwc,co->bhwo", features, logits.kernel[0, 0]) + logits.bias
    classes = np.asarray(ops.resize_asymmetric(scores, 512, 512)).argmax(-1)[0]
    assert (classes == parsed).mean() > 0.9


def test_an_imagenet_file_has_no_deeplab_head(assets_dir):
    with pytest.raises(FsjaxError, match=f"{QUANT}: backbone/block_13/depthwise"):
        pretrained.deeplab_layers(assets_dir / QUANT)
