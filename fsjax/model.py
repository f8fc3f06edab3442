"""FreespaceNet (Singhani 2019) and the MobileNetV2 pieces it is built from, in Flax linen.

Layer for layer as in docs/DESIGN.md, "Network":

    image (B,S,S,3) --MobileNetV2 stem + 13 blocks--> (B,S/16,S/16,96)
      --2 inverted residuals (6, 160)--> --1x1 conv 256-->
      --atrous pyramid (1x1 | 3x3 d1 | 3x3 d2 | 3x3 d4, concat, 1x1 256)-->
      --transposed conv 8x8/4--> (B,S/4,S/4,256)
    aux (B,S/2,S/2,3) --3x3/2 conv 128 --1x1 conv 128--> (B,S/4,S/4,128)
    concat --3x3 conv 256 --1x1 conv 2 --transposed conv 8x8/4--> logits (B,S,S,2)

Channel 0 of the logits is obstacle/background, channel 1 free space. Batch norm lives
only in the MobileNetV2 parts (stem, inverted residuals, the 1x1 256 conv after them);
the pyramid and decoder convolutions have biases and ReLU, as the paper specifies.

Parameter names are stable (``backbone/block_3/depthwise/conv/kernel`` ...) because
:mod:`fsjax.pretrained` maps the ImageNet weights onto them.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from typing import Any, Callable, NamedTuple, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from fsjax import ops
from fsjax.config import ModelConfig
from fsjax.errors import FsjaxError

# MobileNetV2 inverted-residual settings (expansion, filters, repeats, stride) of the full
# ImageNet network; FreespaceNet uses the first five rows (13 blocks, output stride 16).
MOBILENET_V2_BLOCKS = ((1, 16, 1, 1), (6, 24, 2, 2), (6, 32, 3, 2), (6, 64, 4, 2),
                       (6, 96, 3, 1), (6, 160, 3, 2), (6, 320, 1, 1))
FEATURE_BLOCKS = 13
# FreespaceNet's inverted residuals after the backbone: (expansion, filters, stride), no dilation.
HEAD_BLOCKS = ((6, 160, 1), (6, 160, 1))
# Keras MobileNetV2's batch-norm epsilon (the pretrained weights were trained with it).
BN_EPSILON = 1e-3
# Running-statistics decay. Keras uses 0.999, but the TFLite weights come with batch norm folded
# away (running stats start as the identity), and 0.999 leaves them far from the data's after a
# fine-tune of a few hundred steps (val mIoU 0.42 after one CamVid epoch); 0.9 (PyTorch's 0.1)
# converges within ~50 steps.
BN_MOMENTUM = 0.9


class Kernels(NamedTuple):
    """The convolution implementations a network is built with, as the Flax ResNet example
    takes ``conv: ModuleDef``: a property of the machine it runs on, not of the trained model
    (checkpoints do not store it; both sets compute the same function)."""

    conv: Callable
    depthwise_conv: Callable
    conv_transpose: Callable


# fsjax.ops' CPU-tuned forms (Winograd, shifted depthwise sums, overlap-add, custom gradients).
FAST_KERNELS = Kernels(ops.conv, ops.depthwise_conv, ops.conv_transpose)
# XLA's own convolutions (cuDNN on GPU): the plain forms the fast ones are proven equal to.
XLA_KERNELS = Kernels(ops.conv_reference, ops.depthwise_conv_reference, ops.conv_transpose_reference)
KERNEL_CHOICES = ("auto", "fast", "xla")


def select_kernels(choice: "str | Kernels | None" = None) -> Kernels:
    """The kernels for ``choice``: "fast", "xla", or "auto" (the default; fast on CPU, XLA's own
    on GPU/TPU). ``None`` reads ``$FSJAX_KERNELS`` (default "auto"), which ``fsjax --kernels``
    sets for every command."""
    if isinstance(choice, Kernels):
        return choice
    where = "--kernels" if choice is not None else "FSJAX_KERNELS"
    choice = os.environ.get("FSJAX_KERNELS", "auto") if choice is None else choice
    if choice not in KERNEL_CHOICES:
        raise FsjaxError(f"{where}: must be one of {', '.join(KERNEL_CHOICES)}, got {choice!r}")
    if choice == "auto":
        choice = "fast" if jax.default_backend() == "cpu" else "xla"
    return FAST_KERNELS if choice == "fast" else XLA_KERNELS


def channels(features: int, width: float = 1.0, divisor: int = 8) -> int:
    """``features`` scaled by a width multiplier, rounded as Keras's MobileNetV2 rounds
    (``_make_divisible``): to the nearest multiple of ``divisor``, at least ``divisor``, and never
    more than 10 % below the scaled value. Width 1.0 leaves every channel count as it is."""
    value = features * width
    rounded = max(divisor, int(value + divisor / 2) // divisor * divisor)
    return rounded + divisor if rounded < 0.9 * value else rounded


def block_settings(num_blocks: int, width: float = 1.0,
                   blocks_per_stage: int = 0) -> list[tuple[int, int, int]]:
    """(expansion, filters, stride) of each of the first ``num_blocks`` MobileNetV2 blocks,
    at ``width``, keeping at most ``blocks_per_stage`` blocks of each stage (0: all)."""
    settings = []
    for expansion, filters, repeats, stride in MOBILENET_V2_BLOCKS:
        for r in range(repeats):
            settings.append((expansion, channels(filters, width), stride if r == 0 else 1, r))
    return [(e, f, s) for e, f, s, r in settings[:num_blocks]
            if not blocks_per_stage or r < blocks_per_stage]


def bilinear_kernel(size: int, in_features: int, features: int) -> np.ndarray:
    """``(size, size, in, out)`` transposed-conv kernel that upsamples each channel bilinearly.

    The FCN initialisation: channel c maps to channel c with a separable triangle filter;
    cross-channel weights are zero.
    """
    taps = ops.bilinear_taps(size)
    filt = np.outer(taps, taps)
    kernel = np.zeros((size, size, in_features, features), np.float32)
    for c in range(min(in_features, features)):
        kernel[:, :, c, c] = filt
    return kernel


def bilinear_init(key, shape, dtype=jnp.float32):
    """Flax initializer of :func:`bilinear_kernel`'s values (the key is unused), computed in
    the program from the 1D taps: as a constant, the decoder's 8x8x256x256 kernel would put
    16 MB into every program that initialises the network."""
    del key
    size, _, in_features, features = shape
    taps = jnp.asarray(ops.bilinear_taps(size))
    diagonal = jnp.eye(in_features, features, dtype=jnp.float32)
    return (jnp.outer(taps, taps)[:, :, None, None] * diagonal).astype(dtype)


def _dtype(config: ModelConfig):
    return jnp.bfloat16 if config.dtype == "bfloat16" else jnp.float32


class Conv(nn.Module):
    """Dense "SAME" convolution with optional bias; parameters as Flax's ``nn.Conv``
    (``kernel (kh, kw, C_in, features)``, ``bias``), which it equals.

    ``kernels.conv`` computes it (:data:`FAST_KERNELS`: :func:`fsjax.ops.conv`).
    """

    features: int
    kernel_size: int = 1
    stride: int = 1
    dilation: int = 1
    use_bias: bool = True
    kernels: Kernels = FAST_KERNELS
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        k = self.kernel_size
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (k, k, x.shape[-1], self.features),
                            jnp.float32)
        x = x.astype(self.dtype)
        y = self.kernels.conv(x, kernel.astype(self.dtype), self.stride, self.dilation)
        if self.use_bias:
            y = y + self.param("bias", nn.initializers.zeros, (self.features,), jnp.float32).astype(self.dtype)
        return y


class DepthwiseConv(nn.Module):
    """3x3 depthwise convolution, "SAME" padding, no bias; kernel ``(3, 3, 1, C)``."""

    stride: int = 1
    kernel_size: int = 3
    kernels: Kernels = FAST_KERNELS
    dtype: Any = jnp.float32
    dilation: int = 1

    @nn.compact
    def __call__(self, x):
        channels = x.shape[-1]
        kernel = self.param("kernel", nn.initializers.lecun_normal(in_axis=(0, 1, 2), out_axis=3),
                            (self.kernel_size, self.kernel_size, 1, channels), jnp.float32)
        x = x.astype(self.dtype)
        return self.kernels.depthwise_conv(x, kernel.astype(self.dtype), self.stride, self.dilation)


class ConvBN(nn.Module):
    """Convolution (no bias) + batch norm + optional ReLU6: MobileNetV2's basic unit.

    ``depthwise=True`` makes it a depthwise convolution over the input channels (then
    ``features`` must equal the input channel count). ``clip=False`` makes the activation a
    plain ReLU (DeepLab's head).
    """

    features: int
    kernel_size: int = 1
    stride: int = 1
    depthwise: bool = False
    activation: bool = True
    config: ModelConfig = ModelConfig()
    kernels: Kernels = FAST_KERNELS
    dilation: int = 1
    clip: bool = True

    @nn.compact
    def __call__(self, x, train: bool = False):
        dtype = _dtype(self.config)
        if self.depthwise:
            x = DepthwiseConv(self.stride, self.kernel_size, self.kernels, dtype, self.dilation,
                              name="conv")(x)
        else:
            x = Conv(self.features, self.kernel_size, self.stride, self.dilation, use_bias=False,
                     kernels=self.kernels, dtype=dtype, name="conv")(x)
        # Normalisation in float32 at least, whatever the compute dtype (mixed precision;
        # float64 in gradient checks); the activation goes on in the compute dtype.
        x = nn.BatchNorm(use_running_average=not train, momentum=BN_MOMENTUM, epsilon=BN_EPSILON,
                         dtype=jnp.promote_types(jnp.float32, dtype), name="bn")(x)
        if self.activation:
            x = ops.relu6(x, self.config.relu6_as_relu) if self.clip else nn.relu(x)
        return x.astype(dtype)


def atrous_settings(settings: list[tuple[int, int, int]], output_stride: int = 0
                    ) -> list[tuple[int, int, int, int]]:
    """(expansion, filters, stride, dilation) of each block after a stride-2 stem, with
    TF-slim's atrous rule at ``output_stride`` (0: none, every dilation 1): once the features
    reach that stride, each later stride becomes 1 and multiplies the following blocks'
    dilation instead."""
    result, current, rate = [], 2, 1
    for expansion, filters, stride in settings:
        if output_stride and current == output_stride:
            stride, dilation, rate = 1, rate, rate * stride
        else:
            dilation, current = 1, current * stride
        result.append((expansion, filters, stride, dilation))
    return result


class InvertedResidual(nn.Module):
    """MobileNetV2 bottleneck: 1x1 expand (absent when expansion is 1), 3x3 depthwise,
    linear 1x1 project, and a residual add when stride is 1 and the widths match.

    ``tap=True`` returns ``(output, depthwise output)`` (DeepLab's stride-4 features)."""

    expansion: int
    features: int
    stride: int = 1
    config: ModelConfig = ModelConfig()
    kernels: Kernels = FAST_KERNELS
    dilation: int = 1
    tap: bool = False

    @nn.compact
    def __call__(self, x, train: bool = False):
        in_features = x.shape[-1]
        unit = functools.partial(ConvBN, config=self.config, kernels=self.kernels)
        h = x
        if self.expansion != 1:
            h = unit(in_features * self.expansion, 1, name="expand")(h, train)
        hidden = unit(h.shape[-1], 3, self.stride, depthwise=True, dilation=self.dilation,
                      name="depthwise")(h, train)
        h = unit(self.features, 1, activation=False, name="project")(hidden, train)
        if self.stride == 1 and in_features == self.features:
            h = h + x.astype(h.dtype)
        return (h, hidden) if self.tap else h


class MobileNetV2Features(nn.Module):
    """MobileNetV2 stem + the first ``num_blocks`` inverted residuals (at the config's width,
    at most ``config.blocks_per_stage`` of each stage).

    ``(B, S, S, 3)`` in [-1, 1] -> ``(B, S/16, S/16, 96)`` for the default 13 blocks, width 1.

    ``output_stride`` (0: none): TF-slim's atrous rule (DeepLab), once the features reach that
    stride each later stride becomes 1 and dilates the following blocks instead.
    ``tap_block`` (-1: none): also return that block's depthwise output, as ``(x, tapped)``.
    """

    num_blocks: int = FEATURE_BLOCKS
    config: ModelConfig = ModelConfig()
    kernels: Kernels = FAST_KERNELS
    output_stride: int = 0
    tap_block: int = -1

    @nn.compact
    def __call__(self, x, train: bool = False):
        cfg = self.config
        x = ConvBN(channels(32, cfg.width), 3, 2, config=cfg, kernels=self.kernels, name="stem")(x, train)
        tapped = None
        for i, (expansion, filters, stride, dilation) in enumerate(atrous_settings(
                block_settings(self.num_blocks, cfg.width, cfg.blocks_per_stage), self.output_stride)):
            x = InvertedResidual(expansion, filters, stride, self.config, self.kernels, dilation,
                                 tap=i == self.tap_block, name=f"block_{i}")(x, train)
            if i == self.tap_block:
                x, tapped = x
        return x if self.tap_block < 0 else (x, tapped)


class MobileNetV2Classifier(nn.Module):
    """The full ImageNet MobileNetV2 (17 blocks, 1x1 conv 1280, pool, logits).

    Built from the same blocks as FreespaceNet's backbone; used to prove that imported
    ImageNet weights are mapped correctly (it must classify like the TFLite original).
    """

    num_classes: int = 1001
    config: ModelConfig = ModelConfig()
    kernels: Any = None  # a Kernels, a choice for select_kernels, or None (the default choice)

    @nn.compact
    def __call__(self, x, train: bool = False):
        kernels = select_kernels(self.kernels)
        x = MobileNetV2Features(17, self.config, kernels, name="backbone")(x, train)
        x = ConvBN(1280, 1, config=self.config, kernels=kernels, name="head_conv")(x, train)
        x = jnp.mean(x, axis=(1, 2), keepdims=True)
        x = Conv(self.num_classes, 1, kernels=kernels, dtype=_dtype(self.config), name="logits")(x)
        return x[:, 0, 0, :].astype(jnp.float32)


class AtrousPyramid(nn.Module):
    """Four parallel convs (1x1; 3x3 with dilation 1, 2, 4), 256 + ReLU each, no batch
    norm; concatenated and fused by a 1x1 conv 256 + ReLU."""

    features: int = 256
    rates: Sequence[int] = (1, 2, 4)
    kernels: Kernels = FAST_KERNELS
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        conv = functools.partial(Conv, self.features, kernels=self.kernels, dtype=self.dtype)
        branches = [nn.relu(conv(1, name="branch_1x1")(x))]
        for rate in self.rates:
            branches.append(nn.relu(conv(3, dilation=rate, name=f"branch_d{rate}")(x)))
        x = jnp.concatenate(branches, axis=-1)
        return nn.relu(conv(1, name="fuse")(x))


class Upsample4(nn.Module):
    """Transposed convolution, kernel 8x8, stride 4, "SAME", initialised to bilinear upsampling.

    ``(B, H, W, C) -> (B, 4H, 4W, features)``; parameters ``kernel (8, 8, C, features)`` and
    ``bias``, laid out as Flax's ``nn.ConvTranspose`` (which it equals).
    """

    features: int
    kernels: Kernels = FAST_KERNELS
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        kernel = self.param("kernel", bilinear_init, (8, 8, x.shape[-1], self.features), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (self.features,), jnp.float32)
        x = x.astype(self.dtype)
        return self.kernels.conv_transpose(x, kernel.astype(self.dtype), 4) + bias.astype(self.dtype)


class BilinearUpsample4(nn.Module):
    """Fixed 4x bilinear upsampling of every channel, no parameters: the transposed
    convolution of :class:`Upsample4` frozen at its bilinear initialisation, computed as two
    small matrix products (:func:`fsjax.ops.upsample_bilinear`). ``(B, H, W, C) -> (B, 4H, 4W, C)``."""

    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        return ops.upsample_bilinear(x.astype(self.dtype), 4)


def feature_upsampler(config: ModelConfig, kernels: Kernels, dtype) -> Callable[..., nn.Module]:
    """A factory of the module that brings the pyramid's features to stride 4
    (``config.feature_upsample``); call it with ``name="upsample_features"``."""
    if config.feature_upsample == "bilinear":
        return functools.partial(BilinearUpsample4, dtype)
    return functools.partial(Upsample4, channels(256, config.width), kernels, dtype)


def decoder_layers(config: ModelConfig, kernels: Kernels, dtype) -> list[tuple[str, Callable, bool]]:
    """The decoder convolution at stride 4 as ``[(name, module factory, ReLU after)]``.

    ``config.decoder``: "paper", one dense 3x3 conv 256 (bias, ReLU); "separable", its
    depthwise-separable factorisation (DeepLabV3+'s decoder form): a 3x3 depthwise conv over
    the concatenated channels, then a 1x1 conv 256 (bias, ReLU), about 1/9 of the
    multiply-adds at 384 channels.
    """
    features = channels(256, config.width)
    conv = functools.partial(Conv, kernels=kernels, dtype=dtype)
    if config.decoder == "separable":
        return [("decoder_depthwise", functools.partial(DepthwiseConv, 1, 3, kernels, dtype), False),
                ("decoder_conv", functools.partial(conv, features, 1), True)]
    return [("decoder_conv", functools.partial(conv, features, 3), True)]


# DeepLabV3+ MobileNetV2 (decoder "deeplab"): every MobileNetV2 block at output stride 16, and
# the width of its projection of the stride-4 features.
DEEPLAB_BLOCKS = 17
DEEPLAB_OUTPUT_STRIDE = 16
DEEPLAB_LOW_LEVEL_FEATURES = 48


def deeplab_blocks(config: ModelConfig) -> tuple[list[tuple[int, int, int, int]], int]:
    """Decoder "deeplab"'s backbone: (expansion, filters, stride, dilation) of each block, and
    the block whose depthwise output is the head's stride-4 input (the last block at stride 4:
    block 2, 144 channels, in the full network)."""
    settings = atrous_settings(block_settings(DEEPLAB_BLOCKS, config.width, config.blocks_per_stage),
                               DEEPLAB_OUTPUT_STRIDE)
    stride, tap = 2, 0
    for i, (_, _, block_stride, _) in enumerate(settings):
        stride *= block_stride
        if stride == 4:
            tap = i
    return settings, tap


class DeepLabHead(nn.Module):
    """DeepLabV3+'s head over MobileNetV2 features, as the ADE20K scene parser's graph computes
    it (docs/DESIGN.md): ``aspp0`` (1x1 256) beside ``image_pooling`` (global mean, 1x1 256,
    broadcast), concatenated, ``concat_projection`` (1x1 256); resized to stride 4 and
    concatenated with ``feature_projection0`` (1x1 48 of the stride-4 features); two
    depthwise-separable 3x3 convolutions at 256. Every conv has batch norm and ReLU.

    ``(x (B,S/16,S/16,320), low (B,S/4,S/4,144)) -> (B,S/4,S/4,256)``.
    """

    config: ModelConfig = ModelConfig()
    kernels: Kernels = FAST_KERNELS

    @nn.compact
    def __call__(self, x, low, train: bool = False):
        cfg = self.config
        features = channels(256, cfg.width)
        unit = functools.partial(ConvBN, config=cfg, kernels=self.kernels, clip=False)
        pooled = unit(features, 1, name="image_pooling")(jnp.mean(x, axis=(1, 2), keepdims=True), train)
        pooled = ops.resize_asymmetric(pooled, x.shape[1], x.shape[2])
        x = jnp.concatenate([pooled, unit(features, 1, name="aspp0")(x, train)], axis=-1)
        x = unit(features, 1, name="concat_projection")(x, train)
        x = ops.resize_asymmetric(x, low.shape[1], low.shape[2])
        low = unit(channels(DEEPLAB_LOW_LEVEL_FEATURES, cfg.width), 1, name="feature_projection0")(low, train)
        x = jnp.concatenate([x, low.astype(x.dtype)], axis=-1)
        for i in range(2):
            x = unit(x.shape[-1], 3, depthwise=True, name=f"decoder_conv{i}_depthwise")(x, train)
            x = unit(features, 1, name=f"decoder_conv{i}_pointwise")(x, train)
        return x


class FreespaceNet(nn.Module):
    """The paper's network. ``image (B,S,S,3)`` and ``aux (B,S/2,S/2,3)``, both in [-1,1],
    -> logits ``(B,S,S,2)`` float32 (channel 1 = free space).

    ``aux`` is the Sobel X / Sobel Y / Laplacian input of :func:`fsjax.preprocess.aux_input`;
    pass ``None`` when ``config.aux`` is off.

    ``kernels`` picks the convolution implementations (:func:`select_kernels`: "fast", "xla",
    a :class:`Kernels`, or None for ``$FSJAX_KERNELS`` / the backend's default). It is chosen
    when the network is built, not stored with the weights.

    ``config.width`` and ``config.blocks_per_stage`` scale the network down (every layer's
    channels; fewer blocks per stage, the same output stride); ``config.decoder`` and
    ``config.feature_upsample`` pick cheaper decoder layers (:func:`decoder_layers`,
    :func:`feature_upsampler`); the defaults are the paper's.

    ``freeze_backbone`` (training only): the backbone runs in eval mode and its output is a
    constant to the gradient (TrainConfig.freeze_backbone).
    """

    config: ModelConfig = ModelConfig()
    kernels: Any = None

    @nn.compact
    def __call__(self, image, aux=None, train: bool = False, freeze_backbone: bool = False):
        cfg = self.config
        dtype = _dtype(cfg)
        kernels = select_kernels(self.kernels)
        wide = functools.partial(channels, width=cfg.width)
        conv = functools.partial(Conv, kernels=kernels, dtype=dtype)
        block = functools.partial(InvertedResidual, config=cfg, kernels=kernels)
        if cfg.decoder == "deeplab":
            x, low = MobileNetV2Features(DEEPLAB_BLOCKS, cfg, kernels, DEEPLAB_OUTPUT_STRIDE,
                                         deeplab_blocks(cfg)[1], name="backbone")(
                image, train and not freeze_backbone)
            if freeze_backbone:
                x, low = jax.lax.stop_gradient(x), jax.lax.stop_gradient(low)
            x = DeepLabHead(cfg, kernels, name="head")(x, low, train)
            x = conv(2, 1, name="classifier")(x)
            return ops.resize_asymmetric(x, image.shape[1], image.shape[2]).astype(jnp.float32)
        x = MobileNetV2Features(FEATURE_BLOCKS, cfg, kernels, name="backbone")(
            image, train and not freeze_backbone)
        if freeze_backbone:
            x = jax.lax.stop_gradient(x)
        for i, (expansion, filters, stride) in enumerate(HEAD_BLOCKS[:cfg.blocks_per_stage or None]):
            x = block(expansion, wide(filters), stride, name=f"head_block_{i}")(x, train)
        x = ConvBN(wide(256), 1, config=cfg, kernels=kernels, name="head_conv")(x, train)
        if cfg.pyramid:
            x = AtrousPyramid(wide(256), kernels=kernels, dtype=dtype, name="pyramid")(x)
        x = feature_upsampler(cfg, kernels, dtype)(name="upsample_features")(x)
        if cfg.aux:
            if aux is None:
                raise ValueError("FreespaceNet: config.aux is on, so the aux input is required")
            a = nn.relu(conv(wide(128), 3, 2, name="aux_conv")(aux))
            a = nn.relu(conv(wide(128), 1, name="aux_project")(a))
            x = jnp.concatenate([x, a.astype(x.dtype)], axis=-1)
        for name, layer, relu in decoder_layers(cfg, kernels, dtype):
            x = layer(name=name)(x)
            x = nn.relu(x) if relu else x
        x = conv(2, 1, name="classifier")(x)
        x = Upsample4(2, kernels, dtype, name="upsample_logits")(x)
        return x.astype(jnp.float32)


def probabilities(logits: jax.Array) -> jax.Array:
    """``(..., 2)`` logits -> softmax probabilities (channel 1 = free)."""
    return jax.nn.softmax(logits, axis=-1)


def freespace_map(logits: jax.Array) -> jax.Array:
    """``(B, H, W, 2)`` logits -> ``(B, H, W)`` uint8 freespace map (1 = free, the argmax)."""
    return (logits[..., 1] > logits[..., 0]).astype(jnp.uint8)


def inference_fn(config: ModelConfig, variables, kernels=None) -> Callable:
    """``(image, aux=None) -> logits`` with ``variables`` frozen in (``aux`` ignored when off).

    Jitted, the weights become constants of the compiled program, so XLA does the weight-only
    work once at compile time instead of every frame: batch-norm scales, the transposed
    convolutions' kernel re-layout (:func:`fsjax.ops.conv_transpose`). This is what ONNX
    Runtime and TensorRT do with a frozen graph; use it wherever the weights stay fixed
    (inference, benchmarks, export). Training and evaluation across checkpoints pass the
    variables as arguments instead (one compile for all of them).
    """
    net = FreespaceNet(config, kernels)

    def logits(image, aux=None):
        return net.apply(variables, image, aux if config.aux else None)

    return logits


def input_shapes(config: ModelConfig, batch: int = 1):
    """Shapes and dtypes of (image, aux) for a batch, as ``jax.ShapeDtypeStruct``s."""
    s = config.size
    image = jax.ShapeDtypeStruct((batch, s, s, 3), jnp.float32)
    aux = jax.ShapeDtypeStruct((batch, s // 2, s // 2, 3), jnp.float32) if config.aux else None
    return image, aux


# XLA options for programs that run once (random initialisation): compiling them without
# optimisation passes takes a quarter of the time, and running them slower costs nothing.
RUN_ONCE_COMPILER_OPTIONS = {"xla_backend_optimization_level": 0,
                             "xla_llvm_disable_expensive_passes": True}


def init_variables(config: ModelConfig, key: jax.Array):
    """Randomly initialised ``{'params', 'batch_stats'}`` for ``FreespaceNet(config)``.

    No variable's shape or value depends on the input size, so the initialisation runs on the
    smallest input (:data:`INIT_SIZE`, batch 1): one compiled program serves every size.
    """
    if isinstance(key, jax.core.Tracer):  # inside a traced function: part of its program
        return _init_fn(_at_init_size(config))(key)
    return _jitted_init(_at_init_size(config))(key)


INIT_SIZE = 32  # the smallest size a ModelConfig accepts


def _at_init_size(config: ModelConfig) -> ModelConfig:
    return dataclasses.replace(config, size=INIT_SIZE)


@functools.lru_cache(maxsize=16)
def _init_fn(config: ModelConfig) -> Callable:
    image, aux = input_shapes(config, 1)
    model = FreespaceNet(config)

    def init(key):
        aux_value = None if aux is None else jnp.zeros(aux.shape, aux.dtype)
        return model.init(key, jnp.zeros(image.shape, image.dtype), aux_value)

    return init


@functools.lru_cache(maxsize=16)
def _jitted_init(config: ModelConfig) -> Callable:
    return jax.jit(_init_fn(config), compiler_options=RUN_ONCE_COMPILER_OPTIONS)


def abstract_variables(config: ModelConfig):
    """Variable shapes of ``FreespaceNet(config)`` without computing anything (a new tree of the
    same ShapeDtypeStructs on every call: the caller may change it)."""
    return jax.tree_util.tree_map(lambda leaf: leaf, _abstract_variables(config, jax.config.jax_enable_x64))


@functools.lru_cache(maxsize=16)
def _abstract_variables(config: ModelConfig, x64: bool):
    # the jitted initialisation's own trace, which a later init_variables(config) then reuses
    return _jitted_init(_at_init_size(config)).eval_shape(jax.ShapeDtypeStruct((2,), jnp.uint32))


def count_params(params) -> int:
    """Number of scalars in a parameter tree (trainable parameters only when given 'params')."""
    return int(sum(np.prod(p.shape) for p in jax.tree_util.tree_leaves(params)))


def layer_macs(config: ModelConfig) -> dict[str, int]:
    """Multiply-adds of one frame's forward pass, per convolution: ``{module path: MACs}`` in
    the order the network runs them (``"backbone/block_3/expand/conv"``, ``"pyramid/fuse"``,
    ``"upsample_logits"`` ...), counted from shapes.

    Transposed convolutions count only the kernel taps that meet real input pixels
    (each input pixel scatters a kh x kw x C_out patch), which is how the paper's
    4.4 G multiply-adds are counted. Element-wise ops (batch norm, activations) are not
    counted. Runs under ``jax.eval_shape``: nothing is compiled.
    """
    return dict(_layer_macs(config))


@functools.lru_cache(maxsize=16)
def _layer_macs(config: ModelConfig) -> dict[str, int]:
    macs: dict[str, int] = {}

    def interceptor(next_fun: Callable, args, kwargs, context):
        out = next_fun(*args, **kwargs)
        module = context.module
        if context.method_name != "__call__":
            return out
        x, path = args[0], "/".join(module.path)
        if isinstance(module, Upsample4):
            macs[path] = int(np.prod(x.shape[:-1])) * 8 * 8 * x.shape[-1] * module.features
        elif isinstance(module, BilinearUpsample4):  # the two matrix products
            b, h, w, c = x.shape
            macs[path] = b * c * (4 * h * h * w + 16 * h * w * w)
        elif isinstance(module, Conv):
            macs[path] = int(np.prod(out.shape)) * module.kernel_size ** 2 * x.shape[-1]
        elif isinstance(module, DepthwiseConv):
            macs[path] = int(np.prod(out.shape)) * module.kernel_size ** 2
        return out

    image, aux = input_shapes(config)
    with nn.intercept_methods(interceptor):  # init runs the forward pass once: one trace
        jax.eval_shape(FreespaceNet(config).init, jax.random.PRNGKey(0), image, aux)
    return macs


def count_flops(config: ModelConfig) -> int:
    """FLOPs of one frame's forward pass: 2 x the multiply-adds of every conv
    (:func:`layer_macs`), counted from shapes; nothing is compiled."""
    return 2 * sum(layer_macs(config).values())
