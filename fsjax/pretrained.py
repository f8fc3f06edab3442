"""ImageNet MobileNetV2 weights from TensorFlow Lite files, mapped onto :mod:`fsjax.model`.

Known to work (docs/DESIGN.md, "Pretrained weights"), both in ``../shared/assets``:

* ``mobilenet_v2_1.0_224_quant.tflite``, the official TF-slim model: uint8 weights with one
  scale and zero point per tensor.
* ``tf2_mobilenet_v2_1.0_224_ptq.tflite``, from the Keras application: int8 weights with one
  scale per output channel, after a leading QUANTIZE op.

Both have 1001 classes (index 0 = "background", as in ``imagenet_labels.txt``). Float32/float16
files with the same graph are read the same way (their tensors have no quantization).

The files keep only the graph's convolutions, in order: stem, then each block's expand
(absent in block 0), depthwise and project, then the 1x1 conv 1280 and the logits. Batch norm
is folded into conv + bias there, so a folded conv ``(W, b)`` becomes a :class:`~fsjax.model.ConvBN`
whose batch norm is the identity plus ``b`` (scale 1, bias b, mean 0, var 1 - eps) and stays
trainable for fine-tuning.

Everything here is host-side file reading; it returns numpy arrays (``load_into`` places them
where the variables it replaces live).
"""

from __future__ import annotations

import dataclasses
import struct
from pathlib import Path
from typing import Any, Mapping

import flax
import jax
import numpy as np
import tflite
from flax import traverse_util

from fsjax import model
from fsjax.errors import FsjaxError

CLASSIFIER_BLOCKS = 17
HEAD_FEATURES = 1280

# Little-endian numpy types of the tensor types a weight or bias can have.
_NUMPY_TYPES = {
    tflite.TensorType.FLOAT32: np.dtype("<f4"),
    tflite.TensorType.FLOAT16: np.dtype("<f2"),
    tflite.TensorType.INT32: np.dtype("<i4"),
    tflite.TensorType.UINT8: np.dtype("u1"),
    tflite.TensorType.INT8: np.dtype("i1"),
}
_CONV = tflite.BuiltinOperator.CONV_2D
_DEPTHWISE = tflite.BuiltinOperator.DEPTHWISE_CONV_2D
_FULLY_CONNECTED = tflite.BuiltinOperator.FULLY_CONNECTED
_ACTIVATIONS = {tflite.ActivationFunctionType.NONE: "none",
                tflite.ActivationFunctionType.RELU: "relu",
                tflite.ActivationFunctionType.RELU6: "relu6"}


@dataclasses.dataclass(frozen=True)
class FoldedConv:
    """One convolution of the file, batch norm folded in, dequantized, in Flax layout.

    Attributes:
      name: its path in :class:`~fsjax.model.MobileNetV2Classifier`'s variables:
        ``backbone/stem``, ``backbone/block_3/depthwise``, ``head_conv``, ``logits``.
      kernel: ``(kh, kw, in, out)`` float32 (HWIO); depthwise ``(kh, kw, 1, C)``.
      bias: ``(out,)`` float32.
      stride: spatial stride (the same along both axes).
      depthwise: whether it is a depthwise convolution.
      activation: fused activation, ``"relu6"`` or ``"none"``.
      tensor: the weight tensor's name in the file (for messages).
    """

    name: str
    kernel: np.ndarray
    bias: np.ndarray
    stride: int
    depthwise: bool
    activation: str
    tensor: str


@dataclasses.dataclass(frozen=True)
class _Layer:
    """What the Flax classifier expects of one convolution (``out=None``: any width)."""

    name: str
    kernel_size: int
    in_features: int
    out_features: int | None
    stride: int
    depthwise: bool
    activation: str


def _architecture() -> list[_Layer]:
    """The convolutions of ``MobileNetV2Classifier``, in the order the TFLite graph runs them."""
    layers = [_Layer("backbone/stem", 3, 3, 32, 2, False, "relu6")]
    channels = 32
    for i, (expansion, filters, stride) in enumerate(model.block_settings(CLASSIFIER_BLOCKS)):
        hidden = channels * expansion
        if expansion != 1:
            layers.append(_Layer(f"backbone/block_{i}/expand", 1, channels, hidden, 1, False, "relu6"))
        layers.append(_Layer(f"backbone/block_{i}/depthwise", 3, hidden, hidden, stride, True, "relu6"))
        layers.append(_Layer(f"backbone/block_{i}/project", 1, hidden, filters, 1, False, "none"))
        channels = filters
    layers.append(_Layer("head_conv", 1, channels, HEAD_FEATURES, 1, False, "relu6"))
    layers.append(_Layer("logits", 1, HEAD_FEATURES, None, 1, False, "none"))
    return layers


