"""Tests for fsjax.pretrained: TFLite MobileNetV2 weights onto the Flax model.

The proof that the mapping is right: the Flax MobileNetV2 classifier with the imported
weights classifies cat.bmp like the TFLite interpreter running the same file does.
"""

import functools
import struct
from pathlib import Path

import cv2
import jax
import numpy as np
import pytest
import tflite
from flax import traverse_util

from fsjax import model, pretrained
from fsjax.config import ModelConfig
from fsjax.errors import FsjaxError

QUANT = "mobilenet_v2_1.0_224_quant.tflite"
PTQ = "tf2_mobilenet_v2_1.0_224_ptq.tflite"
EGYPTIAN_CAT = 286  # line 287 of imagenet_labels.txt ("background" is index 0)


@functools.lru_cache(maxsize=None)
def _classifier_apply(num_classes: int):
    """One jitted classifier per class count, shared by the two files' tests."""
    return jax.jit(model.MobileNetV2Classifier(num_classes, ModelConfig(size=224)).apply)


def _cat_image(assets: Path) -> np.ndarray:
    """cat.bmp as the classifiers expect it: ``(224, 224, 3)`` float32 RGB in [-1, 1].

    Resized straight to 224x224 (no crop) with area interpolation: an antialiased
    downscale, like the PIL resize of the Coral classification example the image is from.
    """
    bgr = cv2.imread(str(assets / "cat.bmp"))
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    rgb = cv2.resize(rgb, (224, 224), interpolation=cv2.INTER_AREA)
    return rgb.astype(np.float32) / 127.5 - 1.0


def _tflite_logits(path: Path, image: np.ndarray) -> np.ndarray:
    """The TFLite graph's pre-softmax logits ``(classes,)``, dequantized, for a [-1, 1] image.

    The graph ends in SOFTMAX with a uint8 output quantized in steps of 1/256, so most
    probabilities read 0; the softmax's input (the quantized logits) is the fair comparison.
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
