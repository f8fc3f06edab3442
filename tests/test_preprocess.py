"""Tests for fsjax.preprocess: OpenCV agreement on real CamVid frames, jit/vmap agreement,
shapes, crop, resize, blur factor and host-side undistortion."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsjax import preprocess as pp
from fsjax.errors import FsjaxError

from conftest import require_shared

N_FRAMES = 3


@pytest.fixture(scope="module")
def frames() -> np.ndarray:
    """A few real CamVid frames: ``(N, 360, 480, 3)`` uint8 RGB."""
    camvid = require_shared("data", "camvid")
    paths = sorted((camvid / "train").glob("*.png"))
    picks = [paths[i] for i in np.linspace(0, len(paths) - 1, N_FRAMES).astype(int)]
    return np.stack([cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in picks])


@pytest.fixture(scope="module")
def annots() -> np.ndarray:
    """The matching-size CamVid label maps: ``(2, 360, 480)`` uint8 class indices."""
    camvid = require_shared("data", "camvid")
    paths = sorted((camvid / "trainannot").glob("*.png"))[:2]
    return np.stack([cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in paths])


@pytest.fixture(scope="module")
def resized(frames) -> np.ndarray:
    """The frames resized by OpenCV to 224x224: ``(N, 224, 224, 3)`` uint8 RGB."""
    return np.stack([cv2.resize(f, (224, 224), interpolation=cv2.INTER_AREA) for f in frames])


def _cv_grey(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


# ---------------------------------------------------------------- OpenCV agreement

def test_grey_equals_opencv(resized):
    grey = np.asarray(pp.to_grey(resized))
    expected = np.stack([_cv_grey(f) for f in resized]).astype(np.float32)
    assert grey.shape == expected.shape and grey.dtype == np.float32
    assert np.abs(grey - expected).max() <= 1
    if int(cv2.__version__.split(".")[0]) >= 5:
        # The fixed-point formula is OpenCV 5's own, so on uint8 input it is in fact exact.
        np.testing.assert_array_equal(grey, expected)


def test_grey_of_float_input_is_rounded_weighted_sum():
    rgb = np.random.default_rng(0).uniform(0, 255, (16, 16, 3)).astype(np.float32)
    weighted = rgb @ np.array([0.299, 0.587, 0.114], np.float32)
    grey = np.asarray(pp.to_grey(rgb))
    np.testing.assert_array_equal(grey, np.round(grey))
    assert np.abs(grey - weighted).max() <= 0.5 + 1e-3


@pytest.mark.parametrize("name, reference", [
    ("sobel_x", lambda g: cv2.Sobel(g, cv2.CV_16S, 1, 0, ksize=3)),
    ("sobel_y", lambda g: cv2.Sobel(g, cv2.CV_16S, 0, 1, ksize=3)),
    ("laplacian", lambda g: cv2.Laplacian(g, cv2.CV_16S, ksize=1)),
])
def test_gradient_equals_opencv(resized, name, reference):
    filter_fn = getattr(pp, name)
    for rgb in resized:
        grey = _cv_grey(rgb)  # OpenCV's grey, so only the gradient is under test
        signed = np.asarray(filter_fn(grey.astype(np.float32)))
        np.testing.assert_array_equal(signed, reference(grey).astype(np.float32))
        saturated = np.asarray(pp.convert_scale_abs(filter_fn(grey.astype(np.float32))))
        expected = cv2.convertScaleAbs(reference(grey)).astype(np.float32)
        assert np.abs(saturated - expected).max() <= 1


@pytest.mark.parametrize("shape", [(7, 9), (2, 31, 40), (480, 640)])
def test_shifted_sum_filters_equal_the_convolution(shape):
    kernels = np.stack([pp.SOBEL_X_KERNEL, pp.SOBEL_Y_KERNEL, pp.LAPLACIAN_KERNEL], axis=-1)
    rng = np.random.default_rng(0)
    levels = rng.integers(0, 256, shape).astype(np.float32)  # grey levels: exact sums
    np.testing.assert_array_equal(jax.jit(lambda g: pp._filter3x3(g, kernels))(levels),
                                  pp._filter3x3_reference(levels, kernels))
    real = rng.normal(size=shape).astype(np.float32) * 50
    np.testing.assert_allclose(pp._filter3x3(real, kernels), pp._filter3x3_reference(real, kernels),
                               atol=1e-4)


def test_gradients_stack_in_order(resized):
    grey = _cv_grey(resized[0]).astype(np.float32)
    stacked = np.asarray(pp.gradients(grey))
    assert stacked.shape == (224, 224, 3)
    for channel, filter_fn in enumerate([pp.sobel_x, pp.sobel_y, pp.laplacian]):
        np.testing.assert_array_equal(stacked[..., channel],
                                      np.asarray(pp.convert_scale_abs(filter_fn(grey))))


def test_convert_scale_abs_matches_opencv():
    x = np.array([[-300.0, -255.5, -2.5, -1.5, -0.5, 0.0, 0.49, 1.5, 254.5, 255.6, 1e4]])
    np.testing.assert_array_equal(np.asarray(pp.convert_scale_abs(x)),
                                  cv2.convertScaleAbs(x).astype(np.float32))


def _cv_aux(rgb: np.ndarray) -> np.ndarray:
    """The auxiliary input computed with OpenCV and numpy: (S, S, 3) uint8 -> (S/2, S/2, 3)."""
    grey = _cv_grey(rgb)
    grads = np.stack([
        cv2.convertScaleAbs(cv2.Sobel(grey, cv2.CV_16S, 1, 0, ksize=3)),
        cv2.convertScaleAbs(cv2.Sobel(grey, cv2.CV_16S, 0, 1, ksize=3)),
        cv2.convertScaleAbs(cv2.Laplacian(grey, cv2.CV_16S, ksize=1)),
    ], axis=-1).astype(np.float64)
    half = rgb.shape[0] // 2
    return grads.reshape(half, 2, half, 2, 3).mean(axis=(1, 3)) / 127.5 - 1


def test_aux_input_equals_opencv_pipeline(resized):
    aux = np.asarray(pp.aux_input(resized))
    assert aux.shape == (N_FRAMES, 112, 112, 3) and aux.dtype == np.float32
    for rgb, got in zip(resized, aux):
        np.testing.assert_allclose(got, _cv_aux(rgb), atol=1e-5)
    assert aux.min() >= -1 and aux.max() <= 1


def test_aux_input_rounds_float_frames_to_grey_levels(resized):
    jitter = np.random.default_rng(4).uniform(-0.49, 0.49, resized[:1].shape).astype(np.float32)
    floats = np.clip(resized[:1].astype(np.float32) + jitter, 0, 255)
    np.testing.assert_array_equal(np.asarray(pp.aux_input(floats)),
                                  np.asarray(pp.aux_input(resized[:1])))


def test_preprocess_aux_is_opencv_pipeline_on_rounded_resize(frames):
    _, aux = pp.preprocess(frames[0], size=224)
    resized = np.asarray(jnp.round(pp.resize(pp.crop_bottom(frames[0]), 224))).astype(np.uint8)
    np.testing.assert_allclose(np.asarray(aux), _cv_aux(resized), atol=1e-5)


# ---------------------------------------------------------------- plain / jit / vmap

def _cases(frames, annots):
    small = np.stack([cv2.resize(f, (64, 64), interpolation=cv2.INTER_AREA) for f in frames[:2]])
    grey = np.asarray(pp.to_grey(small))
    signed = np.asarray(pp.laplacian(grey)) * 40.0  # large signed values: saturation matters
    return {
        "crop_bottom": (pp.crop_bottom, frames[:2]),
        "crop_bottom_mask": (pp.crop_bottom_mask, annots),
        "resize": (lambda x: pp.resize(x, 64), frames[:2]),
        "resize_mask": (lambda m: pp.resize_mask(m, 64), annots),
        "normalize": (pp.normalize, small),
        "denormalize": (pp.denormalize, np.asarray(pp.normalize(small))),
        "to_grey": (pp.to_grey, small),
        "sobel_x": (pp.sobel_x, grey),
        "sobel_y": (pp.sobel_y, grey),
        "laplacian": (pp.laplacian, grey),
        "convert_scale_abs": (pp.convert_scale_abs, signed),
        "gradients": (pp.gradients, grey),
        "aux_input": (pp.aux_input, small),
        "aux_input_float": (pp.aux_input, small.astype(np.float32) + 0.3),
        "preprocess": (lambda x: pp.preprocess(x, size=64), frames[:2]),
        "blur_factor": (pp.blur_factor, grey),
    }


CASE_NAMES = ["crop_bottom", "crop_bottom_mask", "resize", "resize_mask", "normalize",
              "denormalize", "to_grey", "sobel_x", "sobel_y", "laplacian", "convert_scale_abs",
              "gradients", "aux_input", "aux_input_float", "preprocess", "blur_factor"]


@pytest.mark.parametrize("name", CASE_NAMES)
def test_plain_jit_vmap_agree_exactly(frames, annots, name):
    fn, batch = _cases(frames, annots)[name]
    batch = jnp.asarray(batch)
    plain = fn(batch)
    per_image = jax.tree.map(lambda *xs: jnp.stack(xs), *[fn(x) for x in batch])
    for other in (jax.jit(fn)(batch), jax.vmap(fn)(batch), per_image):
        for a, b in zip(jax.tree.leaves(plain), jax.tree.leaves(other)):
            assert a.shape == b.shape and a.dtype == b.dtype
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


# ---------------------------------------------------------------- shapes, crop, resize

@pytest.mark.parametrize("size", [64, 224])
def test_preprocess_shapes(size):
    frames = np.random.default_rng(1).integers(0, 256, (2, 90, 120, 3), dtype=np.uint8)
    image, aux = pp.preprocess(frames, size=size)
    assert image.shape == (2, size, size, 3) and image.dtype == jnp.float32
    assert aux.shape == (2, size // 2, size // 2, 3) and aux.dtype == jnp.float32
    for x in (image, aux):
        assert float(x.min()) >= -1 and float(x.max()) <= 1
    single_image, single_aux = pp.preprocess(frames[0], size=size)
    assert single_image.shape == (size, size, 3) and single_aux.shape == (size // 2, size // 2, 3)


def test_preprocess_image_is_normalized_resized_crop(frames):
    image, _ = pp.preprocess(frames[0], size=64)
    expected = pp.normalize(pp.resize(frames[0][120:], 64))
    np.testing.assert_array_equal(np.asarray(image), np.asarray(expected))


@pytest.mark.parametrize("kwargs", [{"size": 100}, {"size": 0}, {"size": 64.0}, {"keep": 0.0},
                                    {"keep": 1.5}])
def test_preprocess_rejects_bad_arguments(kwargs):
    with pytest.raises(FsjaxError, match="'size'|'keep'"):
        pp.preprocess(np.zeros((48, 64, 3), np.uint8), **kwargs)


@pytest.mark.parametrize("height, kept", [(360, 240), (224, 149), (9, 6)])
def test_crop_keeps_bottom_two_thirds(height, kept):
    ramp = np.broadcast_to(np.arange(height, dtype=np.int32)[:, None, None], (height, 5, 3))
    cropped = np.asarray(pp.crop_bottom(ramp))
    assert cropped.shape == (kept, 5, 3)
    np.testing.assert_array_equal(cropped[:, 0, 0], np.arange(height - kept, height))
    batched = np.asarray(pp.crop_bottom(np.stack([ramp, ramp + 1000])))
    np.testing.assert_array_equal(batched[1], cropped + 1000)
    np.testing.assert_array_equal(np.asarray(pp.crop_bottom_mask(ramp[..., 0])), cropped[..., 0])
    np.testing.assert_array_equal(np.asarray(pp.crop_bottom(ramp, keep=1.0)), ramp)


def test_resize_upsampling_equals_opencv_bilinear():
    image = np.random.default_rng(2).uniform(0, 255, (24, 40, 3)).astype(np.float32)
    got = np.asarray(pp.resize(image, 64))
    expected = cv2.resize(image, (64, 64), interpolation=cv2.INTER_LINEAR)
    assert got.shape == (64, 64, 3) and got.dtype == np.float32
    np.testing.assert_allclose(got, expected, atol=1e-3)


@pytest.mark.parametrize("shape, size", [((240, 480), 224), ((360, 480), 64), ((45, 60), 224)])
def test_resize_matches_jax_image_resize(frames, shape, size):
    images = np.stack([cv2.resize(f, shape[::-1], interpolation=cv2.INTER_AREA) for f in frames])
    expected = np.asarray(jax.image.resize(images.astype(np.float32),
                                           (N_FRAMES, size, size, 3), "linear", antialias=True))
    # Float input: same kernel; jax computes its weights in float32, hence ~1e-5 relative.
    np.testing.assert_allclose(np.asarray(pp.resize(images.astype(np.float32), size)),
                               expected, atol=2.5e-3)
    # uint8 input, fixed-point weights: rounding the weights moves an output by at most
    # 255 * (sum of positive weight errors) per axis, worst case over all images.
    bound = (_fixed_point_error_bound(shape[0], size, pp._ROW_BITS)
             + _fixed_point_error_bound(shape[1], size, pp._COL_BITS))
    np.testing.assert_allclose(np.asarray(pp.resize(images, size)), expected, atol=bound + 2.5e-3)


def _fixed_point_error_bound(n_in: int, n_out: int, bits: int) -> float:
    _, weights = pp._resize_taps(n_in, n_out)
    errors = pp._fixed_point(weights, bits) / 2 ** bits - weights  # rows sum to 0
    return 255 * np.abs(errors).sum(axis=1).max() / 2


def test_resize_to_same_size_is_identity(resized):
    np.testing.assert_array_equal(np.asarray(pp.resize(resized, 224)), resized.astype(np.float32))


def test_resize_shrinking_is_antialiased():
    noise = np.random.default_rng(3).uniform(0, 255, (256, 256, 1)).astype(np.float32)
    shrunk = np.asarray(pp.resize(noise, 64))
    # Point-sampled bilinear would keep >= 1/2 of the noise's std; a 4x antialias filter
    # averages dozens of pixels.
    assert shrunk.std() < 0.3 * noise.std()
    np.testing.assert_allclose(np.asarray(pp.resize(np.full((90, 120, 3), 77, np.uint8), 32)),
                               77.0, atol=1e-3)


def test_resize_mask_nearest_keeps_labels_and_dtype(annots):
    small = annots[0][::8, ::8]  # (45, 60)
    big = np.repeat(np.repeat(small, 2, axis=0), 2, axis=1)[:64, :64]
    got = np.asarray(pp.resize_mask(big, 32))
    assert got.dtype == np.uint8 and got.shape == (32, 32)
    np.testing.assert_array_equal(got, big[1::2, 1::2])
    resized = np.asarray(pp.resize_mask(annots, 224))
    assert resized.shape == (2, 224, 224) and resized.dtype == np.uint8
    assert set(np.unique(resized)) <= set(np.unique(annots))
    up = np.asarray(pp.resize_mask(small[:16, :16], 64))
    np.testing.assert_array_equal(up, np.repeat(np.repeat(small[:16, :16], 4, 0), 4, 1))


def test_normalize_range_and_inverse():
    values = np.arange(256, dtype=np.uint8)
    normed = np.asarray(pp.normalize(values))
    assert normed[0] == -1 and normed[-1] == 1 and normed.dtype == np.float32
    np.testing.assert_allclose(np.asarray(pp.denormalize(normed)), values, atol=1e-4)


# ---------------------------------------------------------------- blur factor

def test_blur_factor_matches_numpy_and_drops_with_blur(frames):
    grey = _cv_grey(frames[0])
    blurred = cv2.GaussianBlur(grey, (5, 5), 1.5)
    values = np.asarray(pp.blur_factor(np.stack([grey, blurred]).astype(np.float32)))
    assert values.shape == (2,) and values.dtype == np.float32
    for got, image in zip(values, (grey, blurred)):
        expected = np.var(np.abs(cv2.Laplacian(image, cv2.CV_64F, ksize=1)))
        np.testing.assert_allclose(got, expected, rtol=1e-4)
    assert values[1] < values[0]


# ---------------------------------------------------------------- undistortion

K = np.array([[300.0, 0.0, 240.0], [0.0, 310.0, 180.0], [0.0, 0.0, 1.0]])
PINHOLE_D = np.array([-0.25, 0.08, 0.001, -0.0005, -0.01])
FISHEYE_D = np.array([0.05, -0.01, 0.002, -0.001])
UNDISTORTED_PIXELS = np.array([[240.0, 180.0], [100.5, 80.25], [400.0, 300.0], [60.0, 290.0]])


def _rays(pixels: np.ndarray) -> np.ndarray:
    """Points at depth 1 seen at ``pixels`` by the distortion-free camera K: (N, 1, 3)."""
    xy = (pixels - K[:2, 2]) / np.diag(K)[:2]
    return np.concatenate([xy, np.ones((len(xy), 1))], axis=1)[:, None, :]


def _blob(center: np.ndarray, shape=(360, 480), sigma=1.5) -> np.ndarray:
    rows, cols = np.mgrid[: shape[0], : shape[1]]
    dist2 = (cols - center[0]) ** 2 + (rows - center[1]) ** 2
    return np.round(255 * np.exp(-dist2 / (2 * sigma ** 2))).astype(np.uint8)


def _centroid_near(image: np.ndarray, near: np.ndarray, radius: int = 10) -> np.ndarray:
    x0, y0 = int(near[0]) - radius, int(near[1]) - radius
    window = image[y0: y0 + 2 * radius + 1, x0: x0 + 2 * radius + 1].astype(np.float64)
    rows, cols = np.mgrid[: window.shape[0], : window.shape[1]]
    total = window.sum()
    assert total > 0, "the blob did not land near its undistorted pixel"
    return np.array([(cols * window).sum() / total + x0, (rows * window).sum() / total + y0])


def test_undistort_with_zero_distortion_is_identity(frames):
    undistort = pp.Undistorter(K, np.zeros(5))
    out = undistort(frames[0])
    assert out.shape == frames[0].shape and out.dtype == np.uint8
    assert np.abs(out.astype(int) - frames[0].astype(int)).max() <= 1


@pytest.mark.parametrize("model", ["pinhole", "fisheye"])
def test_undistort_returns_distorted_point_to_its_pixel(model):
    rays = _rays(UNDISTORTED_PIXELS)
    zero = np.zeros(3)
    if model == "pinhole":
        distorted, _ = cv2.projectPoints(rays, zero, zero, K, PINHOLE_D)
        undistort = pp.Undistorter(K, PINHOLE_D, "pinhole")
    else:
        distorted, _ = cv2.fisheye.projectPoints(rays, zero, zero, K, FISHEYE_D)
        undistort = pp.Undistorter(K, FISHEYE_D, "fisheye")
    distorted = distorted.reshape(-1, 2)
    # The points really move, so landing back on the undistorted pixel is a real check.
    assert np.linalg.norm(distorted - UNDISTORTED_PIXELS, axis=1).max() > 5
    for pixel, seen in zip(UNDISTORTED_PIXELS, distorted):
        out = undistort(_blob(seen))
        np.testing.assert_allclose(_centroid_near(out, pixel), pixel, atol=1.0)


def test_undistorter_caches_maps_and_handles_stacks(frames):
    undistort = pp.Undistorter(K.reshape(-1).tolist(), PINHOLE_D.tolist(), "plumb_bob")
    first = undistort.maps(360, 480)
    assert undistort.maps(360, 480) is first
    stack = undistort(frames[:2])
    assert stack.shape == frames[:2].shape
    np.testing.assert_array_equal(stack[1], undistort(frames[1]))
    assert undistort(frames[0][..., :1]).shape == (360, 480, 1)


@pytest.mark.parametrize("kwargs, field", [
    ({"K": np.eye(3)[:2]}, "'K'"),
    ({"K": np.diag([0.0, 300.0, 1.0])}, "'K'"),
    ({"K": np.array([[300.0, 0, 240], [0, 300, 180], [0, 1, 1]])}, "'K'"),
    ({"K": [["a", 0, 0], [0, 1, 0], [0, 0, 1]]}, "'K'"),
    ({"K": np.diag([300.0, np.inf, 1.0])}, "'K'"),
    ({"D": [0.1, 0.2, 0.3]}, "'D'"),
    ({"D": [np.nan, 0, 0, 0, 0]}, "'D'"),
    ({"D": np.zeros(5), "model": "fisheye"}, "'D'"),
    ({"model": "kannala_brandt"}, "'model'"),
    ({"model": None}, "'model'"),
    ({"new_K": np.ones((3, 3))}, "'new_K'"),
])
def test_bad_calibration_raises(kwargs, field):
    args = {"K": K, "D": PINHOLE_D, "model": "pinhole", **kwargs}
    field = field[:-1] + r"(\[\d\])?'"  # the field, or one entry of it: 'K' or 'K[0]'
    with pytest.raises(FsjaxError, match=field):
        pp.Undistorter(**args)


def test_undistort_rejects_non_uint8_frame():
    with pytest.raises(FsjaxError, match="uint8"):
        pp.Undistorter(K, np.zeros(5))(np.zeros((360, 480, 3), np.float32))
