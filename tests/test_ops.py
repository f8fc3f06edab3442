"""Each fast formulation in fsjax.ops equals its plain twin within 1e-4."""

import jax
import jax.numpy as jnp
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


# k a multiple of the stride: overlap-add and shared-window forms; 3/2: phase groups
TRANSPOSE_FORMS = {"dispatch": ops.conv_transpose, "overlap_add": ops._conv_transpose_overlap_add,
                   "one_window": ops._conv_transpose_one_window, "phase_groups": ops._conv_transpose_phase_groups}


TRANSPOSE_CASES = [((2, 5, 7, 3), 8, 4), ((1, 6, 6, 4), 4, 2), ((1, 5, 4, 2), 6, 3), ((1, 4, 4, 2), 4, 4),
                   ((1, 4, 4, 2), 3, 2)]


@pytest.mark.parametrize("form,shape,k,stride", [
    (form, shape, k, stride) for shape, k, stride in TRANSPOSE_CASES for form in TRANSPOSE_FORMS
    if k % stride == 0 or form in ("dispatch", "phase_groups")])
def test_subpixel_conv_transpose_equals_transposed_conv(form, shape, k, stride):
    kx, kk = jax.random.split(jax.random.PRNGKey(1))
    x = jax.random.normal(kx, shape)
    kernel = jax.random.normal(kk, (k, k, shape[-1], 5))
    fast = TRANSPOSE_FORMS[form](x, kernel, stride)
    plain = ops.conv_transpose_reference(x, kernel, stride)
    assert fast.shape == plain.shape == (shape[0], shape[1] * stride, shape[2] * stride, 5)
    np.testing.assert_allclose(fast, plain, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("shape,stride", [((2, 5, 7, 3), 4), ((1, 14, 14, 8), 4), ((1, 3, 6, 2), 2)])
def test_bilinear_upsampling_equals_its_transposed_convolution(shape, stride):
    x = jax.random.normal(jax.random.PRNGKey(2), shape)
    fast = ops.upsample_bilinear(x, stride)
    plain = ops.upsample_bilinear_reference(x, stride)
    assert fast.shape == plain.shape == (shape[0], shape[1] * stride, shape[2] * stride, shape[3])
    np.testing.assert_allclose(fast, plain, atol=1e-5)
    # the reference is the network's learned upsampling at its initialisation, channel by channel
    from fsjax.model import bilinear_kernel
    kernel = jnp.asarray(bilinear_kernel(2 * stride, shape[-1], shape[-1]))
    np.testing.assert_allclose(ops.conv_transpose_reference(x, kernel, stride), plain, atol=1e-5)


@pytest.mark.parametrize("shape,size", [((2, 8, 8, 3), (32, 32)), ((1, 5, 7, 2), (20, 28)),
                                        ((1, 1, 1, 4), (6, 6)), ((1, 9, 9, 2), (4, 5))])
def test_asymmetric_resize_equals_its_gathers(shape, size):
    x = jax.random.normal(jax.random.PRNGKey(3), shape)
    fast = ops.resize_asymmetric(x, *size)
    plain = ops.resize_asymmetric_reference(x, *size)
    assert fast.shape == plain.shape == (shape[0], *size, shape[3])
    np.testing.assert_allclose(fast, plain, atol=1e-5)


def test_asymmetric_resize_follows_tensorflows_rule():
    # resize_bilinear(align_corners=False, half_pixel_centers=False): output o reads input o/4
    row = jnp.asarray([0.0, 4.0, 8.0]).reshape(1, 3, 1, 1)
    expected = [0, 1, 2, 3, 4, 5, 6, 7, 8, 8, 8, 8]
    np.testing.assert_allclose(ops.resize_asymmetric(row, 12, 1)[0, :, 0, 0], expected, atol=1e-6)
    np.testing.assert_allclose(ops.resize_asymmetric_reference(row, 12, 1)[0, :, 0, 0], expected,
                               atol=1e-6)


def test_conv_transpose_dispatch_by_block_size(monkeypatch):
    x = jax.random.normal(jax.random.PRNGKey(5), (1, 3, 3, 2))
    kernel = jax.random.normal(jax.random.PRNGKey(6), (8, 8, 2, 3))
    np.testing.assert_array_equal(ops.conv_transpose(x, kernel, 4), ops._conv_transpose_overlap_add(x, kernel, 4))
    monkeypatch.setattr(ops, "_OVERLAP_ADD_MAX_VALUES", 3 * 3 * 8 * 8 * 3 - 1)  # one value too many
    np.testing.assert_array_equal(ops.conv_transpose(x, kernel, 4), ops._conv_transpose_one_window(x, kernel, 4))


@pytest.mark.parametrize("form,k,stride", [("overlap_add", 8, 4), ("one_window", 8, 4), ("phase_groups", 8, 4),
                                           ("dispatch", 3, 2)])
def test_subpixel_conv_transpose_gradients_equal(form, k, stride):
    x = jax.random.normal(jax.random.PRNGKey(2), (1, 4, 4, 3))
    kernel = jax.random.normal(jax.random.PRNGKey(3), (k, k, 3, 2))
    target = jax.random.normal(jax.random.PRNGKey(4), (1, 4 * stride, 4 * stride, 2))

    def loss(fn):
        return lambda x, k: jnp.sum((fn(x, k, stride) - target) ** 2)

    fast = jax.jit(jax.grad(loss(TRANSPOSE_FORMS[form]), argnums=(0, 1)))(x, kernel)
    plain = jax.grad(loss(ops.conv_transpose_reference), argnums=(0, 1))(x, kernel)
    for a, b in zip(fast, plain):
        np.testing.assert_allclose(a, b, atol=1e-3, rtol=1e-4)


# Through ops.conv's dispatch: XLA's conv (few tiles), im2col (3 channels in), dilation,
# 1x1 matmul (Winograd's dispatch: test_conv_dispatch_picks_winograd_for_large_maps)
@pytest.mark.parametrize("shape,k,stride,dilation", [
    ((2, 9, 9, 5), 3, 1, 1), ((1, 10, 10, 3), 3, 2, 1), ((1, 12, 12, 4), 3, 1, 4), ((2, 6, 6, 7), 1, 1, 1)])
def test_conv_values_and_gradients_equal_lax(shape, k, stride, dilation):
    kx, kk, kt = jax.random.split(jax.random.PRNGKey(5), 3)
    x = jax.random.normal(kx, shape)
    kernel = jax.random.normal(kk, (k, k, shape[-1], 6))
    np.testing.assert_allclose(ops.conv(x, kernel, stride, dilation),
                               ops.conv_reference(x, kernel, stride, dilation), atol=1e-4, rtol=1e-4)
    out_shape = ops.conv_reference(x, kernel, stride, dilation).shape
    target = jax.random.normal(kt, out_shape)

    def loss(fn):
        return lambda x, w: jnp.sum((fn(x, w, stride, dilation) - target) ** 2)

    fast = jax.jit(jax.grad(loss(ops.conv), argnums=(0, 1)))(x, kernel)
    plain = jax.grad(loss(ops.conv_reference), argnums=(0, 1))(x, kernel)
    for a, b in zip(fast, plain):
        np.testing.assert_allclose(a, b, atol=1e-3, rtol=1e-4)


@pytest.mark.parametrize("stride,dilation", [(1, 1), (1, 2), (2, 1)])
def test_depthwise_conv_gradients_equal_grouped_conv(stride, dilation):
    x = jax.random.normal(jax.random.PRNGKey(6), (2, 10, 10, 4))
    kernel = jax.random.normal(jax.random.PRNGKey(7), (3, 3, 1, 4))
    target = jax.random.normal(jax.random.PRNGKey(8), ops.depthwise_conv_reference(x, kernel, stride, dilation).shape)

    def loss(fn):
        return lambda x, k: jnp.sum((fn(x, k, stride, dilation) - target) ** 2)

    fast = jax.jit(jax.grad(loss(ops.depthwise_conv), argnums=(0, 1)))(x, kernel)
    plain = jax.grad(loss(ops.depthwise_conv_reference), argnums=(0, 1))(x, kernel)
    for a, b in zip(fast, plain):
        np.testing.assert_allclose(a, b, atol=1e-3, rtol=1e-4)


# Sizes that are and are not multiples of the 4x4 output tile, batch above 1, many channels
@pytest.mark.parametrize("shape", [(1, 8, 8, 3), (2, 9, 13, 5), (1, 16, 12, 64)])
def test_winograd_conv3x3_values_and_gradients_equal_lax(shape):
    kx, kk, kt = jax.random.split(jax.random.PRNGKey(9), 3)
    x = jax.random.normal(kx, shape)
    # He-scaled weights, as in a trained network: outputs of order 1
    kernel = jax.random.normal(kk, (3, 3, shape[-1], 7)) * np.sqrt(2.0 / (9 * shape[-1]))
    fast = jax.jit(ops.conv3x3_winograd)(x, kernel)
    plain = ops.conv_reference(x, kernel)
    assert fast.shape == plain.shape
    np.testing.assert_allclose(fast, plain, atol=1e-4, rtol=1e-4)
    target = jax.random.normal(kt, plain.shape)

    def loss(fn):
        return lambda x, w: jnp.sum((fn(x, w) - target) ** 2)

    fast = jax.jit(jax.grad(loss(ops.conv3x3_winograd), argnums=(0, 1)))(x, kernel)
    plain = jax.grad(loss(ops.conv_reference), argnums=(0, 1))(x, kernel)
    for a, b in zip(fast, plain):
        np.testing.assert_allclose(a, b, atol=1e-3, rtol=1e-4)


@pytest.mark.parametrize("shape,k,stride,dilation,padding", [
    ((2, 9, 9, 5), 3, 1, 1, None), ((1, 12, 12, 4), 3, 1, 4, None), ((1, 10, 10, 3), 3, 2, 1, None),
    ((1, 5, 7, 6), 2, 1, 1, ((1, 1), (0, 2)))])
def test_conv_as_matmuls_equals_lax(shape, k, stride, dilation, padding):
    kx, kk = jax.random.split(jax.random.PRNGKey(10))
    x = jax.random.normal(kx, shape)
    kernel = jax.random.normal(kk, (k, k, shape[-1], 6))
    np.testing.assert_allclose(ops.conv_as_matmuls(x, kernel, stride, dilation, padding),
                               ops.conv_reference(x, kernel, stride, dilation, padding), atol=1e-4, rtol=1e-4)


def test_bfloat16_conv_matches_lax_bfloat16_conv():
    # The bfloat16 path (matrix products, float32 accumulation) rounds no worse than XLA's own
    # bfloat16 convolution: both within bfloat16's resolution of the float32 result.
    kx, kk = jax.random.split(jax.random.PRNGKey(11))
    x = jax.random.normal(kx, (1, 16, 16, 32))
    kernel = jax.random.normal(kk, (3, 3, 32, 16)) / np.sqrt(9 * 32)
    exact = ops.conv_reference(x, kernel)
    fast = ops.conv(x.astype(jnp.bfloat16), kernel.astype(jnp.bfloat16))
    plain = ops.conv_reference(x.astype(jnp.bfloat16), kernel.astype(jnp.bfloat16))
    assert fast.dtype == jnp.bfloat16
    fast_error = float(jnp.max(jnp.abs(fast.astype(jnp.float32) - exact)))
    plain_error = float(jnp.max(jnp.abs(plain.astype(jnp.float32) - exact)))
    assert fast_error <= max(plain_error, 2.0 ** -8 * float(jnp.max(jnp.abs(exact))))


def test_conv_dispatch_picks_winograd_for_large_maps():
    kernel = jax.random.normal(jax.random.PRNGKey(12), (3, 3, 8, 4)) / np.sqrt(72)
    large = jax.random.normal(jax.random.PRNGKey(13), (1, 32, 32, 8))  # 64 tiles of 4x4
    small = large[:, :28, :28]  # 49 tiles: XLA's convolution
    conv, winograd, reference = jax.jit(ops.conv), jax.jit(ops.conv3x3_winograd), jax.jit(ops.conv_reference)
    np.testing.assert_array_equal(conv(large, kernel), winograd(large, kernel))
    np.testing.assert_array_equal(conv(small, kernel), reference(small, kernel))


# bfloat16 gradients of each fast form (the path `--dtype bfloat16` training takes: dense and
# 1x1 convolutions as matrix products, the shifted depthwise, the overlap-add transpose) against
# XLA's own bfloat16 convolution: no further from the float32 gradient than lax is, within a
# factor 2, or within two bfloat16 steps (2^-7) of the gradient's scale. Measured: the 3x3
# im2col form's input gradient 0.0070 of scale (its 9 taps are summed in bfloat16), lax 0.0028;
# a wrong gradient is off by order 1.
def _bf16_cases():
    ks = jax.random.split(jax.random.PRNGKey(14), 6)
    dense = (jax.random.normal(ks[0], (2, 12, 12, 16)), jax.random.normal(ks[1], (3, 3, 16, 8)) / 12)
    pointwise = (dense[0], jax.random.normal(ks[2], (1, 1, 16, 8)) / 4)
    depthwise = (dense[0], jax.random.normal(ks[3], (3, 3, 1, 16)) / 3)
    transpose = (jax.random.normal(ks[4], (2, 5, 5, 8)), jax.random.normal(ks[5], (8, 8, 8, 4)) / 8)
    return {
        "conv 3x3": (ops.conv, ops.conv_reference, dense),
        "conv 1x1": (ops.conv, ops.conv_reference, pointwise),
        "depthwise": (ops.depthwise_conv, ops.depthwise_conv_reference, depthwise),
        "conv_transpose": (lambda x, k: ops.conv_transpose(x, k, 4),
                           lambda x, k: ops.conv_transpose_reference(x, k, 4), transpose)}


@pytest.mark.parametrize("name", ["conv 3x3", "conv 1x1", "depthwise", "conv_transpose"])
def test_bfloat16_gradients_of_fast_forms_match_lax_bfloat16(name):
    fast_fn, plain_fn, (x, kernel) = _bf16_cases()[name]
    target = jax.random.normal(jax.random.PRNGKey(15), plain_fn(x, kernel).shape)

    def grads(fn, dtype):
        def loss(x, w):
            y = fn(x.astype(dtype), w.astype(dtype)).astype(jnp.float32)
            return jnp.sum((y - target) ** 2)
        return jax.jit(jax.grad(loss, argnums=(0, 1)))(x, kernel)

    exact = grads(plain_fn, jnp.float32)
    fast, plain = grads(fast_fn, jnp.bfloat16), grads(plain_fn, jnp.bfloat16)
    for which, e, f, p in zip(("input", "kernel"), exact, fast, plain):
        scale = float(jnp.max(jnp.abs(e)))
        fast_error = float(jnp.max(jnp.abs(f - e))) / scale
        plain_error = float(jnp.max(jnp.abs(p - e))) / scale
        assert fast_error <= max(2 * plain_error, 2.0 ** -7), (which, fast_error, plain_error)
