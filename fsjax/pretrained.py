"""MobileNetV2 weights from TensorFlow Lite files, mapped onto :mod:`fsjax.model`.

Two layouts are known (docs/DESIGN.md, "Pretrained weights"); a file is read as the one it fits.

The ImageNet classifier (stem, 17 blocks at output stride 32, 1x1 conv 1280, logits):

* ``mobilenet_v2_1.0_224_quant.tflite``, the official TF-slim model: uint8 weights with one
  scale and zero point per tensor.
* ``tf2_mobilenet_v2_1.0_224_ptq.tflite``, from the Keras application: int8 weights with one
  scale per output channel, after a leading QUANTIZE op.

Both have 1001 classes (index 0 = "background", as in ``imagenet_labels.txt``). Float32/float16
files with the same graph are read the same way (their tensors have no quantization).

DeepLabV3+ on ADE20K (stem, 17 blocks at output stride 16, then a segmentation head):

* ``deeplabv3_mnv2_ade20k_uint8.tflite``: uint8, one scale per tensor, ReLU6 left to the
  output tensors' [0, 6] range instead of fused.
* ``deeplabv3_mnv2_ade20k_int8.tflite``: int8, one scale per output channel.

What maps onto FreespaceNet (:func:`load_into`):

* stem and blocks 0-12 -> ``backbone``: the same in both layouts.
* DeepLab's block 13 -> ``head_block_0``: at output stride 16 its stride is 1, as fsjax's.
* not DeepLab's block 14 -> ``head_block_1``: same shapes, but DeepLab dilates it by 2.
* not ImageNet's block 13 -> ``head_block_0``: stride 2 there, 1 in fsjax.
* not DeepLab's ``aspp0`` / ``image_pooling`` (320 -> 256) -> ``head_conv`` (160 -> 256).
* not DeepLab's ``concat_projection`` (512 -> 256) -> ``pyramid/fuse`` (1024 -> 256).
* not DeepLab's decoder (depthwise-separable, stride 4, 304 in) -> fsjax's (3x3 dense, 384 in).
* not DeepLab's ``logits/semantic`` (32 classes, 128x128) -> ``classifier`` (2 classes).

The files keep only the graph's convolutions, in order: stem, then each block's expand
(absent in block 0), depthwise and project, then the classifier's 1x1 conv 1280 and logits
or DeepLab's head (which this module reads no further). Batch norm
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
      dilation: kernel dilation (the same along both axes).
      depthwise: whether it is a depthwise convolution.
      activation: its activation, ``"relu6"`` or ``"none"``.
      tensor: the weight tensor's name in the file (for messages).
      operator: the operator's index in the file's graph.
    """

    name: str
    kernel: np.ndarray
    bias: np.ndarray
    stride: int
    dilation: int
    depthwise: bool
    activation: str
    tensor: str
    operator: int


@dataclasses.dataclass(frozen=True)
class _Layer:
    """What a Flax layer (or a file's layout) expects of one convolution (``out=None``: any width)."""

    name: str
    kernel_size: int
    in_features: int
    out_features: int | None
    stride: int
    depthwise: bool
    activation: str
    dilation: int = 1


def _block_layers(prefix: str, in_features: int, expansion: int, filters: int, stride: int,
                  dilation: int = 1) -> list[_Layer]:
    """The convolutions of one inverted residual (``model.InvertedResidual``) named ``prefix``."""
    hidden = in_features * expansion
    layers = []
    if expansion != 1:
        layers.append(_Layer(f"{prefix}/expand", 1, in_features, hidden, 1, False, "relu6"))
    layers.append(_Layer(f"{prefix}/depthwise", 3, hidden, hidden, stride, True, "relu6", dilation))
    layers.append(_Layer(f"{prefix}/project", 1, hidden, filters, 1, False, "none"))
    return layers


