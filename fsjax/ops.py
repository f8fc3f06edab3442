"""Fast formulations of layers, each next to the plain formulation it must equal.

XLA:CPU runs some standard layers far below the machine's speed; the functions here
rewrite them as operations it handles well. Every fast function has a plain twin
(suffix ``_reference``) and a test in ``tests/test_ops.py`` proving both agree within 1e-4.
The model uses the fast versions on CPU (``fsjax.model.FAST_KERNELS``, chosen by
``fsjax.model.select_kernels``).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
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


Padding = tuple  # ((top, bottom), (left, right)); None means "SAME"


def _pads(shape, kh: int, kw: int, stride: int, dilation: int, padding: Padding | None) -> Padding:
    if padding is not None:
        return tuple(tuple(p) for p in padding)
    return same_padding(shape[1], kh, stride, dilation), same_padding(shape[2], kw, stride, dilation)


def _windows(x: jax.Array, kh: int, kw: int, stride: int, dilation: int,
             padding: Padding | None = None) -> list[jax.Array]:
    """The ``kh*kw`` shifted, strided views of the padded ``(B,H,W,C)`` input that a
    convolution multiplies by each kernel tap (row-major), each ``(B, H_out, W_out, C)``."""
    (top, bottom), (left, right) = _pads(x.shape, kh, kw, stride, dilation, padding)
    padded = jnp.pad(x, ((0, 0), (top, bottom), (left, right), (0, 0)))
    out_h = (padded.shape[1] - (kh - 1) * dilation - 1) // stride + 1
    out_w = (padded.shape[2] - (kw - 1) * dilation - 1) // stride + 1
    return [lax.slice(padded, (0, i * dilation, j * dilation, 0),
                      (padded.shape[0], i * dilation + (out_h - 1) * stride + 1,
                       j * dilation + (out_w - 1) * stride + 1, padded.shape[3]),
                      (1, stride, stride, 1))
            for i in range(kh) for j in range(kw)]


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
    return lax.conv_general_dilated(
        x, kernel.astype(x.dtype), window_strides=(stride, stride),
        padding=_pads(x.shape, kh, kw, stride, dilation, None), rhs_dilation=(dilation, dilation),
        dimension_numbers=("NHWC", "HWIO", "NHWC"), feature_group_count=x.shape[-1])


def _depthwise_shifted(x: jax.Array, kernel: jax.Array, stride: int, dilation: int) -> jax.Array:
    kh, kw = kernel.shape[:2]
    # bfloat16 inputs are summed in float32 (as the matrix products accumulate): rounding every
    # partial sum to bfloat16 is less accurate and, on CPU, a convert pair per operation.
    acc = jnp.promote_types(x.dtype, jnp.float32)
    weights = kernel.astype(acc).reshape(kh * kw, -1)
    windows = _windows(x, kh, kw, stride, dilation)
    total = windows[0].astype(acc) * weights[0]
    for window, weight in zip(windows[1:], weights[1:]):
        total = total + window.astype(acc) * weight
    return total.astype(x.dtype)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _depthwise_stride1(x, kernel, dilation):
    return _depthwise_shifted(x, kernel, 1, dilation)


def _depthwise_stride1_fwd(x, kernel, dilation):
    return _depthwise_shifted(x, kernel, 1, dilation), (x, kernel)


def _depthwise_stride1_bwd(dilation, residuals, grad):
    x, kernel = residuals
    kh, kw = kernel.shape[:2]
    # At stride 1 with odd kernels the input gradient is the same depthwise convolution of
    # the output gradient with the kernel flipped; the kernel gradient is one weighted sum
    # per tap. Autodiff of the shifted slices instead pads and adds a full-size tensor per tap.
    grad_x = _depthwise_shifted(grad, kernel[::-1, ::-1], 1, dilation)
    windows = _windows(x, kh, kw, 1, dilation)
    grad_kernel = jnp.stack([jnp.sum(window * grad, axis=(0, 1, 2)) for window in windows])
    return grad_x, grad_kernel.reshape(kernel.shape).astype(kernel.dtype)


_depthwise_stride1.defvjp(_depthwise_stride1_fwd, _depthwise_stride1_bwd)


def depthwise_conv(x: jax.Array, kernel: jax.Array, stride: int = 1, dilation: int = 1) -> jax.Array:
    """Depthwise convolution as kh*kw shifted multiply-adds; equals :func:`depthwise_conv_reference`.

    XLA:CPU lowers grouped convolutions to a slow generic loop; a sum of strided slices
    times a per-channel weight vectorises over channels instead (tens of times faster).
    At stride 1 (odd kernels) the gradients are written the same way (``_depthwise_stride1_bwd``).

    Args:
      x: ``(B, H, W, C)``.
      kernel: ``(kh, kw, 1, C)``.
    Returns:
      ``(B, ceil(H/stride), ceil(W/stride), C)``.
    """
    kernel = kernel.astype(x.dtype)
    if stride == 1 and kernel.shape[0] % 2 == 1 and kernel.shape[1] % 2 == 1:
        return _depthwise_stride1(x, kernel, dilation)
    return _depthwise_shifted(x, kernel, stride, dilation)


def conv_reference(x: jax.Array, kernel: jax.Array, stride: int = 1, dilation: int = 1,
                   padding: Padding | None = None) -> jax.Array:
    """Dense convolution (``lax.conv_general_dilated``), HWIO kernel, "SAME" padding unless
    explicit ``((top, bottom), (left, right))`` padding is given."""
    kh, kw = kernel.shape[:2]
    return lax.conv_general_dilated(x, kernel.astype(x.dtype), (stride, stride),
                                    _pads(x.shape, kh, kw, stride, dilation, padding),
                                    rhs_dilation=(dilation, dilation),
                                    dimension_numbers=("NHWC", "HWIO", "NHWC"))


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def _conv(x, kernel, stride, dilation, padding):
    return conv_reference(x, kernel, stride, dilation, padding)


def _conv_fwd(x, kernel, stride, dilation, padding):
    return conv_reference(x, kernel, stride, dilation, padding), (x, kernel)


def _conv_bwd(stride, dilation, padding, residuals, grad):
    x, kernel = residuals
    _, input_vjp = jax.vjp(lambda x: conv_reference(x, kernel, stride, dilation, padding), x)
    (grad_x,) = input_vjp(grad)
    kh, kw, c_in, c_out = kernel.shape
    # The kernel gradient as one matrix product of the im2col matrix with the output
    # gradient: XLA:CPU runs it ~2x faster than its own backprop-filter convolution.
    cols = jnp.concatenate(_windows(x, kh, kw, stride, dilation, padding), axis=-1)
    cols = cols.reshape(-1, kh * kw * c_in)
    grad_kernel = (cols.T @ grad.reshape(-1, c_out).astype(cols.dtype)).reshape(kernel.shape)
    return grad_x, grad_kernel.astype(kernel.dtype)


_conv.defvjp(_conv_fwd, _conv_bwd)


# Winograd F(4x4, 3x3) (Lavin & Gray, "Fast Algorithms for Convolutional Neural Networks",
# 2016; interpolation points 0, +-1, +-2): a 6x6 input tile d and a 3x3 kernel g give the
# 4x4 output tile  AT [(G g G^T) * (BT d BT^T)] AT^T,  36 products per tile instead of 144.
_WINOGRAD_BT = np.array([[4, 0, -5, 0, 1, 0],
                         [0, -4, -4, 1, 1, 0],
                         [0, 4, -4, -1, 1, 0],
                         [0, -2, -1, 2, 1, 0],
                         [0, 2, -1, -2, 1, 0],
                         [0, 4, 0, -5, 0, 1]], np.float32)
_WINOGRAD_G = np.array([[1 / 4, 0, 0],
                        [-1 / 6, -1 / 6, -1 / 6],
                        [-1 / 6, 1 / 6, -1 / 6],
                        [1 / 24, 1 / 12, 1 / 6],
                        [1 / 24, -1 / 12, 1 / 6],
                        [0, 0, 1]])  # float64: rounded to the weights' dtype where used
_WINOGRAD_AT = np.array([[1, 1, 1, 1, 1, 0],
                         [0, 1, -1, 2, -2, 0],
                         [0, 1, 1, 4, 4, 0],
                         [0, 1, -1, 8, -8, 1]], np.float32)
_TILE = 4  # output pixels per tile side
_SPAN = _TILE + 2  # input pixels per tile side
# Below this many tiles (batch 1 at 14x14: 16) the 36 transformed weight matrices, 4x the
# kernel's size, cost more to read than the multiplications saved: XLA's convolution is used.
_WINOGRAD_MIN_TILES = 64


def _tile_counts(h: int, w: int) -> tuple[int, int]:
    """4x4 output tiles along each axis, the last ones padded."""
    return -(-h // _TILE), -(-w // _TILE)


def _small_matmul(matrix: np.ndarray, parts: list[jax.Array]) -> list[jax.Array]:
    """``matrix @ parts`` for a small constant matrix and a list of equal-shape arrays,
    as additions (zero coefficients skipped, +-1 without a multiply): XLA fuses them into
    one elementwise pass instead of a tiny, slow contraction."""
    rows = []
    for coefficients in matrix:
        total = None
        for c, part in zip(coefficients.tolist(), parts):
            if c == 0:
                continue
            term = part if c == 1 else -part if c == -1 else part * c
            total = term if total is None else total + term
        rows.append(total)
    return rows


def _winograd_tiles(x: jax.Array) -> jax.Array:
    """The transformed 6x6 input tiles ``BT d BT^T`` of the zero-padded input:
    ``(36, B * tiles_h * tiles_w, C)``, index ``6*row + column`` of the transformed tile."""
    b, h, w, c = x.shape
    tiles_h, tiles_w = _tile_counts(h, w)
    padded = jnp.pad(x, ((0, 0), (1, _TILE * tiles_h + 1 - h), (1, _TILE * tiles_w + 1 - w), (0, 0)))

    def tile_rows(a, axis, tiles):  # row r of every tile along `axis`, r = 0.._SPAN - 1
        return [lax.slice_in_dim(a, r, r + _TILE * (tiles - 1) + 1, _TILE, axis=axis) for r in range(_SPAN)]

    # Rows first, all six stacked into one array, then columns: two fused passes (transforming
    # each of the 36 outputs on its own is ~2x slower).
    rows = jnp.stack(_small_matmul(_WINOGRAD_BT, tile_rows(padded, 1, tiles_h)))  # (6, B, th, W+2, C)
    tiles = jnp.stack(_small_matmul(_WINOGRAD_BT, tile_rows(rows, 3, tiles_w)), axis=1)  # (6, 6, B, th, tw, C)
    return tiles.reshape(_SPAN * _SPAN, b * tiles_h * tiles_w, c)


def _winograd_weights(kernel: jax.Array) -> jax.Array:
    """``G g G^T`` per channel pair: ``(36, C_in, C_out)``."""
    g = jnp.asarray(_WINOGRAD_G, kernel.dtype)
    return jnp.einsum("ik,klcd,jl->ijcd", g, kernel, g).reshape(-1, *kernel.shape[2:])


def _winograd_forward(x: jax.Array, kernel: jax.Array) -> tuple[jax.Array, jax.Array]:
    b, h, w, _ = x.shape
    c_out = kernel.shape[-1]
    tiles_h, tiles_w = _tile_counts(h, w)
    tiles = _winograd_tiles(x)
    products = jnp.einsum("tnc,tcd->tnd", tiles, _winograd_weights(kernel))
    products = products.reshape(_SPAN, _SPAN, b, tiles_h, tiles_w, c_out)
    out_rows = []
    for row in _small_matmul(_WINOGRAD_AT, list(products)):
        out_rows.append(jnp.stack(_small_matmul(_WINOGRAD_AT, list(row)), axis=3))  # (B, th, tw, 4, C)
    y = jnp.stack(out_rows, axis=2)  # (B, tiles_h, 4, tiles_w, 4, C_out)
    return y.reshape(b, _TILE * tiles_h, _TILE * tiles_w, c_out)[:, :h, :w], tiles


@jax.custom_vjp
def conv3x3_winograd(x: jax.Array, kernel: jax.Array) -> jax.Array:
    """3x3 stride-1 "SAME" convolution by Winograd's F(4x4, 3x3); equals :func:`conv_reference`.

    The input is cut into overlapping 6x6 tiles (stride 4) and each tile and the kernel are
    transformed by the constant matrices above; the convolution becomes 36 independent
    matrix products ``(tiles, C_in) @ (C_in, C_out)``, 4x fewer multiplications than the
    direct form. On FreespaceNet's decoder conv (56x56x384 -> 256 at 224) it is ~2x faster
    than XLA:CPU's convolution (9.3 vs 22.0 ms). Rounding differs from the direct sum by up to
    ~2e-5 of the largest output (float32, 384 input channels; ~3e-6 typical). Gradients stay
    in the Winograd domain (``_winograd_bwd``).

    Args:
      x: ``(B, H, W, C_in)``, float32.
      kernel: ``(3, 3, C_in, C_out)``.
    Returns:
      ``(B, H, W, C_out)``.
    """
    return _winograd_forward(x, kernel)[0]


def _winograd_fwd(x, kernel):
    y, tiles = _winograd_forward(x, kernel)
    return y, (tiles, kernel)


def _winograd_bwd(residuals, grad):
    tiles, kernel = residuals
    b, h, w, c_out = grad.shape
    tiles_h, tiles_w = _tile_counts(h, w)
    # Adjoint of the output transform: each 4x4 gradient tile g -> AT^T g AT (6x6).
    padded = jnp.pad(grad, ((0, 0), (0, _TILE * tiles_h - h), (0, _TILE * tiles_w - w), (0, 0)))
    padded = padded.reshape(b, tiles_h, _TILE, tiles_w, _TILE, c_out)
    grad_products = []
    for row in _small_matmul(_WINOGRAD_AT.T, [padded[:, :, a] for a in range(_TILE)]):
        grad_products.extend(_small_matmul(_WINOGRAD_AT.T, [row[:, :, :, a] for a in range(_TILE)]))
    grad_products = jnp.stack(grad_products).reshape(len(grad_products), -1, c_out)
    # Kernel gradient: 36 products tiles^T @ grad_products, back through G -- no im2col matrix.
    grad_weights = jnp.einsum("tnc,tnd->tcd", tiles, grad_products)
    g = jnp.asarray(_WINOGRAD_G, grad_weights.dtype)
    grad_weights = grad_weights.reshape(_SPAN, _SPAN, *grad_weights.shape[1:])
    grad_kernel = jnp.einsum("ik,ijcd,jl->klcd", g, grad_weights, g)
    # Input gradient: at stride 1 with symmetric padding, the same convolution of the output
    # gradient with the kernel turned 180 degrees and its channel axes swapped.
    grad_x = _winograd_forward(grad, jnp.swapaxes(kernel[::-1, ::-1], 2, 3))[0]
    return grad_x, grad_kernel.astype(kernel.dtype)


conv3x3_winograd.defvjp(_winograd_fwd, _winograd_bwd)


def conv_as_matmuls(x: jax.Array, kernel: jax.Array, stride: int = 1, dilation: int = 1,
                    padding: Padding | None = None) -> jax.Array:
    """Dense convolution as matrix products summed in float32 (or float64); equals :func:`conv_reference`.

    At stride 1, one product per kernel tap of the shifted input with that tap's
    ``(C_in, C_out)`` matrix; at larger strides (few input channels: the stem, the aux
    branch), one product of the im2col matrix. This is the bfloat16 path: XLA:CPU runs
    bfloat16 convolutions without the CPU's bfloat16 matrix units (AMX), while its
    bfloat16 matrix products use them (~4x faster for the decoder conv).
    """
    kh, kw, c_in, c_out = kernel.shape
    acc = jnp.promote_types(x.dtype, jnp.float32)  # float64 stays float64
    windows = _windows(x, kh, kw, stride, dilation, padding)
    if stride != 1:
        cols = jnp.concatenate(windows, axis=-1)
        y = jnp.einsum("bhwk,kd->bhwd", cols, kernel.reshape(kh * kw * c_in, c_out),
                       preferred_element_type=acc)
        return y.astype(x.dtype)
    taps = kernel.reshape(kh * kw, c_in, c_out)
    total = None
    for window, tap in zip(windows, taps):
        y = jnp.einsum("bhwc,cd->bhwd", window, tap, preferred_element_type=acc)
        total = y if total is None else total + y
    return total.astype(x.dtype)


@jax.custom_vjp
def _pointwise(x: jax.Array, matrix: jax.Array) -> jax.Array:
    """1x1 convolution ``(B, H, W, C_in) @ (C_in, C_out)``."""
    return jnp.einsum("bhwc,cd->bhwd", x, matrix)


def _pointwise_fwd(x, matrix):
    return _pointwise(x, matrix), (x, matrix)


def _pointwise_bwd(residuals, grad):
    x, matrix = residuals
    grad_x = jnp.einsum("bhwd,cd->bhwc", grad, matrix)
    # Written as (input^T) @ grad, XLA transposes the input (C_in is small in MobileNetV2's
    # expansions); left to autodiff it transposes the wider gradient instead, fused with
    # batch norm's backward pass into one slow strided write (~2x slower training layers).
    grad_matrix = x.reshape(-1, x.shape[-1]).T @ grad.reshape(-1, grad.shape[-1])
    return grad_x, grad_matrix.astype(matrix.dtype)


_pointwise.defvjp(_pointwise_fwd, _pointwise_bwd)


def conv(x: jax.Array, kernel: jax.Array, stride: int = 1, dilation: int = 1,
         padding: Padding | None = None) -> jax.Array:
    """Dense convolution; equals :func:`conv_reference`, values and gradients.

    Which formulation runs, first match:

    * 1x1, stride 1: one matrix product over channels (XLA:CPU runs it ~20 % faster than the
      same convolution), kernel gradient as ``input^T @ grad`` (``_pointwise_bwd``).
    * bfloat16 input, or at most 4 input and 32 output channels: :func:`conv_as_matmuls`.
    * 3x3, stride 1, no dilation, "SAME", at least ``_WINOGRAD_MIN_TILES`` 4x4 output tiles:
      :func:`conv3x3_winograd`.
    * otherwise XLA's own convolution, with the kernel gradient as one im2col matrix
      product (``_conv_bwd``).

    Args:
      x: ``(B, H, W, C_in)``.
      kernel: ``(kh, kw, C_in, C_out)``.
      padding: ``((top, bottom), (left, right))``; None = "SAME".
    Returns:
      ``(B, H_out, W_out, C_out)``; ``ceil(H/stride)`` for "SAME".
    """
    padding = None if padding is None else tuple(tuple(p) for p in padding)
    kernel = kernel.astype(x.dtype)
    if kernel.shape[:2] == (1, 1) and stride == 1 and padding in (None, ((0, 0), (0, 0))):
        return _pointwise(x, kernel[0, 0])
    if x.dtype == jnp.bfloat16 or (x.shape[-1] <= 4 and kernel.shape[-1] <= 32):
        # bfloat16: matrix products use the AMX units. A few channels in and out (MobileNetV2's
        # stem, 3 -> 32): one im2col product is ~1.5x faster than XLA:CPU's convolution.
        return conv_as_matmuls(x, kernel, stride, dilation, padding)
    if (kernel.shape[:2] == (3, 3) and stride == 1 and dilation == 1 and padding is None
            and x.shape[0] * np.prod(_tile_counts(*x.shape[1:3])) >= _WINOGRAD_MIN_TILES):
        return conv3x3_winograd(x, kernel)
    return _conv(x, kernel, stride, dilation, padding)


def conv_transpose_reference(x: jax.Array, kernel: jax.Array, stride: int) -> jax.Array:
    """Transposed convolution with "SAME" padding, as Flax's ``nn.ConvTranspose`` computes it.

    Args:
      x: ``(B, H, W, C_in)``.
      kernel: ``(k, k, C_in, C_out)`` (not flipped: ``transpose_kernel=False``).
    Returns:
      ``(B, H*stride, W*stride, C_out)``.
    """
    return lax.conv_transpose(x, kernel.astype(x.dtype), (stride, stride), "SAME",
                              dimension_numbers=("NHWC", "HWIO", "NHWC"))


def _transpose_same_pad_before(kernel: int, stride: int) -> int:
    # lax.conv_transpose's "SAME" rule: padding before the stride-dilated input
    pad_len = kernel + stride - 2
    return kernel - 1 if stride > kernel - 1 else -(-pad_len // 2)


def phase_groups(kernel: int, stride: int) -> list[tuple[list[int], list[int], list[int]]]:
    """How a transposed convolution splits into ordinary ones, along one axis.

    Output pixel ``o = stride*m + r`` (phase ``r``) is ``sum_d x[m + d] * w[stride*d + pad - r]``
    over the input offsets ``d`` whose tap exists. Phases with the same offsets form a
    group, computed by one small convolution.

    Returns:
      ``[(phases, offsets, taps)]`` per group, in phase order; ``taps[p][j]`` is the kernel
      index for phase ``phases[p]`` and offset ``offsets[j]``.
    """
    pad = _transpose_same_pad_before(kernel, stride)
    groups = []
    for r in range(stride):
        offsets = [d for d in range(-kernel, kernel + 1) if 0 <= stride * d + pad - r < kernel]
        taps = [stride * d + pad - r for d in offsets]
        if groups and groups[-1][1] == offsets:
            groups[-1][0].append(r)
            groups[-1][2].append(taps)
        else:
            groups.append(([r], offsets, [taps]))
    return groups


def _conv_transpose_phase_groups(x: jax.Array, kernel: jax.Array, stride: int) -> jax.Array:
    """Transposed convolution as one stride-1 convolution per group of output phases."""
    b, h, w, _ = x.shape
    c_out = kernel.shape[-1]
    groups = phase_groups(kernel.shape[0], stride)
    rows = []
    for phases_y, offsets_y, taps_y in groups:
        cols = []
        for phases_x, offsets_x, taps_x in groups:
            # (len(offsets_y), len(offsets_x), C_in, len(phases_y) * len(phases_x) * C_out)
            sub = jnp.stack([jnp.stack([
                jnp.concatenate([kernel[taps_y[py][i], taps_x[px][j]]
                                 for py in range(len(phases_y)) for px in range(len(phases_x))], axis=-1)
                for j in range(len(offsets_x))]) for i in range(len(offsets_y))])
            padding = ((-offsets_y[0], offsets_y[-1]), (-offsets_x[0], offsets_x[-1]))
            y = conv(x, sub, padding=padding)
            cols.append(y.reshape(b, h, w, len(phases_y), len(phases_x), c_out))
        rows.append(jnp.concatenate(cols, axis=4))
    y = jnp.concatenate(rows, axis=3)  # (B, H, W, stride, stride, C_out)
    return y.transpose(0, 1, 3, 2, 4, 5).reshape(b, h * stride, w * stride, c_out)


# Largest overlap-add block array (B*H*W*k*k*C_out values; 2**23 floats = 32 MiB).
_OVERLAP_ADD_MAX_VALUES = 2 ** 23


def _conv_transpose_one_window(x: jax.Array, kernel: jax.Array, stride: int) -> jax.Array:
    """Transposed convolution (kernel a multiple of the stride) as one stride-1 convolution.

    With ``L = k / stride`` taps per output phase, every phase reads the same ``L x L``
    window of input pixels once its output rows are counted from a per-phase origin
    (see :func:`conv_transpose`): one VALID convolution whose ``stride**2 * C_out`` output
    channels are the phases, and whose kernel is the original one reshaped to
    ``(L, stride, L, stride, C_in, C_out)`` with the phase axes reversed -- no per-tap
    gathering of the weights.
    """
    b, h, w, c_in = x.shape
    k, c_out = kernel.shape[0], kernel.shape[-1]
    taps = k // stride
    pad = _transpose_same_pad_before(k, stride)
    # Output pixel o = stride*n + q, q in [q_lo, pad], reads inputs n .. n+taps-1 through kernel
    # taps stride*d + (pad - q). Windows n run from the first whose outputs reach o = 0 to the
    # last that reaches o = stride*size - 1; the flattened (n, q) order starts `crop` before o = 0.
    q_lo = pad - stride + 1
    n_first = (-q_lo) // stride
    crop = -(stride * n_first + q_lo)

    def padding(size):
        n_last = -(-(stride * size - 1 - pad) // stride)
        return -n_first, n_last + taps - size

    sub = kernel.reshape(taps, stride, taps, stride, c_in, c_out)[:, ::-1, :, ::-1]
    sub = sub.transpose(0, 2, 4, 1, 3, 5).reshape(taps, taps, c_in, stride * stride * c_out)
    y = conv(x, sub, padding=(padding(h), padding(w)))
    rows, cols = y.shape[1], y.shape[2]
    y = y.reshape(b, rows, cols, stride, stride, c_out).transpose(0, 1, 3, 2, 4, 5)
    y = y.reshape(b, rows * stride, cols * stride, c_out)
    return y[:, crop:crop + h * stride, crop:crop + w * stride]


def _conv_transpose_overlap_add(x: jax.Array, kernel: jax.Array, stride: int) -> jax.Array:
    """Transposed convolution (kernel a multiple of the stride) as one matrix product and an
    overlap-add ("col2im"): every input pixel times all ``k*k`` taps in one
    ``(pixels, C_in) @ (C_in, k*k*C_out)`` product -- exactly the multiplications the layer
    needs -- then each pixel's ``k x k`` block is added into the output at stride ``stride``.

    With ``L = k / stride``, tap ``(stride*l + a)`` of input block ``i`` lands on output
    block ``i + l``, phase ``a``: the overlap-add is ``L*L`` shifted (padded) additions of
    whole blocks, then a depth-to-space reshape and the "SAME" crop.
    """
    b, h, w, _ = x.shape
    k, c_out = kernel.shape[0], kernel.shape[-1]
    taps = k // stride
    # lax.conv_transpose's "SAME" form: input pixel i, kernel tap t -> output stride*i + pad - t;
    # with the kernel turned 180 degrees, tap t' -> stride*i + t' - crop.
    crop = k - 1 - _transpose_same_pad_before(k, stride)
    acc = jnp.promote_types(x.dtype, jnp.float32)  # bfloat16: products and sums in float32
    blocks = jnp.einsum("bhwc,klcd->bhwkld", x, kernel[::-1, ::-1], preferred_element_type=acc)
    blocks = blocks.reshape(b, h, w, taps, stride, taps, stride, c_out)
    y = None
    for l_row in range(taps):
        for l_col in range(taps):
            part = jnp.pad(blocks[:, :, :, l_row, :, l_col],
                           ((0, 0), (l_row, taps - 1 - l_row), (l_col, taps - 1 - l_col), (0, 0), (0, 0), (0, 0)))
            y = part if y is None else y + part
    rows, cols = h + taps - 1, w + taps - 1
    y = y.transpose(0, 1, 3, 2, 4, 5).reshape(b, rows * stride, cols * stride, c_out)
    return y[:, crop:crop + h * stride, crop:crop + w * stride].astype(x.dtype)


def conv_transpose(x: jax.Array, kernel: jax.Array, stride: int) -> jax.Array:
    """Transposed convolution without the zeros; equals :func:`conv_transpose_reference`.

    XLA:CPU runs a strided transposed convolution as a convolution over the input with
    ``stride - 1`` zeros between pixels: mostly multiplications by zero, and very slow to
    differentiate. When the kernel size is a multiple of the stride (FreespaceNet's 8x8/4):

    * small layers: one matrix product and an overlap-add
      (:func:`_conv_transpose_overlap_add`: exactly the layer's multiplications; at 224 the
      feature upsampling is ~20 % faster than the shared-window form);
    * once its per-pixel blocks pass ``_OVERLAP_ADD_MAX_VALUES`` values (512 and up, or
      training batches), one stride-1 convolution over a shared window
      (:func:`_conv_transpose_one_window`): the blocks no longer fit in cache and the
      overlap-add's memory traffic costs more than the window's extra row and column
      (~25 % slower at 512 and 768).

    Otherwise the output phases (``o = stride*m + r``) become output channels of one ordinary
    stride-1 convolution per group of phases with the same input offsets
    (:func:`phase_groups`), interleaved by a depth-to-space reshuffle.

    Args:
      x: ``(B, H, W, C_in)``.
      kernel: ``(k, k, C_in, C_out)``.
    Returns:
      ``(B, H*stride, W*stride, C_out)``.
    """
    kernel = kernel.astype(x.dtype)
    b, h, w, _ = x.shape
    k, c_out = kernel.shape[0], kernel.shape[-1]
    if kernel.shape[0] == kernel.shape[1] and k % stride == 0:
        if b * h * w * k * k * c_out <= _OVERLAP_ADD_MAX_VALUES:
            return _conv_transpose_overlap_add(x, kernel, stride)
        return _conv_transpose_one_window(x, kernel, stride)
    return _conv_transpose_phase_groups(x, kernel, stride)


# --------------------------------------------------------------------------- fixed upsampling

def bilinear_taps(size: int) -> np.ndarray:
    """The 1D triangle filter of a ``size``-tap bilinear transposed convolution (the FCN
    initialisation; its outer product with itself is the 2D kernel)."""
    factor = (size + 1) // 2
    centre = factor - 1 if size % 2 == 1 else factor - 0.5
    return (1 - np.abs(np.arange(size) - centre) / factor).astype(np.float32)


def upsample_bilinear_reference(x: jax.Array, stride: int = 4) -> jax.Array:
    """Each channel upsampled by the ``2*stride``-tap bilinear transposed convolution
    (:func:`conv_transpose_reference` with the triangle kernel, one channel at a time).

    ``(B, H, W, C) -> (B, H*stride, W*stride, C)``.
    """
    b, h, w, c = x.shape
    taps = bilinear_taps(2 * stride)
    kernel = jnp.asarray(np.outer(taps, taps)[:, :, None, None], x.dtype)
    planes = jnp.moveaxis(x, -1, 1).reshape(b * c, h, w, 1)
    y = conv_transpose_reference(planes, kernel, stride)
    return jnp.moveaxis(y.reshape(b, c, h * stride, w * stride), 1, -1)


def upsampling_matrix(n: int, stride: int) -> np.ndarray:
    """``(n*stride, n)``: the 1D bilinear transposed convolution as a matrix. Output ``o``
    takes input ``i`` with tap ``stride*i - o + pad`` (lax's "SAME" rule, kernel not flipped)."""
    size = 2 * stride
    taps, pad = bilinear_taps(size), _transpose_same_pad_before(size, stride)
    out, inp = np.arange(n * stride)[:, None], np.arange(n)[None, :]
    index = stride * inp - out + pad
    return np.where((index >= 0) & (index < size), taps[np.clip(index, 0, size - 1)],
                    0.0).astype(np.float32)


def upsample_bilinear(x: jax.Array, stride: int = 4) -> jax.Array:
    """Equals :func:`upsample_bilinear_reference`: the separable filter as two small matrix
    products (rows, then columns), without the transposed convolution's zeros or its
    per-channel kernel."""
    _, h, w, _ = x.shape
    rows = jnp.asarray(upsampling_matrix(h, stride), x.dtype)
    cols = jnp.asarray(upsampling_matrix(w, stride), x.dtype)
    y = jnp.einsum("oh,bhwc->bowc", rows, x)
    return jnp.einsum("pw,bowc->bopc", cols, y)


# --------------------------------------------------------------------------- TensorFlow's resize

def resize_asymmetric_reference(x: jax.Array, height: int, width: int) -> jax.Array:
    """TensorFlow's ``resize_bilinear`` without corner alignment or half-pixel centres (the
    rule of DeepLab's TFLite graphs): output pixel ``o`` reads input ``o * in / out``, the last
    input pixel repeated past the edge. ``(B, H, W, C) -> (B, height, width, C)``, by gathers."""
    def along(x, axis, out):
        n = x.shape[axis]
        source = np.arange(out) * (n / out)
        low = np.floor(source).astype(np.int32)
        high = np.minimum(low + 1, n - 1)
        frac = (source - low).astype(np.float32)
        shape = [1] * x.ndim
        shape[axis] = out
        frac = jnp.asarray(frac.reshape(shape), x.dtype)
        return jnp.take(x, low, axis=axis) * (1 - frac) + jnp.take(x, high, axis=axis) * frac
    return along(along(x, 1, height), 2, width)


def resize_matrix(n: int, out: int) -> np.ndarray:
    """``(out, n)``: :func:`resize_asymmetric_reference` along one axis as a matrix."""
    source = np.arange(out) * (n / out)
    low = np.floor(source).astype(np.int64)
    high = np.minimum(low + 1, n - 1)
    frac = source - low
    matrix = np.zeros((out, n), np.float64)
    np.add.at(matrix, (np.arange(out), low), 1 - frac)
    np.add.at(matrix, (np.arange(out), high), frac)
    return matrix.astype(np.float32)


def resize_asymmetric(x: jax.Array, height: int, width: int) -> jax.Array:
    """Equals :func:`resize_asymmetric_reference`: two small matrix products (rows, then
    columns) instead of four gathers; a 1x1 map is broadcast."""
    _, h, w, _ = x.shape
    if h == w == 1:
        return jnp.broadcast_to(x, (x.shape[0], height, width, x.shape[-1]))
    rows = jnp.asarray(resize_matrix(h, height), x.dtype)
    cols = jnp.asarray(resize_matrix(w, width), x.dtype)
    y = jnp.einsum("oh,bhwc->bowc", rows, x)
    return jnp.einsum("pw,bowc->bopc", cols, y)