def dequantize(values: np.ndarray, scale: np.ndarray, zero_point: np.ndarray,
               axis: int = 0) -> np.ndarray:
    """``(values - zero_point) * scale`` as float32, per tensor or per channel.

    Args:
      values: integer array, any shape.
      scale: ``(1,)`` (per tensor) or ``(values.shape[axis],)`` (per channel) float.
      zero_point: same length as ``scale`` (or empty for 0).
      axis: the channel axis for per-channel parameters (TFLite's ``quantized_dimension``).
    Returns:
      float32 array of ``values.shape``.
    """
    scale = np.asarray(scale, np.float64).reshape(-1)
    zero_point = np.asarray(zero_point, np.float64).reshape(-1)
    if zero_point.size == 0:
        zero_point = np.zeros_like(scale)
    if scale.size > 1:
        broadcast = [1] * values.ndim
        broadcast[axis] = scale.size
        scale, zero_point = scale.reshape(broadcast), zero_point.reshape(broadcast)
    return ((values.astype(np.float64) - zero_point) * scale).astype(np.float32)


class _Graph:
    """Read access to the first subgraph of a parsed TFLite flatbuffer."""

    def __init__(self, path: Path):
        self.path = path
        if not path.is_file():
            raise FsjaxError(f"{path}: no such TensorFlow Lite file (see the README for where to "
                             f"download mobilenet_v2_1.0_224_quant.tflite)")
        try:
            self.data = path.read_bytes()
        except OSError as exc:
            raise FsjaxError(f"{path}: cannot read TensorFlow Lite file ({exc.strerror})") from exc
        if len(self.data) < 8 or self.data[4:8] != b"TFL3":
            raise FsjaxError(f"{path}: not a TensorFlow Lite file (no 'TFL3' flatbuffer identifier)")
        self.model = tflite.Model.GetRootAs(self.data, 0)
        if self.model.SubgraphsLength() < 1:
            raise FsjaxError(f"{path}: TensorFlow Lite file has no subgraph")
        self.graph = self.model.Subgraphs(0)
        self.producers = {}
        for k in range(self.graph.OperatorsLength()):
            for t in self.graph.Operators(k).OutputsAsNumpy():
                self.producers[int(t)] = k

    def opcode(self, k: int) -> int:
        code = self.model.OperatorCodes(self.graph.Operators(k).OpcodeIndex())
        # Old files keep the code in the deprecated int8 field; tflite's own readers take the max.
        return max(code.BuiltinCode(), code.DeprecatedBuiltinCode())

    def tensor_name(self, index: int) -> str:
        return self.graph.Tensors(index).Name().decode("utf-8", "replace")

    def constant(self, index: int) -> np.ndarray:
        """A constant tensor's values, dequantized to float32."""
        tensor = self.graph.Tensors(index)
        name = self.tensor_name(index)
        dtype = _NUMPY_TYPES.get(tensor.Type())
        if dtype is None:
            raise FsjaxError(f"{self.path}: tensor '{name}' has unsupported type {tensor.Type()}")
        if tensor.Sparsity() is not None:
            raise FsjaxError(f"{self.path}: tensor '{name}' is sparse; only dense weights are supported")
        shape = tuple(int(d) for d in tensor.ShapeAsNumpy()) if tensor.ShapeLength() else ()
        buffer = self.model.Buffers(tensor.Buffer())
        if buffer.Offset() > 1:  # large models keep buffers after the flatbuffer
            start, size = buffer.Offset(), buffer.Size()
            raw = self.data[start:start + size]
        elif buffer.DataLength():
            raw = buffer.DataAsNumpy().tobytes()
        else:
            raise FsjaxError(f"{self.path}: tensor '{name}' has no constant data "
                             f"(weights computed at run time are not supported)")
        if len(raw) != int(np.prod(shape)) * dtype.itemsize:
            raise FsjaxError(f"{self.path}: tensor '{name}' holds {len(raw)} bytes, its shape {shape} "
                             f"needs {int(np.prod(shape)) * dtype.itemsize} (truncated file?)")
        values = np.frombuffer(raw, dtype).reshape(shape)
        quant = tensor.Quantization()
        if quant is None or quant.ScaleLength() == 0:
            if dtype.kind != "f":
                raise FsjaxError(f"{self.path}: integer tensor '{name}' has no quantization scale")
            return values.astype(np.float32)
        scale = quant.ScaleAsNumpy()
        zero_point = quant.ZeroPointAsNumpy() if quant.ZeroPointLength() else []
        axis = quant.QuantizedDimension()
        if scale.size != 1 and not (0 <= axis < len(shape) and scale.size == shape[axis]):
            raise FsjaxError(f"{self.path}: tensor '{name}' has {scale.size} scales for shape {shape} "
                             f"along axis {axis}")
        return dequantize(values, scale, zero_point, axis)

    def conv_ancestors(self, tensor: int) -> set[int]:
        """The nearest convolution ops upstream of ``tensor`` (through any other ops)."""
        found, stack, seen = set(), [tensor], set()
        while stack:
            t = stack.pop()
            k = self.producers.get(t)
            if k is None or k in seen:
                continue
            seen.add(k)
            if self.opcode(k) in (_CONV, _DEPTHWISE, _FULLY_CONNECTED):
                found.add(k)
            else:
                stack.extend(int(i) for i in self.graph.Operators(k).InputsAsNumpy() if i >= 0)
        return found