def _mobilenet_layers(num_blocks: int, output_stride: int | None = None) -> list[_Layer]:
    """Stem + the first ``num_blocks`` blocks, in the order a TFLite graph runs them.

    With ``output_stride``, TF-slim's atrous rule (DeepLab): once the features reach that
    stride, each later stride becomes 1 and multiplies the following blocks' dilation instead.
    """
    layers = [_Layer("backbone/stem", 3, 3, 32, 2, False, "relu6")]
    channels = 32
    for i, (expansion, filters, stride, dilation) in enumerate(
            model.atrous_settings(model.block_settings(num_blocks), output_stride or 0)):
        layers += _block_layers(f"backbone/block_{i}", channels, expansion, filters, stride, dilation)
        channels = filters
    return layers


def _architecture() -> list[_Layer]:
    """The convolutions of ``MobileNetV2Classifier``, in the order the TFLite graph runs them."""
    layers = _mobilenet_layers(CLASSIFIER_BLOCKS)
    channels = layers[-1].out_features
    layers.append(_Layer("head_conv", 1, channels, HEAD_FEATURES, 1, False, "relu6"))
    layers.append(_Layer("logits", 1, HEAD_FEATURES, None, 1, False, "none"))
    return layers


@dataclasses.dataclass(frozen=True)
class _Layout:
    """A known graph: its MobileNetV2 convolutions, and whether more (a head not read) follow."""

    description: str
    layers: tuple[_Layer, ...]
    head_follows: bool


# Tried in this order; a file that fits neither is reported against the one it follows furthest.
_LAYOUTS = (
    _Layout("ImageNet MobileNetV2 classifier", tuple(_architecture()), False),
    _Layout("DeepLabV3+ MobileNetV2 at output stride 16", tuple(_mobilenet_layers(CLASSIFIER_BLOCKS, 16)),
            True),
)
_KNOWN = "known: width-1.0 " + " or ".join(layout.description for layout in _LAYOUTS)


def _flax_shape(layer: _Layer) -> tuple:
    """The kernel shape ``layer`` has in Flax (HWIO; depthwise ``(k, k, 1, C)``); None: any."""
    k = layer.kernel_size
    return (k, k, 1, layer.in_features) if layer.depthwise else (k, k, layer.in_features,
                                                                 layer.out_features)


def _computes(conv: FoldedConv, layer: _Layer) -> bool:
    """Whether the file's ``conv`` computes what ``layer`` computes (shapes, stride, dilation,
    activation): the one rule for which of a file's layers an fsjax layer takes."""
    return (conv.depthwise == layer.depthwise and conv.stride == layer.stride
            and conv.dilation == layer.dilation and conv.activation == layer.activation
            and conv.kernel.ndim == 4
            and all(e is None or e == s for e, s in zip(_flax_shape(layer), conv.kernel.shape)))


def _describe(kernel_shape: tuple, depthwise: bool, stride: int, dilation: int, activation: str) -> str:
    kind = "depthwise conv" if depthwise else "conv"
    return (f"a {kind} {tuple('*' if d is None else d for d in kernel_shape)}, stride {stride}, "
            f"dilation {dilation}, {activation}")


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


def _integer_range(graph: _Graph, tensor: int) -> tuple[float, float, float] | None:
    """``(lowest, highest, step)`` an integer tensor with one scale can hold; None otherwise."""
    t = graph.graph.Tensors(tensor)
    quant, dtype = t.Quantization(), _NUMPY_TYPES.get(t.Type())
    if quant is None or quant.ScaleLength() != 1 or dtype is None or dtype.kind == "f":
        return None
    scale = float(quant.ScaleAsNumpy()[0])
    zero_point = int(quant.ZeroPointAsNumpy()[0]) if quant.ZeroPointLength() else 0
    info = np.iinfo(dtype)
    return (info.min - zero_point) * scale, (info.max - zero_point) * scale, scale


def _clamps_to_relu6(graph: _Graph, tensor: int) -> bool:
    """Whether an integer tensor can hold only [0, 6] (to within one step)."""
    held = _integer_range(graph, tensor)
    return held is not None and held[0] == 0 and abs(held[1] - 6.0) <= held[2]


