"""Fast formulations of layers, each next to the plain formulation it must equal.

XLA:CPU runs some standard layers far below the machine's speed; the functions here
rewrite them as operations it handles well. Every fast function has a plain twin
(suffix ``_reference``) and a test in ``tests/test_ops.py`` proving both agree within 1e-4.
The model uses the fast versions when ``ModelConfig.fast_ops`` is true (the default).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax


def relu6(x: jax.Array, as_relu: bool = False) -> jax.Array:
    """min(max(x, 0), 6); with ``as_relu``, the TensorRT-friendly relu(x) - relu(x - 6)."""
    if as_relu:
        return jax.nn.relu(x) - jax.nn.relu(x - 6.0)
    return jnp.clip(x, 0.0, 6.0)


def same_padding(size: int, kernel: int, stride: int, dilation: int = 1) -> tuple[int, int]:
    """TensorFlow/XLA "SAME" padding (before, after) for one spatial axis.

    For a stride-2 3x3 convolution on an even input this is (0, 1): the extra row and
    column go to the bottom and right, as the ImageNet MobileNetV2 weights were trained.
    """
    out = -(-size // stride)
    effective = (kernel - 1) * dilation + 1
    total = max((out - 1) * stride + effective - size, 0)
    return total // 2, total - total // 2


def depthwise_conv_reference(x: jax.Array, kernel: jax.Array, stride: int = 1,
                             dilation: int = 1) -> jax.Array:
    """Depthwise convolution with "SAME" padding, as one grouped ``lax`` convolution.

    Args:
      x: ``(B, H, W, C)``.
      kernel: ``(kh, kw, 1, C)`` (Flax's layout for ``feature_group_count=C``).
    Returns:
      ``(B, ceil(H/stride), ceil(W/stride), C)``.
    """
    kh, kw = kernel.shape[:2]
    pads = [same_padding(x.shape[1], kh, stride, dilation), same_padding(x.shape[2], kw, stride, dilation)]
    return lax.conv_general_dilated(
        x, kernel.astype(x.dtype), window_strides=(stride, stride), padding=pads,
        rhs_dilation=(dilation, dilation), dimension_numbers=("NHWC", "HWIO", "NHWC"),
        feature_group_count=x.shape[-1])


def depthwise_conv(x: jax.Array, kernel: jax.Array, stride: int = 1, dilation: int = 1) -> jax.Array:
    """Depthwise convolution as kh*kw shifted multiply-adds; equals :func:`depthwise_conv_reference`.

    XLA:CPU lowers grouped convolutions to a slow generic loop; a sum of strided slices
    times a per-channel weight vectorises over channels instead (tens of times faster).

    Args:
      x: ``(B, H, W, C)``.
      kernel: ``(kh, kw, 1, C)``.
    Returns:
      ``(B, ceil(H/stride), ceil(W/stride), C)``.
    """
    kh, kw = kernel.shape[:2]
    _, h, w, _ = x.shape
    (top, bottom), (left, right) = (same_padding(h, kh, stride, dilation),
                                    same_padding(w, kw, stride, dilation))
    padded = jnp.pad(x, ((0, 0), (top, bottom), (left, right), (0, 0)))
    out_h, out_w = -(-h // stride), -(-w // stride)
    weights = kernel.astype(x.dtype)
    total = None
    for i in range(kh):
        for j in range(kw):
            window = lax.slice(
                padded, (0, i * dilation, j * dilation, 0),
                (padded.shape[0], i * dilation + (out_h - 1) * stride + 1,
                 j * dilation + (out_w - 1) * stride + 1, padded.shape[3]),
                (1, stride, stride, 1))
            term = window * weights[i, j, 0]
            total = term if total is None else total + term
    return total