def _options(graph: _Graph, k: int, opcode: int):
    """(stride_h, stride_w, dilation_h, dilation_w, padding, activation, depth_multiplier)."""
    table = graph.graph.Operators(k).BuiltinOptions()
    if opcode == _FULLY_CONNECTED:
        opts = tflite.FullyConnectedOptions()
        opts.Init(table.Bytes, table.Pos)
        return 1, 1, 1, 1, tflite.Padding.VALID, opts.FusedActivationFunction(), 1
    opts = tflite.Conv2DOptions() if opcode == _CONV else tflite.DepthwiseConv2DOptions()
    opts.Init(table.Bytes, table.Pos)
    multiplier = opts.DepthMultiplier() if opcode == _DEPTHWISE else 1
    return (opts.StrideH(), opts.StrideW(), opts.DilationHFactor(), opts.DilationWFactor(),
            opts.Padding(), opts.FusedActivationFunction(), multiplier)


def _read_conv(graph: _Graph, k: int, layer: _Layer) -> FoldedConv:
    """Operator ``k`` as the Flax layer ``layer``; raises naming both when they disagree."""
    path = graph.path
    opcode = graph.opcode(k)
    inputs = [int(i) for i in graph.graph.Operators(k).InputsAsNumpy()]
    weight_name = graph.tensor_name(inputs[1])
    kernel = graph.constant(inputs[1])
    stride_h, stride_w, dil_h, dil_w, padding, activation, multiplier = _options(graph, k, opcode)
    activation = _ACTIVATIONS.get(activation, str(activation))

    kind = "depthwise conv" if layer.depthwise else "conv"
    ks, out = layer.kernel_size, layer.out_features
    expected = (1, ks, ks, layer.in_features) if layer.depthwise else (out, ks, ks, layer.in_features)
    if opcode == _FULLY_CONNECTED and layer.kernel_size == 1 and kernel.ndim == 2:
        kernel = kernel[:, None, None, :]  # (out, in) -> OHWI
    ok_op = opcode == (_DEPTHWISE if layer.depthwise else _CONV) or (
        layer.name == "logits" and opcode == _FULLY_CONNECTED)
    ok_shape = kernel.ndim == 4 and all(e is None or e == s for e, s in zip(expected, kernel.shape))
    ok_options = (stride_h == stride_w == layer.stride and dil_h == dil_w == 1 and multiplier == 1
                  and (ks == 1 or padding == tflite.Padding.SAME) and activation == layer.activation)
    if not (ok_op and ok_shape and ok_options):
        want = tuple("*" if e is None else e for e in expected)
        raise FsjaxError(
            f"{path}: operator {k} ('{weight_name}') should be MobileNetV2's {layer.name}, a {kind} "
            f"with weights {want}, stride {layer.stride}, SAME padding, {layer.activation}; it is "
            f"{tflite.utils.opcode2name(opcode)} with weights {tuple(kernel.shape)}, stride "
            f"{stride_h}x{stride_w}, dilation {dil_h}x{dil_w}, "
            f"{'SAME' if padding == tflite.Padding.SAME else 'VALID'} padding, {activation} "
            f"(only width-1.0 MobileNetV2 files are supported)")
    out_features = kernel.shape[3] if layer.depthwise else kernel.shape[0]
    if len(inputs) > 2 and inputs[2] >= 0:
        bias = graph.constant(inputs[2]).reshape(-1)
    else:
        bias = np.zeros(out_features, np.float32)
    if bias.shape != (out_features,):
        raise FsjaxError(f"{path}: operator {k} ('{weight_name}') has bias of shape {bias.shape}, "
                         f"expected ({out_features},)")
    # TFLite stores conv weights OHWI and depthwise 1HWC; Flax wants HWIO and (kh, kw, 1, C).
    kernel = kernel.transpose(1, 2, 0, 3) if layer.depthwise else kernel.transpose(1, 2, 3, 0)
    return FoldedConv(layer.name, np.ascontiguousarray(kernel), bias, layer.stride,
                      layer.depthwise, activation, weight_name)