def _clamps_below_at_zero(graph: _Graph, tensor: int) -> bool:
    """Whether an integer tensor's lowest value is 0 (a ReLU left to the output type's range)."""
    held = _integer_range(graph, tensor)
    return held is not None and held[0] == 0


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
    output = int(graph.graph.Operators(k).OutputsAsNumpy()[0])
    if activation == "none" and opcode != _FULLY_CONNECTED and _clamps_to_relu6(graph, output):
        # An integer kernel clamps to its output type's range; [0, 6] there is ReLU6.
        activation = "relu6"
    elif activation == "none" and layer.activation == "relu" and _clamps_below_at_zero(graph, output):
        activation = "relu"

    kind = "depthwise conv" if layer.depthwise else "conv"
    ks, out = layer.kernel_size, layer.out_features
    expected = (1, ks, ks, layer.in_features) if layer.depthwise else (out, ks, ks, layer.in_features)
    if opcode == _FULLY_CONNECTED and layer.kernel_size == 1 and kernel.ndim == 2:
        kernel = kernel[:, None, None, :]  # (out, in) -> OHWI
    ok_op = opcode == (_DEPTHWISE if layer.depthwise else _CONV) or (
        layer.name == "logits" and opcode == _FULLY_CONNECTED)
    ok_shape = kernel.ndim == 4 and all(e is None or e == s for e, s in zip(expected, kernel.shape))
    ok_options = (stride_h == stride_w == layer.stride and dil_h == dil_w == layer.dilation
                  and multiplier == 1 and (ks == 1 or padding == tflite.Padding.SAME)
                  and activation == layer.activation)
    if not (ok_op and ok_shape and ok_options):
        want = tuple("*" if e is None else e for e in expected)
        raise FsjaxError(
            f"{path}: operator {k} ('{weight_name}') should be MobileNetV2's {layer.name}, a {kind} "
            f"with weights {want}, stride {layer.stride}, dilation {layer.dilation}, SAME padding, "
            f"{layer.activation}; it is {tflite.utils.opcode2name(opcode)} with weights "
            f"{tuple(kernel.shape)}, stride {stride_h}x{stride_w}, dilation {dil_h}x{dil_w}, "
            f"{'SAME' if padding == tflite.Padding.SAME else 'VALID'} padding, {activation} "
            f"(not a known MobileNetV2 layout; {_KNOWN})")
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
    return FoldedConv(layer.name, np.ascontiguousarray(kernel), bias, layer.stride, layer.dilation,
                      layer.depthwise, activation, weight_name, k)


def _match(graph: _Graph, conv_ops: list[int], layout: _Layout
           ) -> tuple[list[FoldedConv], FsjaxError | None]:
    """The file's convolutions read as ``layout``'s, and the error where it stops fitting."""
    path, layers = graph.path, layout.layers
    convs = []
    for i, (k, layer) in enumerate(zip(conv_ops, layers)):
        ancestors = graph.conv_ancestors(int(graph.graph.Operators(k).InputsAsNumpy()[0]))
        if (i == 0 and ancestors) or (i > 0 and conv_ops[i - 1] not in ancestors):
            return convs, FsjaxError(f"{path}: operator {k} does not follow the previous convolution; "
                                     f"the graph is not a MobileNetV2 chain")
        try:
            convs.append(_read_conv(graph, k, layer))
        except FsjaxError as exc:
            return convs, exc
    if len(conv_ops) > len(layers) and not layout.head_follows:
        return convs, FsjaxError(f"{path}: has {len(conv_ops)} convolutions, more than the "
                                 f"{layout.description}'s {len(layers)} ({_KNOWN})")
    return convs, None


def load_tflite_weights(path: str | Path) -> list[FoldedConv]:
    """Every MobileNetV2 convolution of a TFLite file, dequantized, in graph order.

    The file's CONV_2D / DEPTHWISE_CONV_2D (and a FULLY_CONNECTED logits layer) are matched in
    order to a known layout's convolutions: the ImageNet classifier's
    (:class:`~fsjax.model.MobileNetV2Classifier`: stem, 17 blocks' expand/depthwise/project,
    ``head_conv``, ``logits``), else DeepLabV3+'s (stem and 17 blocks at output stride 16:
    block 13 at stride 1, blocks 14-16 dilated by 2; its segmentation head is not read). Each
    must have the expected kernel shape, stride, dilation and activation and read the previous
    one's output. A file may stop early (a headless feature extractor); callers check that what
    they need is there (and that it computes what their layer computes).

    Args:
      path: a ``.tflite`` file.
    Returns:
      ``FoldedConv`` list named as in the classifier, at most 53 long (52 for stem + blocks +
      head_conv, then logits; 51 for DeepLab).
    Raises:
      FsjaxError: missing, not TFLite, truncated or corrupt file, or neither known layout
        (the message names the first layer where the file departs from the nearer one).
    """
    path = Path(path)
    try:
        graph = _Graph(path)
        conv_ops = [k for k in range(graph.graph.OperatorsLength())
                    if graph.opcode(k) in (_CONV, _DEPTHWISE, _FULLY_CONNECTED)]
        results = [_match(graph, conv_ops, layout) for layout in _LAYOUTS]
        for convs, error in results:
            if error is None:
                return convs
        raise max(results, key=lambda result: len(result[0]))[1]  # ties: the first layout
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


