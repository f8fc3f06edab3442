"""Each fast formulation in fsjax.ops equals its plain twin within 1e-4."""

import jax
import numpy as np
import pytest

from fsjax import ops


@pytest.mark.parametrize("shape,stride,dilation", [
    ((2, 16, 16, 8), 1, 1), ((1, 16, 16, 8), 2, 1), ((1, 15, 17, 4), 2, 1), ((1, 12, 12, 4), 1, 2)])
def test_depthwise_conv_equals_grouped_conv(shape, stride, dilation):
    kx, kk = jax.random.split(jax.random.PRNGKey(0))
    x = jax.random.normal(kx, shape)
    kernel = jax.random.normal(kk, (3, 3, 1, shape[-1]))
    fast = ops.depthwise_conv(x, kernel, stride, dilation)
    plain = ops.depthwise_conv_reference(x, kernel, stride, dilation)
    assert fast.shape == plain.shape == (shape[0], -(-shape[1] // stride), -(-shape[2] // stride), shape[3])
    np.testing.assert_allclose(fast, plain, atol=1e-4, rtol=1e-4)


def test_same_padding_matches_tensorflow_convention():
    # stride-2 3x3 on an even input pads 0 before and 1 after (the pretrained weights rely on it)
    assert ops.same_padding(224, 3, 2) == (0, 1)
    assert ops.same_padding(15, 3, 2) == (1, 1)
    assert ops.same_padding(14, 3, 1, dilation=4) == (4, 4)


def test_relu6_rewrite_equals_clip():
    x = np.linspace(-10, 10, 401, dtype=np.float32)
    np.testing.assert_allclose(ops.relu6(x, as_relu=True), np.clip(x, 0, 6), atol=1e-6)
    np.testing.assert_array_equal(ops.relu6(x), np.clip(x, 0, 6))