def load_tflite_weights(path: str | Path) -> list[FoldedConv]:
    """Every convolution of a MobileNetV2 TFLite file, dequantized, in graph order.

    The file's CONV_2D / DEPTHWISE_CONV_2D (and a FULLY_CONNECTED logits layer) are matched in
    order to the convolutions of :class:`~fsjax.model.MobileNetV2Classifier` (stem, 17 blocks'
    expand/depthwise/project, ``head_conv``, ``logits``); each must have the expected kernel
    shape, stride and fused activation and read the previous one's output. A file may stop
    early (a headless feature extractor); callers check that what they need is there.

    Args:
      path: a ``.tflite`` file.
    Returns:
      ``FoldedConv`` list, at most 53 long (52 for stem + blocks + head_conv, then logits).
    Raises:
      FsjaxError: missing, not TFLite, truncated or corrupt file, or not a width-1.0 MobileNetV2.
    """
    path = Path(path)
    try:
        graph = _Graph(path)
        conv_ops = [k for k in range(graph.graph.OperatorsLength())
                    if graph.opcode(k) in (_CONV, _DEPTHWISE, _FULLY_CONNECTED)]
        layers = _architecture()
        if len(conv_ops) > len(layers):
            raise FsjaxError(f"{path}: has {len(conv_ops)} convolutions, more than MobileNetV2's "
                             f"{len(layers)} (only width-1.0 MobileNetV2 files are supported)")
        convs = []
        for i, (k, layer) in enumerate(zip(conv_ops, layers)):
            ancestors = graph.conv_ancestors(int(graph.graph.Operators(k).InputsAsNumpy()[0]))
            if (i == 0 and ancestors) or (i > 0 and conv_ops[i - 1] not in ancestors):
                raise FsjaxError(f"{path}: operator {k} does not follow the previous convolution; "
                                 f"the graph is not a MobileNetV2 chain")
            convs.append(_read_conv(graph, k, layer))
        return convs
    except FsjaxError:
        raise
    except (IndexError, struct.error, ValueError, TypeError, AttributeError, UnicodeDecodeError) as exc:
        raise FsjaxError(f"{path}: corrupt or truncated TensorFlow Lite file "
                         f"({' '.join(str(exc).split())})") from exc


def _conv_bn_variables(conv: FoldedConv) -> tuple[dict, dict]:
    """A folded conv as ``ConvBN`` (params, batch_stats) whose batch norm is identity + bias."""
    channels = conv.bias.shape[0]
    params = {"conv": {"kernel": conv.kernel},
              "bn": {"scale": np.ones(channels, np.float32), "bias": conv.bias}}
    # (x - 0) / sqrt(var + eps) == x with var = 1 - eps.
    stats = {"bn": {"mean": np.zeros(channels, np.float32),
                    "var": np.full(channels, 1.0 - model.BN_EPSILON, np.float32)}}
    return params, stats