def _take(convs: list[FoldedConv], layers: list[_Layer], path: Path, what: str) -> list[FoldedConv]:
    """The file's convs named as ``layers``; raises unless each computes what its layer does."""
    by_name = {c.name: c for c in convs}
    missing = [layer.name for layer in layers if layer.name not in by_name]
    if missing:
        raise FsjaxError(f"{path}: has {len(convs)} MobileNetV2 convolutions, {what} needs "
                         f"{len(layers)} (first missing: {missing[0]})")
    for layer in layers:
        conv = by_name[layer.name]
        if not _computes(conv, layer):
            found = _describe(conv.kernel.shape, conv.depthwise, conv.stride, conv.dilation,
                              conv.activation)
            needed = _describe(_flax_shape(layer), layer.depthwise, layer.stride, layer.dilation,
                               layer.activation)
            raise FsjaxError(f"{path}: {layer.name} is {found} in the file; {what} needs {needed}")
    return [by_name[layer.name] for layer in layers]


def _variables(convs: list[FoldedConv], prefix: str) -> dict:
    """``{'params', 'batch_stats'}`` holding ``convs`` (``prefix`` stripped from their names)."""
    params, stats = {}, {}
    for conv in convs:
        name = conv.name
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
      num_blocks: how many inverted-residual blocks (0..17; FreespaceNet uses 13; DeepLab files
        have 13 that compute what ``MobileNetV2Features`` computes).
    Returns:
      numpy float32 trees with keys ``stem``, ``block_0`` .. ``block_{num_blocks-1}``.
    """
    path = Path(path)
    if not 0 <= num_blocks <= CLASSIFIER_BLOCKS:
        raise FsjaxError(f"num_blocks must be in 0..{CLASSIFIER_BLOCKS}, got {num_blocks}")
    convs = _take(load_tflite_weights(path), _mobilenet_layers(num_blocks), path,
                  f"a {num_blocks}-block backbone")
    return _variables(convs, "backbone/")


def classifier_variables(path: str | Path) -> dict:
    """``{'params', 'batch_stats'}`` of the full ``MobileNetV2Classifier`` from a TFLite file.

    Build the classifier with ``num_classes = variables['params']['logits']['bias'].shape[0]``
    (1001 for both known ImageNet files: index 0 is "background").
    """
    path = Path(path)
    return _variables(_take(load_tflite_weights(path), _architecture(), path, "the classifier"), "")


def freespace_layers(path: str | Path, num_blocks: int = model.FEATURE_BLOCKS,
                     head_blocks: int = len(model.HEAD_BLOCKS)) -> list[FoldedConv]:
    """The file's convolutions that FreespaceNet takes, named by FreespaceNet's variables.

    Always the stem and blocks ``0 .. num_blocks-1`` (``backbone/...``). Then, for as long as it
    holds, the file's block ``num_blocks + i`` as ``head_block_i`` when it computes what
    FreespaceNet's does (:data:`fsjax.model.HEAD_BLOCKS`: shapes, stride 1, no dilation):
    DeepLab's block 13 (stride 1 at output stride 16) does; ImageNet's block 13 (stride 2) and
    DeepLab's block 14 (dilation 2) do not.

    Args:
      path: a MobileNetV2 ``.tflite`` file.
      num_blocks: the backbone's blocks (FreespaceNet: 13).
      head_blocks: how many of FreespaceNet's head blocks the model has (0..2).
    Returns:
      ``FoldedConv`` list in graph order; ``operator`` says which of the file's ops each one is.
    """
    path = Path(path)
    convs = load_tflite_weights(path)
    taken = _take(convs, _mobilenet_layers(num_blocks), path, f"a {num_blocks}-block backbone")
    by_name = {c.name: c for c in convs}
    channels = taken[-1].kernel.shape[-1]
    for i, (expansion, filters, stride) in enumerate(model.HEAD_BLOCKS[:head_blocks]):
        wanted = _block_layers(f"head_block_{i}", channels, expansion, filters, stride)
        in_file = _block_layers(f"backbone/block_{num_blocks + i}", channels, expansion, filters, stride)
        found = [by_name.get(layer.name) for layer in in_file]
        if not all(conv is not None and _computes(conv, layer) for conv, layer in zip(found, wanted)):
            break
        taken += [dataclasses.replace(conv, name=layer.name) for conv, layer in zip(found, wanted)]
        channels = filters
    return taken


def freespace_variables(path: str | Path, num_blocks: int = model.FEATURE_BLOCKS,
                        head_blocks: int = len(model.HEAD_BLOCKS)) -> dict:
    """``{'params', 'batch_stats'}`` of the FreespaceNet parts a TFLite file initialises:
    ``backbone`` and the ``head_block_i`` of :func:`freespace_layers` (top-level keys)."""
    return _variables(freespace_layers(path, num_blocks, head_blocks), "")


# DeepLabV3+'s head (ModelConfig decoder "deeplab"): each conv's layer in FreespaceNet, told
# apart in the file by (depthwise, input channels, output channels); the two 320 -> 256 convs
# by whether an average pool feeds them. ``scene_logits`` is the file's own classifier.
_DEEPLAB_HEAD = (
    _Layer("head/aspp0", 1, 320, 256, 1, False, "relu"),
    _Layer("head/image_pooling", 1, 320, 256, 1, False, "relu"),
    _Layer("head/concat_projection", 1, 512, 256, 1, False, "relu"),
    _Layer("head/feature_projection0", 1, 144, 48, 1, False, "relu"),
    _Layer("head/decoder_conv0_depthwise", 3, 304, 304, 1, True, "relu"),
    _Layer("head/decoder_conv0_pointwise", 1, 304, 256, 1, False, "relu"),
    _Layer("head/decoder_conv1_depthwise", 3, 256, 256, 1, True, "relu"),
    _Layer("head/decoder_conv1_pointwise", 1, 256, 256, 1, False, "relu"),
    _Layer("scene_logits", 1, 256, None, 1, False, "none"),
)
_AVERAGE_POOL = tflite.BuiltinOperator.AVERAGE_POOL_2D


def deeplab_layers(path: str | Path) -> list[FoldedConv]:
    """Every convolution of a DeepLabV3+ MobileNetV2 file, named by FreespaceNet's variables
    with decoder "deeplab": ``backbone/...`` (stem and 17 blocks at output stride 16), then
    ``head/...`` (:data:`_DEEPLAB_HEAD`), then ``scene_logits`` (the file's 256 -> classes
    classifier, which FreespaceNet's 2-class ``classifier`` does not take).

    Raises:
      FsjaxError: not a DeepLabV3+ MobileNetV2 file (an ImageNet file has no head), or a head
        convolution missing or not as expected (names it).
    """
    path = Path(path)
    backbone = _take(load_tflite_weights(path), _mobilenet_layers(model.DEEPLAB_BLOCKS, 16), path,
                     "a DeepLabV3+ backbone")
    graph = _Graph(path)
    used = {conv.operator for conv in backbone}
    found = {}
    for k in range(graph.graph.OperatorsLength()):
        if k in used or graph.opcode(k) not in (_CONV, _DEPTHWISE):
            continue
        op = graph.graph.Operators(k)
        weights = graph.graph.Tensors(int(op.InputsAsNumpy()[1])).ShapeAsNumpy()
        depthwise = graph.opcode(k) == _DEPTHWISE
        in_features, out_features = int(weights[3]), int(weights[3] if depthwise else weights[0])
        producer = graph.producers.get(int(op.InputsAsNumpy()[0]))
        pooled = producer is not None and graph.opcode(producer) == _AVERAGE_POOL
        for layer in _DEEPLAB_HEAD:
            if (layer.depthwise == depthwise and layer.in_features == in_features
                    and layer.out_features in (None, out_features)
                    and (layer.name != "head/aspp0" or not pooled)
                    and (layer.name != "head/image_pooling" or pooled)
                    and layer.name not in found):
                found[layer.name] = _read_conv(graph, k, layer)
                break
    missing = [layer for layer in _DEEPLAB_HEAD if layer.name not in found]
    if missing:
        raise FsjaxError(f"{path}: has no DeepLabV3+ head {missing[0].name} (a conv of "
                         f"{missing[0].in_features} input channels); decoder 'deeplab' loads only "
                         f"the DeepLabV3+ MobileNetV2 files")
    return backbone + [found[layer.name] for layer in _DEEPLAB_HEAD]


def deeplab_variables(path: str | Path) -> dict:
    """``{'params', 'batch_stats'}`` of FreespaceNet (decoder "deeplab") from a DeepLabV3+ file:
    ``backbone`` and ``head`` (everything but the 2-class ``classifier``)."""
    return _variables([conv for conv in deeplab_layers(path) if conv.name != "scene_logits"], "")


def load_into(variables: Mapping[str, Any], path: str | Path) -> dict:
    """FreespaceNet variables with the parts a TFLite file has replaced by its weights.

    The ``backbone`` always; for a DeepLab file also ``head_block_0`` (:func:`freespace_layers`),
    or, into the DeepLabV3+ network (decoder "deeplab"), its whole ``backbone`` and ``head``
    (:func:`deeplab_variables`; only the 2-class ``classifier`` stays as it was).
    Every other leaf is kept as it is. Each replaced leaf keeps its shape, dtype and (for
    ``jax.Array`` leaves) its sharding. The number of blocks is read off the variables.

    Args:
      variables: ``{'params', 'batch_stats'}`` of :class:`~fsjax.model.FreespaceNet` (e.g. from
        :func:`fsjax.model.init_variables`).
      path: a MobileNetV2 ``.tflite`` file (ImageNet classifier or DeepLabV3+ layout).
    Returns:
      a new variables dict (the input is not modified).
    Raises:
      FsjaxError: bad file, or its backbone does not fit the variables' (names a leaf).
    """
    path = Path(path)
    variables = flax.core.unfreeze(variables)
    try:
        backbone, _ = variables["params"]["backbone"], variables["batch_stats"]["backbone"]
    except (KeyError, TypeError):
        raise FsjaxError(f"{path}: the variables to load into have no params/batch_stats 'backbone' "
                         f"(not FreespaceNet variables)") from None
    num_blocks = sum(1 for key in backbone if key.startswith("block_"))
    head_blocks = sum(1 for key in variables["params"] if key.startswith("head_block_"))
    if "head" in variables["params"]:
        loaded = deeplab_variables(path)
    else:
        loaded = freespace_variables(path, num_blocks, head_blocks)
    for collection in ("params", "batch_stats"):
        for part, new_tree in loaded[collection].items():
            old = traverse_util.flatten_dict(variables[collection][part])
            new = traverse_util.flatten_dict(new_tree)
            if set(old) != set(new):
                extra = sorted("/".join(k) for k in set(old) ^ set(new))
                raise FsjaxError(f"{path}: {part} {collection} do not match the model's: "
                                 f"{', '.join(extra[:3])} differ")
            replaced = {}
            for key, old_leaf in old.items():
                value = new[key]
                if tuple(value.shape) != tuple(old_leaf.shape):
                    raise FsjaxError(f"{path}: {part}/{'/'.join(key)} has shape {value.shape} in the "
                                     f"file, {tuple(old_leaf.shape)} in the model")
                value = value.astype(old_leaf.dtype)
                replaced[key] = (jax.device_put(value, old_leaf.sharding)
                                 if isinstance(old_leaf, jax.Array) else value)
            variables[collection][part] = traverse_util.unflatten_dict(replaced)
    return variables