def _variables(convs: list[FoldedConv], names: list[str], prefix: str, path: Path, what: str) -> dict:
    """``{'params', 'batch_stats'}`` holding the convs ``names`` (prefix stripped from paths)."""
    by_name = {c.name: c for c in convs}
    missing = [n for n in names if n not in by_name]
    if missing:
        raise FsjaxError(f"{path}: has {len(convs)} MobileNetV2 convolutions, {what} needs "
                         f"{len(names)} (first missing: {missing[0]})")
    params, stats = {}, {}
    for name in names:
        conv = by_name[name]
        key = tuple(name[len(prefix):].split("/"))
        if name == "logits":
            params[key + ("kernel",)] = conv.kernel
            params[key + ("bias",)] = conv.bias
            continue
        p, s = _conv_bn_variables(conv)
        params.update({key + k: v for k, v in traverse_util.flatten_dict(p).items()})
        stats.update({key + k: v for k, v in traverse_util.flatten_dict(s).items()})
    return {"params": traverse_util.unflatten_dict(params),
            "batch_stats": traverse_util.unflatten_dict(stats)}


def backbone_variables(path: str | Path, num_blocks: int = model.FEATURE_BLOCKS) -> dict:
    """``{'params', 'batch_stats'}`` of ``MobileNetV2Features(num_blocks)`` from a TFLite file.

    Args:
      path: a MobileNetV2 ``.tflite`` file.
      num_blocks: how many inverted-residual blocks (0..17; FreespaceNet uses 13).
    Returns:
      numpy float32 trees with keys ``stem``, ``block_0`` .. ``block_{num_blocks-1}``.
    """
    path = Path(path)
    if not 0 <= num_blocks <= CLASSIFIER_BLOCKS:
        raise FsjaxError(f"num_blocks must be in 0..{CLASSIFIER_BLOCKS}, got {num_blocks}")
    names = [layer.name for layer in _architecture() if layer.name == "backbone/stem"
             or any(layer.name.startswith(f"backbone/block_{i}/") for i in range(num_blocks))]
    return _variables(load_tflite_weights(path), names, "backbone/", path,
                      f"a {num_blocks}-block backbone")


def classifier_variables(path: str | Path) -> dict:
    """``{'params', 'batch_stats'}`` of the full ``MobileNetV2Classifier`` from a TFLite file.

    Build the classifier with ``num_classes = variables['params']['logits']['bias'].shape[0]``
    (1001 for both known files: index 0 is "background").
    """
    path = Path(path)
    names = [layer.name for layer in _architecture()]
    return _variables(load_tflite_weights(path), names, "", path, "the classifier")


def load_into(variables: Mapping[str, Any], path: str | Path) -> dict:
    """FreespaceNet variables with their ``backbone`` replaced by a TFLite file's weights.

    Every other leaf is kept as it is. Each replaced leaf keeps its shape, dtype and (for
    ``jax.Array`` leaves) its sharding. The number of blocks is read off the variables.

    Args:
      variables: ``{'params', 'batch_stats'}`` of :class:`~fsjax.model.FreespaceNet` (e.g. from
        :func:`fsjax.model.init_variables`).
      path: a MobileNetV2 ``.tflite`` file.
    Returns:
      a new variables dict (the input is not modified).
    Raises:
      FsjaxError: bad file, or its backbone does not fit the variables' (names a leaf).
    """
    path = Path(path)
    variables = flax.core.unfreeze(variables)
    try:
        current = {c: variables[c]["backbone"] for c in ("params", "batch_stats")}
    except (KeyError, TypeError):
        raise FsjaxError(f"{path}: the variables to load into have no params/batch_stats 'backbone' "
                         f"(not FreespaceNet variables)") from None
    num_blocks = sum(1 for key in current["params"] if key.startswith("block_"))
    loaded = backbone_variables(path, num_blocks)
    for collection, old_tree in current.items():
        old, new = traverse_util.flatten_dict(old_tree), traverse_util.flatten_dict(loaded[collection])
        if set(old) != set(new):
            extra = sorted("/".join(k) for k in set(old) ^ set(new))
            raise FsjaxError(f"{path}: backbone {collection} do not match the model's: "
                             f"{', '.join(extra[:3])} differ")
        replaced = {}
        for key, old_leaf in old.items():
            value = new[key]
            if tuple(value.shape) != tuple(old_leaf.shape):
                raise FsjaxError(f"{path}: backbone/{'/'.join(key)} has shape {value.shape} in the "
                                 f"file, {tuple(old_leaf.shape)} in the model")
            value = value.astype(old_leaf.dtype)
            replaced[key] = (jax.device_put(value, old_leaf.sharding)
                             if isinstance(old_leaf, jax.Array) else value)
        variables[collection]["backbone"] = traverse_util.unflatten_dict(replaced)
    return variables
